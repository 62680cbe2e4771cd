"""Cost of the contact stage inside the real engine step, per particle-step.

A bonded block of n^3 spheres (simple-cubic lattice of spacing 1 mm, radius 0.45 mm,
random jitter of +-5 % of the spacing, beams between face neighbours by gap tolerance;
n = 22: 10,648 particles) is compressed by an affine velocity field (edge speed
``--speed`` m/s, the block's top and bottom faces closing) so that the neighbour list
has to be rebuilt from time to time.  Three builds of the same specimen:

- ``beams``: beams only, no contact search compiled,
- ``contacts``: beams + Hertz-Mindlin contacts (neighbour list, bonded pairs excluded),
- ``walls``: beams + contacts + 2 walls (platens on the top and bottom faces, moving with
  the faces' speed),

each in float32 and float64.  ``engine.advance`` of ``--steps`` steps is compiled ahead of
time (the compile time is reported) and then called ``--repeats`` times, each call going
on from the state the previous one left (so the block keeps compressing and the list keeps
being rebuilt); the cases take turns call by call, so that load from other jobs on a
shared machine hits them alike.  Reported: median and min-max of the microseconds per particle-step, and
the neighbour-list rebuilds per 1000 steps over all timed calls.

Run ``python benchmarks/bench_contact_stage.py`` (10,648 particles) or ``--tiny`` for a
smoke run (343 particles).  Prints a table, writes
``benchmarks/results/contact_stage[_tiny].json`` with the machine info.

``--compact`` (issue #16 item 2, "contacts only where they can load") times instead, on the
block at rest in float32 (every candidate pair bonded, no beam broken), the previous contact
path (``ContactSpec(compact=False)``: the Hertz law on every slot, a binary search for bonded
pairs every step, every sphere against every wall) against the compact one (the default:
candidates only, bonds recorded per slot at the list build, the wall law on touching spheres
only), each with 2 walls 1 m away ("far"), or pressed 0.5 % ("touching": no beam breaks within
the timed steps) or 5 % ("pressed": beams near the platens break within the first steps, so
the timed steps have contact candidates) of a radius into the top and bottom faces.  Three timings per variant, each in process CPU time, the min over
``--repeats`` (>= 5) of the mean of a batch of calls: the contact stage without walls
(``contacts.stage.loads``, jitted, at a fixed state: the list is not rebuilt), the wall stage
alone (``walls.wall_forces`` / ``walls.wall_forces_compact``) and the full step
(``engine.advance`` of ``--steps`` steps from rest).  Writes
``benchmarks/results/contact_stage_compact[_tiny].json`` with the 1-minute load average before
and after each variant.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: float64 needs it

import numpy as np  # noqa: E402

from bpmjax.core import engine  # noqa: E402
from bpmjax.packing.bonding import bond_pairs, coordination_number  # noqa: E402
from bpmjax.core.build import build_model, make_params  # noqa: E402
from bpmjax.contacts.stage import make_contact_params, make_wall_params  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine import machine_info  # noqa: E402  (one machine record for every benchmark, its loads included)

SPACING = 1e-3  # m
E_BEAM = 10e9  # Pa
E_CONTACT, NU_CONTACT, RESTITUTION, FRICTION = 10e9, 0.25, 0.5, 0.5
CASES = ("beams", "contacts", "walls")


def block(n: int, jitter: float = 0.05, seed: int = 0):
    """(positions (n^3, 3) m, radii (n^3,) m, beam pairs (B, 2)) of a jittered cubic block."""
    rng = np.random.default_rng(seed)
    g = np.arange(n) * SPACING
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + rng.uniform(-jitter, jitter, x.shape) * SPACING
    # radius 0.45 mm: face neighbours come no closer than 0.9 mm, so no sphere overlaps another
    # (a broken bond then opens gently instead of firing a Hertz overlap), gaps 0-0.2 mm
    r = np.full(len(x), 0.5 * (1.0 - 2.0 * jitter) * SPACING)
    # tolerance 0.3 x 0.9 mm = 0.27 mm: every face neighbour, no face diagonal (gap >= 0.37 mm)
    return x, r, bond_pairs(x, r, gap_tolerance=0.3)


def compression_velocity(x, speed):
    """Affine field closing the block along z at +-speed on its faces, bulging in x, y by half."""
    c = 0.5 * (x.min(0) + x.max(0))
    half = 0.5 * (x.max(0) - x.min(0))
    rate = speed / half[2]
    v = np.empty_like(x)
    v[:, 2] = -rate * (x[:, 2] - c[2])
    v[:, :2] = 0.5 * rate * (x[:, :2] - c[:2])
    return v


def setup(case, precision, x, r, pairs, speed):
    """(model, params, state) of one case."""
    n_walls = 2 if case == "walls" else 0
    model = build_model(x, r, pairs, contacts=case != "beams", n_walls=n_walls, max_speed=2 * speed,
                        precision=precision, breakage="hard")
    spec = model.spec
    kw = {}
    if case != "beams":
        kw["contact"] = make_contact_params(spec, E_CONTACT, NU_CONTACT, RESTITUTION, FRICTION)
    if n_walls:
        lo, hi = x[:, 2].min() - r.max(), x[:, 2].max() + r.max()
        kw["walls"] = make_wall_params(spec, [
            dict(point=[0, 0, lo], normal=[0, 0, 1], velocity=[0, 0, speed],
                 youngs_modulus=E_CONTACT, poisson=NU_CONTACT, friction=FRICTION),
            dict(point=[0, 0, hi], normal=[0, 0, -1], velocity=[0, 0, -speed],
                 youngs_modulus=E_CONTACT, poisson=NU_CONTACT, friction=FRICTION),
        ])
    return model, kw


def time_step(x, r, pairs, speed, safety=0.5):
    """One dt for every case: ``safety`` x the critical step of the beams + contacts + walls
    model in float64 (``bpmjax.timestep``: Lanczos on the beam stiffness, Hertz limit of an
    impact at ``max_speed`` for the contacts and walls)."""
    from bpmjax.core.timestep import critical_time_step as full_critical

    model, kw = setup("walls", "float64", x, r, pairs, speed)
    params = make_params(model.spec, beam_youngs_modulus=E_BEAM, dt=1e-9, **kw)
    crit = full_critical(model, params, jax.jit(engine.init)(model, params, x))
    return safety * crit["critical"], crit


class Case:
    """One compiled case; ``call`` runs one timed chunk, going on from the last state."""

    def __init__(self, case, precision, x, r, pairs, speed, steps, dt):
        self.case, self.precision, self.steps = case, precision, steps
        self.n, self.n_beams = len(r), int(len(pairs))
        self.model, kw = setup(case, precision, x, r, pairs, speed)
        self.params = make_params(self.model.spec, beam_youngs_modulus=E_BEAM, dt=dt, **kw)
        self.state = jax.jit(engine.init)(self.model, self.params, x, velocity=compression_velocity(x, speed))
        jax.block_until_ready(self.state)
        t0 = time.perf_counter()
        self.compiled = engine.advance.lower(self.model, self.params, self.state, steps).compile()
        self.compile_s = time.perf_counter() - t0
        self.state, self.meas = self.compiled(self.model, self.params, self.state)  # warm-up, not timed
        jax.block_until_ready(self.state)
        self.rebuilds0 = self._rebuilds()
        self.samples = []

    def _rebuilds(self):
        return int(self.state.contact.neighbours.rebuilds) if self.case != "beams" else 0

    def call(self):
        t0 = time.perf_counter()
        self.state, self.meas = self.compiled(self.model, self.params, self.state)
        jax.block_until_ready(self.state)
        self.samples.append(time.perf_counter() - t0)

    def row(self, dt):
        if int(self.state.error):
            raise RuntimeError(f"{self.case}/{self.precision}: error bits {int(self.state.error)}")
        per = [1e6 * s / (self.steps * self.n) for s in self.samples]
        meas = self.meas
        row = {
            "case": self.case,
            "precision": self.precision,
            "n_particles": self.n,
            "n_beams": self.n_beams,
            "steps_per_call": self.steps,
            "repeats": len(self.samples),
            "dt_s": dt,
            "compile_s": self.compile_s,
            "us_per_particle_step": statistics.median(per),
            "us_per_particle_step_min": min(per),
            "us_per_particle_step_max": max(per),
            # the same calls per beam (issue #16 item 5: beam densities differ between benchmarks)
            "ns_per_beam_step": 1e9 * statistics.median(self.samples) / (self.steps * self.n_beams),
            "call_s_median": statistics.median(self.samples),
            "broken_beams_end": float(np.asarray(meas.broken)[-1]),
        }
        if self.case != "beams":
            nl = self.state.contact.neighbours
            nspec = self.model.spec.contacts.neighbours
            rebuilds = self._rebuilds() - self.rebuilds0
            row.update(
                rebuilds=rebuilds,
                rebuilds_per_1000_steps=1000.0 * rebuilds / (self.steps * len(self.samples)),
                pairs_in_list=int(nl.n_pairs),
                capacity=nspec.capacity,
                skin_m=nspec.skin,
                contact_energy_end=float(np.asarray(meas.contact_energy)[-1]),
            )
        if self.case == "walls":
            row["wall_force_end_N"] = np.asarray(meas.wall_force)[-1, :, 2].tolist()
        return row


def _cpu_ms(fn, calls, repeats):
    """min over ``repeats`` of the process CPU ms per call of ``fn`` (a batch of ``calls`` calls)."""
    fn()  # warm-up (compiles)
    samples = []
    for _ in range(repeats):
        c0 = time.process_time()
        for _ in range(calls):
            fn()
        samples.append(1e3 * (time.process_time() - c0) / calls)
    return min(samples), statistics.median(samples)


def compact_benchmark(n, steps, repeats, calls, out):
    """Before/after of the compact contact stage (``--compact``); see the module docstring."""
    import dataclasses

    from bpmjax.contacts import stage as contact_stage
    from bpmjax.contacts import walls as wall_mod

    x, r, pairs = block(n)
    dt = 1.3e-7  # s, the dt of contact_stage.json (0.5 x the critical step of this block)
    rows = []
    for walls in ("far", "touching", "pressed"):
        base = build_model(x, r, pairs, contacts=True, n_walls=2, max_speed=2.0, precision="float32", breakage="hard")
        spec = base.spec
        gap = {"far": 1.0, "touching": -0.005 * float(r.max()), "pressed": -0.05 * float(r.max())}[walls]  # m
        lo, hi = x[:, 2].min() - r.max() - gap, x[:, 2].max() + r.max() + gap
        wp = make_wall_params(spec, [
            dict(point=[0, 0, lo], normal=[0, 0, 1], youngs_modulus=E_CONTACT, poisson=NU_CONTACT, friction=FRICTION),
            dict(point=[0, 0, hi], normal=[0, 0, -1], youngs_modulus=E_CONTACT, poisson=NU_CONTACT, friction=FRICTION)])
        params = make_params(spec, beam_youngs_modulus=E_BEAM, dt=dt, walls=wp,
                             contact=make_contact_params(spec, E_CONTACT, NU_CONTACT, RESTITUTION, FRICTION))
        for compact in (False, True):
            load0 = os.getloadavg()[0]
            cspec = dataclasses.replace(spec.contacts, compact=compact)
            model = dataclasses.replace(base, spec=dataclasses.replace(spec, contacts=cspec))
            state = jax.jit(engine.init)(model, params, x)
            jax.block_until_ready(state)
            mass, _ = engine.particle_mass(params, model.topology)
            pairs_only = dataclasses.replace(model, spec=dataclasses.replace(model.spec, n_walls=0))
            stage_fn = jax.jit(contact_stage.loads)
            args = (params, state.contact, state.wall_position, state.position, state.velocity,
                    state.angular_velocity, mass, state.damage)
            if compact:
                k = model.spec.contacts.neighbours.wall_slots
                wall_fn = jax.jit(lambda *a: wall_mod.wall_forces_compact(*a, capacity=k)[:5])
            else:
                wall_fn = jax.jit(wall_mod.wall_forces)
            wargs = (state.wall_position, params.walls, state.position, state.velocity, state.angular_velocity,
                     model.topology.radius, mass, state.contact.wall_history, params.dt, params.contact)
            stage_min, stage_med = _cpu_ms(lambda: jax.block_until_ready(stage_fn(pairs_only, *args)), calls, repeats)
            wall_min, wall_med = _cpu_ms(lambda: jax.block_until_ready(wall_fn(*wargs)), calls, repeats)
            compiled = engine.advance.lower(model, params, state, steps).compile()
            step_min, step_med = _cpu_ms(lambda: jax.block_until_ready(compiled(model, params, state)), 1, repeats)
            final, meas = compiled(model, params, state)
            xz = np.asarray(state.position)[:, 2]
            touching = int(np.sum(r - (xz - lo) > 0) + np.sum(r - (hi - xz) > 0))
            f, _, cs, _, reaction, err = stage_fn(model, *args)
            row = dict(walls=walls, path="compact" if compact else "previous (compact=False)", n_particles=len(r),
                       n_beams=int(len(pairs)), pair_slots=model.spec.contacts.neighbours.capacity,
                       pairs_in_list=int(state.contact.neighbours.n_pairs),
                       candidate_slots=model.spec.contacts.neighbours.candidate_slots,
                       wall_slots=model.spec.contacts.neighbours.wall_slots,
                       sphere_wall_contacts_at_start=touching,
                       contact_stage_ms_min=stage_min, contact_stage_ms_median=stage_med,
                       wall_stage_ms_min=wall_min, wall_stage_ms_median=wall_med,
                       step_ms_min=step_min / steps, step_ms_median=step_med / steps,
                       us_per_particle_step_min=1e3 * step_min / steps / len(r),
                       ns_per_beam_step_min=1e6 * step_min / steps / max(len(pairs), 1),
                       steps_per_call=steps, stage_calls_per_repeat=calls, repeats=repeats,
                       wall_reaction_z_N=np.asarray(reaction)[:, 2].tolist(), error_bits=int(final.error) | int(err),
                       broken_beams_end=float(np.asarray(meas.broken)[-1]),
                       load_average_1min={"start": load0, "end": os.getloadavg()[0]})
            rows.append(row)
            print(f"walls {walls:8} {row['path']:25} contact stage {stage_min:7.3f} ms  wall stage {wall_min:7.3f} ms  "
                  f"step {row['step_ms_min']:7.3f} ms  (min of {repeats}, CPU time; load {load0:.2f})", flush=True)
    result = {"benchmark": "contact_stage_compact", "precision": "float32", "dt_s": dt, "machine": machine_info(),
              "timing": "process CPU time (all threads), min over repeats of the mean of a batch of calls",
              "results": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="smoke run: 7^3 = 343 particles, 2 repeats")
    parser.add_argument("--n", type=int, default=22, help="particles per block edge (default 22: 10,648)")
    parser.add_argument("--steps", type=int, default=100, help="steps per timed call")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--speed", type=float, default=1.0, help="m/s, closing speed of the top/bottom faces")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory, or a .json path (default benchmarks/results/contact_stage[_tiny].json)")
    parser.add_argument("--compact", action="store_true",
                        help="before/after of the compact contact stage on the block at rest (see the docstring)")
    args = parser.parse_args()
    if args.compact:
        n, steps, repeats = (7, 5, 2) if args.tiny else (args.n, min(args.steps, 20), max(args.repeats, 5))
        name = "contact_stage_compact_tiny.json" if args.tiny else "contact_stage_compact.json"
        out = args.out or (Path(__file__).parent / "results" / name)
        compact_benchmark(n, steps, repeats, 3 if args.tiny else 10, out if out.suffix == ".json" else out / name)
        return
    n, steps, repeats = (7, 20, 2) if args.tiny else (args.n, args.steps, args.repeats)
    name = "contact_stage_tiny.json" if args.tiny else "contact_stage.json"
    out = args.out or (Path(__file__).parent / "results" / name)
    if out.suffix != ".json":  # a directory
        out = out / name

    load_start = os.getloadavg()[0]  # other jobs on the machine skew the numbers
    x, r, pairs = block(n)
    dt, crit = time_step(x, r, pairs, args.speed)
    print("critical steps (s):", {k: f"{v:.3g}" for k, v in crit.items()}, flush=True)
    cases = []
    for precision in ("float32", "float64"):
        for case in CASES:
            cases.append(Case(case, precision, x, r, pairs, args.speed, steps, dt))
            print(f"  compiled {case}/{precision} in {cases[-1].compile_s:.1f} s", flush=True)
    # round robin: a burst of load from other jobs hits every case alike
    for _ in range(repeats):
        for c in cases:
            c.call()
    rows = [c.row(dt) for c in cases]

    print(f"\nN = {len(r)} particles, {len(pairs)} beams (Z = {coordination_number(pairs, len(r)):.2f}), "
          f"dt = {dt:.3g} s, {steps} steps x {repeats} repeats")
    print(f"{'case':9} {'dtype':8} {'us/particle-step':>26} {'compile s':>10} {'rebuilds/1000 steps':>20}"
          f" {'pairs':>8}")
    for row in rows:
        spread = (f"{row['us_per_particle_step']:7.3f} "
                  f"[{row['us_per_particle_step_min']:.3f}-{row['us_per_particle_step_max']:.3f}]")
        rb = f"{row['rebuilds_per_1000_steps']:.1f}" if "rebuilds" in row else "-"
        pr = f"{row['pairs_in_list']}" if "pairs_in_list" in row else "-"
        print(f"{row['case']:9} {row['precision']:8} {spread:>26} {row['compile_s']:10.1f} {rb:>20} {pr:>8}")
    result = {"benchmark": "contact_stage", "tiny": args.tiny, "steps_per_call": steps, "repeats": repeats,
              "speed_m_per_s": args.speed, "dt_s": dt, "critical_steps_s": crit, "machine": machine_info(),
              "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
              "results": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
