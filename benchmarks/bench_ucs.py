"""UCS benchmark: wall time of the UCS scene and how UCS and E move with loading speed, dt and particle size.

    python benchmarks/bench_ucs.py                # default run + sweep (several minutes on 2 cores)
    python benchmarks/bench_ucs.py --paper        # + the seed paper's 50 x 100 mm specimen (~21k spheres):
                                                  #   built, a fixed chunk of steps timed, full run EXTRAPOLATED
    python benchmarks/bench_ucs.py --paper-full   # + the paper specimen run for real (hours)
    python benchmarks/bench_ucs.py --tiny         # smoke run (< 1 min), writes ucs_tiny.json only with --out
    python benchmarks/bench_ucs.py --rebase       # errors and plot again from the saved JSON

Cases (all float32, one process, run one after the other):

* ``default``: ``load_config()`` with no overrides (the shipped 979-sphere specimen,
  platen speed 0.1 m/s, ``dt_safety`` 0.5);
* ``speed``: platen speed 0.05 / 0.2 / 0.4 m/s (0.1 is the default run);
* ``dt``: ``[simulation] dt_safety`` 0.25 / 0.8 (0.5 is the default run);
* ``size``: cylinders of the default size (20 x 40 mm, same aspect ratio) packed with
  ``[specimen] r_min, r_max`` scaled by 1.4 (fewer spheres) and 0.75 (more spheres);
* ``reference``: the default specimen at the slowest speed (0.05 m/s) and the smallest
  dt_safety (0.25).  UCS and E errors of every case are relative to it, in %.

Timings: each case is ONE run and its time is the run's own ``wall_seconds`` (full UCS
runs are too long to repeat).  Before each run one chunk of ``curve_every`` steps is
advanced once on a throw-away copy to compile the step, so ``wall_seconds`` is
(nearly) free of JIT compilation; that time is reported separately (``compile s``).
us/particle-step = wall_seconds / (steps x particles).  The machine's 1-minute load
average before each run is recorded (the benchmark machine may be shared).

Paper size (``--paper``): built from ``bpmjax.ucs.PAPER_PRESET``; ``--paper-steps`` steps
are advanced with ``bpmjax.engine.advance`` in chunks of ``curve_every`` (as the UCS
runner does), median of 3 repeats; the full run's step count is extrapolated from the
default run's steps scaled by the height ratio and the time step ratio
(steps ~ strain x H / (speed x dt), dt ~ particle size), assuming the same strain at the
stop criterion.  The result is an extrapolation, not a measurement, and is labelled so.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _machine import machine_info, write_json  # noqa: E402

SPEEDS = [0.05, 0.1, 0.2, 0.4]
DT_SAFETIES = [0.25, 0.5, 0.8]
SIZE_SCALES = [1.4, 0.75]
TINY = {
    "specimen": {"diameter": 0.008, "height": 0.016, "r_min": 0.9e-3, "r_max": 1.2e-3},
    "platens": {"speed": 0.4},
    "loading": {"strain_limit": 0.004},
}
SUMMARY_KEYS = ["ucs_mpa", "young_gpa", "young_secant_gpa", "poisson", "peak_strain", "quasi_static_error",
                "broken_fraction", "n_particles", "n_beams", "steps", "dt_s", "wall_seconds"]


def _float(v):
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None  # strict JSON
    return v


def cases(full_sweep: bool) -> list[tuple[str, str, dict]]:
    """(group, label, overrides) in run order; the default run first."""
    from bpmjax.scenes.ucs import UCS_SCHEMA

    out = [("default", "default (0.1 m/s, dt_safety 0.5)", {})]
    if not full_sweep:
        return out
    d_speed = UCS_SCHEMA["platens"]["speed"][1]
    d_safety = UCS_SCHEMA["simulation"]["dt_safety"][1]
    for v in SPEEDS:
        if v != d_speed:
            out.append(("speed", f"speed {v:g} m/s", {"platens": {"speed": v}}))
    for f in DT_SAFETIES:
        if f != d_safety:
            out.append(("dt", f"dt_safety {f:g}", {"simulation": {"dt_safety": f}}))
    r0, r1 = UCS_SCHEMA["specimen"]["r_min"][1], UCS_SCHEMA["specimen"]["r_max"][1]
    for k in SIZE_SCALES:
        out.append(("size", f"radii x{k:g} ({r0 * k * 1e3:.2f}-{r1 * k * 1e3:.2f} mm)",
                    {"specimen": {"r_min": r0 * k, "r_max": r1 * k}}))
    out.append(("reference", f"reference ({min(SPEEDS):g} m/s, dt_safety {min(DT_SAFETIES):g})",
                {"platens": {"speed": min(SPEEDS)}, "simulation": {"dt_safety": min(DT_SAFETIES)}}))
    return out


def warm_up(setup) -> float:
    """Compile the runner's chunk (curve_every steps) for this model; seconds taken."""
    import jax

    from bpmjax.core import engine

    t0 = time.perf_counter()
    s, _ = engine.advance(setup.model, setup.params, setup.state, setup.config["simulation"]["curve_every"])
    jax.block_until_ready(s.position)
    return time.perf_counter() - t0


