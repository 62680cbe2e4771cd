"""The calibration's Brazilian check (calibrate.tension.TensionCheck) at the main job's fitted point.

    python benchmarks/bench_tension.py                 # 8 seeds, 3 checks (about 3 minutes on 2 cores)
    python benchmarks/bench_tension.py --params DIR/params.json --config UCS.toml --seeds 8
    python benchmarks/bench_tension.py --point recovery-truth   # the recovery's truth (eps_th x 0.3), about 7 minutes
    python benchmarks/bench_tension.py --recovered benchmarks/results/recovery_*.json   # BTS at recovered points
    python benchmarks/bench_tension.py --tiny --out DIR  # smoke run: 2 seeds, platens 8 x faster
    python benchmarks/bench_tension.py --test direct --point recovery-truth   # the direct tension check instead

Figures (printed, and written as ``tension.json`` into ``--out``, default benchmarks/results): the disc's sphere
and beam counts; the seconds of one check (8 seeds, threads one per core; the packing and the first build are
timed apart, the first check includes the compilation, so the reported figure is the second one, at the base
point again); the mean BTS over the seeds and its spread (standard deviation over the seeds, ddof 1); the
worst seed's quasi-static error; d log BTS / d log eps_th and d log BTS / d log theta_th by forward
differences in log (each threshold x exp(0.1), the same seeds), with the per-seed differences' mean and
standard deviation.  The machine's 1-minute load average is recorded beside each check (a shared machine:
the seconds are upper bounds).

The default point is the main job's fit (``bpmjax-calibrate fit`` on calibrate/data/default.toml, its
params.json): E_b, eps_th, theta_th below, diameter ratio 1/12, Weibull modulus 6; ``--params`` reads a fit's
params.json instead, and ``--point recovery-truth`` the truth of ``benchmarks/bench_recovery.py`` (the config's
parameters with the strain threshold x 0.3, where both terms of the Kun-Herrmann measure act in the UCS test;
written as ``tension_recovery_truth.json``).  The UCS config is the calibration's default; the check applies the values by
similarity, as the fit does.

``--recovered FILE ...`` (results of ``benchmarks/bench_recovery.py``): for each, the check at its truth over its
truth's seeds and at its fitted point over the fit's seeds (0 .. K-1), and the fitted point's BTS error: whether a BTS
target would have told that point from the truth (the recoveries' targets have no BTS).  Written as
``tension_recovered.json``; each truth's check runs once.

``--test direct``: the same figures for the direct tension check (``calibrate.tension.DirectTensionCheck``: the UCS
specimen pulled by its gripped ends, ``direct_tension_mpa``), written as ``direct_tension.json`` (or
``direct_tension_recovery_truth.json``).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))
from _machine import machine_info, save_results  # noqa: E402

#: the main job's fitted point (its params.json, 412 spheres, 8 seeds)
MAIN_JOB = {"youngs_modulus": 107824372417337.0, "strain_threshold": 0.004462907079146064,
            "angle_threshold": 0.022314535395730323, "diameter_ratio": 1.0 / 12.0, "weibull_modulus": 6.0}
NAMES = tuple(MAIN_JOB)
#: the log step of the forward differences
STEP = 0.1
#: Lac du Bonnet granite's lab BTS (MPa; calibrate.targets.ROCKS) and its lab direct tensile strength (MPa; the same
#: source's lab average, docs/rocks.md)
LAB_BTS_MPA = 8.8
LAB_DIRECT_MPA = 6.9


def read_params(path: str) -> dict:
    with open(path) as fh:
        p = json.load(fh)
    return {k: float(p[k]["value"]) for k in NAMES if k in p}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="the UCS calibration config (default calibrate/data/default.toml)")
    ap.add_argument("--params", default=None, help="a fit's params.json (default: the main job's point)")
    ap.add_argument("--point", choices=("main-job", "recovery-truth"), default="main-job",
                    help="the point checked without --params: the main job's fit (default) or the recovery's truth")
    ap.add_argument("--recovered", nargs="+", default=None, metavar="FILE",
                    help="bench_recovery results: BTS at each one's truth and fitted point")
    ap.add_argument("--seeds", type=int, default=8, help="disorder seeds per check (0 .. K-1)")
    ap.add_argument("--threads", type=int, default=None, help="members at once (default one per core)")
    ap.add_argument("--tiny", action="store_true", help="smoke run: 2 seeds, platens 8 x faster (not quasi-static)")
    ap.add_argument("--test", choices=("brazilian", "direct"), default="brazilian",
                    help="the Brazilian check (default) or the direct tension check of the UCS specimen")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory for tension.json")
    args = ap.parse_args(argv)

    import jax

    # a script, not the library: the check's disc runs in float64 where float32 cannot resolve its slow platen
    # (calibrate.tension), as under bpmjax-calibrate
    jax.config.update("jax_enable_x64", True)
    from bpmjax.scenes.ucs import load_config
    from calibrate.defaults import DEFAULT_CONFIG
    from calibrate.tension import DirectTensionCheck, TensionCheck

    cfg = load_config(args.config or DEFAULT_CONFIG)
    if args.params:
        values = read_params(args.params)
    elif args.point == "recovery-truth":
        from calibrate.recovery import config_values

        values = config_values(None, cfg, strain_threshold=0.3)  # as bench_recovery's truth (no UCS specimen needed)
    elif args.recovered:
        with open(args.recovered[0]) as fh:
            values = json.load(fh)["truth"]  # the base is built at its diameter ratio
    else:
        values = dict(MAIN_JOB)
    seeds = list(range(2 if args.tiny else args.seeds))
    speed_factor = 8.0 if args.tiny else 1.0
    t0 = time.perf_counter()
    direct = args.test == "direct"
    key, label = ("direct_tension_mpa", "T") if direct else ("bts_mpa", "BTS")
    if direct:
        check = DirectTensionCheck(cfg, threads=args.threads)
    else:
        check = TensionCheck(cfg, threads=args.threads)
        check.base(values.get("diameter_ratio"))
    build_s = time.perf_counter() - t0

    def one(vals, what, on=None):
        load = os.getloadavg()[0]
        r = check.run(vals, on or seeds, speed_factor=speed_factor)
        print(f"{what}: {label} {r[key]:.3f} +- {r['seed_spread'][key]:.3f} MPa (sd over {len(r['seeds'])} seeds), "
              f"worst quasi-static error {r['quasi_static_error'] * 100:.1f} %, {r['steps']} steps, "
              f"{r['wall_seconds']:.1f} s at load {load:.2f}", flush=True)
        return {"load_avg_1min_before": load, **{k: v for k, v in r.items() if k != "units"}}

    if args.recovered:
        return recovered(args, check, one)
    first = one(values, "base (compiling)")
    base = one(values, "base")
    slopes = {}
    slope_key = f"d_log_{key.removesuffix('_mpa')}_d_log"
    for name in ("strain_threshold", "angle_threshold"):
        up = one({**values, name: values[name] * math.exp(STEP)}, f"{name} x exp({STEP})")
        per_seed = (np.log(up["seed_metrics"][key]) - np.log(base["seed_metrics"][key])) / STEP
        slopes[name] = {
            slope_key: float((math.log(up[key]) - math.log(base[key])) / STEP),
            "per_seed_mean": float(per_seed.mean()),
            "per_seed_sd": float(per_seed.std(ddof=1)) if len(per_seed) > 1 else 0.0,
            "check": up,
        }
        print(f"d log {label} / d log {name} = {slopes[name][slope_key]:.3f} (per seed "
              f"{slopes[name]['per_seed_mean']:.3f} +- {slopes[name]['per_seed_sd']:.3f} sd)", flush=True)
    size = (f"cylinder D {base['diameter_m'] * 1e3:.2f} mm x H {base['height_m'] * 1e3:.2f} mm" if direct else
            f"disc D {base['diameter_m'] * 1e3:.2f} mm x t {base['thickness_m'] * 1e3:.2f} mm")
    print(f"{size}: {base['n_particles']} spheres, {base['n_beams']} beams; built in {build_s:.1f} s; one {len(seeds)}-seed check "
          f"{base['wall_seconds']:.1f} s (the first, compiling: {first['wall_seconds']:.1f} s); lab {label} "
          f"{LAB_DIRECT_MPA if direct else LAB_BTS_MPA} MPa (Lac du Bonnet)")
    payload = {"benchmark": "direct_tension" if direct else "tension", "test": args.test, "key": key, "tiny": args.tiny, "machine": machine_info(), "config": cfg.path,
               "values": values, "seeds": seeds, "speed_factor": speed_factor, "log_step": STEP,
               "lab_mpa": LAB_DIRECT_MPA if direct else LAB_BTS_MPA, "lab_bts_mpa": LAB_BTS_MPA, "build_seconds": build_s, "first_check": first, "check": base,
               "slopes": slopes,
               "notes": "wall_seconds: one check of all seeds (threads one per core) on a shared machine, an upper "
                        "bound; load_avg_1min_before: the 1-minute load average before each check"}
    name = "tension_recovery_truth" if args.point == "recovery-truth" and not args.params else "tension"
    if direct:
        name = "direct_" + name
    save_results(name + ("_tiny" if args.tiny else ""), payload, args.out)
    return 0


def recovered(args, check, one) -> int:
    """``--recovered``: BTS at each recovery result's truth (its truth seeds, once per truth) and fitted point."""
    from calibrate.recovery import brazilian, predicted_bts

    truths, rows = {}, []
    for path in args.recovered:
        with open(path) as fh:
            r = json.load(fh)
        truth = {k: float(v) for k, v in r["truth"].items()}
        key = json.dumps([truth, r["truth_seeds"]], sort_keys=True)
        if key not in truths:
            truths[key] = brazilian(check, truth, r["truth_seeds"], f"the truth of {path}")
            t = truths[key]
            print(f"truth of {os.path.basename(path)}: BTS {t['bts_mpa']:.3f} +- {t['seed_spread']['bts_mpa']:.3f} MPa "
                  f"over seeds {r['truth_seeds'][0]}-{r['truth_seeds'][-1]}, {t['wall_seconds']:.0f} s", flush=True)
        t = truths[key]
        fitted = one({**truth, **{k: float(v) for k, v in r["fitted"].items()}}, f"fitted point of {os.path.basename(path)}",
                     list(range(int(r["seeds"]))))
        bts = predicted_bts(t, fitted)
        print(f"  BTS error {bts['relative_error'] * 100:+.2f} % (the recovery: {r['status']}; parameter errors "
              + ", ".join(f"{k} {v * 100:+.1f} %" for k, v in r["parameter_error"].items()) + ")", flush=True)
        rows.append({"file": os.path.basename(path), "n_particles": r.get("n_particles"), "status": r["status"],
                     "parameter_error": r["parameter_error"], "threshold_ratio_error": r["threshold_ratio_error"],
                     "bts": bts, "fitted": fitted})
    payload = {"benchmark": "tension_recovered", "machine": machine_info(), "rows": rows,
               "notes": "the Brazilian check (the UCS config's disc) at each recovery's truth over its truth's seeds "
                        "and at its fitted point over the fit's seeds; wall_seconds on a 2-core machine"}
    save_results("tension_recovered", payload, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
