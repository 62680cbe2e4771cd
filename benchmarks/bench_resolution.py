"""Do calibrated beam parameters hold at another particle size, or on a larger specimen? (issue #14, item 0)

    python benchmarks/bench_resolution.py                       # 4 cases x 4 seeds (about 15 minutes on 2 cores)
    python benchmarks/bench_resolution.py --calibrated DIR      # a fit's output folder (its calibrated.toml)
    python benchmarks/bench_resolution.py --tiny --out DIR      # smoke run: two coarse specimens, 1 seed, fast platens

The parameters are held fixed (the main job's fit, or ``--calibrated DIR``'s) and the specimen changes:

* **particle size** at the calibration specimen's size (12 mm x 24 mm): the sphere radii of the calibration
  default (0.8-1.1 mm) times 1.25, 1 and 0.8;
* **specimen size** at the calibration's particle size: 18 mm x 36 mm against 12 mm x 24 mm.

Each case is the mean of K disorder seeds (``calibrate.ensemble.SeedEnsemble``: the fit's own checks), at the
fit's platen speed.  Figures (printed, and written as ``resolution.json`` into ``--out``, default
benchmarks/results): per case the spheres, beams and mean radius; E on the gauge and on the platens, Poisson's
ratio on the gauge and on the platens, UCS and peak strain (gauge), each as the mean over the seeds with its
standard deviation; the ratio of each to the reference case (the fit's own specimen) and whether that change
is within the seed spread (|mean - reference mean| <= the larger of the two seed standard deviations); the
worst seed's quasi-static error; the 1-minute load average before each case.  No figure is asserted here:
the answer is what it is, and docs/calibration.md quotes it.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))
from _machine import machine_info, save_results  # noqa: E402

#: the main job's fitted point (bpmjax-calibrate fit with the gauge strain, this repository's calibrated.toml)
MAIN_JOB = {
    "beams": {"youngs_modulus": 1699061170176.0, "strain_threshold": 0.005043255630880594,
              "angle_threshold": 0.025216279551386833, "diameter_ratio": 0.3274739682674408, "weibull_modulus": 6.0},
    "platens": {"speed": 0.19297590851783752},
}
#: the calibration specimen's size (m) and sphere radii (m): calibrate/data/default.toml
REFERENCE = {"diameter": 0.012, "height": 0.024, "r_min": 0.0008, "r_max": 0.0011}
#: (label, size factor, radius factor); the first is the reference
CASES = [("fit's specimen", 1.0, 1.0), ("coarser spheres x1.25", 1.0, 1.25), ("finer spheres x0.8", 1.0, 0.8),
         ("larger specimen x1.5", 1.5, 1.0)]
TINY_CASES = [("coarse reference", 1.0, 1.6), ("larger specimen x1.25", 1.25, 1.6)]
#: the figures compared: (name, unit, where it comes from)
FIGURES = ("young_gpa", "young_platen_gpa", "poisson", "poisson_platen", "ucs_mpa", "peak_strain")


def case_config(base, size: float, radius: float, speed_factor: float):
    """``base`` (a UCS config) on a specimen ``size`` x the reference's, spheres ``radius`` x its radii, packed."""
    from bpmjax.scenes.ucs import replace_config

    spec = {"file": None, "diameter": REFERENCE["diameter"] * size, "height": REFERENCE["height"] * size,
            "r_min": REFERENCE["r_min"] * radius, "r_max": REFERENCE["r_max"] * radius}
    return replace_config(base, {"specimen": spec, "simulation": {"dt": "auto"},
                                 "platens": {"speed": base["platens"]["speed"] * speed_factor},
                                 "calibration": {"mean_radius_m": None, "n_spheres": None}})