def run_case(group: str, label: str, overrides: dict) -> dict:
    from bpmjax.scenes.ucs import build_ucs, load_config, run_ucs

    cfg = load_config(overrides=overrides)
    t0 = time.perf_counter()
    setup = build_ucs(cfg)
    build_s = time.perf_counter() - t0
    compile_s = warm_up(setup)
    load = os.getloadavg()[0]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = run_ucs(setup)
    s = res.summary
    row = {"group": group, "case": label, "overrides": overrides,
           "speed_m_s": cfg["platens"]["speed"], "dt_safety": cfg["simulation"]["dt_safety"],
           "height_m": s["specimen"]["height_m"], "diameter_m": s["specimen"]["diameter_m"],
           **{k: _float(s[k]) for k in SUMMARY_KEYS},
           "us_per_particle_step": s["wall_seconds"] / (s["steps"] * s["n_particles"]) * 1e6,
           "ns_per_beam_step": s["wall_seconds"] / (s["steps"] * max(s["n_beams"], 1)) * 1e9,
           "build_seconds": build_s, "compile_seconds": compile_s, "load_avg_1min_before": load,
           "warnings": [str(w.message) for w in caught]}
    print(f"  done {label}: {s['steps']} steps, {s['wall_seconds']:.1f} s, UCS {s['ucs_mpa']:.2f} MPa, "
          f"E {s['young_gpa']:.2f} GPa, QS error {s['quasi_static_error'] * 100:.1f} %", flush=True)
    return row


def _valid(r: dict) -> bool:
    """A run that reached a peak and softened (not stopped by a start-up transient)."""
    return r.get("young_gpa") is not None and r["young_gpa"] == r["young_gpa"] and r["steps"] > 1000


def add_errors(rows: list[dict]) -> dict | None:
    """Errors in % against the reference run; if that run failed (measured once: it stopped after
    140 steps on a start-up transient), against the slowest valid speed case, and the row says so."""
    ref = next((r for r in rows if r["group"] == "reference" and _valid(r)), None)
    if ref is None:
        slow = [r for r in rows if r["group"] in ("speed", "default") and _valid(r)]
        ref = min(slow, key=lambda r: r["speed_m_s"]) if slow else None
        if ref is None:
            return None
        ref["reference_note"] = "used as the reference: the reference run did not reach a peak"
    for r in rows:
        r["error_reference"] = ref["case"]
    for r in rows:
        for key, name in (("ucs_mpa", "ucs_error_pct"), ("young_gpa", "young_error_pct")):
            a, b = r[key], ref[key]
            r[name] = None if not _valid(r) or a is None or b is None else (a - b) / b * 100.0
    return ref


