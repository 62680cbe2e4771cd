"""Batched sweeps: members per second against batch size, against a Python loop of single runs.

The UCS test of the calibration's default config (calibrate/data/default.toml: 12 mm x 24 mm,
about 400 spheres, float32) over a Latin hypercube of the two strength thresholds, run to a
fixed strain.  For each batch size b: ``calibrate.sweep.Sweeper.run_chunk`` on b members
(compile timed apart, then the median of ``--repeats`` timed chunks), members per second
and XLA's temporary memory of the compiled chunk (``memory_analysis``) per member against
the estimate ``member_bytes`` that ``batch_size = "auto"`` uses.  Baseline: the same
members one at a time through the unbatched, jitted run (``UCSProblem.curve``), the loop a
user would write.  The speed-up of batching is members/s batched over members/s looped.
A second baseline: the same single runs two at a time from one thread per core (what
``calibrate.ensemble`` does for the fit's seeds).  Every batched member is checked against its
single run (max |stress difference| / peak).

Devices: as ``bpmjax-calibrate sweep``, the CPU host is split into one JAX device per core
(``calibrate.sweep.use_cpu_cores``; ``--cpu-devices 1`` for one device), and a chunk's members are
shared among them (a ``shard_map``); the single runs use the first device.

    python benchmarks/bench_sweep.py                 # batch sizes 1..32
    python benchmarks/bench_sweep.py --tiny --out /tmp/b
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine import machine_info, write_json  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: small specimen, few steps, batch sizes 1 and 2")
    ap.add_argument("--batches", default="1,2,4,8,16,32", help="comma-separated batch sizes")
    ap.add_argument("--strain-end", type=float, default=0.004, help="axial strain each member runs to")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--precision", default="float32", choices=["float32", "float64"])
    ap.add_argument("--cpu-devices", type=int, default=None, help="CPU devices (default one per core, as the sweep command)")
    ap.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)  # float32 models are built float32 and stay float32 under x64
    from calibrate.sweep import use_cpu_cores

    use_cpu_cores(args.cpu_devices)
    import jax.numpy as jnp

    from bpmjax.scenes.ucs import build_ucs, load_config, load_specimen
    from calibrate.defaults import DEFAULT_CONFIG
    from calibrate.simulator import UCSProblem
    from calibrate.sweep import Range, Sweeper, design, member_bytes

    over = {"simulation": {"precision": args.precision}}
    batches = [int(b) for b in args.batches.split(",")]
    strain_end, n_points, repeats = args.strain_end, 20, args.repeats
    if args.tiny:
        over["specimen"] = {"diameter": 0.007, "height": 0.014, "r_min": 0.8e-3, "r_max": 1.0e-3, "seed": 1}
        batches, strain_end, n_points, repeats = [1, 2], 0.0005, 4, 1
    cfg = load_config(DEFAULT_CONFIG, overrides=over)
    setup = build_ucs(cfg, specimen=load_specimen(cfg))
    n = setup.model.spec.n_particles
    members = max(batches)
    table = design([Range("strain_threshold", 4e-3, 1e-2, "log"), Range("angle_threshold", 2e-2, 5e-2, "log")],
                   "lhs", members=members, seed=0)
    names = list(table)

    # baseline: a Python loop of single (unbatched) jitted runs
    sw1 = Sweeper(setup, names, strain_end, n_points)
    prob = UCSProblem(setup, sw1.n_record, sw1.curve_every)
    single = jax.jit(prob.curve)
    t0 = time.perf_counter()
    jax.block_until_ready(single({k: table[k][0] for k in names}))
    loop_compile = time.perf_counter() - t0
    loop_members = min(members, 2 if args.tiny else 8)
    single_stress, times = [], []
    for i in range(loop_members):
        t0 = time.perf_counter()
        out = jax.block_until_ready(single({k: jnp.asarray(table[k][i]) for k in names}))
        times.append(time.perf_counter() - t0)
        single_stress.append(np.asarray(out["axial_stress_MPa"], float))
    loop_rate = 1.0 / statistics.median(times)
    # the same single runs, one thread per core (jitted calls release the GIL)
    import concurrent.futures

    from calibrate.ensemble import default_threads

    workers = default_threads()
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        t0 = time.perf_counter()
        list(pool.map(lambda i: jax.block_until_ready(single({k: jnp.asarray(table[k][i]) for k in names})),
                      range(loop_members)))
        threads_s = time.perf_counter() - t0
    threads_rate = loop_members / threads_s
    steps = sw1.n_steps
    print(f"{n} spheres, {setup.n_beams} beams, {steps} steps per member ({args.precision}), "
          f"{len(jax.devices())} x {jax.devices()[0]}")
    print(f"loop of single runs: {statistics.median(times):.2f} s per member (min {min(times):.2f}, max {max(times):.2f}), "
          f"compile {loop_compile:.1f} s; {workers} threads of single runs: {threads_rate:.3f} members/s "
          f"({threads_rate / loop_rate:.2f}x the loop)")
    rows = []
    nd = len(jax.devices())
    # a chunk is split evenly among the devices: batch sizes are multiples of the device count
    batches = sorted({-(-b // nd) * nd for b in batches})
    for b in batches:
        sw = Sweeper(setup, names, strain_end, n_points)
        vals = {k: table[k][:b] for k in names}
        fn = sw._build()
        inputs = sw._inputs({k: np.asarray(v, float) for k, v in vals.items()}, b)
        t0 = time.perf_counter()
        compiled = fn.lower(inputs).compile()
        compile_s = time.perf_counter() - t0
        try:
            temp = compiled.memory_analysis().temp_size_in_bytes
        except Exception:  # not every backend reports it
            temp = None
        sw._compiled = compiled
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            raw = sw.run_chunk(vals, b)
            ts.append(time.perf_counter() - t0)
        med = statistics.median(ts)
        k = min(b, loop_members)
        err = max(float(np.max(np.abs(raw["axial_stress_MPa"][i] - single_stress[i])) / np.max(np.abs(single_stress[i])))
                  for i in range(k))
        row = {
            "batch": b, "compile_s": compile_s, "chunk_s_median": med, "chunk_s_min": min(ts), "chunk_s_max": max(ts),
            "members_per_s": b / med, "speedup_vs_loop": (b / med) / loop_rate,
            "speedup_vs_threads": (b / med) / threads_rate,
            "us_per_particle_step": med / (b * n * steps) * 1e6,
            "ns_per_beam_step": med / (b * setup.n_beams * steps) * 1e9,
            "xla_temp_bytes_per_member": None if temp is None else temp / b,
            "estimated_bytes_per_member": member_bytes(sw.setup, sw.n_record, sw.curve_every, False),
            "max_rel_stress_diff_vs_single": err, "failed": int(np.sum(raw["status"] != 0)),
        }
        rows.append(row)
        mem = "n/a" if temp is None else f"{temp / b / 1e6:.2f}"
        print(f"batch {b:>3}: {row['members_per_s']:.3f} members/s ({row['speedup_vs_loop']:.2f}x the loop), "
              f"chunk {med:.2f} s [{min(ts):.2f}-{max(ts):.2f}], {row['us_per_particle_step']:.2f} us/particle-step, "
              f"compile {compile_s:.1f} s, XLA temp {mem} MB/member (estimate {row['estimated_bytes_per_member'] / 1e6:.2f}), "
              f"max |diff| vs single {err:.1e} of the peak")
    best = max(rows, key=lambda r: r["members_per_s"])
    payload = {
        "machine": machine_info(),
        "settings": {"n_particles": n, "n_beams": setup.n_beams, "steps_per_member": steps, "precision": args.precision,
                     "strain_end": strain_end, "repeats": repeats, "config": DEFAULT_CONFIG,
                     "devices": [str(d) for d in jax.devices()]},
        "loop": {"seconds_per_member_median": statistics.median(times), "min": min(times), "max": max(times),
                 "members_per_s": loop_rate, "compile_s": loop_compile, "members": loop_members},
        "threads": {"workers": workers, "members": loop_members, "seconds": threads_s, "members_per_s": threads_rate,
                    "speedup_vs_loop": threads_rate / loop_rate},
        "batched": rows,
        "headline": {"best_batch": best["batch"], "speedup_vs_loop": best["speedup_vs_loop"],
                     "speedup_vs_threads": best["speedup_vs_threads"]},
        "units": "seconds, members per second, microseconds per particle-step, bytes",
    }
    path = write_json("sweep", payload, args.out)
    _plot(rows, loop_rate, threads_rate, workers, os.path.join(os.path.dirname(path), "sweep.png"), n, steps)
    print(f"best: batch {best['batch']}, {best['speedup_vs_loop']:.2f}x the loop of single runs, "
          f"{best['speedup_vs_threads']:.2f}x {workers} threads of single runs; wrote {path}")


def _plot(rows, loop_rate, threads_rate, workers, path, n, steps):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = [r["batch"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(b, [r["members_per_s"] for r in rows], "o-", label="batched (vmap)")
    lo = [r["batch"] / r["chunk_s_max"] for r in rows]
    hi = [r["batch"] / r["chunk_s_min"] for r in rows]
    ax.fill_between(b, lo, hi, alpha=0.2)
    ax.axhline(loop_rate, color="k", ls="--", label="loop of single runs")
    ax.axhline(threads_rate, color="grey", ls=":", label=f"single runs, {workers} threads")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("batch size (members per chunk)")
    ax.set_ylabel("members per second")
    ax.set_title(f"UCS sweep, {n} spheres, {steps} steps/member", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
