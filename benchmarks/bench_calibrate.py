"""Calibration benchmark: bpmjax-calibrate's fit against a gradient-free baseline, same simulator, same targets.

    python benchmarks/bench_calibrate.py            # Lac du Bonnet E and UCS on the 242-sphere test specimen
    python benchmarks/bench_calibrate.py --default  # on the CLI's default specimen (412 spheres; slower)
    python benchmarks/bench_calibrate.py --tiny     # smoke run: 83 spheres, 1 gradient iteration, Nelder-Mead budget 2

Both methods start from the same parameters (the config's beam modulus and thresholds) and
stop when E and UCS of a hard-breakage run are within the targets' tolerances (3 %):

* ``bpmjax``: ``calibrate.fit.Fitter`` (Poisson stage off: no Poisson target here), i.e. the
  scaling stage (Broyden in log E_b, log k) and, if needed, gradient iterations;
* ``nelder_mead``: ``scipy.optimize.minimize(method="Nelder-Mead")`` over (log E_b, log k)
  (the same two variables, so the comparison is of the search, not of the parametrisation),
  objective sum of squared log-errors of E and UCS from a hard run, stopped by a callback as
  soon as a run is within tolerance, at most ``--budget`` runs.

Counted per method: hard simulations, wall seconds, and the errors of the best run.
Results: ``benchmarks/results/calibrate.json``.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine import machine_info, write_json  # noqa: E402

# both searches on one disorder seed and no uncertainty stage: this benchmark compares the searches on the same
# single-seed simulator (the fit's seed ensemble multiplies every run's cost by the seeds / cores for both alike)
ONE_SEED = {"seeds": 1, "uncertainty": False}

class Budget(Exception):
    pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--default", action="store_true", help="the CLI's default specimen (412 spheres) instead of 242")
    ap.add_argument("--budget", type=int, default=40, help="hard runs at most for Nelder-Mead (default 40)")
    ap.add_argument("--tiny", action="store_true", help="smoke run: 83-sphere specimen, 1 iteration, budget 2")
    ap.add_argument("--out", default=None, help="output directory (default benchmarks/results)")
    args = ap.parse_args(argv)
    if args.tiny:
        args.budget = min(args.budget, 2)

    import numpy as np
    from scipy.optimize import minimize

    from bpmjax.packing.specimen import pack
    from bpmjax.scenes.ucs import load_config, load_specimen
    from calibrate.defaults import DEFAULT_CONFIG
    from calibrate.fit import FitOptions, Fitter
    from calibrate.targets import SummaryTargets, rock_targets

    rock = rock_targets("lac_du_bonnet")
    targets = SummaryTargets(young_gpa=rock.young_gpa, ucs_mpa=rock.ucs_mpa)
    cfg = load_config(DEFAULT_CONFIG)  # the CLI's default problem; only the specimen differs
    if args.tiny:
        specimen = pack("cylinder", diameter=0.008, height=0.016, r_min=0.9e-3, r_max=1.2e-3, seed=0,
                        gap_tolerance=0.2, refill=False)
    elif args.default:
        specimen = load_specimen(cfg, None)
    else:
        specimen = pack("cylinder", diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3,
                        gap_tolerance=0.2, refill=False)
    fit = ("youngs_modulus", "strain_threshold", "angle_threshold")
    tol = 0.03

    # --- bpmjax
    f = Fitter(targets, config=cfg, specimen=specimen, options=FitOptions(fit=fit, iterations=1 if args.tiny else 8, **ONE_SEED), log=print)
    t0 = time.perf_counter()
    import tempfile

    with tempfile.TemporaryDirectory() as out:
        summary, params, _ = f.run(out, progress=False)
    ours = {"simulations": summary["simulations"], "forward_equivalents": summary["forward_equivalents"],
            "wall_seconds": time.perf_counter() - t0, "converged": summary["converged"],
            "iterations": summary["iterations"],
            "young_error": summary["metrics"]["young_gpa"]["relative_error"],
            "ucs_error": summary["metrics"]["ucs_mpa"]["relative_error"]}
    print("bpmjax:", ours)

    # --- Nelder-Mead on the same hard runs
    nm = Fitter(targets, config=cfg, specimen=specimen, options=FitOptions(fit=fit, **ONE_SEED), log=lambda *a: None)
    base = dict(nm.values)
    runs = []

    def values_at(x):
        v = dict(base)
        v["youngs_modulus"] = base["youngs_modulus"] * math.exp(x[0])
        v["strain_threshold"] = base["strain_threshold"] * math.exp(x[1])
        v["angle_threshold"] = base["angle_threshold"] * math.exp(x[1])
        return v

    def objective(x):
        if len(runs) >= args.budget:
            raise Budget
        s = nm.hard_run(values_at(x)).summary
        e, u = s["young_gpa"] / targets.young_gpa - 1, s["ucs_mpa"] / targets.ucs_mpa - 1
        runs.append({"x": list(map(float, x)), "young_error": e, "ucs_error": u})
        if abs(e) <= tol and abs(u) <= tol:
            raise StopIteration
        if not (s["young_gpa"] > 0 and s["ucs_mpa"] > 0):
            return 1e3
        return math.log1p(e) ** 2 + math.log1p(u) ** 2

    t0 = time.perf_counter()
    reached = False
    try:
        minimize(objective, np.zeros(2), method="Nelder-Mead", options={"initial_simplex": [[0, 0], [0.5, 0], [0, 0.5]]})
    except StopIteration:
        reached = True
    except Budget:
        pass
    best = min(runs, key=lambda r: abs(r["young_error"]) + abs(r["ucs_error"]))
    theirs = {"simulations": len(runs), "wall_seconds": time.perf_counter() - t0, "converged": reached,
              "young_error": best["young_error"], "ucs_error": best["ucs_error"]}
    print("Nelder-Mead:", theirs)
    path = write_json("calibrate_tiny" if args.tiny else "calibrate", {
        "what": "simulations and wall time to bring E and UCS of a hard UCS run within 3 % of Lac du Bonnet",
        "specimen_spheres": specimen.n_spheres, "targets": {"young_gpa": targets.young_gpa, "ucs_mpa": targets.ucs_mpa},
        "tolerance": tol, "bpmjax": ours, "nelder_mead": theirs, "nelder_mead_budget": args.budget,
        "machine": machine_info(),
    }, args.out)
    print(f"{'method':<12} {'sims':>5} {'wall s':>8} {'E err %':>8} {'UCS err %':>9} converged")
    for name, r in (("bpmjax", ours), ("Nelder-Mead", theirs)):
        print(f"{name:<12} {r['simulations']:>5} {r['wall_seconds']:>8.0f} {100 * r['young_error']:>8.2f} "
              f"{100 * r['ucs_error']:>9.2f} {r['converged']}")
    print("wrote", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
