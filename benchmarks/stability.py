"""Stability on hard cases, the long versions of tests/test_stability.py (issue 9).

    python benchmarks/stability.py [--tiny] [--out DIR]

Cases and their pass criteria (each derived from the physics, not from a previous run):

1. ``dt_0.9``: a free, undamped, unbreakable jittered block (64 spheres) at 0.9 x its critical
   step for 1e5 steps.  Velocity Verlet conserves a shadow energy; a mode's measured energy swings
   between it and it / (1 - c), c = (dt / dt_crit)^2, so E(t)/E(0) must stay in [1 - c, 1/(1 - c)].
   ``dt_1.1``: the guard refuses 1.1 x, and a forced run is stopped by the runner (step, quantity).
2. ``float32``: the same block at 0.5 x critical, float32 against float64 from the same state, 1e5
   steps: |E32 - E64| / E0 over the run, and the step after which float32 is no longer trustworthy,
   stated as the first step where that error exceeds 1 % (the size of the float64 run's own
   Verlet swing at 0.5 x critical is 33 %, measured against E0 it averages out; 1 % is where the
   float32 energy bookkeeping stops resolving a balance the tests close to 1 %).  Plus the UCS of the
   calibration's default UCS job in both precisions.
3. ``rigid``: the bonded block spun at 5000 rad/s, moving at 100 m/s, far from the origin: no broken
   beam in float64 at 1 km and float32 at 1 cm.  Each drift x += v dt rounds to eps |x|, a random walk
   of eps |x| sqrt(n): float32 at 1 m (2e-6 m after 1000 steps) and 1 km pass the breaking stretch
   (threshold x L0 = 1e-6 m) and are recorded to show the limit.
4. ``impact``: a 64-sphere bonded cube on a wall at 10, 30 and 60 m/s (e = 1, no friction, viscous
   damping): unbreakable beams must close kinetic + elastic + dissipated to 1 % (0.2 x critical:
   c / (1 - c) = 4 % of the vibration energy at most); breakable ones may only lose energy.
5. ``ucs_10x``: the shipped UCS scene at 10 x the default speed: the quasi-static check
   (|top - bottom| / mean <= 5 % before the peak) must fail (``--with-default-speed`` adds the 1 x
   control, about 70 s alone, which must pass).

Writes DIR/stability.json and DIR/stability.png and prints a table.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)  # float32 cases are built with precision "float32"

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from _machine import machine_info  # noqa: E402
from bpmjax.contacts import stage as contact_stage  # noqa: E402
from bpmjax.core import engine
from bpmjax.host import runner
from bpmjax.packing.bonding import bond_pairs  # noqa: E402
from bpmjax.core.build import build_model, make_params  # noqa: E402
from bpmjax.contacts.stage import make_contact_params, make_wall_params  # noqa: E402
from bpmjax.core.errors import SimulationError  # noqa: E402
from bpmjax.core.timestep import TimeStepError, choose_time_step, critical_time_step  # noqa: E402
from helpers import jittered_block  # noqa: E402

init = jax.jit(engine.init)
E_B = 1e10
UNBREAKABLE = dict(strain_threshold=1e3, angle_threshold=1e3)
TRUST = 0.01  # relative energy error at which float32 stops being trustworthy (see the docstring)


def total_energy(m):
    return np.asarray(m["kinetic"], float) + np.asarray(m["beam_energy"], float) + np.asarray(m["contact_energy"], float)


def block(precision="float64", n=4):
    x, r, pairs = jittered_block(n)
    model = build_model(x, r, pairs, breakage="hard", precision=precision)
    return x, model


def excited(model, x, dt):
    params = make_params(model.spec, beam_youngs_modulus=E_B, dt=dt, **UNBREAKABLE)
    v = np.random.default_rng(1).normal(0.0, 0.1, x.shape)
    v -= v.mean(0)
    w = np.random.default_rng(2).normal(0.0, 100.0, x.shape)
    return params, init(model, params, x, v, w)


def case_dt(steps, chunk):
    x, model = block()
    params, state = excited(model, x, 1.0)
    crit = critical_time_step(model, params, state)["critical"]
    c = 0.81
    t0 = time.perf_counter()
    res = runner.run(model, params._replace(dt=jnp.asarray(0.9 * crit)), state, steps, chunk, energy_tolerance=0.9,
                     critical_time_step=crit, keep_frames=False)
    e = total_energy(res.measures)
    ratio = e / e[0]
    out = {"n_particles": model.spec.n_particles, "critical_dt_s": crit, "steps": res.steps, "band": [1 - c, 1 / (1 - c)],
           "ratio_min": float(ratio.min()), "ratio_max": float(ratio.max()), "wall_s": time.perf_counter() - t0}
    out["pass_0.9"] = bool(res.steps == steps and 1 - c <= ratio.min() and ratio.max() <= 1 / (1 - c))
    try:
        choose_time_step(model, params, state, 1.1 * crit)
        out["refused_1.1"] = False
    except TimeStepError as e_:
        out["refused_1.1"] = True
        out["refusal"] = str(e_)
    try:
        runner.run(model, params._replace(dt=jnp.asarray(1.1 * crit)), state, steps, chunk, critical_time_step=crit, keep_frames=False)
        out["stopped_1.1"] = None
    except SimulationError as err:
        out["stopped_1.1"] = {"step": err.step, "quantity": err.quantity, "message": str(err)}
    out["pass_1.1"] = bool(out["refused_1.1"] and out["stopped_1.1"] is not None)
    every = max(1, steps // 2000)
    return out, {"ratio": ratio[::every], "every": every}


def case_float32(steps, chunk, ucs_steps):
    x, m64 = block()
    _, m32 = block("float32")
    p64, s64 = excited(m64, x, 1.0)
    crit = critical_time_step(m64, p64, s64)["critical"]
    p64, s64 = excited(m64, x, 0.5 * crit)
    p32, s32 = excited(m32, x, 0.5 * crit)
    t0 = time.perf_counter()
    r64 = runner.run(m64, p64, s64, steps, chunk, keep_frames=False)
    r32 = runner.run(m32, p32, s32, steps, chunk, keep_frames=False)
    e64, e32 = total_energy(r64.measures), total_energy(r32.measures)
    err = np.abs(e32 - e64) / e64[0]
    bad = np.nonzero(err > TRUST)[0]
    out = {"steps": steps, "dt_over_critical": 0.5, "max_rel_energy_error": float(err.max()),
           "rel_energy_error_at": {str(k): float(err[k - 1]) for k in (10**3, 10**4, 10**5) if k <= steps},
           "float64_drift": float(abs(np.mean(e64[-1000:]) - np.mean(e64[:1000])) / e64[0]),
           "float32_drift": float(abs(np.mean(e32[-1000:]) - np.mean(e32[:1000])) / e64[0]),
           "trust_threshold": TRUST,
           "float32_untrustworthy_after_steps": int(bad[0] + 1) if len(bad) else None,
           "position_difference_m": float(np.max(np.abs(np.asarray(r32.state.position, float) - np.asarray(r64.state.position)))),
           "wall_s": time.perf_counter() - t0}
    # the calibration's default UCS job in both precisions (hard breakage, 0.4 m/s)
    from bpmjax.scenes.ucs import build_ucs, load_config, run_ucs

    ucs = {}
    path = os.path.join(HERE, "..", "calibrate", "data", "default.toml")
    for prec in ("float32", "float64"):
        over = {"simulation": {"precision": prec}}
        if ucs_steps:
            over["loading"] = {"max_steps": ucs_steps}
        cfg = load_config(path, overrides=over)
        t1 = time.perf_counter()
        res = run_ucs(build_ucs(cfg), quasi_static="ignore")
        s = res.summary
        ucs[prec] = {"ucs_mpa": s["ucs_mpa"], "young_gpa": s["young_gpa"], "steps": s["steps"], "broken_fraction": s["broken_fraction"],
                     "final_stress_mpa": float(res.curve["axial_stress_MPa"][-1]), "wall_s": time.perf_counter() - t1}
    ucs["ucs_rel_difference"] = (ucs["float32"]["ucs_mpa"] - ucs["float64"]["ucs_mpa"]) / ucs["float64"]["ucs_mpa"]
    ucs["n_particles"] = res.summary["n_particles"]
    out["ucs"] = ucs
    every = max(1, steps // 2000)
    return out, {"err": err[::every], "every": every}


def case_rigid(steps, chunk):
    out = {}
    x, m64 = block()
    _, m32 = block("float32")
    p, s = excited(m64, x, 1.0)
    crit = critical_time_step(m64, p, s)["critical"]
    c = x.mean(0)
    omega = np.array([0.0, 0.0, 5000.0])
    v = np.array([100.0, 0.0, 0.0]) + np.cross(omega, x - c)
    w = np.broadcast_to(omega, x.shape)
    for name, model, offset in (("float64_1km", m64, 1e3), ("float32_1cm", m32, 1e-2), ("float32_1m", m32, 1.0), ("float32_1km", m32, 1e3)):
        params = make_params(model.spec, beam_youngs_modulus=E_B, strain_threshold=1e-3, angle_threshold=1e-2, dt=0.5 * crit)
        state = init(model, params, x + offset, v, w)
        try:
            res = runner.run(model, params, state, steps, chunk, keep_frames=False, domain=None)
            m = res.measures
            out[name] = {"broken": int(m["broken"][-1]), "n_beams": model.spec.n_beams, "turns": float(5000.0 * steps * 0.5 * crit / (2 * np.pi)),
                         "max_beam_energy_over_kinetic": float(np.max(m["beam_energy"]) / m["kinetic"][0]),
                         "offset_m": offset, "steps": steps, "dt_s": 0.5 * crit}
        except SimulationError as err:
            out[name] = {"stopped": str(err)}
    return rigid_verdict(out)


def rigid_verdict(out, speed=100.0, stretch=1e-3 * 1e-3):
    """Pass: float64 at 1 km keeps every beam, and each float32 case breaks beams exactly when the predicted
    round-off walk eps32 |x|max sqrt(n) (|x|max = offset + speed x time) exceeds the breaking stretch
    threshold x L0 = 1e-6 m (so the limit is where the rounding model puts it)."""
    eps = float(np.finfo(np.float32).eps)
    agree = True
    for name, case in out.items():
        if not isinstance(case, dict) or "broken" not in case:
            continue
        duration = case["turns"] * 2 * np.pi / 5000.0
        steps = case.get("steps", round(duration / case["dt_s"])) if "dt_s" in case else None
        if name.startswith("float32") and steps:
            walk = eps * (case["offset_m"] + speed * duration) * np.sqrt(steps)
            case["predicted_walk_m"] = walk
            case["predicted_break"] = bool(walk > stretch)
            agree &= case["predicted_break"] == (case["broken"] > 0)
    out["pass"] = bool(out["float64_1km"].get("broken") == 0 and agree)
    return out


def lattice(n, spacing=2e-3, gap=0.02):
    g = np.arange(n) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    r = np.full(len(x), 0.5 * (1.0 - gap) * spacing)
    return x, r, bond_pairs(x, r, gap_tolerance=2.5 * gap)


def case_impact(steps, chunk, speeds):
    x, r, pairs = lattice(4)
    x = x + np.array([0.0, 0.0, r[0] + 1e-5])
    model = build_model(x, r, pairs, breakage="hard", contacts=True, n_walls=1, viscous_damping=True, max_speed=max(speeds))
    out, series = {}, {}
    for speed in speeds:
        for label, th in (("unbreakable", UNBREAKABLE), ("breakable", dict(strain_threshold=2e-3, angle_threshold=2e-2))):
            cp = make_contact_params(model.spec, E_B, 0.25, 1.0, 0.0)
            wp = make_wall_params(model.spec, [dict(point=[0, 0, 0], normal=[0, 0, 1], youngs_modulus=E_B, poisson=0.25, friction=0.0)])
            params = make_params(model.spec, beam_youngs_modulus=E_B, damping_viscous=500.0, contact=cp, walls=wp, dt=1.0, **th)
            params = params._replace(dt=jnp.asarray(0.2 * contact_stage.critical_time_step(model, params, None)))
            state = init(model, params, x, np.broadcast_to([0.0, 0.0, -speed], x.shape))
            key = f"{speed:g}_{label}"
            try:
                res = runner.run(model, params, state, steps, chunk, keep_frames=False)
            except SimulationError as err:
                out[key] = {"stopped": str(err)}
                continue
            m = res.measures
            e0 = float(engine.kinetic_energy(params, model.topology, state))
            bal = (total_energy(m) + np.asarray(m["dissipated"], float) - e0) / e0
            out[key] = {"finite": bool(np.all(np.isfinite(total_energy(m)))), "max_abs_balance": float(np.max(np.abs(bal))),
                        "max_balance_growth": float(np.max(bal)), "broken_fraction": float(m["broken"][-1] / model.spec.n_beams),
                        "dissipated_fraction": float(m["dissipated"][-1] / e0),
                        "rebound_speed_m_s": float(np.mean(np.asarray(res.state.velocity)[:, 2]))}
            ok = out[key]["finite"] and (out[key]["max_abs_balance"] < 0.01 if label == "unbreakable" else out[key]["max_balance_growth"] < 0.01)
            out[key]["pass"] = bool(ok)
            series[key] = bal
    out["n_particles"] = model.spec.n_particles
    return out, series


def case_ucs(tiny, control=False):
    from bpmjax.scenes.ucs import QS_WARN, UCS_SCHEMA, build_ucs, load_config, run_ucs

    base = UCS_SCHEMA["platens"]["speed"][1]
    out, curves = {}, {}
    for factor in ((1, 10) if control else (10,)):
        over = {"platens": {"speed": factor * base}}
        if tiny:
            over["loading"] = {"stop_fraction": 0.95}
        cfg = load_config(overrides=over)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = run_ucs(build_ucs(cfg))
        s = res.summary
        out[f"{factor}x"] = {"speed_m_s": factor * base, "quasi_static_error": s["quasi_static_error"], "quasi_static": s["quasi_static"],
                             "status": s["status"], "ucs_mpa": s["ucs_mpa"], "steps": s["steps"], "wall_s": time.perf_counter() - t0}
        curves[f"{factor}x"] = res.curve
    out["limit"] = QS_WARN
    out["pass"] = (out["10x"]["quasi_static"] is False) and (not control or out["1x"]["quasi_static"] is True)
    return out, curves


def plot(path, dt_series, f32_series, impact_series, ucs_curves, results):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    a = ax[0, 0]
    k = np.arange(len(dt_series["ratio"])) * dt_series["every"]
    a.plot(k, dt_series["ratio"], lw=0.4)
    for b in results["dt"]["band"]:
        a.axhline(b, color="k", ls="--", lw=0.8)
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_ylabel("E / E0")
    a.set_title("0.9 x critical step, undamped (band: Verlet shadow-energy bound)")
    a = ax[0, 1]
    k = np.arange(len(f32_series["err"])) * f32_series["every"]
    a.semilogy(k + 1, np.maximum(f32_series["err"], 1e-12), lw=0.5)
    a.axhline(TRUST, color="r", ls="--", lw=0.8, label=f"trust threshold {TRUST:g}")
    n = results["float32"]["float32_untrustworthy_after_steps"]
    if n:
        a.axvline(n, color="r", lw=0.8)
    a.set_xlabel("step")
    a.set_ylabel("|E32 - E64| / E0")
    a.set_title("float32 against float64 (0.5 x critical)")
    a.legend(fontsize=8)
    a = ax[1, 0]
    for key, bal in impact_series.items():
        a.plot(bal, lw=0.8, label=key)
    a.set_xlabel("step")
    a.set_ylabel("(E + dissipated - E0) / E0")
    a.set_title("impact on a wall: energy balance")
    a.legend(fontsize=7)
    a = ax[1, 1]
    for key, c in ucs_curves.items():
        a.plot(c["axial_strain"] * 100, c["stress_top_MPa"], lw=0.8, label=f"{key} top")
        a.plot(c["axial_strain"] * 100, c["stress_bottom_MPa"], lw=0.8, ls="--", label=f"{key} bottom")
    a.set_xlabel("axial strain (%)")
    a.set_ylabel("platen stress (MPa)")
    a.set_title("UCS platen stresses at 10 x the default speed")
    a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="smoke-size run (minutes less, figures not meaningful)")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="output directory (default benchmarks/results)")
    ap.add_argument("--with-default-speed", action="store_true", help="also run the UCS at the default speed (the control)")
    args = ap.parse_args(argv)
    long_steps, chunk = (2000, 1000) if args.tiny else (100_000, 10_000)
    t0 = time.perf_counter()
    results = {"machine": machine_info(), "tiny": args.tiny}
    results["dt"], dt_series = case_dt(long_steps, chunk)
    print("dt done", time.perf_counter() - t0, flush=True)
    results["float32"], f32_series = case_float32(long_steps, chunk, 300 if args.tiny else None)
    print("float32 done", time.perf_counter() - t0, flush=True)
    results["rigid"] = case_rigid(1000 if args.tiny else 10_000, 1000)
    print("rigid done", time.perf_counter() - t0, flush=True)
    results["impact"], impact_series = case_impact(1000 if args.tiny else 5000, 500, (30.0,) if args.tiny else (10.0, 30.0, 60.0))
    print("impact done", time.perf_counter() - t0, flush=True)
    results["ucs_10x"], ucs_curves = case_ucs(args.tiny, args.with_default_speed)
    results["wall_s"] = time.perf_counter() - t0
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "stability.json")
    with open(path, "w") as fh:
        json.dump(results, fh, indent=2, default=float)
    try:
        plot(os.path.join(args.out, "stability.png"), dt_series, f32_series, impact_series, ucs_curves, results)
    except ImportError:
        pass
    d, f, rg, im, u = results["dt"], results["float32"], results["rigid"], results["impact"], results["ucs_10x"]
    rows = [
        ("dt 0.9 x critical", f"E/E0 in [{d['ratio_min']:.3f}, {d['ratio_max']:.3f}] over {d['steps']} steps, band [{d['band'][0]:.2f}, {d['band'][1]:.2f}]", d["pass_0.9"]),
        ("dt 1.1 x critical", f"refused: {d['refused_1.1']}; forced run stopped: {d['stopped_1.1'] and (d['stopped_1.1']['quantity'], d['stopped_1.1']['step'])}", d["pass_1.1"]),
        ("float32 vs float64", f"max |dE|/E0 {f['max_rel_energy_error']:.2e}; untrustworthy (> {TRUST:g}) after {f['float32_untrustworthy_after_steps']} steps; "
                               f"UCS {f['ucs']['float32']['ucs_mpa']:.2f} vs {f['ucs']['float64']['ucs_mpa']:.2f} MPa ({f['ucs']['ucs_rel_difference'] * 100:+.2f} %)", None),
        ("rigid motion", "; ".join(f"{k}: {v.get('broken', v.get('stopped'))} broken" for k, v in rg.items() if k != "pass"), rg["pass"]),
    ]
    for k, v in im.items():
        if isinstance(v, dict):
            rows.append((f"impact {k} m/s", f"balance max |.| {v.get('max_abs_balance', float('nan')):.2e}, growth {v.get('max_balance_growth', float('nan')):.2e}, broken {v.get('broken_fraction', float('nan')) * 100:.0f} %", v.get("pass")))
    rows.append(("UCS speed", "; ".join(f"{k}: QS error {v['quasi_static_error'] * 100:.1f} %" for k, v in u.items() if isinstance(v, dict)), u["pass"]))
    w = max(len(r[0]) for r in rows)
    print(f"\n{'case'.ljust(w)}  pass   measured")
    for name, text, ok in rows:
        print(f"{name.ljust(w)}  {'-' if ok is None else ('yes' if ok else 'NO '):5s}  {text}")
    print(f"\nwrote {path} ({results['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
