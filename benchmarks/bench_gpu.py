"""The GPU figures, in one run of at most 8 minutes: ``benchmarks/gpu.sh`` calls this script.

    python benchmarks/bench_gpu.py --out DIR          # the full set (meant for a GPU; runs anywhere)
    python benchmarks/bench_gpu.py --tiny --out DIR   # smoke run on CPU (under 3 minutes on 2 cores)

Parts, each in its own process with its own time budget, so that one slow or failing part costs only
its budget and the others still report:

* ``ucs_paper``: the seed article's UCS test (50 mm x 100 mm, ``bpmjax.scenes.ucs.PAPER_PRESET``, about
  21,400 spheres, float32) run to failure, or for ``--ucs-budget`` seconds (default 170); the figures are the steps run, wall
  seconds (compilation apart), microseconds per particle-step and nanoseconds per beam-step, and the
  summary (UCS, E) when the run completed, else the steps the run would still need at most (its strain
  limit) and the time that takes at the measured rate (marked as extrapolated);
* ``step_400k``: ``bench_scaling.py --sides 74`` (74^3 = 405,224 particles): the full step (beams,
  Hertz–Mindlin contacts with a neighbour list, two walls) and the beams-only step, float32 and float64;
* ``sweep``: ``bench_sweep.py`` at batch sizes 1, 4, 16 and 64: sweep members per second against a loop of
  single runs;
* ``blast``: ``bench_blast.py --part cost --steps 512``: the default blast block (4,769 spheres) during the pulse,
  microseconds per particle-step and per beam-step, steps per second (``--tiny``: its 0.2 m block);

``gpu.json`` holds each part's figures (or its failure and the tail of its output), the device and the
machine. ``--tiny``: a 242-sphere UCS test for 15 s, ``bench_scaling --tiny`` and ``bench_sweep --tiny``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

# seconds per part (full set): 170 s of the UCS run (its packing and compilation come on top, about a minute),
# 100 s of the 400k-particle step (two precisions), 60 s of the blast block, 100 s of sweeps; gpu.sh stops everything at 8 minutes and
# gpu.json is rewritten after every part, so what finished is kept
BUDGETS = {"ucs_paper": 170.0, "step_400k": 100.0, "blast": 60.0, "sweep": 100.0}
TINY_BUDGETS = {"ucs_paper": 15.0, "step_400k": 120.0, "blast": 120.0, "sweep": 120.0}


def ucs_child(budget: float, tiny: bool) -> dict:
    """The UCS part, in this (child) process: build, compile, run until failure or ``budget`` seconds."""
    import numpy as np

    from bpmjax.host.runner import Interrupted
    from bpmjax.packing.specimen import pack
    from bpmjax.scenes.ucs import PAPER_PRESET, build_ucs, load_config, run_ucs

    t0 = time.perf_counter()
    if tiny:
        cfg = load_config()
        specimen = pack("cylinder", diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3, refill=False)
    else:
        cfg = load_config(overrides=PAPER_PRESET)
        specimen = None  # packed from the preset's [specimen]
    setup = build_ucs(cfg, specimen=specimen)
    built = time.perf_counter() - t0
    n, b = setup.model.spec.n_particles, setup.n_beams
    max_steps = setup.steps_to(cfg["loading"]["strain_limit"])
    # compile the chunk outside the timed window: one curve point on a throw-away copy
    from bpmjax.core import engine

    t1 = time.perf_counter()
    state, _ = engine.advance(setup.model, setup.params, setup.state, setup.curve_every)
    np.asarray(state.position)
    compile_s = time.perf_counter() - t1
    deadline = time.perf_counter() + budget
    done = {"steps": 0}

    def stop(steps_done):
        done["steps"] = steps_done
        return time.perf_counter() > deadline

    t2 = time.perf_counter()
    row = {"n_particles": n, "n_beams": b, "dt_s": float(setup.params.dt), "build_s": built, "compile_s": compile_s,
           "max_steps": max_steps, "budget_s": budget}
    try:
        result = run_ucs(setup, quasi_static="ignore", interrupt=stop)
        wall = time.perf_counter() - t2
        s = result.summary
        row.update(status="complete", steps=result.steps, wall_s=wall, ucs_mpa=s["ucs_mpa"], young_gpa=s["young_gpa"],
                   poisson=s["poisson"], quasi_static_error=s["quasi_static_error"])
    except Interrupted:
        wall = time.perf_counter() - t2
        row.update(status=f"stopped at the budget ({budget:g} s)", steps=done["steps"], wall_s=wall)
    steps = max(row["steps"], 1)
    row["us_per_particle_step"] = wall / steps / n * 1e6
    row["ns_per_beam_step"] = wall / steps / max(b, 1) * 1e9
    row["steps_per_s"] = steps / wall
    if row["status"] != "complete":
        left = max_steps - row["steps"]
        row["extrapolated"] = {"steps_left_at_most": left, "seconds_left_at_most": left / row["steps_per_s"],
                               "note": "EXTRAPOLATED at the measured rate to the strain limit (the run stops earlier, "
                                       "after the peak, at [loading] stop_fraction)"}
    return row


def run_part(cmd: list, budget: float) -> tuple[dict | None, str]:
    """Run ``cmd`` with ``budget`` seconds (plus start-up slack); (its last JSON line or None, output tail)."""
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=budget + 60.0, cwd=os.path.dirname(HERE))
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        return None, f"timed out after {budget + 60.0:g} s\n" + out[-3000:]
    tail = (p.stdout + p.stderr)[-3000:]
    if p.returncode != 0:
        return None, f"exit {p.returncode}\n" + tail
    for line in reversed(p.stdout.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line), tail
    return {}, tail


def read_json(path: str):
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run on CPU (small sizes, short budgets)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "gpu"), help="folder for gpu.json and the parts' files")
    ap.add_argument("--ucs-budget", type=float, default=None, help="seconds of the UCS run (default 170; --tiny 15)")
    ap.add_argument("--ucs-child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.ucs_child:
        job = json.loads(args.ucs_child)
        print(json.dumps(ucs_child(job["budget"], job["tiny"])))
        return 0

    from _machine import machine_info, write_json

    budgets = dict(TINY_BUDGETS if args.tiny else BUDGETS)
    if args.ucs_budget is not None:
        budgets["ucs_paper"] = args.ucs_budget
    os.makedirs(args.out, exist_ok=True)
    py = sys.executable
    t_start = time.perf_counter()
    parts = {}
    name = "gpu_tiny" if args.tiny else "gpu"
    info = machine_info()

    def save():
        payload = {"benchmark": "gpu", "tiny": args.tiny, "machine": info, "budgets_s": budgets,
                   "total_s": time.perf_counter() - t_start, "parts": parts}
        return write_json(name, payload, args.out), payload

    print(f"ucs_paper: {'a 242-sphere UCS test' if args.tiny else 'the paper-size UCS test'}, "
          f"{budgets['ucs_paper']:g} s at most ...", flush=True)
    row, tail = run_part([py, __file__, "--ucs-child", json.dumps({"budget": budgets["ucs_paper"], "tiny": args.tiny})],
                         budgets["ucs_paper"] + 120.0)  # packing and compiling come before the timed run
    parts["ucs_paper"] = row if row is not None else {"failed": tail}
    print("  ", json.dumps(parts["ucs_paper"])[:400], flush=True)
    save()

    scaling_dir = os.path.join(args.out, "scaling")
    cmd = [py, os.path.join(HERE, "bench_scaling.py"), "--out", scaling_dir]
    cmd += ["--tiny"] if args.tiny else ["--sides", "74", "--repeats", "3", "--timeout", str(budgets["step_400k"])]
    print(f"step_400k: {' '.join(cmd[1:])} ...", flush=True)
    row, tail = run_part(cmd, 2 * budgets["step_400k"])  # two precisions, each in its own process
    data = read_json(os.path.join(scaling_dir, "scaling_tiny.json" if args.tiny else "scaling.json"))
    parts["step_400k"] = {"rows": data.get("rows") if data else None} if row is not None else {"failed": tail}
    print("  ", json.dumps(parts["step_400k"])[:400], flush=True)
    save()

    blast_dir = os.path.join(args.out, "blast")
    cmd = [py, os.path.join(HERE, "bench_blast.py"), "--part", "cost", "--out", blast_dir]
    cmd += ["--tiny"] if args.tiny else ["--steps", "512"]
    print(f"blast: {' '.join(cmd[1:])} ...", flush=True)
    row, tail = run_part(cmd, budgets["blast"])
    data = read_json(os.path.join(blast_dir, "blast.json"))
    parts["blast"] = data if row is not None and data else {"failed": tail}
    print("  ", json.dumps(parts["blast"])[:400], flush=True)
    save()

    sweep_dir = os.path.join(args.out, "sweep")
    cmd = [py, os.path.join(HERE, "bench_sweep.py"), "--out", sweep_dir]
    cmd += ["--tiny"] if args.tiny else ["--batches", "1,4,16,64", "--repeats", "2"]
    print(f"sweep: {' '.join(cmd[1:])} ...", flush=True)
    row, tail = run_part(cmd, budgets["sweep"])
    found = [f for f in os.listdir(sweep_dir) if f.endswith(".json")] if os.path.isdir(sweep_dir) else []
    parts["sweep"] = read_json(os.path.join(sweep_dir, found[0])) if row is not None and found else {"failed": tail}
    print("  ", json.dumps(parts["sweep"])[:400], flush=True)

    path, payload = save()
    print(f"written: {path} ({payload['total_s']:.0f} s)")
    failed = [k for k, v in parts.items() if "failed" in v]
    if failed:
        print(f"failed parts: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
