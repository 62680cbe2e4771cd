"""Parameter recovery by the Gauss-Newton stage (issue #14 item 4): synthetic targets from the model's own seed mean
at known parameters, fitted from a start off by x2 in the threshold ratio and x1.5 in the Weibull modulus.

    python benchmarks/bench_recovery.py                  # 242 spheres (the tests' 10 mm x 20 mm), 8 seeds, ~10 min
    python benchmarks/bench_recovery.py --truth-seeds 100 --truth-k 16   # targets from 16 other seeds (the issue's)
    python benchmarks/bench_recovery.py --curve          # the truth's mean curve as the lab curve, with E, UCS, peak strain
    python benchmarks/bench_recovery.py --curve --strain-measure platen   # the same on the platen travel
    python benchmarks/bench_recovery.py --curve --strain-measure platen --start strain_threshold=1   # a start at the ratio
    python benchmarks/bench_recovery.py --curve --strain-measure platen --specimen default   # 412 spheres, ~25 min
    python benchmarks/bench_recovery.py --tiny --out DIR # smoke run: 2 seeds, 2 steps
    python benchmarks/bench_recovery.py ... --bts         # and BTS at the truth and at the fitted point (not a target)
    # the issue's recovery (16 held-out seeds, 3 %), with the figures beside the curve that see the Weibull modulus:
    python benchmarks/bench_recovery.py --curve --strain-measure platen --truth-seeds 100 --truth-k 16 --tolerance 0.03 \
        --targets young_gpa,ucs_mpa,peak_strain,crack_initiation_ratio,peak_lateral_strain   # ~7 min

The platens move at ``--speed`` (default 0.1 m/s), and the truth's ensemble must pass the UCS scene's quasi-static
check (``calibrate.recovery`` raises otherwise): a truth with a dynamic offset cannot be met by a fit that slows down.
The truth is the default parameters with the strain threshold x 0.3 (where both terms of the Kun-Herrmann measure
act: at the default ratio the strain term is negligible in compression and no UCS figure sees the strain threshold).
Targets: E, UCS, peak strain, the crack initiation ratio and the lateral strain at the peak (``calibrate.recovery``),
with ``--tolerance`` (the lateral strain and BTS twice it, for their seed noise).  With ``--curve``: the truth's mean
curve (its rising points on the gauge) is the lab curve, judged by its RMS misfit (``--curve-tolerance``, default ``--tolerance``), beside E, UCS and
peak strain, the figures a lab curve gives.  BTS (the Brazilian check of ``calibrate.tension`` on the config's disc,
float64, about 100 s per 8 seeds) enters as a target with ``--targets ...,bts_mpa`` (every check of the fit runs it)
or, with ``--bts``, as a prediction: the check at the truth over its seeds and at the fitted point over the fit's,
after the fit (not in its cost).  Either way 64-bit JAX is turned on for the run, as ``bpmjax-calibrate`` does.
The direct tensile strength (``calibrate.tension.DirectTensionCheck``: the fit's own specimen pulled by its gripped
ends, the config's precision, about 9 s per 8 seeds) enters with ``--targets ...,direct_tension_mpa`` in BTS's place,
at ``--tolerance`` (its seed sd at the truth, 3.9 % per seed, gives 1.7 % between an 8- and a 16-seed mean).
By default the truth's seeds are the fit's own (0..K-1): the fit's model can then meet the targets exactly, and what
is measured is whether the targets determine the parameters and whether the stage finds them, apart from seed noise.
After the fit the fit's own check at the truth over the fit's seeds gives the noise floor: the
truth's figures on the fit's seeds against the targets and their cost (``at_truth``), beside the fitted point's
(``fitted_misfit``).  Printed and written as ``recovery.json`` into ``--out`` (default benchmarks/results) with the
machine's load.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)
from _machine import machine_info, save_results  # noqa: E402

START = {"strain_threshold": 2.0, "weibull_modulus": 1.5, "youngs_modulus": 1.3}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=8, help="the fit's disorder seeds K (default 8)")
    p.add_argument("--truth-seeds", type=int, default=0, help="first seed of the truth's ensemble (default 0: the fit's)")
    p.add_argument("--truth-k", type=int, default=None, help="seeds of the truth's ensemble (default: --seeds)")
    p.add_argument("--tolerance", type=float, default=0.01, help="relative tolerance of the targets (default 0.01)")
    p.add_argument("--feature-runs", type=int, default=24, help="Gauss-Newton checks at most (default 24)")
    p.add_argument("--speed", type=float, default=0.1,
                   help="platen speed at the config's modulus, m/s (default 0.1: the truth's 8 seeds on 242 spheres differ by "
                        "0.9 %% between the platens before the peak; at the config's 0.4 by 8.5 %%, above the 5 %% of the "
                        "quasi-static check, and the truth must be quasi-static)")
    p.add_argument("--curve", action="store_true", help="the truth's mean curve as the lab curve, with E, UCS and peak strain")
    p.add_argument("--curve-tolerance", type=float, default=None, help="RMS misfit of the curve over its peak (default --tolerance)")
    p.add_argument("--strain-measure", choices=("gauge", "platen"), default="gauge",
                   help="[loading] strain_measure of the fit and of the truth's lab curve (default gauge, the config's)")
    p.add_argument("--start", action="append", default=[], metavar="NAME=FACTOR",
                   help="the start's factor on the truth for a fitted parameter, replacing the default's "
                        f"(default {', '.join(f'{k}={v:g}' for k, v in START.items())}); repeatable")
    p.add_argument("--specimen", choices=("small", "default"), default="small",
                   help="small: the tests' 242 spheres, 10 mm x 20 mm (default); default: the calibration's default "
                        "specimen (the shipped config's [specimen], 412 spheres, 12 mm x 24 mm)")
    p.add_argument("--targets", default=None, metavar="KEY,KEY",
                   help="the summary targets, comma-separated (default young_gpa,ucs_mpa,peak_strain,peak_lateral_strain,"
                        "crack_initiation_ratio; with --curve young_gpa,ucs_mpa,peak_strain)")
    p.add_argument("--bts", action="store_true",
                   help="after the fit, the Brazilian check at the truth (its seeds) and at the fitted point (the fit's): "
                        "the fitted point's BTS against the truth's, a prediction (BTS not a target)")
    p.add_argument("--tiny", action="store_true", help="smoke run: 2 seeds, 2 Gauss-Newton steps")
    p.add_argument("--out", default=os.path.join(HERE, "results"))
    a = p.parse_args(argv)

    from bpmjax.packing.specimen import pack
    from bpmjax.scenes.ucs import load_config, load_specimen, replace_config
    from calibrate.defaults import DEFAULT_CONFIG
    from calibrate.recovery import CURVE_KEYS, KEYS, TARGET_KEYS, config_values, recover

    start = dict(START)
    for item in a.start:
        name, _, factor = item.partition("=")
        if name not in START:
            p.error(f"--start {item}: NAME is one of {', '.join(START)}")
        try:
            start[name] = float(factor)
        except ValueError:
            p.error(f"--start {item}: FACTOR must be a number, as in strain_threshold=2")
    keys = tuple(k.strip() for k in a.targets.split(",")) if a.targets else None
    if keys and set(keys) - set(TARGET_KEYS):
        p.error(f"--targets {a.targets}: each KEY is one of {', '.join(TARGET_KEYS)}")
    if a.bts or "bts_mpa" in (keys or ()):
        import jax

        # the Brazilian check's disc runs in float64 (calibrate.tension: float32 cannot resolve its slow platen)
        jax.config.update("jax_enable_x64", True)
    seeds = 2 if a.tiny else a.seeds
    k_truth = seeds if a.truth_k is None else a.truth_k
    cfg = replace_config(load_config(DEFAULT_CONFIG), {"platens": {"speed": a.speed},
                                                          "loading": {"strain_measure": a.strain_measure}})
    if a.specimen == "small":
        sp = pack("cylinder", diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3, gap_tolerance=0.2,
                  refill=False)
    else:
        sp = load_specimen(cfg)
    truth = config_values(sp, cfg, strain_threshold=0.3)
    tol = {k: a.tolerance for k in ("young_gpa", "ucs_mpa", "peak_strain", "crack_initiation_ratio")}
    # twice the tolerance, as their seed noise asks: the lateral strain's; and BTS's, whose disc (96 spheres) has a
    # seed sd of 8.7 % per seed at the truth (16 seeds): the fit's seeds 0-7 at the truth itself give 27.01 MPa
    # against 25.66 over the truth's seeds 100-115 (+5.3 %), so at 3 % the truth would not meet its own target
    tol["peak_lateral_strain"] = tol["bts_mpa"] = 2 * a.tolerance
    tol["direct_tension_mpa"] = a.tolerance
    machine = machine_info()
    with tempfile.TemporaryDirectory() as work:
        out = recover(sp, cfg, truth, start, seeds=seeds, truth_seeds=range(a.truth_seeds, a.truth_seeds + k_truth),
                      tolerance=tol, feature_runs=2 * 4 + 1 if a.tiny else a.feature_runs, out_dir=work,
                      iterations=2 if a.tiny else 12, uncertainty=not a.tiny, curve=a.curve,
                      curve_tolerance=a.tolerance if a.curve_tolerance is None else a.curve_tolerance, keys=keys,
                      bts_check=a.bts, truth_check=True)
    out.update(n_particles=int(sp.n_spheres), machine=machine, load_avg_1min_after=os.getloadavg()[0])
    for k, e in out["parameter_error"].items():
        ident = out.get("identifiable", {}).get(k)
        print(f"{k:<18} truth {out['truth'][k]:.4g}  start {out['start'][k]:.4g}  fitted {out['fitted'][k]:.4g}  "
              f"error {e * 100:+.1f} %" + ("" if ident is None else ("  (identifiable)" if ident else
                                                                       "  (reported not identifiable)")))
    print(f"threshold ratio error {out['threshold_ratio_error'] * 100:+.1f} %")
    for k, m in out["metrics"].items():
        print(f"{k:<24} target {m['target']:.4g}  achieved {m['achieved']:.4g}  error {m['relative_error'] * 100:+.2f} %")
    if a.curve:
        c = out["curve"]
        print(f"{'curve':<24} RMS misfit {c['rms_misfit_mpa']:.3g} MPa = {c['rms_misfit_fraction'] * 100:.2f} % of the "
              f"lab's peak (tolerance {c['tolerance'] * 100:g} %)")
    if "bts" in out:
        b = out["bts"]
        print(f"{'BTS' + ('' if b['target'] else ' (predicted, not a target)'):<24} truth {b['truth_mpa']:.4g} MPa "
              f"(seed sd {b['truth_seed_spread_mpa']:.3g})  fitted point {b['fitted_mpa']:.4g} MPa  error "
              f"{b['relative_error'] * 100:+.2f} %")
    fm = out["fitted_misfit"]
    print(f"cost (sum of squared misfits in tolerances) at the fitted point {fm['cost']:.3g}")
    if "at_truth" in out:
        t = out["at_truth"]
        print("the fit's own check at the truth (its seeds, the noise floor): "
              + ", ".join(f"{k} {e * 100:+.2f} %" for k, e in t["relative_error"].items())
              + (f", curve {t['curve_rms_fraction'] * 100:.2f} %" if "curve_rms_fraction" in t else "")
              + f"; cost {t['cost']:.3g}" + ("" if t["within"] else " (the truth itself misses a tolerance)"))
    print(f"{out['status']}; {out['checks']} checks, {out['member_runs']} member runs, {out['wall_seconds']:.0f} s "
          f"(load {machine['load_avg_1min']:.2f} before)")
    name = "recovery_tiny" if a.tiny else ("recovery" if a.truth_seeds == 0 and k_truth == seeds else
                                           f"recovery_truth_seeds{a.truth_seeds}-{a.truth_seeds + k_truth - 1}")
    name += f"_seeds{seeds}" if seeds != 8 and not a.tiny else ""
    name += "_curve" if a.curve else ""
    name += "_platen" if a.strain_measure == "platen" else ""
    name += "_default-specimen" if a.specimen == "default" else ""
    if keys and keys != (CURVE_KEYS if a.curve else KEYS):
        name += "_targets-" + "-".join(keys)
    name += "".join(f"_start-{k}{v:g}" for k, v in start.items() if v != START[k])
    name += "_bts" if a.bts else ""
    save_results(name, out, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
