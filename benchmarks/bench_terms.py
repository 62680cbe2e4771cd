"""Only what a scene needs: step cost with each optional physics term off, compiled in but idle, and on.

    python benchmarks/bench_terms.py           # 18^3 = 5,832 particles, float32 (~6 min on 2 cores)
    python benchmarks/bench_terms.py --tiny    # smoke run: 5^3 particles, 3 variants
    python benchmarks/bench_terms.py --out DIR # write terms.json / terms.png into DIR

Specimen: ``bench_contact_stage.block`` (imported): a jittered cubic block of bonded spheres
(spacing 1 mm), every particle started with the affine compression field of
``bench_contact_stage.compression_velocity`` at 0.1 m/s, hard breakage, float32, one dt
(0.5 x the critical step of the walls model) for every variant.  The optional terms are ``Spec``
switches set through ``bpmjax.build.build_model`` (``rotation``, ``local_damping``,
``viscous_damping``, ``gravity``, ``contacts``, ``n_walls``); a switch that is False is not traced.

Variants (each compiled on its own, ``engine.advance.lower(...).compile()``):

* ``baseline``: beams only, rotation on (the ``Spec`` defaults), nothing else;
* ``off (rebuilt)``: the baseline built again with every switch passed explicitly as False and
  compiled again -- the "off" state of every switchable term; its difference to the baseline is
  the timing noise floor of this run;
* per term ``compiled, zero``: switch on with a zero coefficient (damping alpha = 0, c = 0, gravity
  (0, 0, 0); walls placed 1 m away from the block, so they never touch; contacts: the neighbour
  list and Hertz pairs compiled, every touching pair bonded, so no contact force);
* per term ``on``: switch on and acting (alpha = 0.7, c = 8e4 1/s, g = 9.81 m/s^2, walls on the
  top and bottom faces moving with them), and ``rotation off`` (spheres never rotate).

The compiled variants take turns call by call (round robin), so load from other jobs on the
machine hits them alike.  Reported per variant: median and min-max of us/particle-step over
``--repeats`` calls of ``--steps`` steps, in wall time and in the process's CPU time (the shared
machine's load makes wall time noisy; CPU time measures the work), the ratio to the baseline's median, the number of
instructions in the optimised HLO and XLA's flop estimate (``compiled.cost_analysis()``).
"""
from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

SPEED = 0.1  # m/s, compression field at the faces
ALPHA, VISCOUS, GRAVITY = 0.7, 8.0e4, (0.0, 0.0, -9.81)


def variants(tiny: bool):
    """(term, variant label, build_model switches, make_params keywords, walls mode)."""
    off = dict(rotation=True, local_damping=False, viscous_damping=False, gravity=False)
    v = [("baseline", "baseline", {}, {}, None),
         ("(all)", "off (rebuilt)", dict(off), {}, None),
         ("local damping", "compiled, zero", dict(local_damping=True), dict(damping_local=0.0), None)]
    if tiny:
        return v
    v += [("local damping", "on", dict(local_damping=True), dict(damping_local=ALPHA), None),
          ("viscous damping", "compiled, zero", dict(viscous_damping=True), dict(damping_viscous=0.0), None),
          ("viscous damping", "on", dict(viscous_damping=True), dict(damping_viscous=VISCOUS), None),
          ("gravity", "compiled, zero", dict(gravity=True), dict(gravity=(0.0, 0.0, 0.0)), None),
          ("gravity", "on", dict(gravity=True), dict(gravity=GRAVITY), None),
          ("rotation", "off", dict(rotation=False), {}, None),
          ("contacts", "compiled, zero", dict(contacts=True), {}, None),
          ("walls", "compiled, zero", dict(n_walls=2), {}, "far"),
          ("walls", "on", dict(n_walls=2), {}, "touching")]
    return v


