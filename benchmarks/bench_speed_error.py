"""Speed against error for the UCS scene, and the stability map (dt factor x loading speed x precision).

    python benchmarks/bench_speed_error.py           # grid + reference + particle count (~15 min on the loaded 2 cores)
    python benchmarks/bench_speed_error.py --tiny    # smoke run: a ~60-sphere specimen, 3 short runs
    python benchmarks/bench_speed_error.py --out DIR # speed_error.json, speed_error.png, speed_error_map.png in DIR

Specimen: a small cylinder packed once (10 mm x 20 mm, radii 0.8-1.1 mm, seed 3, ~240 spheres; the
specimen of bench_calibrate), every other setting the ``bpmjax.ucs`` defaults
(``load_config(overrides=...)``, ``build_ucs``, ``run_ucs``) except ``[loading] strain_limit`` 0.012
(a run that never softens ends there).  Varied:

* ``[simulation] dt_safety`` (fraction of the critical step): 0.5, 0.9, 1.05 (above 1: beyond the limit);
* ``[platens] speed`` (m/s): 0.1, 0.4, 1.6;
* ``[simulation] precision``: float32, float64;
* particle count: the same cylinder packed with radii x1.25 and x0.8 (float32, dt_safety 0.5,
  0.4 m/s): their errors mix discretisation (another specimen) with the numerics.

Reference: float64, dt_safety 0.25, 0.05 m/s on the same specimen.  Errors are (value - reference) /
reference in %, for UCS (MPa) and for E (the tangent at 50 % of peak, GPa).

E is given twice.  ``young_gpa`` is ``bpmjax.ucs``'s own figure, whose axial strain is the nominal
platen travel (time x speed / H0).  ``young_wall_gpa`` uses the platen's actual travel instead (its
measured position at the end of the run): in float32 the wall position is advanced by
``wall_position += dt * velocity`` at |z| ~ H0, where one step's travel (speed x dt ~ 1e-9-1e-8 m)
is a few units of float32 spacing (1.9e-9 m at 16-31 mm, 3.7e-9 m at 31-62 mm), so every increment is
rounded the same way and the platen moves a fixed fraction faster or slower than nominal (between
~0.75x and 1.25x, depending on speed and dt).  Stress is measured correctly, strain is not, so E is
off by that factor: this is the cause of the E -25 % of bench_ucs's speed sweep (its 0.05 and 0.1 m/s
runs travel 1.25x nominal, its 0.2 and 0.4 m/s runs 0.94x: ratio 0.75).  float64 is not affected.

Each point is ONE run (a full UCS test is too long to repeat here); its time is the run's own
``wall_seconds`` with the compilation done beforehand (``bench_ucs.warm_up``).  Run status: ``ok``;
``not quasi-static`` (platen stresses differ by more than 5 % before the peak); ``no peak`` (never
softened before the strain limit); ``failed`` (``run_ucs`` raised: NaN, energy growth, time step
refused...; the message is kept).  Outputs: a table, ``speed_error.json``, ``speed_error.png``
(error against wall time, Pareto front marked) and ``speed_error_map.png`` (stability map: dt
factor x speed per precision, status and errors at each point; issue 9).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

SPECIMEN = dict(diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3, gap_tolerance=0.2, refill=False)
DT_SAFETIES = [0.5, 0.9, 1.05]
SPEEDS = [0.1, 0.4, 1.6]  # m/s
PRECISIONS = ["float32", "float64"]
SIZE_SCALES = [1.25, 0.8]
SIZE_POINT = (0.5, 0.4)  # dt_safety, speed of the particle-count runs
REFERENCE = ("float64", 0.25, 0.05)
STRAIN_LIMIT = 0.012
TINY_SPECIMEN = dict(diameter=0.008, height=0.016, r_min=0.9e-3, r_max=1.2e-3, seed=0, gap_tolerance=0.2, refill=False)


def _f(v):
    v = float(v)
    return v if math.isfinite(v) else None


def pack_specimen(settings, scale=1.0):
    from bpmjax.packing.specimen import pack

    s = dict(settings)
    s["r_min"], s["r_max"] = s["r_min"] * scale, s["r_max"] * scale
    return pack("cylinder", **s)


def run_point(specimen, precision, dt_safety, speed, kind, scale=1.0, strain_limit=STRAIN_LIMIT):
    from bench_ucs import warm_up
    from bpmjax.scenes.ucs import build_ucs, load_config, run_ucs

    row = {"kind": kind, "precision": precision, "dt_safety": dt_safety, "speed_m_s": speed, "radius_scale": scale,
           "n_particles": int(specimen.n_spheres)}
    ov = {"platens": {"speed": speed}, "simulation": {"dt_safety": dt_safety, "precision": precision},
          "loading": {"strain_limit": strain_limit}}
    t0 = time.perf_counter()
    try:
        setup = build_ucs(load_config(overrides=ov), specimen=specimen)
        row["build_s"] = time.perf_counter() - t0
        row["dt_s"] = float(setup.params.dt)
        row["critical_dt_s"] = float(setup.critical_time_step["critical"])
        row["compile_s"] = warm_up(setup)
        row["load_avg_1min_before"] = os.getloadavg()[0]
        z0 = float(np.asarray(setup.state.wall_position)[1, 2])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = run_ucs(setup)
    except Exception as e:  # a failed or refused run is a result of the map
        row.update(status="failed", message=f"{type(e).__name__}: {e}"[:400], wall_seconds=time.perf_counter() - t0)
        print(f"  {kind:9s} {precision} dt_safety {dt_safety:<5g} {speed:<4g} m/s: FAILED {row['message'][:150]}",
              flush=True)
        return row
    s = res.summary
    travel = z0 - float(np.asarray(res.final_state.wall_position)[1, 2])  # m, actual top-platen travel
    nominal = float(res.final_state.time) * speed  # m
    ratio = travel / nominal if nominal > 0 else float("nan")
    row.update(
        ucs_mpa=_f(s["ucs_mpa"]), young_gpa=_f(s["young_gpa"]),
        young_wall_gpa=_f(s["young_gpa"] / ratio) if ratio == ratio else None,
        wall_travel_over_nominal=ratio, poisson=_f(s["poisson"]), peak_strain=_f(s["peak_strain"]),
        quasi_static_error=_f(s["quasi_static_error"]), broken_fraction=_f(s["broken_fraction"]),
        steps=int(s["steps"]), wall_seconds=float(s["wall_seconds"]),
        us_per_particle_step=float(s["wall_seconds"]) / (s["steps"] * s["n_particles"]) * 1e6,
        warnings=[str(w.message)[:200] for w in caught])
    softened = s["broken_fraction"] > 0 and s["peak_strain"] < 0.98 * STRAIN_LIMIT and row["young_gpa"] is not None
    qs = row["quasi_static_error"]
    row["status"] = "no peak" if not softened else ("not quasi-static" if qs is not None and qs > 0.05 else "ok")
    print(f"  {kind:9s} {precision} dt_safety {dt_safety:<5g} {speed:<4g} m/s: {row['status']:16s} "
          f"{row['steps']:7d} steps {row['wall_seconds']:7.1f} s  UCS {s['ucs_mpa']:.2f} MPa  E {s['young_gpa']:.2f} "
          f"GPa (wall travel x{ratio:.3f} -> {row['young_wall_gpa']:.2f} GPa)", flush=True)
    return row


def add_errors(rows, ref):
    for r in rows:
        for key, name in (("ucs_mpa", "ucs_error_pct"), ("young_gpa", "young_error_pct"),
                          ("young_wall_gpa", "young_wall_error_pct")):
            a, b = r.get(key), ref.get(key)
            r[name] = None if a is None or b is None or r["status"] == "failed" else (a - b) / b * 100.0
        if r.get("ucs_error_pct") is not None and r.get("young_wall_error_pct") is not None:
            r["error_pct"] = max(abs(r["ucs_error_pct"]), abs(r["young_wall_error_pct"]))
            r["error_nominal_e_pct"] = max(abs(r["ucs_error_pct"]), abs(r["young_error_pct"]))


def pareto(rows, key="error_pct"):
    """Rows not dominated in (wall_seconds, error): no other row is both faster and more accurate."""
    pts = [r for r in rows if r.get(key) is not None and r["status"] in ("ok", "not quasi-static")
           and r["kind"] == "grid"]
    pts.sort(key=lambda r: (r["wall_seconds"], r[key]))
    front, best = [], float("inf")
    for r in pts:
        if r[key] < best:
            front.append(r)
            best = r[key]
    return front


def plot_front(rows, front, front_nominal, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.6))
    mk = {"float32": "o", "float64": "s"}
    for k, (key, fr, title) in enumerate([
            ("error_pct", front, "E from the platen's actual travel"),
            ("error_nominal_e_pct", front_nominal, "E from the nominal travel (bpmjax.ucs summary)")]):
        a = ax[k]
        for r in rows:
            if r.get(key) is None:
                continue
            col = {"ok": "C0", "not quasi-static": "C1", "no peak": "C3"}.get(r["status"], "C3")
            face = col if r["kind"] == "grid" else "none"
            a.scatter(r["wall_seconds"], max(r[key], 1e-3), marker=mk[r["precision"]], edgecolors=col, facecolors=face)
            lab = f"{r['dt_safety']:g}/{r['speed_m_s']:g}" + ("" if r["kind"] == "grid" else f" r x{r['radius_scale']:g}")
            a.annotate(lab, (r["wall_seconds"], max(r[key], 1e-3)), fontsize=6, textcoords="offset points",
                       xytext=(3, 2))
        if fr:
            a.plot([r["wall_seconds"] for r in fr], [max(r[key], 1e-3) for r in fr], "k--", lw=0.8, label="Pareto front")
        d = next((r for r in rows if r["kind"] == "grid" and r["precision"] == "float32" and r["dt_safety"] == 0.5
                  and r["speed_m_s"] == 0.1 and r.get(key) is not None), None)
        if d:
            a.scatter(d["wall_seconds"], max(d[key], 1e-3), s=200, facecolors="none", edgecolors="k",
                      label="defaults (float32, dt_safety 0.5, 0.1 m/s)")
        a.scatter([], [], marker="o", color="gray", label="float32")
        a.scatter([], [], marker="s", color="gray", label="float64")
        a.scatter([], [], marker="o", color="C1", label="not quasi-static (> 5 %)")
        a.scatter([], [], marker="o", facecolors="none", edgecolors="C0", label="other particle count")
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("wall time of the run (s, one run, compile excluded)")
        a.set_ylabel("max(|UCS error|, |E error|) vs reference (%)")
        a.set_title(title, fontsize=9)
        a.legend(fontsize=6)
    fig.suptitle("UCS scene, speed against error (labels: dt_safety / platen speed in m/s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_map(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, len(PRECISIONS), figsize=(6 * len(PRECISIONS), 4.6), squeeze=False)
    style = {"ok": ("o", "C2"), "not quasi-static": ("D", "C1"), "no peak": ("v", "C4"), "failed": ("X", "C3")}
    for k, prec in enumerate(PRECISIONS):
        a = ax[0, k]
        for r in rows:
            if r["kind"] != "grid" or r["precision"] != prec:
                continue
            m, c = style.get(r["status"], ("X", "C3"))
            a.scatter(r["speed_m_s"], r["dt_safety"], marker=m, color=c, s=90)
            if r["status"] == "failed":
                txt = "failed"
            else:
                txt = (f"UCS {r['ucs_error_pct']:+.1f}%\nE {r['young_wall_error_pct']:+.1f}%"
                       f"\n(E nom {r['young_error_pct']:+.1f}%)") if r.get("ucs_error_pct") is not None else r["status"]
            a.annotate(txt, (r["speed_m_s"], r["dt_safety"]), fontsize=6, textcoords="offset points", xytext=(7, -8))
        for name, (m, c) in style.items():
            a.scatter([], [], marker=m, color=c, label=name)
        a.axhline(1.0, color="k", lw=0.6, ls=":")
        a.set_xscale("log")
        a.set_xlabel("platen speed (m/s)")
        a.set_ylabel("dt / critical dt (dt_safety)")
        a.set_title(f"{prec}", fontsize=10)
        a.set_xlim(min(SPEEDS) / 1.6, max(SPEEDS) * 3.5)
        a.set_ylim(0.1, 1.25)
        a.legend(fontsize=7, loc="lower left")
    fig.suptitle("UCS stability map: status and errors vs the float64 reference "
                 f"({REFERENCE[0]}, dt_safety {REFERENCE[1]}, {REFERENCE[2]} m/s)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: ~60 spheres, reference + 2 grid points, short")
    ap.add_argument("--out", default=os.path.join(HERE, "results"),
                    help="directory for speed_error.json, speed_error.png, speed_error_map.png")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # a script: the float64 runs need it
    from _machine import machine_info

    load_start = os.getloadavg()[0]
    t_start = time.perf_counter()
    if args.tiny:
        spec0 = pack_specimen(TINY_SPECIMEN)
        ref = run_point(spec0, "float64", 0.5, 0.8, "reference", strain_limit=0.004)
        rows = [ref] + [run_point(spec0, p, 0.5, 1.6, "grid", strain_limit=0.004) for p in PRECISIONS]
    else:
        spec0 = pack_specimen(SPECIMEN)
        print(f"specimen: {spec0.n_spheres} spheres", flush=True)
        ref = run_point(spec0, *REFERENCE, "reference")
        rows = [ref]
        for prec in PRECISIONS:
            for f in DT_SAFETIES:
                for v in SPEEDS:
                    rows.append(run_point(spec0, prec, f, v, "grid"))
        for k in SIZE_SCALES:
            sp = pack_specimen(SPECIMEN, k)
            rows.append(run_point(sp, "float32", *SIZE_POINT, "size", scale=k))
    add_errors(rows, ref)
    front = pareto(rows)
    front_nominal = pareto(rows, "error_nominal_e_pct")
    for r in rows:
        r["on_pareto_front"] = any(r is f for f in front)

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    print(f"\nreference: {ref['precision']}, dt_safety {ref['dt_safety']}, {ref['speed_m_s']} m/s: "
          f"UCS {fmt(ref.get('ucs_mpa'), '.2f')} MPa, E {fmt(ref.get('young_wall_gpa'), '.2f')} GPa")
    head = (f"{'kind':9s} {'dtype':7s} {'dt_saf':>6s} {'m/s':>5s} {'parts':>5s} {'status':16s} {'steps':>7s} "
            f"{'wall s':>7s} {'UCS MPa':>8s} {'dUCS %':>7s} {'E GPa':>6s} {'dE %':>6s} {'E nom GPa':>9s} "
            f"{'dEnom %':>7s} {'travel x':>8s} {'QS %':>5s} {'front':>5s}")
    print(head)
    for r in rows:
        qs = None if r.get("quasi_static_error") is None else 100 * r["quasi_static_error"]
        print(f"{r['kind']:9s} {r['precision']:7s} {r['dt_safety']:6g} {r['speed_m_s']:5g} {r['n_particles']:5d} "
              f"{r['status']:16s} {fmt(r.get('steps'), '7d')} {r['wall_seconds']:7.1f} {fmt(r.get('ucs_mpa'), '8.2f')} "
              f"{fmt(r.get('ucs_error_pct'), '+7.2f')} {fmt(r.get('young_wall_gpa'), '6.2f')} "
              f"{fmt(r.get('young_wall_error_pct'), '+6.1f')} {fmt(r.get('young_gpa'), '9.2f')} "
              f"{fmt(r.get('young_error_pct'), '+7.1f')} {fmt(r.get('wall_travel_over_nominal'), '8.3f')} "
              f"{fmt(qs, '5.1f')} {'*' if r['on_pareto_front'] else '':>5s}")
    print("(one run per point; wall s = the run's own wall_seconds, compilation excluded; errors vs the reference; "
          "E = tangent at 50 % from the actual platen travel, E nom = bpmjax.ucs's nominal-travel figure)")
    print("Pareto front (grid, max(|dUCS|, |dE|) vs wall time):")
    for r in front:
        print(f"  {r['precision']} dt_safety {r['dt_safety']:g} {r['speed_m_s']:g} m/s: {r['wall_seconds']:.1f} s, "
              f"error {r['error_pct']:.2f} %")
    os.makedirs(args.out, exist_ok=True)
    name = "speed_error_tiny" if args.tiny else "speed_error"
    payload = {"benchmark": "speed_error", "tiny": args.tiny, "machine": machine_info(),
               "specimen": TINY_SPECIMEN if args.tiny else SPECIMEN, "strain_limit": STRAIN_LIMIT,
               "reference": {"precision": ref["precision"], "dt_safety": ref["dt_safety"], "speed_m_s": ref["speed_m_s"]},
               "timing_note": "one run per point, its own wall_seconds, compilation excluded",
               "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
               "total_seconds": time.perf_counter() - t_start,
               "pareto_front": [{k: r.get(k) for k in ("precision", "dt_safety", "speed_m_s", "wall_seconds", "error_pct")}
                                for r in front],
               "rows": rows}
    path = os.path.join(args.out, f"{name}.json")
    with open(path, "w") as fh:
        json.dump(payload, fh, indent=2)
    print("written:", path)
    try:
        plot_front(rows, front, front_nominal, os.path.join(args.out, f"{name}.png"))
        plot_map(rows, os.path.join(args.out, f"{name}_map.png"))
        print("written:", os.path.join(args.out, f"{name}.png"), os.path.join(args.out, f"{name}_map.png"))
    except ImportError:
        print("(matplotlib missing: no plot)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
