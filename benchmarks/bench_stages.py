"""Where the step's time goes: the time of each stage of ``engine.advance``, from XLA's own profiler.

The 10,648-sphere block of ``bench_contact_stage`` (22^3 jittered bonded spheres, beams + Hertz-Mindlin
contacts + 2 walls on its top and bottom faces closing at ``--speed``, float32, hard breakage, dt 0.5 x
the critical step), the case of issue #16's table.  ``engine.advance`` of ``--steps`` steps is compiled,
run once (warm-up), then run ``--repeats`` times under ``jax.profiler.trace``.  Every thunk XLA:CPU ran
(a fusion, a gather, the native beam kernel's custom call, ...) is attributed to a stage by the
``jax.named_scope`` path in its HLO metadata (``compiled.as_text()``):

* ``beam loads``: the ``beams`` scope (the native kernel, or the pure-JAX closed form);
* ``contacts (Hertz)``: ``contact_candidates`` / ``hertz_contacts`` / ``neighbour_bonds``;
* ``walls``: ``wall_contacts``;
* ``neighbour list``: ``neighbour_update`` / ``neighbour_build`` (the rebuild test every step, the rebuilds);
* ``integration``: ``integrate`` (and ``damping``, ``applied``);
* ``measures``: ``measure`` / ``energy``;
* ``other``: what carries no stage scope (loop control, copies between stages).

Containers (``while``, ``cond``, ``call``) are not counted themselves, only the thunks inside them; the
profiled step's wall time in which no thunk ran is ``between thunks`` (XLA's executor).  A stage's time is
the union of its thunks' intervals over every thread (a thunk split over the pool is counted once); XLA's
executor may run independent thunks side by side, so the stages can overlap (``stage_overlap_ms_profiled``,
the shares then add to more than 100 %).  The tracer
slows every thunk a little, so the shares are of the profiled step and each stage's milliseconds are
its share of the plain (unprofiled, min of ``--repeats`` calls) step: an estimate.  Times are wall
time; ``cpu_over_wall`` says how much of the step ran on the pool's threads besides.
Each variant runs in its own process: ``native`` (the C++ beam kernel, the default where it is built)
and ``jax`` (``BPMJAX_NATIVE=0``: the pure-JAX closed form).

    python benchmarks/bench_stages.py            # 10,648 spheres, ~2 min
    python benchmarks/bench_stages.py --tiny     # smoke run: 6^3 spheres
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import re
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine import machine_info, step_costs, write_json  # noqa: E402

STAGES = (
    ("beam loads", ("/beams",)),
    ("walls", ("wall_contacts",)),
    ("neighbour list", ("neighbour_update", "neighbour_build")),
    ("contacts (Hertz)", ("contact_candidates", "hertz_contacts", "neighbour_bonds", "/contacts")),
    ("integration", ("integrate", "damping", "applied")),
    ("measures", ("measure", "energy")),
)
CONTAINERS = re.compile(r"^(while|cond|call|conditional|case)(\.\d+)?$")
_INSTR = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?op_name="([^"]*)"')


def stage_of(op_name: str) -> str:
    """The stage of an HLO instruction from its ``op_name`` metadata (the innermost known scope wins)."""
    best, where = "other", -1
    for stage, keys in STAGES:
        for k in keys:
            i = op_name.rfind(k)
            if i > where:
                best, where = stage, i
    return best


def union_ns(spans) -> float:
    """Length of the union of (start, end) intervals (a stage's wall time when its thunks overlap)."""
    total, end = 0.0, None
    for a, b in sorted(spans):
        if end is None or a > end:
            total += b - a
            end = b
        elif b > end:
            total += b - end
            end = b
    return total


def op_names(hlo_text: str) -> dict:
    """{instruction name: op_name} of a compiled module's text."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def child(args):
    """One variant in this process: prints one JSON line."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax.profiler import ProfileData

    from bench_contact_stage import E_BEAM, block, compression_velocity, setup, time_step
    from bpmjax import native
    from bpmjax.core import engine
    from bpmjax.core.build import make_params

    x, r, pairs = block(args.n)
    # --tiny: the dt bench_contact_stage measured for this lattice (0.5 x its critical step; the spacing and
    # stiffnesses do not depend on the size), not the float64 Lanczos estimate (a minute of the smoke run)
    dt = 1.3e-7 if args.tiny else time_step(x, r, pairs, args.speed)[0]
    model, kw = setup("walls", "float32", x, r, pairs, args.speed)
    params = make_params(model.spec, beam_youngs_modulus=E_BEAM, dt=dt, **kw)
    state = jax.jit(engine.init)(model, params, x, velocity=compression_velocity(x, args.speed))
    compiled = engine.advance.lower(model, params, state, args.steps).compile()
    names = op_names(compiled.as_text())
    state, _ = compiled(model, params, state)
    jax.block_until_ready(state)
    walls, cpus = [], []
    for _ in range(args.repeats):  # unprofiled timing of the same calls
        t0, c0 = time.perf_counter(), time.process_time()
        state, _ = compiled(model, params, state)
        jax.block_until_ready(state)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            for _ in range(args.repeats):
                state, _ = compiled(model, params, state)
                jax.block_until_ready(state)
            traced_wall = time.perf_counter() - t0
        pd = ProfileData.from_file(glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0])
        spans, per_op = collections.defaultdict(list), collections.Counter()
        for plane in pd.planes:
            for line in plane.lines:
                for ev in line.events:
                    name = ev.name
                    if name not in names or CONTAINERS.match(name):
                        continue
                    stage = stage_of(names[name])
                    spans[stage].append((ev.start_ns, ev.start_ns + ev.duration_ns))
                    spans["(any)"].append((ev.start_ns, ev.start_ns + ev.duration_ns))
                    per_op[(stage, name)] += ev.duration_ns
        per_stage = {k: union_ns(v) for k, v in spans.items()}
        busy = per_stage.pop("(any)", 0.0)
    n_steps = args.steps * args.repeats
    step_ms = min(walls) / args.steps * 1e3
    # the profiled calls run slower than the plain ones (the tracer's own cost per thunk): the shares are
    # of the profiled step, and each stage's plain figure is its share of the plain step (an estimate)
    profiled_step_ms = traced_wall / n_steps * 1e3
    rows = {s: per_stage.get(s, 0) / n_steps / 1e6 for s, _ in STAGES + (("other", ()),)}
    rows["between thunks"] = max(profiled_step_ms - busy / n_steps / 1e6, 0.0)
    # XLA's executor runs independent thunks side by side on its pool: stages may overlap in time
    overlap_ms = sum(rows.values()) - profiled_step_ms
    shares = {s: v / profiled_step_ms for s, v in rows.items()}
    top = [{"stage": s, "thunk": n, "ms_per_step_profiled": v / n_steps / 1e6} for (s, n), v in per_op.most_common(8)]
    print(json.dumps({
        "variant": "native" if native.available() else "jax", "isa": native.isa(),
        "n_particles": int(len(r)), "n_beams": int(len(pairs)), "steps_per_call": args.steps, "repeats": args.repeats,
        "dt_s": float(dt), "step_ms_min": step_ms, "step_ms_median": float(np.median(walls)) / args.steps * 1e3,
        "cpu_over_wall": float(sum(cpus) / sum(walls)), "profiled_step_ms": profiled_step_ms,
        "stages_ms_per_step_profiled": rows, "stage_shares": shares, "stage_overlap_ms_profiled": overlap_ms,
        "stages_ms_per_step": {k: v * step_ms for k, v in shares.items()}, "top_thunks": top,
        "error_bits": int(state.error), **step_costs(walls, args.steps, int(len(r)), int(len(pairs))),
    }), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: 6^3 spheres, 20 steps")
    ap.add_argument("--n", type=int, default=22, help="spheres per edge of the block (22: 10,648)")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--speed", type=float, default=0.1, help="m/s, the faces' closing speed")
    ap.add_argument("--variants", default="native,jax")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    args = ap.parse_args(argv)
    if args.tiny:
        args.n, args.steps, args.repeats = 6, 20, 1
    if args.child:
        return child(args)
    load0 = os.getloadavg()
    rows = []
    for variant in args.variants.split(","):
        env = dict(os.environ)
        if variant == "jax":
            env["BPMJAX_NATIVE"] = "0"
        cmd = [sys.executable, os.path.abspath(__file__), "--child", "--n", str(args.n), "--steps", str(args.steps),
               "--repeats", str(args.repeats), "--speed", str(args.speed)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.exit(f"variant {variant} failed:\n{proc.stderr[-3000:]}")
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row["requested"] = variant
        rows.append(row)
        print(f"\n{row['variant']} ({row['n_particles']} spheres, {row['n_beams']} beams, float32): "
              f"{row['step_ms_min']:.2f} ms per step (min of {args.repeats} calls of {args.steps} steps; "
              f"CPU/wall {row['cpu_over_wall']:.2f}); error bits {row['error_bits']}")
        print(f"  {'stage':<18} {'ms/step':>8} {'share':>6}   (share of the profiled step, "
              f"{row['profiled_step_ms']:.2f} ms; ms = share x the plain step)")
        for s, v in sorted(row["stage_shares"].items(), key=lambda kv: -kv[1]):
            print(f"  {s:<18} {row['stages_ms_per_step'][s]:>8.3f} {100 * v:>5.1f}%")
        print(f"  (stages overlapping in time: {row['stage_overlap_ms_profiled']:.3f} ms of the profiled step)")
    payload = {"machine": machine_info(), "load_avg_1_5_15min_start": list(load0), "rows": rows,
               "units": "milliseconds of wall time per step (one thread); shares of the plain step's wall time",
               "note": "shares of the profiled step (the tracer's cost included); ms = share x the plain step"}
    path = write_json("stages", payload, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
