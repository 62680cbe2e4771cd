"""Throughput and scaling: microseconds per particle-step against particle count, float32 and float64.

    python benchmarks/bench_scaling.py              # N ~ 1k, 5k, 20k, 100k (about 6 min on 2 cores)
    python benchmarks/bench_scaling.py --tiny       # smoke run: 216 particles, float32
    python benchmarks/bench_scaling.py --out DIR    # write scaling.json / scaling.png into D

Specimen and loading are those of ``bench_contact_stage`` (its ``block``, ``setup``, ``Case``
and ``time_step`` are imported, not copied): a jittered cubic block of n^3 bonded spheres
(spacing 1 mm), compressed by an affine velocity field (1 m/s at the faces) so that the
neighbour list is rebuilt from time to time (face speed 1 m/s x side / 22, i.e. the strain rate of
bench_contact_stage's 22^3 block at every size: at a fixed face speed the small blocks strained 2 %
and overflowed their neighbour list).  Two steps are timed:

* ``full``: the UCS-like step, beams + Hertz-Mindlin contacts (neighbour list) + 2 walls;
* ``beams``: beams only (no contact search compiled).

Every (N, precision) runs in its own fresh Python process: first the beams-only step, then the
full step.  ``peak_rss_mib`` is ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of that process
(host RAM; JAX's ``Device.memory_stats()`` returns None on CPU, so it is not used) read after
each: the beams row is the beams-only peak, the full row the peak of the whole process, i.e.
max(beams, full) -- an upper bound of the full step's own peak.  ``rss_before_build_mib`` is
the resident size after importing JAX, before any model exists.  (One process per size and
precision rather than per step: on the shared 2-core machine each process start and compile
costs tens of seconds.)
Compile time is ``engine.advance.lower(...).compile()``.  The timed figure is the median (and
min-max) of ``--repeats`` calls of ``steps`` steps each, after one untimed warm-up call; the step
count per call falls with N (1.2e5 / N, between 10 and 120; the total strain stays ~1 %).  At
N >= 20k a call is only 10 steps: neighbour-list rebuilds (about 1.4 per 1000 steps here) are
then mostly outside the timed window, so the full-step figure at that size is a little low.

Two clocks: wall time (``perf_counter``) and the process's CPU time (``process_time``, all threads)
of each call.  On the shared machine (load average up to ~14 on 2 cores during the committed run)
wall time mostly measures the other jobs; CPU time measures the work, so the fit and the plot use
CPU time first (wall-time fits are in the JSON and the table too).

One time step for all sizes: 0.5 x the critical step of the 1000-particle full model in float64
(the lattice, radii and stiffnesses are the same at every size, so the limit is too).

Fit: least squares of log(us/particle-step) on log(N); the time per step then grows as N^(1+slope)
(slope 0 = linear).  Outputs: a table, ``scaling.json`` (machine info, every case) and
``scaling.png`` (us/particle-step and peak memory against N, log-log).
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

SIDES = [10, 17, 27, 46]  # 1,000 / 4,913 / 19,683 / 97,336 particles
SPEED = 1.0  # m/s, face closing speed of the 22^3 block of bench_contact_stage
REF_SIDE = 22  # the face speed is SPEED x side / REF_SIDE: the same strain rate at every size
STEPS_BUDGET = 1.2e5  # particle-steps per timed call
CASE_OF = {"full": "walls", "beams": "beams"}  # our names -> bench_contact_stage cases


def child(job: dict) -> list:
    """The beams-only then the full step of one (N, precision) in this (fresh) process; returns the rows."""
    import bench_contact_stage as bcs  # sets jax_enable_x64 (a script)
    import jax

    from _machine import rss_mib

    rss0 = rss_mib()
    x, r, pairs = bcs.block(job["side"])
    rows = []
    for step in ("beams", "full"):
        t0 = time.perf_counter()
        speed = SPEED * job["side"] / REF_SIDE  # m/s: the same strain rate (about 95 1/s) at every size
        c = bcs.Case(CASE_OF[step], job["precision"], x, r, pairs, speed, job["steps"], job["dt"])
        setup_s = time.perf_counter() - t0
        cpu = []
        for _ in range(job["repeats"]):
            t_cpu = time.process_time()
            c.call()
            cpu.append(time.process_time() - t_cpu)
        row = c.row(job["dt"])
        cpu_per = [1e6 * t / (job["steps"] * row["n_particles"]) for t in cpu]
        rows.append({
            "step": step,
            "precision": job["precision"],
            "n_particles": row["n_particles"],
            "n_beams": row["n_beams"],
            "steps_per_call": job["steps"],
            "repeats": job["repeats"],
            "us_per_particle_step": row["us_per_particle_step"],
            "us_per_particle_step_min": row["us_per_particle_step_min"],
            "us_per_particle_step_max": row["us_per_particle_step_max"],
            "cpu_us_per_particle_step": float(np.median(cpu_per)),
            "cpu_us_per_particle_step_min": min(cpu_per),
            "cpu_us_per_particle_step_max": max(cpu_per),
            "ns_per_beam_step": row["ns_per_beam_step"],
            "cpu_ns_per_beam_step": float(np.median(cpu)) / (job["steps"] * max(row["n_beams"], 1)) * 1e9,
            "compile_s": row["compile_s"],
            "setup_incl_compile_and_warmup_s": setup_s,
            "rebuilds_per_1000_steps": row.get("rebuilds_per_1000_steps"),
            "rss_before_build_mib": rss0,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "jax_memory_stats": jax.devices()[0].memory_stats(),
            "load_avg_1min_end": os.getloadavg()[0],
        })
        del c
    return rows


def run_child(job: dict, timeout: float) -> list:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(job)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        ok, tail = p.returncode == 0, p.stderr[-2000:]
    except subprocess.TimeoutExpired:
        ok, tail = False, f"timed out after {timeout:g} s"
    if not ok:
        return [{**job, "step": s, "failed": True, "stderr_tail": tail} for s in ("beams", "full")]
    rows = json.loads(p.stdout.strip().splitlines()[-1])
    for row in rows:
        row["process_wall_s"] = time.perf_counter() - t0
    return rows


def fit_exponent(rows, step, precision, key="us_per_particle_step"):
    sel = sorted((r for r in rows if r["step"] == step and r["precision"] == precision and not r.get("failed")),
                 key=lambda r: r["n_particles"])
    if len(sel) < 2:
        return None
    n = np.log([r["n_particles"] for r in sel])
    y = np.log([r[key] for r in sel])
    slope, intercept = np.polyfit(n, y, 1)
    return {"step": step, "precision": precision, "metric": key, "slope_us_per_particle_step": float(slope),
            "time_per_step_exponent": float(1.0 + slope), "prefactor_us": float(np.exp(intercept)),
            "sizes": [r["n_particles"] for r in sel]}


def plot(rows, fits, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.4))
    for k, (step, prec) in enumerate([(s, p) for s in ("full", "beams") for p in ("float32", "float64")]):
        sel = sorted((r for r in rows if r["step"] == step and r["precision"] == prec and not r.get("failed")),
                     key=lambda r: r["n_particles"])
        if not sel:
            continue
        n = np.array([r["n_particles"] for r in sel])
        y = np.array([r["cpu_us_per_particle_step"] for r in sel])
        lo = y - np.array([r["cpu_us_per_particle_step_min"] for r in sel])
        hi = np.array([r["cpu_us_per_particle_step_max"] for r in sel]) - y
        f = next((f for f in fits if f["step"] == step and f["precision"] == prec
                  and f["metric"] == "cpu_us_per_particle_step"), None)
        lab = f"{step}, {prec}" + (f" (CPU time/step ~ N^{f['time_per_step_exponent']:.2f})" if f else "")
        ax[0].errorbar(n, y, yerr=[lo, hi], marker="os^v"[k], capsize=3, label=lab, color=f"C{k}")
        ax[0].plot(n, [r["us_per_particle_step"] for r in sel], ls=":", marker="os^v"[k], mfc="none", color=f"C{k}",
                   alpha=0.6)
        ax[1].plot(n, [r["peak_rss_mib"] for r in sel], marker="os^v"[k], color=f"C{k}", label=f"{step}, {prec}")
        ax[2].plot(n, [r["compile_s"] for r in sel], marker="os^v"[k], color=f"C{k}", label=f"{step}, {prec}")
    for a in ax:
        a.set_xscale("log")
        a.set_xlabel("particles N")
        a.legend(fontsize=7)
    ax[0].set_yscale("log")
    ax[0].set_ylabel("CPU time per particle-step (us), median, bars min-max")
    ax[0].set_title("solid: CPU time, dotted: wall time (shared machine); flat = linear", fontsize=9)
    ax[1].set_yscale("log")
    ax[1].set_ylabel("peak RSS of the process (MiB)")
    ax[2].set_ylabel("compile time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: one size (216 particles), float32, 2 repeats")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory for scaling.json / scaling.png")
    ap.add_argument("--sides", type=int, nargs="+", default=SIDES, help="block sides (N = side^3)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per case process")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0

    import bench_contact_stage as bcs
    from _machine import machine_info, save_results

    sides, precisions, repeats = ([6], ["float32"], 2) if args.tiny else (args.sides, ["float32", "float64"], args.repeats)
    x, r, pairs = bcs.block(6 if args.tiny else 10)
    dt, crit = bcs.time_step(x, r, pairs, SPEED)
    load_start = os.getloadavg()[0]
    rows = []
    for side in sides:
        n = side**3
        steps = 10 if args.tiny else int(max(10, min(120, round(STEPS_BUDGET / n))))
        for prec in precisions:
            job = dict(side=side, precision=prec, steps=steps, repeats=repeats, dt=dt)
            for row in run_child(job, args.timeout):
                rows.append(row)
                if row.get("failed"):
                    print(f"  N={n} {prec} {row['step']}: FAILED\n{row['stderr_tail']}", flush=True)
                else:
                    print(f"  N={n:6d} {prec} {row['step']:5s}: {row['us_per_particle_step']:.3f} us/particle-step, "
                          f"compile {row['compile_s']:.1f} s, peak RSS {row['peak_rss_mib']:.0f} MiB", flush=True)
    fits = [f for f in (fit_exponent(rows, s, p, key) for key in ("cpu_us_per_particle_step", "us_per_particle_step")
                        for s in ("full", "beams") for p in precisions) if f]

    print(f"\ndt = {dt:.3g} s (0.5 x critical of the 1000-particle full model); median [min-max] of {repeats} calls")
    print(f"{'step':5s} {'dtype':8s} {'N':>7s} {'beams':>7s} {'steps/call':>10s} {'wall us/particle-step':>24s} "
          f"{'CPU us/particle-step':>24s} {'compile s':>9s} {'peak RSS MiB':>12s} {'RSS before MiB':>14s}")
    for row in rows:
        if row.get("failed"):
            print(f"{row['step']:5s} {row['precision']:8s} {row['side'] ** 3:7d} FAILED")
            continue
        spread = (f"{row['us_per_particle_step']:.3f} [{row['us_per_particle_step_min']:.3f}-"
                  f"{row['us_per_particle_step_max']:.3f}]")
        cspread = (f"{row['cpu_us_per_particle_step']:.3f} [{row['cpu_us_per_particle_step_min']:.3f}-"
                   f"{row['cpu_us_per_particle_step_max']:.3f}]")
        print(f"{row['step']:5s} {row['precision']:8s} {row['n_particles']:7d} {row['n_beams']:7d} "
              f"{row['steps_per_call']:10d} {spread:>24s} {cspread:>24s} {row['compile_s']:9.1f} {row['peak_rss_mib']:12.0f} "
              f"{row['rss_before_build_mib']:14.0f}")
    print("\npower-law fit of us/particle-step = a N^s  (time per step ~ N^(1+s)):")
    for f in fits:
        print(f"  {f['metric']:26s} {f['step']:5s} {f['precision']}: s = {f['slope_us_per_particle_step']:+.3f}, "
              f"time per step ~ N^{f['time_per_step_exponent']:.3f}")
    os.makedirs(args.out, exist_ok=True)
    name = "scaling_tiny" if args.tiny else "scaling"
    payload = {"benchmark": "scaling", "tiny": args.tiny, "machine": machine_info(), "dt_s": dt,
               "critical_steps_s": crit, "speed_m_per_s": SPEED,
               "memory_note": "peak_rss_mib = ru_maxrss of a fresh process per (N, precision), read after the beams-only "
                              "step (beams row) and after the full step (full row = max of both); host RAM incl. the "
                              "JAX runtime (rss_before_build_mib); jax memory_stats() is None on CPU",
               "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
               "fits": fits, "rows": rows}
    save_results(name, payload, args.out, lambda png: plot(rows, fits, png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