class Variant:
    def __init__(self, term, name, switches, pkw, walls, x, r, pairs, dt, steps):
        import jax

        import bench_contact_stage as bcs
        from bpmjax.core import engine
        from bpmjax.core.build import build_model, make_params
        from bpmjax.contacts.stage import make_contact_params, make_wall_params

        self.term, self.name, self.steps, self.n = term, name, steps, len(r)
        model = build_model(x, r, pairs, precision="float32", breakage="hard", max_speed=2 * SPEED, **switches)
        kw = dict(pkw)
        spec = model.spec
        if spec.contacts is not None:
            kw["contact"] = make_contact_params(spec, bcs.E_CONTACT, bcs.NU_CONTACT, bcs.RESTITUTION, bcs.FRICTION)
        if walls:
            gap = 1.0 if walls == "far" else 0.0  # m
            lo, hi = x[:, 2].min() - r.max() - gap, x[:, 2].max() + r.max() + gap
            wall = dict(youngs_modulus=bcs.E_CONTACT, poisson=bcs.NU_CONTACT, friction=bcs.FRICTION)
            kw["walls"] = make_wall_params(spec, [
                dict(point=[0, 0, lo], normal=[0, 0, 1], velocity=[0, 0, SPEED], **wall),
                dict(point=[0, 0, hi], normal=[0, 0, -1], velocity=[0, 0, -SPEED], **wall)])
        self.model = model
        self.params = make_params(spec, beam_youngs_modulus=bcs.E_BEAM, dt=dt, **kw)
        self.state = jax.jit(engine.init)(model, self.params, x, velocity=bcs.compression_velocity(x, SPEED))
        jax.block_until_ready(self.state)
        t0 = time.perf_counter()
        self.compiled = engine.advance.lower(model, self.params, self.state, steps).compile()
        self.compile_s = time.perf_counter() - t0
        text = self.compiled.as_text()
        self.hlo_instructions = sum(1 for line in text.splitlines() if " = " in line)
        self.hlo_hash = hashlib.sha1(text.encode()).hexdigest()[:12]
        try:
            ca = self.compiled.cost_analysis()
            ca = ca[0] if isinstance(ca, (list, tuple)) else ca
            self.flops = float(ca.get("flops", float("nan")))
        except Exception:  # cost analysis is best effort on CPU
            self.flops = float("nan")
        self.state, _ = self.compiled(model, self.params, self.state)  # warm-up, not timed
        jax.block_until_ready(self.state)
        self.samples, self.cpu = [], []

    def call(self):
        import jax

        t0, c0 = time.perf_counter(), time.process_time()
        self.state, meas = self.compiled(self.model, self.params, self.state)
        jax.block_until_ready(self.state)
        self.samples.append(time.perf_counter() - t0)
        self.cpu.append(time.process_time() - c0)

    def row(self):
        per = [1e6 * s / (self.steps * self.n) for s in self.samples]
        cpu = [1e6 * s / (self.steps * self.n) for s in self.cpu]
        return {"cpu_us_per_particle_step": statistics.median(cpu), "cpu_us_per_particle_step_min": min(cpu),
                "cpu_us_per_particle_step_max": max(cpu),"term": self.term, "variant": self.name, "n_particles": self.n, "steps_per_call": self.steps,
                "repeats": len(per), "us_per_particle_step": statistics.median(per),
                "us_per_particle_step_min": min(per), "us_per_particle_step_max": max(per),
                "compile_s": self.compile_s, "hlo_instructions": self.hlo_instructions, "hlo_sha1": self.hlo_hash,
                "xla_flops_estimate": self.flops, "error_bits": int(self.state.error)}


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 0.45 * len(rows) + 1.5))
    labels = [f"{r['term']}: {r['variant']}" if r["term"] != "baseline" else "baseline" for r in rows]
    y = np.arange(len(rows))[::-1]
    med = np.array([r["cpu_us_per_particle_step"] for r in rows])
    lo = med - [r["cpu_us_per_particle_step_min"] for r in rows]
    hi = np.array([r["cpu_us_per_particle_step_max"] for r in rows]) - med
    colors = ["k" if r["term"] in ("baseline", "(all)") else ("C0" if "zero" in r["variant"] else "C1") for r in rows]
    ax.barh(y, med, xerr=[lo, hi], color=colors, alpha=0.75, capsize=3)
    ax.axvline(rows[0]["cpu_us_per_particle_step"], color="k", lw=0.7, ls="--")
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=8)
    ax.set_xlabel("CPU time per particle-step (us, process_time), median, bars min-max")
    ax.set_title(f"cost of each optional term, {rows[0]['n_particles']} particles, float32 "
                 "(black: off, blue: compiled with zero coefficient, orange: on)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: 5^3 particles, 3 variants, 2 repeats")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory for terms.json / terms.png")
    ap.add_argument("--n", type=int, default=18, help="block side in particles (18^3 = 5,832)")
    ap.add_argument("--steps", type=int, default=50, help="steps per timed call")
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # a script (the walls model's float64 critical step)
    import bench_contact_stage as bcs
    from _machine import machine_info, save_results

    n, steps, repeats = (5, 10, 2) if args.tiny else (args.n, args.steps, args.repeats)
    load_start = os.getloadavg()[0]
    x, r, pairs = bcs.block(n)
    dt, crit = bcs.time_step(x, r, pairs, SPEED)
    cases = []
    for term, name, sw, pkw, walls in variants(args.tiny):
        cases.append(Variant(term, name, sw, pkw, walls, x, r, pairs, dt, steps))
        print(f"  compiled {term}: {name} in {cases[-1].compile_s:.1f} s", flush=True)
    for _ in range(repeats):
        for c in cases:
            c.call()
    rows = [c.row() for c in cases]
    base, cbase = rows[0]["us_per_particle_step"], rows[0]["cpu_us_per_particle_step"]
    for row in rows:
        row["ratio_to_baseline"] = row["us_per_particle_step"] / base
        row["cpu_ratio_to_baseline"] = row["cpu_us_per_particle_step"] / cbase
        row["same_hlo_as_baseline"] = row["hlo_sha1"] == rows[0]["hlo_sha1"]
    print(f"\nN = {len(r)} particles, {len(pairs)} beams, float32, dt = {dt:.3g} s, {steps} steps x {repeats} "
          f"repeats (round robin)")
    print(f"{'term':16s} {'variant':15s} {'wall us/particle-step':>24s} {'x base':>6s} {'CPU us/particle-step':>24s} "
          f"{'x base':>6s} {'HLO instr':>9s} "
          f"{'same HLO':>8s} {'XLA flops':>10s} {'compile s':>9s}")
    for row in rows:
        spread = (f"{row['us_per_particle_step']:.3f} [{row['us_per_particle_step_min']:.3f}-"
                  f"{row['us_per_particle_step_max']:.3f}]")
        cspread = (f"{row['cpu_us_per_particle_step']:.3f} [{row['cpu_us_per_particle_step_min']:.3f}-"
                   f"{row['cpu_us_per_particle_step_max']:.3f}]")
        print(f"{row['term']:16s} {row['variant']:15s} {spread:>24s} {row['ratio_to_baseline']:6.3f} {cspread:>24s} "
              f"{row['cpu_ratio_to_baseline']:6.3f} "
              f"{row['hlo_instructions']:9d} {str(row['same_hlo_as_baseline']):>8s} {row['xla_flops_estimate']:10.3g} "
              f"{row['compile_s']:9.1f}")
    os.makedirs(args.out, exist_ok=True)
    name = "terms_tiny" if args.tiny else "terms"
    payload = {"benchmark": "terms", "tiny": args.tiny, "machine": machine_info(), "dt_s": dt,
               "critical_steps_s": crit, "speed_m_per_s": SPEED, "precision": "float32",
               "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]}, "rows": rows}
    save_results(name, payload, args.out, lambda png: plot(rows, png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
