"""Beams-only step: microseconds per particle-step, nanoseconds per beam-step and compile time, float32 and float64,
with float32's error against float64 (positions and the driven face's force after the same steps at the same dt).

A jittered simple-cubic block of n^3 bonded spheres (1 mm), undamped, no contacts,
one fixed and one driven group (so groups are compiled in).  Each figure is the
median of ``--repeats`` timed chunks, with min and max.  Run:

    python benchmarks/bench_engine.py            # ~10,000 particles (22^3)
    python benchmarks/bench_engine.py --tiny     # smoke run
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _machine import machine_info, step_costs, write_json  # noqa: E402


def block(n, spacing=1e-3, jitter=0.05, seed=0):
    from bpmjax.packing.bonding import bond_pairs

    rng = np.random.default_rng(seed)
    g = np.arange(n) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + rng.uniform(-jitter, jitter, x.shape) * spacing
    r = np.full(len(x), 0.5 * spacing)
    return x, r, bond_pairs(x, r, gap_tolerance=0.6)


def measure(precision, n_side, steps, repeats, dt=None):
    import jax
    import jax.numpy as jnp

    from bpmjax.core import engine
    from bpmjax.core.build import Group, build_model, make_params
    from bpmjax.core.timestep import critical_time_step

    x, r, pairs = block(n_side)
    z = x[:, 2]
    groups = [
        Group("bottom", np.nonzero(z < z.min() + 0.5e-3)[0], fixed=True),
        Group("top", np.nonzero(z > z.max() - 0.5e-3)[0], velocity=[0.0, 0.0, -0.01]),
    ]
    model = build_model(x, r, pairs, groups=groups, breakage="hard", precision=precision)
    params = make_params(model.spec, groups, dt=1.0)
    s0 = engine.init(model, params, x)
    if dt is None:
        dt = 0.5 * critical_time_step(model, params, s0)["critical"]
    params = params._replace(dt=jnp.asarray(dt, model.spec.dtype))
    t0 = time.perf_counter()
    s, _ = engine.advance(model, params, s0, steps)
    jax.block_until_ready(s.position)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        s, meas = engine.advance(model, params, s, steps)
        jax.block_until_ready(s.position)
        times.append(time.perf_counter() - t0)
    row = {
        "precision": precision,
        "particles": len(x),
        "beams": len(pairs),
        "steps_per_repeat": steps,
        **step_costs(times, steps, len(x), len(pairs)),
        "compile_seconds": first - float(np.median(times)),
        "dt_s": dt,
        "top_force_n": float(np.asarray(meas.group_force)[-1, 1, 2]),
    }
    return row, np.asarray(s.position, np.float64)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: 6^3 particles, few steps")
    ap.add_argument("--side", type=int, default=22, help="block side in particles (22^3 = 10,648)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="output directory (default benchmarks/results; --tiny writes engine_tiny.json)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    side, steps, repeats = (6, 20, 2) if args.tiny else (args.side, args.steps, args.repeats)
    r64, x64 = measure("float64", side, steps, repeats)
    r32, x32 = measure("float32", side, steps, repeats, dt=r64["dt_s"])  # the same step, for the error figure
    rows = [r32, r64]
    # the error figure beside the speed: both precisions ran the same steps from the same state, so the float32
    # run's distance from the float64 one after (1 + repeats) x steps steps, relative to the float64 run's RMS
    # displacement from the start, and its top-platen force relative to float64's
    x0, _, _ = block(side)
    disp = float(np.sqrt(np.mean(np.sum((x64 - x0) ** 2, axis=1))))
    r32["position_error_vs_float64"] = float(np.sqrt(np.mean(np.sum((x32 - x64) ** 2, axis=1)))) / disp
    r32["top_force_error_vs_float64"] = r32["top_force_n"] / r64["top_force_n"] - 1.0
    print(f"{'precision':>9} {'particles':>9} {'beams':>7} {'us/particle-step (median [min-max])':>38} "
          f"{'ns/beam-step':>12} {'compile s':>9}")
    for r in rows:
        print(
            f"{r['precision']:>9} {r['particles']:>9} {r['beams']:>7} "
            f"{r['us_per_particle_step_median']:>14.3f} [{r['us_per_particle_step_min']:.3f}-{r['us_per_particle_step_max']:.3f}]"
            f"{'':>10} {r['ns_per_beam_step_median']:>12.1f} {r['compile_seconds']:>9.2f}"
        )
    print(f"float32 against float64 after {(1 + repeats) * steps} steps: positions {r32['position_error_vs_float64']:.2e} "
          f"of the RMS displacement, top force {100 * r32['top_force_error_vs_float64']:+.4f} %")
    if not args.tiny or args.out:
        name = "engine_tiny" if args.tiny else "engine"
        print("written:", write_json(name, {"machine": machine_info(), "rows": rows}, args.out))
    return rows


if __name__ == "__main__":
    main()