def paper(default_row: dict, chunk_steps: int, repeats: int, full: bool) -> dict:
    """The paper-size specimen: build, time ``chunk_steps`` steps (median of ``repeats``), extrapolate."""
    import jax

    from bpmjax.core import engine
    from bpmjax.host import runner
    from bpmjax.core.errors import MAX_REALLOCATIONS, Error, describe
    from bpmjax.scenes.ucs import PAPER_PRESET, UCS_SCHEMA, build_ucs, load_config, run_ucs

    cfg = load_config(overrides=PAPER_PRESET)
    t0 = time.perf_counter()
    setup = build_ucs(cfg, progress=True)
    build_s = time.perf_counter() - t0
    n = setup.model.spec.n_particles
    every = cfg["simulation"]["curve_every"]
    chunk_steps = max(every, chunk_steps // every * every)
    model, params, state = setup.model, setup.params, setup.state

    def chunk(model, state, steps):
        """``steps`` steps in runner-sized pieces, growing the contact list like the runner does."""
        done = grown = 0
        while done < steps:
            new, _ = engine.advance(model, params, state, every)
            code = int(new.error)  # a host sync per piece, as in the runner
            if code == Error.NEIGHBOUR_OVERFLOW and grown < MAX_REALLOCATIONS:
                model, state = runner.grow_contact_capacity(model, state, new.contact.neighbours)
                grown += 1
                continue
            grown = 0
            if code:
                raise RuntimeError(f"paper-size chunk failed: {describe(code)}")
            state = new
            done += every
        jax.block_until_ready(state.position)
        return model, state

    t0 = time.perf_counter()
    model, state = chunk(model, state, every)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model, state = chunk(model, state, chunk_steps)
        times.append(time.perf_counter() - t0)
    per_step = float(np.median(times)) / chunk_steps
    d = default_row
    height_ratio = setup.height / d["height_m"]
    dt_ratio = d["dt_s"] / float(setup.params.dt)
    size_ratio = ((UCS_SCHEMA["specimen"]["r_min"][1] + UCS_SCHEMA["specimen"]["r_max"][1])
                  / (PAPER_PRESET["specimen"]["r_min"] + PAPER_PRESET["specimen"]["r_max"]))
    steps_est = d["steps"] * height_ratio * dt_ratio
    ld = cfg["loading"]
    cap = min(ld["max_steps"], int(np.ceil(ld["strain_limit"] / (setup.speed * float(setup.params.dt) / setup.height))))
    out = {
        "case": "paper preset (50 x 100 mm)",
        "preset": PAPER_PRESET,
        "n_particles": n,
        "n_beams": setup.n_beams,
        "height_m": setup.height,
        "diameter_m": setup.diameter,
        "dt_s": float(setup.params.dt),
        "build_seconds": build_s,
        "compile_seconds": compile_s,
        "timed_steps_per_repeat": chunk_steps,
        "repeats": repeats,
        "chunk_seconds": times,
        "seconds_per_step_median": per_step,
        "us_per_particle_step_median": per_step / n * 1e6,
        "us_per_particle_step_min": min(times) / chunk_steps / n * 1e6,
        "us_per_particle_step_max": max(times) / chunk_steps / n * 1e6,
        "ns_per_beam_step_median": per_step / setup.n_beams * 1e9,
        "extrapolation": {
            "note": "EXTRAPOLATED, not measured: default run's steps x height ratio x dt ratio, "
                    "times the median seconds per step of the timed chunk (early elastic stage)",
            "default_steps": d["steps"],
            "height_ratio": height_ratio,
            "dt_ratio_default_over_paper": dt_ratio,
            "particle_size_ratio_default_over_paper": size_ratio,
            "default_specimen_height_m": d["height_m"],
            "steps_estimate": steps_est,
            "step_cap_of_run": cap,
            "wall_seconds_estimate": min(steps_est, cap) * per_step,
        },
    }
    if full:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = run_ucs(setup, progress=True)
        s = res.summary
        out["full_run"] = {**{k: _float(s[k]) for k in SUMMARY_KEYS},
                           "us_per_particle_step": s["wall_seconds"] / (s["steps"] * n) * 1e6,
                           "ns_per_beam_step": s["wall_seconds"] / (s["steps"] * setup.n_beams) * 1e9,
                           "warnings": [str(w.message) for w in caught]}
    return out


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def print_table(rows: list[dict]):
    head = (f"{'case':36s} {'parts':>5s} {'steps':>7s} {'wall s':>7s} {'us/p-step':>9s} {'UCS MPa':>8s} "
            f"{'dUCS %':>7s} {'E GPa':>7s} {'dE %':>6s} {'nu':>6s} {'QS err %':>8s} {'compile s':>9s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        qs = None if r["quasi_static_error"] is None else r["quasi_static_error"] * 100
        print(f"{r['case']:36s} {r['n_particles']:5d} {r['steps']:7d} {r['wall_seconds']:7.1f} "
              f"{r['us_per_particle_step']:9.3f} {_fmt(r['ucs_mpa'], '8.2f')} {_fmt(r.get('ucs_error_pct'), '+7.1f')} "
              f"{_fmt(r['young_gpa'], '7.2f')} {_fmt(r.get('young_error_pct'), '+6.1f')} {_fmt(r['poisson'], '6.3f')} "
              f"{_fmt(qs, '8.1f')} {r['compile_seconds']:9.1f}")
    print("(each wall time: a single run, its own wall_seconds, compilation excluded; errors vs the reference run)")


def print_paper(p: dict):
    e = p["extrapolation"]
    print(f"\npaper preset: {p['n_particles']} particles, {p['n_beams']} beams, dt {p['dt_s']:.3e} s, "
          f"build {p['build_seconds']:.1f} s, compile {p['compile_seconds']:.1f} s")
    print(f"  timed: {p['timed_steps_per_repeat']} steps x {p['repeats']} repeats, median "
          f"{p['us_per_particle_step_median']:.3f} us/particle-step "
          f"[{p['us_per_particle_step_min']:.3f}-{p['us_per_particle_step_max']:.3f}], "
          f"{p['seconds_per_step_median'] * 1e3:.2f} ms/step")
    print(f"  EXTRAPOLATION (not a measurement): {e['default_steps']} default steps x height ratio "
          f"{e['height_ratio']:.2f} x dt ratio {e['dt_ratio_default_over_paper']:.2f} "
          f"(particle size ratio {e['particle_size_ratio_default_over_paper']:.2f}) = {e['steps_estimate']:.0f} steps "
          f"(run cap {e['step_cap_of_run']}) -> ~{e['wall_seconds_estimate']:.0f} s = "
          f"{e['wall_seconds_estimate'] / 3600:.2f} h")
    if "full_run" in p:
        f = p["full_run"]
        print(f"  full run (measured): {f['steps']} steps, {f['wall_seconds']:.0f} s, UCS {f['ucs_mpa']:.2f} MPa, "
              f"E {f['young_gpa']:.2f} GPa, QS error {f['quasi_static_error'] * 100:.1f} %")


def plot(rows: list[dict], path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.3))
    markers = {"default": "o", "speed": "s", "dt": "^", "size": "D", "reference": "*"}
    for r in rows:
        if r.get("ucs_error_pct") is None:
            continue
        m = markers.get(r["group"], "o")
        ax[0].scatter(r["wall_seconds"], abs(r["ucs_error_pct"]), marker=m, color="C0")
        ax[0].scatter(r["wall_seconds"], abs(r["young_error_pct"]), marker=m, color="C1")
        ax[0].annotate(r["case"].split(" (")[0], (r["wall_seconds"], abs(r["ucs_error_pct"])),
                       fontsize=6, textcoords="offset points", xytext=(3, 3))
    ax[0].scatter([], [], color="C0", label="|UCS error|")
    ax[0].scatter([], [], color="C1", label="|E error|")
    for g, m in markers.items():
        ax[0].scatter([], [], marker=m, color="gray", label=g)
    ax[0].set_xscale("log")
    ax[0].set_xlabel("wall time of the run (s, single run)")
    ax[0].set_ylabel("error vs reference run (%)")
    ax[0].legend(fontsize=7)
    sp = sorted((r for r in rows if r["group"] in ("default", "speed", "reference") and _valid(r)
                 and r["dt_safety"] == rows[0]["dt_safety"]), key=lambda r: r["speed_m_s"])
    ax[1].plot([r["speed_m_s"] for r in sp], [r["quasi_static_error"] * 100 for r in sp], "o-",
               label=f"dt_safety {rows[0]['dt_safety']:g}")
    ref = [r for r in rows if r["group"] == "reference" and _valid(r)]
    if ref:
        ax[1].plot([ref[0]["speed_m_s"]], [ref[0]["quasi_static_error"] * 100], "*", ms=12,
                   label=f"reference (dt_safety {ref[0]['dt_safety']:g})")
    ax[1].axhline(5.0, color="k", lw=0.6, ls="--", label="QS_WARN 5 %")
    ax[1].set_xscale("log")
    ax[1].set_xlabel("platen speed (m/s)")
    ax[1].set_ylabel("quasi-static error (%)")
    ax[1].legend(fontsize=7)
    fig.suptitle(f"UCS benchmark, default specimen {rows[0]['n_particles']} spheres, float32")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true",
                    help="smoke run: a small packed specimen, one short case (writes ucs_tiny.json only with --out)")
    ap.add_argument("--out", default=None, help="output directory for ucs.json / ucs.png (default benchmarks/results)")
    ap.add_argument("--paper", action="store_true", help="also build the paper-size specimen, time a chunk, extrapolate")
    ap.add_argument("--paper-full", action="store_true", help="also run the paper-size specimen for real (hours)")
    ap.add_argument("--paper-steps", type=int, default=2000, help="steps per timed repeat of the paper-size chunk")
    ap.add_argument("--no-sweep", action="store_true", help="only the default run (and the paper size if asked)")
    ap.add_argument("--rebase", action="store_true",
                    help="recompute the errors and the plot of the saved results/ucs.json (no run)")
    args = ap.parse_args(argv)

    if args.rebase:
        import json

        path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "ucs.json")
        with open(path) as fh:
            payload = json.load(fh)
        ref = add_errors(payload["cases"])
        payload["reference_case"] = ref["case"] if ref else None
        with open(path, "w") as fh:
            json.dump(payload, fh, indent=2)
        print_table(payload["cases"])
        plot(payload["cases"], os.path.join(os.path.dirname(path), "ucs.png"))
        return payload["cases"]

    if args.tiny:
        row = run_case("tiny", "tiny packed specimen, 0.4 m/s", TINY)
        print_table([row])
        if args.out:
            print("written:", write_json("ucs_tiny", {"machine": machine_info(), "cases": [row]}, args.out))
        if args.paper or args.paper_full:
            print("(--tiny: the paper size is skipped)")
        return [row]

    rows = []
    for group, label, ov in cases(not args.no_sweep):
        print(f"running {label} ...", flush=True)
        rows.append(run_case(group, label, ov))
    ref = add_errors(rows)
    print()
    print_table(rows)
    pap = None
    if args.paper or args.paper_full:
        print("\nbuilding the paper-size specimen ...", flush=True)
        pap = paper(rows[0], args.paper_steps, 3, args.paper_full)
        print_paper(pap)
    payload = {"machine": machine_info(), "reference_case": ref["case"] if ref else None,
               "timing_note": "each case: one run, its own wall_seconds (compilation done beforehand, excluded)",
               "cases": rows}
    if pap is not None:
        payload["paper"] = pap
    path = write_json("ucs", payload, args.out)
    print("\nwritten:", path)
    if ref is not None:
        png = os.path.join(os.path.dirname(path), "ucs.png")
        try:
            plot(rows, png)
            print("written:", png)
        except ImportError:
            print("(matplotlib missing: no plot)")
    return rows


if __name__ == "__main__":
    main()
