"""Cost of the blast scene's step: microseconds per particle-step and per beam-step, steps per second.

    python benchmarks/bench_blast.py [--tiny] [--steps N] [--out DIR]

Builds the default blast (``bpmjax.scenes.blast``; ``--tiny``: a 0.2 m block of a few hundred spheres), runs
one warm-up call (compilation) and then ``--steps`` steps in the run's own calls of ``blast.CALL_STEPS``
steps during the pulse (t from 0: the costly part, with the contact list rebuilt as the crushed zone moves),
and writes ``<out>/blast.json`` (default ``benchmarks/results``).  The paper-size figure is an extrapolation
from this one at the same cost per particle-step, marked as such.  Not measured here: the speed-against-error
rows of issue #17 (dt_safety and precision against a float64 reference).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _machine import machine_info, write_json  # noqa: E402

PAPER_SPHERES = 405_672  # the seed paper's blast specimen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="a 0.2 m block (seconds), for the smoke test")
    ap.add_argument("--steps", type=int, default=None, help="timed steps (default 1024; tiny 256)")
    ap.add_argument("--out", default=None, help="folder of blast.json (default benchmarks/results)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from bpmjax.core import engine
    from bpmjax.scenes import blast

    if args.tiny:
        cfg = blast.load_config(overrides={"specimen": {"size": [0.2, 0.2, 0.2], "r_min": 0.014, "r_max": 0.019},
                                           "borehole": {"radius": 0.025, "charge_length": 0.07, "stemming": 0.06}},
                                layers=[{"thickness": 0.1}, {"thickness": 0.1}])
    else:
        cfg = blast.load_config()
    steps = args.steps or (256 if args.tiny else 1024)
    calls = max(1, steps // blast.CALL_STEPS)
    t0 = time.perf_counter()
    setup = blast.build_blast(cfg)
    build_s = time.perf_counter() - t0
    state = setup.state
    t0 = time.perf_counter()
    state, _ = engine.advance(setup.model, setup.params, state, blast.CALL_STEPS)
    jax.block_until_ready(state.position)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(calls):
        state, _ = engine.advance(setup.model, setup.params, state, blast.CALL_STEPS)
    jax.block_until_ready(state.position)
    wall = time.perf_counter() - t0
    n_steps = calls * blast.CALL_STEPS
    n, b = setup.model.spec.n_particles, setup.model.spec.n_beams
    per_step = wall / n_steps
    steps_20ms = 20e-3 / setup.dt
    row = {
        "particles": n, "beams": b, "precision": setup.model.spec.precision, "dt_s": setup.dt,
        "timed_steps": n_steps, "simulated_from_s": 0.0, "wall_seconds": wall, "build_seconds": build_s,
        "first_call_seconds_with_compilation": compile_s, "steps_per_second": 1.0 / per_step,
        "us_per_particle_step": per_step / n * 1e6, "us_per_beam_step": per_step / max(b, 1) * 1e6,
        "contact_capacity": setup.model.spec.contacts.neighbours.capacity,
        "estimated_seconds_to_20ms": per_step * steps_20ms,
        "broken_beams_at_end": int((state.damage >= 0.5).sum()),
        "overflowed": bool(int(state.error) != 0),
    }
    paper = {
        "particles": PAPER_SPHERES,
        "estimated_seconds_to_0_8ms_extrapolated": per_step / n * PAPER_SPHERES * 0.8e-3 / setup.dt,
        "estimated_seconds_to_20ms_extrapolated": per_step / n * PAPER_SPHERES * steps_20ms,
        "note": "extrapolated, not measured: the cost per particle-step of this block times the paper's spheres, at "
                "this block's dt (the paper preset's radii are close); a neighbour-list overflow would add reruns",
    }
    payload = {"benchmark": "blast", "tiny": bool(args.tiny), "machine": machine_info(), "row": row, "paper": paper,
               "units": "seconds s, us microseconds, dt_s s"}
    path = write_json("blast", payload, args.out)
    print(f"blast: {n} particles, {b} beams, {n_steps} steps in {wall:.2f} s: {row['us_per_particle_step']:.3f} us per "
          f"particle-step, {row['us_per_beam_step']:.3f} us per beam-step, {row['steps_per_second']:.1f} steps/s; "
          f"20 ms would take about {row['estimated_seconds_to_20ms']:.0f} s (dt {setup.dt:.3g} s); paper size "
          f"extrapolated: {paper['estimated_seconds_to_0_8ms_extrapolated'] / 60:.0f} min to 0.8 ms; wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
