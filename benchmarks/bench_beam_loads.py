"""Beam stage: the native kernel (``bpmjax.native``, what ``beams.loads`` runs on CPU when built) and the
pure-JAX closed form (``beams._closed_form_loads``) against the reverse-mode reference
(``beams.loads_reference``), alone and inside the full ``engine`` step.

    python benchmarks/bench_beam_loads.py           # 22^3 = 10,648 spheres, 30,492 beams, float32 and float64
    python benchmarks/bench_beam_loads.py --tiny    # smoke run: 5^3 spheres, float32 only, 2 repeats
    python benchmarks/bench_beam_loads.py --out DIR # write beam_loads.json into DIR
    python benchmarks/bench_beam_loads.py --cores 1 # pinned to one core (the recorded figures)
    python benchmarks/bench_beam_loads.py --paths closed_form,native --native-threads 0,1
    python benchmarks/bench_beam_loads.py --ucs     # also the whole step of the calibration's 412-sphere specimen

Specimen: ``bench_contact_stage.block`` (the jittered cubic block of bench_terms and
bench_contact_stage, spacing 1 mm, face-neighbour beams), hard breakage, E_beam 10 GPa.

* ``stage``: the beam loads alone, ``--evals`` evaluations in one compiled ``lax.scan`` at a
  deformed configuration (rest positions moved by N(0, 1 um), particles turned by N(0, 1 mrad)
  about each axis; each evaluation's input depends on the previous output, so none is hoisted
  or skipped); every output (forces, torques, damage, energy) is consumed.
Paths: ``reference``, ``closed_form`` (pure JAX), ``native`` (the C++ kernel, XLA's intra-op pool's
threads; ``native_t1``: one thread; skipped with a message when the kernel is not built).

* ``step``: ``--steps`` full velocity-Verlet steps (``engine.rollout``, beams only, rotation on),
  from ``engine.init`` with the compression field of ``bench_contact_stage.compression_velocity``
  at 0.1 m/s, each call going on from the state the last one left; dt = 0.5 x the critical step
  of a 6^3 block of the same lattice (float64 Lanczos; the step's cost does not depend on dt).
  Each variant is compiled with ``beams.loads`` swapped for its path's function while it is traced
  (the engine looks the function up at trace time).
* ``ucs_step`` (``--ucs``): the same on the calibration's specimen (``calibrate/data/default.toml``,
  412 spheres, its precision float32, platens and contacts as the fit runs them), from its
  ``build_ucs`` state.

Every variant is compiled ahead of time, then all take turns call by call (round robin,
``--repeats`` calls each), so load from other jobs hits them alike.  Reported: process CPU time
(``time.process_time``: the shared machine's load makes wall time noisy) per beam-evaluation
(ns; stage and step both divided by the number of beams) and per step (ms); min, median and max
over the repeats; wall time beside it; the 1-minute load average (``os.getloadavg``, the figures
``uptime`` prints) at each sample.  With ``--cores 1`` the process is pinned to one core before JAX
starts, so XLA:CPU runs one thread and the CPU time is the work itself: unpinned on the 2-core
machine, XLA spreads the larger loops over both cores whenever the other one is free, and the
process CPU time then counts both threads (up to twice the wall time).
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

SPEED = 0.1  # m/s


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def path_function(path):
    """The beam-load function of a path (primal only: the benchmark differentiates nothing)."""
    from bpmjax import native
    from bpmjax.core import beams

    if path == "reference":
        return beams.loads_reference
    if path == "closed_form":
        return beams._closed_form_loads
    threads = 1 if path == "native_t1" else 0

    def native_loads(spec, params, topo, position, quaternion, damage):
        eps_th, ang_th = beams.thresholds(spec, params, topo)
        return native.loads(spec, beams.section(params, topo), eps_th, ang_th, params.soft_temperature, topo,
                            position, quaternion, damage, threads=threads)

    return native_loads


class Variant:
    """One compiled variant; ``call`` times one call."""

    def __init__(self, kind, path, precision, x, r, pairs, dt, evals, steps, ucs=None):
        import jax
        import jax.numpy as jnp

        import bench_contact_stage as bcs
        from bpmjax.core import beams, engine
        from bpmjax.core import quaternion as quat
        from bpmjax.core.build import build_model, make_params

        self.kind, self.path, self.precision = kind, path, precision
        fn = path_function(path)
        if kind == "ucs_step":
            model, params, state = ucs
            self.n, self.n_beams = model.spec.n_particles, model.spec.n_beams
        else:
            self.n, self.n_beams = len(r), len(pairs)
            model = build_model(x, r, pairs, precision=precision, breakage="hard", max_speed=2 * SPEED)
            params = make_params(model.spec, beam_youngs_modulus=bcs.E_BEAM, dt=dt)
        spec, topo = model.spec, model.topology
        dtype = spec.dtype
        if kind == "stage":
            self.per_call = evals
            rng = np.random.default_rng(0)
            pos = jnp.asarray(x + rng.normal(size=x.shape) * 1e-6, dtype)
            q = jnp.asarray(quat.from_rotation_vector(jnp.asarray(rng.normal(size=x.shape) * 1e-3)), dtype)
            damage = jnp.zeros(spec.n_beams, dtype)

            def many(params, topo, pos, q, damage):  # the topology an argument, as in the engine
                def body(c, _):
                    f, t, d, e = fn(spec, params, topo, pos + c, q, damage)
                    # a dependence of the next input on every output, too small to move anything
                    return c + 1e-30 * (e + jnp.sum(f) + jnp.sum(t) + jnp.sum(d)), None

                return jax.lax.scan(body, jnp.zeros((), dtype), None, length=evals)[0]

            self.args = (params, topo, pos, q, damage)
            t0 = time.perf_counter()
            self.compiled = jax.jit(many).lower(*self.args).compile()
            self.compile_s = time.perf_counter() - t0
            self.carry = False
        else:
            self.per_call = steps
            if kind == "step":
                state = jax.jit(engine.init)(model, params, x, velocity=bcs.compression_velocity(x, SPEED))
            saved = beams.loads
            try:
                beams.loads = fn  # what engine.internal_loads calls, looked up while this is traced
                t0 = time.perf_counter()
                self.compiled = jax.jit(lambda m, p, s: engine.rollout(m, p, s, steps)[0]).lower(
                    model, params, state).compile()
                self.compile_s = time.perf_counter() - t0
            finally:
                beams.loads = saved
            self.args = (model, params, state)
            self.carry = True
        self._run()  # warm-up, not timed
        self.cpu, self.wall, self.load = [], [], []

    def _run(self):
        import jax

        out = self.compiled(*self.args)
        jax.block_until_ready(out)
        if self.carry:
            self.args = self.args[:2] + (out,)
        return out

    def call(self):
        self.load.append(os.getloadavg()[0])
        c0, t0 = time.process_time(), time.perf_counter()
        self._run()
        self.cpu.append(time.process_time() - c0)
        self.wall.append(time.perf_counter() - t0)

    def row(self):
        per_beam = [1e9 * s / (self.per_call * self.n_beams) for s in self.cpu]
        wall = [1e9 * s / (self.per_call * self.n_beams) for s in self.wall]
        row = {"kind": self.kind, "path": self.path, "precision": self.precision, "n_particles": self.n,
               "n_beams": self.n_beams, "evaluations_per_call": self.per_call, "repeats": len(per_beam),
               "cpu_ns_per_beam_min": min(per_beam), "cpu_ns_per_beam_median": statistics.median(per_beam),
               "cpu_ns_per_beam_max": max(per_beam), "wall_ns_per_beam_min": min(wall),
               "wall_ns_per_beam_median": statistics.median(wall),
               "cpu_ms_per_evaluation_min": 1e3 * min(self.cpu) / self.per_call,
               "load_average_1min_at_samples": self.load, "compile_s": self.compile_s}
        if self.kind != "stage":
            if int(self.args[2].error):
                raise RuntimeError(f"step {self.path} {self.precision}: error bits {int(self.args[2].error)}")
            row["cpu_us_per_particle_step_min"] = 1e6 * min(self.cpu) / (self.per_call * self.n)
        return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: 5^3 spheres, float32, 2 repeats")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory for beam_loads.json")
    ap.add_argument("--n", type=int, default=22, help="block side in spheres (22^3 = 10,648)")
    ap.add_argument("--evals", type=int, default=20, help="beam-load evaluations per timed stage call")
    ap.add_argument("--steps", type=int, default=20, help="steps per timed step call")
    ap.add_argument("--repeats", type=int, default=7, help="timed calls per variant (min is reported)")
    ap.add_argument("--precisions", default="float32,float64")
    ap.add_argument("--cores", type=int, default=0, help="pin the process to this many cores (0: as started)")
    ap.add_argument("--paths", default="reference,closed_form,native", help="reference, closed_form, native")
    ap.add_argument("--native-threads", default="0", help="native variants: 0 (the pool's threads) and/or 1")
    ap.add_argument("--kinds", default="stage,step", help="stage and/or step (the 10,648-sphere block)")
    ap.add_argument("--ucs", action="store_true", help="also ucs_step: the calibration's 412-sphere specimen")
    args = ap.parse_args(argv)
    if args.cores:
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[: args.cores])  # before JAX sizes its pools
    import jax

    jax.config.update("jax_enable_x64", True)  # a script: float64 needs it
    import bench_contact_stage as bcs
    from _machine import machine_info, save_results
    from bpmjax import native
    from bpmjax.core import engine
    from bpmjax.core.build import build_model, make_params
    from bpmjax.core.timestep import beam_critical_time_step

    n, repeats, precisions = (5, 2, ["float32"]) if args.tiny else (args.n, args.repeats, args.precisions.split(","))
    evals, steps = (3, 3) if args.tiny else (args.evals, args.steps)
    up_start = uptime()
    # dt from a small block of the same lattice (the critical step is a local property)
    xs, rs, ps = bcs.block(min(n, 6))
    small = build_model(xs, rs, ps, breakage="hard")
    sp = make_params(small.spec, beam_youngs_modulus=bcs.E_BEAM)
    dt = 0.5 * beam_critical_time_step(small, sp, engine.init(small, sp, xs))
    x, r, pairs = bcs.block(n)
    paths = []
    for path in args.paths.split(","):
        if path != "native":
            paths.append(path)
        elif not native.available():
            print(f"  native kernel not available ({native.unavailable_reason()}): its variants are skipped")
        else:
            paths += ["native" if t == "0" else "native_t1" for t in args.native_threads.split(",")]
    print(f"  native kernel: {native.isa() or 'not available'}")
    variants = []
    for precision in precisions:
        for kind in args.kinds.split(","):
            for path in paths:
                variants.append(Variant(kind, path, precision, x, r, pairs, dt, evals, steps))
                print(f"  compiled {kind} {path} {precision} in {variants[-1].compile_s:.1f} s", flush=True)
    if args.ucs:
        from bpmjax.scenes.ucs import build_ucs, load_config, load_specimen
        from calibrate.defaults import DEFAULT_CONFIG

        cfg = load_config(DEFAULT_CONFIG)
        setup = build_ucs(cfg, load_specimen(cfg, None))
        ucs = (setup.model, setup.params, setup.state)
        for path in paths:
            variants.append(Variant("ucs_step", path, setup.model.spec.precision, None, None, None, None, evals,
                                    steps * 5, ucs=ucs))
            print(f"  compiled ucs_step {path} in {variants[-1].compile_s:.1f} s", flush=True)
    for _ in range(repeats):
        for v in variants:
            v.call()
    rows = [v.row() for v in variants]
    up_end = uptime()
    print(f"\nN = {len(r)} spheres, {len(pairs)} beams, dt = {dt:.3g} s; {repeats} repeats round robin; "
          f"load at the samples {min(min(r_['load_average_1min_at_samples']) for r_ in rows):.2f}-"
          f"{max(max(r_['load_average_1min_at_samples']) for r_ in rows):.2f}")
    print(f"{'kind':8s} {'precision':9s} {'path':12s} {'CPU ns/beam min':>16s} {'median':>8s} {'wall min':>9s} "
          f"{'ms/eval':>8s} {'ref/this':>9s} {'closed/this':>11s}")
    summary = {}

    def ratio(row, path):
        other = [q for q in rows if q["kind"] == row["kind"] and q["precision"] == row["precision"] and q["path"] == path]
        return other[0]["cpu_ns_per_beam_min"] / row["cpu_ns_per_beam_min"] if other else float("nan")

    for row in rows:
        row["speedup_vs_reference"] = ratio(row, "reference")
        row["speedup_vs_closed_form"] = ratio(row, "closed_form")
        print(f"{row['kind']:8s} {row['precision']:9s} {row['path']:12s} {row['cpu_ns_per_beam_min']:16.1f} "
              f"{row['cpu_ns_per_beam_median']:8.1f} {row['wall_ns_per_beam_min']:9.1f} "
              f"{row['cpu_ms_per_evaluation_min']:8.2f} {row['speedup_vs_reference']:9.2f} {row['speedup_vs_closed_form']:11.2f}")
        summary[f"{row['kind']}/{row['precision']}/{row['path']}"] = round(row["cpu_ns_per_beam_min"], 1)
    payload = {"benchmark": "beam_loads", "tiny": args.tiny, "machine": machine_info(), "dt_s": dt,
               "speed_m_per_s": SPEED, "uptime": {"start": up_start, "end": up_end},
               "cpu_affinity": sorted(os.sched_getaffinity(0)), "native_isa": native.isa(),
               "cpu_ns_per_beam_min": summary, "rows": rows}
    save_results("beam_loads_tiny" if args.tiny else "beam_loads", payload, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
