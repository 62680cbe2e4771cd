"""Gradient cost: time and peak memory of jax.grad through a rollout against the forward run.

    python benchmarks/bench_gradient.py           # 125 particles, 1k / 5k / 20k steps (~25 min on the loaded 2 cores)
    python benchmarks/bench_gradient.py --steps 1000 5000 20000 50000   # + 50k steps (K = 250)
    python benchmarks/bench_gradient.py --tiny    # smoke run: 64 particles, 200 steps
    python benchmarks/bench_gradient.py --out DIR # write gradient.json / gradient.png into DIR

Specimen: ``bench_engine.block`` (imported), a jittered cubic block of 5^3 = 125 bonded spheres
(1 mm), bottom layer fixed, top layer driven down at 1 mm/s, beams unbreakable (breakage "off":
the derivative is smooth), viscous damping 1e4 1/s, float64, dt = 0.5 x the critical step.

Loss: the beam strain energy at the last step (J); the derivative is taken with respect to
``Params.beam_youngs_modulus`` (Pa).  Cases, each in its own fresh Python process (so that the
peak memory of one does not pollute another):

* ``forward``: ``jit(loss)``;
* ``grad``: ``jit(grad(loss))`` through ``engine.rollout(..., checkpoints=None)`` (every step's
  residuals kept: memory O(n));
* ``grad K=k``: through ``engine.rollout(..., checkpoints=k)`` (k segments, each recomputed in the
  backward pass: memory O(k + n/k) states); K = 10 and 100 at 1k steps, K = 100 at 5k and 20k,
  K = 250 at 50k (not in the default run: on the shared, overloaded machine a 50k-step gradient
  took longer than the time budget of this benchmark).

Compiled ahead of time (``jit(...).lower(E).compile()``, compile time reported), then timed in wall
time (``perf_counter``) and the process's CPU time (``process_time``, all threads; on the shared
machine wall time is mostly the other jobs' load, so the plot uses CPU time):
median (min-max) of 3 calls at 1k steps, 2 at 5k, ONE at 20k and 50k (a long gradient takes
minutes on the shared 2-core machine; those rows have no spread).  Memory:
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of the case's process at the end
(host RAM); ``rss_before_mib`` is the resident size after building the model and before compiling,
so ``peak - before`` is what compiling and running the case added.  The un-checkpointed gradient is
capped: it is not run when the memory extrapolated linearly from the previous step count exceeds
``--cap-mib`` (default 4096 MiB; 3 other jobs share this 24 GiB machine); the skipped case is
listed with its extrapolated figure.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

STEPS = [1000, 5000, 20000]  # --steps 1000 5000 20000 50000 adds the 50k case (K = 250)
KS_BY_STEPS = {1000: [10, 100], 5000: [100], 20000: [100], 50000: [250]}  # K = checkpoints
REPEATS = {1000: 3, 5000: 2, 20000: 1, 50000: 1}


def child(job: dict) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)  # a script: float64 needs it
    import jax.numpy as jnp

    from bench_engine import block
    from bpmjax.core import engine
    from bpmjax.core.build import Group, build_model, make_params
    from bpmjax.core.timestep import critical_time_step

    x, r, pairs = block(job["side"])
    z = x[:, 2]
    groups = [Group("bottom", np.nonzero(z < z.min() + 0.5e-3)[0], fixed=True),
              Group("top", np.nonzero(z > z.max() - 0.5e-3)[0], velocity=[0.0, 0.0, -1e-3])]
    model = build_model(x, r, pairs, groups=groups, breakage="off", viscous_damping=True, precision="float64")
    params = make_params(model.spec, groups, dt=1.0, damping_viscous=1e4)
    s0 = engine.init(model, params, x)
    dt = 0.5 * critical_time_step(model, params, s0)["critical"]
    params = params._replace(dt=jnp.asarray(dt))
    n, k = job["steps"], job["checkpoints"]

    def loss(e_beam):
        p = params._replace(beam_youngs_modulus=e_beam)
        _, meas = engine.rollout(model, p, s0, n, checkpoints=k)
        return meas.beam_energy[-1]

    fn = jax.jit(loss) if job["mode"] == "forward" else jax.jit(jax.grad(loss))
    e0 = params.beam_youngs_modulus
    from _machine import rss_mib

    rss0 = rss_mib()
    t0 = time.perf_counter()
    fn = fn.lower(e0).compile()
    compile_s = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(job["repeats"]):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn(e0))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    med = float(np.median(times))
    return {**job, "n_particles": len(x), "n_beams": len(pairs), "dt_s": dt,
            "seconds_median": med, "seconds_min": min(times), "seconds_max": max(times),
            "cpu_seconds_median": float(np.median(cpu)), "cpu_seconds_min": min(cpu), "cpu_seconds_max": max(cpu),
            "us_per_step_median": med / n * 1e6, "compile_s": compile_s,
            "value": np.asarray(out).tolist(), "rss_before_mib": rss0,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "load_avg_1min_end": os.getloadavg()[0]}


def run_child(job: dict, timeout: float) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(job)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {**job, "failed": f"timed out after {timeout:g} s"}
    if p.returncode != 0:
        return {**job, "failed": f"exit {p.returncode}: {p.stderr[-1500:]}"}
    return json.loads(p.stdout.strip().splitlines()[-1])


def label(row):
    if row["mode"] == "forward":
        return "forward"
    return "grad" if not row["checkpoints"] else f"grad K={row['checkpoints']}"


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11.5, 4.4))
    names = []
    for r in rows:
        if label(r) not in names:
            names.append(label(r))
    for i, name in enumerate(names):
        sel = sorted((r for r in rows if label(r) == name and "failed" not in r and not r.get("skipped")),
                     key=lambda r: r["steps"])
        if not sel:
            continue
        n = [r["steps"] for r in sel]
        t = np.array([r["cpu_seconds_median"] for r in sel])
        err = [t - [r["cpu_seconds_min"] for r in sel], np.array([r["cpu_seconds_max"] for r in sel]) - t]
        ax[0].errorbar(n, t, yerr=err, marker="o", capsize=3, label=name, color=f"C{i}")
        ax[1].plot(n, [r["peak_rss_mib"] - r["rss_before_mib"] for r in sel], "o-", label=name, color=f"C{i}")
        skipped = [r for r in rows if label(r) == name and r.get("skipped")]
        for r in skipped:
            ax[1].plot([r["steps"]], [r["extrapolated_added_mib"]], "x", ms=10, color=f"C{i}",
                       label=f"{name}: not run, extrapolated")
    for a in ax:
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("rollout steps")
        a.legend(fontsize=7)
    ax[0].set_ylabel("CPU time per call (s, process_time), median, bars min-max")
    ax[1].set_ylabel("peak RSS added by compile + run (MiB)")
    fig.suptitle(f"gradient of the final beam energy w.r.t. beam Young's modulus, {rows[0].get('n_particles', '?')} "
                 f"particles, float64")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: 4^3 particles, 200 steps, K = 10")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory for gradient.json / gradient.png")
    ap.add_argument("--steps", type=int, nargs="+", default=STEPS)
    ap.add_argument("--cap-mib", type=float, default=4096.0, help="skip un-checkpointed cases extrapolated above this")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per case process")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    from _machine import machine_info, save_results

    side, steps_list, ks_by = (4, [200], {200: [10]}, ) if args.tiny else (5, args.steps, KS_BY_STEPS)
    rows = []
    last_plain = None  # (steps, added MiB) of the last un-checkpointed gradient that ran
    load_start = os.getloadavg()[0]
    for n in steps_list:
        repeats = 2 if args.tiny else REPEATS.get(n, 1)
        jobs = [dict(mode="forward", checkpoints=None)]
        jobs.append(dict(mode="grad", checkpoints=None))
        jobs += [dict(mode="grad", checkpoints=k) for k in ks_by.get(n, [10]) if n % k == 0]
        for j in jobs:
            job = dict(side=side, steps=n, repeats=repeats, **j)
            if j["mode"] == "grad" and not j["checkpoints"] and last_plain is not None:
                est = last_plain[1] * n / last_plain[0]
                if est > args.cap_mib:
                    rows.append({**job, "skipped": True, "extrapolated_added_mib": est,
                                 "reason": f"extrapolated {est:.0f} MiB > cap {args.cap_mib:.0f} MiB"})
                    print(f"  {n} steps, grad (no checkpoints): SKIPPED, extrapolated {est:.0f} MiB "
                          f"> cap {args.cap_mib:.0f} MiB", flush=True)
                    continue
            row = run_child(job, args.timeout)
            rows.append(row)
            if "failed" in row:
                print(f"  {n} steps, {label(row)}: FAILED {row['failed']}", flush=True)
                continue
            added = row["peak_rss_mib"] - row["rss_before_mib"]
            if j["mode"] == "grad" and not j["checkpoints"]:
                last_plain = (n, added)
            print(f"  {n:6d} steps, {label(row):12s}: {row['seconds_median']:8.2f} s, peak RSS {row['peak_rss_mib']:7.0f} "
                  f"MiB (+{added:.0f} MiB), value {row['value']}", flush=True)
    # ratios to the forward run of the same step count (same script run)
    for r in rows:
        fwd = next((f for f in rows if f["steps"] == r["steps"] and f["mode"] == "forward" and "seconds_median" in f),
                   None)
        if fwd is not None and "seconds_median" in r:
            r["time_ratio_to_forward"] = r["seconds_median"] / fwd["seconds_median"]
            r["cpu_ratio_to_forward"] = r["cpu_seconds_median"] / fwd["cpu_seconds_median"]
    print(f"\n{rows[0].get('n_particles', '?')} particles; median [min-max] of the repeats; "
          f"memory = peak RSS of the case's process (added = peak - RSS before compiling)")
    print(f"{'steps':>6s} {'case':12s} {'wall s':>24s} {'x fwd':>6s} {'CPU s':>24s} {'x fwd':>6s} "
          f"{'peak RSS MiB':>12s} {'added MiB':>9s} "
          f"{'compile s':>9s} {'dLoss/dE (J/Pa)':>16s}")
    for r in rows:
        if r.get("skipped"):
            print(f"{r['steps']:6d} {label(r):12s} {'not run: ' + r['reason']}")
            continue
        if "failed" in r:
            print(f"{r['steps']:6d} {label(r):12s} FAILED")
            continue
        t = f"{r['seconds_median']:.2f} [{r['seconds_min']:.2f}-{r['seconds_max']:.2f}]"
        c = f"{r['cpu_seconds_median']:.2f} [{r['cpu_seconds_min']:.2f}-{r['cpu_seconds_max']:.2f}]"
        v = r["value"][0] if isinstance(r["value"], list) else r["value"]
        print(f"{r['steps']:6d} {label(r):12s} {t:>24s} {r.get('time_ratio_to_forward', float('nan')):6.2f} "
              f"{c:>24s} {r.get('cpu_ratio_to_forward', float('nan')):6.2f} "
              f"{r['peak_rss_mib']:12.0f} {r['peak_rss_mib'] - r['rss_before_mib']:9.0f} "
              f"{r['compile_s']:9.1f} {v:16.6e}")
    os.makedirs(args.out, exist_ok=True)
    name = "gradient_tiny" if args.tiny else "gradient"
    payload = {"benchmark": "gradient", "tiny": args.tiny, "machine": machine_info(),
               "loss": "beam energy at the last step (J); derivative w.r.t. beam_youngs_modulus (Pa); "
                       "forward rows: value = loss (J)",
               "memory_note": "ru_maxrss of a fresh process per case (host RAM); rss_before_mib after building the "
                              "model, before compiling; jax memory_stats() is None on CPU",
               "cap_mib": args.cap_mib, "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
               "rows": rows}
    save_results(name, payload, args.out, lambda png: plot(rows, png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
