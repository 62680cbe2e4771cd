"""Beams-only step: microseconds per particle-step and compile time, float32 and float64.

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
from _machine import machine_info, write_json  # noqa: E402


def block(n, spacing=1e-3, jitter=0.05, seed=0):
    from bpmjax.packing.bonding import bond_pairs

    rng = np.random.default_rng(seed)
    g = np.arange(n) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + rng.uniform(-jitter, jitter, x.shape) * spacing
    r = np.full(len(x), 0.5 * spacing)
    return x, r, bond_pairs(x, r, gap_tolerance=0.6)


def measure(precision, n_side, steps, repeats):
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
    per = np.array(times) / (steps * len(x)) * 1e6
    return {
        "precision": precision,
        "particles": len(x),
        "beams": len(pairs),
        "steps_per_repeat": steps,
        "us_per_particle_step_median": float(np.median(per)),
        "us_per_particle_step_min": float(per.min()),
        "us_per_particle_step_max": float(per.max()),
        "compile_seconds": first - float(np.median(times)),
        "dt_s": dt,
    }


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
    rows = [measure(p, side, steps, repeats) for p in ("float32", "float64")]
    print(f"{'precision':>9} {'particles':>9} {'beams':>7} {'us/particle-step (median [min-max])':>38} {'compile s':>9}")
    for r in rows:
        print(
            f"{r['precision']:>9} {r['particles']:>9} {r['beams']:>7} "
            f"{r['us_per_particle_step_median']:>14.3f} [{r['us_per_particle_step_min']:.3f}-{r['us_per_particle_step_max']:.3f}]"
            f"{'':>10} {r['compile_seconds']:>9.2f}"
        )
    if not args.tiny or args.out:
        name = "engine_tiny" if args.tiny else "engine"
        print("written:", write_json(name, {"machine": machine_info(), "rows": rows}, args.out))
    return rows


if __name__ == "__main__":
    main()