def figures(result) -> dict:
    """Per-seed figures of an ensemble result: the summary's seed metrics and the platen measure's, from each
    member's curve by the scene's own metrics."""
    from bpmjax.scenes.metrics import labelled, ucs_metrics

    per = result.summary["seed_metrics"]
    platen = [labelled(ucs_metrics(c["axial_strain"], c["axial_stress_MPa"], c["lateral_strain"], c["broken_beams"]))
              for c in result.members]
    return {"young_gpa": list(per["young_gpa"]), "poisson": list(per["poisson"]), "ucs_mpa": list(per["ucs_mpa"]),
            "peak_strain": list(per["peak_strain"]), "young_platen_gpa": [p["young_gpa"] for p in platen],
            "poisson_platen": [p["poisson"] for p in platen]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibrated", default=None,
                    help="a fit's output folder: its calibrated.toml gives the parameters (default: the main job's)")
    ap.add_argument("--seeds", type=int, default=4, help="disorder seeds per case ([beams] seed and the next ones)")
    ap.add_argument("--threads", type=int, default=None, help="members at once (default one per core)")
    ap.add_argument("--tiny", action="store_true", help="smoke run: two coarse specimens, 1 seed, platens 4 x faster")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory for resolution.json")
    args = ap.parse_args(argv)

    from bpmjax.scenes.ucs import build_ucs, load_config
    from calibrate.defaults import DEFAULT_CONFIG
    from calibrate.ensemble import SeedEnsemble

    if args.calibrated:
        base = load_config(os.path.join(args.calibrated, "calibrated.toml"))
        source = os.path.join(args.calibrated, "calibrated.toml")
    else:
        base = load_config(DEFAULT_CONFIG, overrides=MAIN_JOB)
        source = "the main job's fit (MAIN_JOB)"
    cases = TINY_CASES if args.tiny else CASES
    n_seeds = 1 if args.tiny else args.seeds
    speed_factor = 4.0 if args.tiny else 1.0
    s0 = int(base["beams"]["seed"])
    seeds = list(range(s0, s0 + n_seeds))
    rows = []
    for label, size, radius in cases:
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        setup = build_ucs(case_config(base, size, radius, speed_factor))
        built = time.perf_counter() - t0
        result = SeedEnsemble(setup, seeds, args.threads).run()
        per = figures(result)
        row = {"case": label, "size_factor": size, "radius_factor": radius,
               "diameter_mm": setup.diameter * 1e3, "height_mm": setup.height * 1e3,
               "n_particles": int(setup.model.spec.n_particles), "n_beams": int(setup.n_beams),
               "mean_radius_mm": float(np.mean(np.asarray(setup.model.topology.radius, np.float64))) * 1e3,
               "per_seed": per,
               "mean": {k: float(np.mean(v)) for k, v in per.items()},
               "sd": {k: float(np.std(v, ddof=1)) if len(v) > 1 else 0.0 for k, v in per.items()},
               "quasi_static_error": float(result.summary["quasi_static_error"]),
               "build_seconds": built, "run_seconds": float(result.wall_seconds), "load_avg_1min_before": load}
        rows.append(row)
        m, sd = row["mean"], row["sd"]
        print(f"{label}: {row['n_particles']} spheres ({row['diameter_mm']:.1f} x {row['height_mm']:.1f} mm, mean "
              f"radius {row['mean_radius_mm']:.3f} mm), {n_seeds} seeds: E {m['young_gpa']:.1f} +- {sd['young_gpa']:.1f} "
              f"GPa (gauge), {m['young_platen_gpa']:.1f} +- {sd['young_platen_gpa']:.1f} GPa (platens); Poisson "
              f"{m['poisson']:.3f} +- {sd['poisson']:.3f} (gauge), {m['poisson_platen']:.3f} (platens); UCS "
              f"{m['ucs_mpa']:.1f} +- {sd['ucs_mpa']:.1f} MPa; worst quasi-static error "
              f"{row['quasi_static_error'] * 100:.1f} %; {row['run_seconds']:.0f} s at load {load:.2f}", flush=True)
    ref = rows[0]
    for row in rows[1:]:
        row["relative_to_reference"] = {}
        for k in FIGURES:
            d = row["mean"][k] - ref["mean"][k]
            spread = max(row["sd"][k], ref["sd"][k])
            row["relative_to_reference"][k] = {"ratio": row["mean"][k] / ref["mean"][k],
                                               "within_seed_spread": bool(abs(d) <= spread) if spread > 0 else None}
        r = row["relative_to_reference"]
        print(f"{row['case']} / {ref['case']}: " + ", ".join(
            f"{k} x{r[k]['ratio']:.3f}{' (within the seed spread)' if r[k]['within_seed_spread'] else ''}"
            for k in FIGURES), flush=True)
    payload = {"benchmark": "resolution", "tiny": args.tiny, "machine": machine_info(), "parameters": source,
               "beams": {k: base["beams"][k] for k in ("youngs_modulus", "strain_threshold", "angle_threshold",
                                                      "diameter_ratio", "weibull_modulus")},
               "platen_speed_m_s": float(base["platens"]["speed"]) * speed_factor, "seeds": seeds, "cases": rows,
               "units": "E GPa, UCS MPa, strains as fractions, sizes mm; mean and sd over the seeds (ddof 1)",
               "notes": "run_seconds: all seeds of a case (threads one per core), on a shared machine an upper bound"}
    save_results("resolution_tiny" if args.tiny else "resolution", payload, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
