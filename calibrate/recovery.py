"""Parameter recovery: fit synthetic targets made by the model itself at known parameters (issue #14 item 4).

The targets are the seed-mean figures of the hard UCS test at ``truth`` over ``truth_seeds`` disorder seeds
(by default 16 seeds that the fit does not use: the fit's model is the mean over its own K seeds, so the
truth and the fit's model differ by seed noise, as a lab's specimens differ from any simulation's); the fit
starts from ``start`` and must come back.  What is judged: each parameter's relative error, each target's
(from the fit's own best check), and the cost in hard checks (K-seed ensembles) and in member runs.

With ``curve=True`` the truth's mean curve is the lab curve as well (``synthetic_curve``: its rising points on the
metrics' strain measure, through the peak) and the summary targets are ``CURVE_KEYS``: what a lab curve gives, the
fit judging the curve's points beside them (``FitOptions.curve_tolerance``).

Used by ``tests/test_calibrate.py`` (a small specimen) and ``benchmarks/bench_recovery.py`` (the default one).
"""
from __future__ import annotations

import math
import time

import numpy as np

from bpmjax.scenes.metrics import rising_points
from bpmjax.scenes.ucs import QuasiStaticError, metric_strain

from .ensemble import SeedEnsemble
from .fit import Fitter, FitOptions
from .targets import TENSILE, LabCurve, SummaryTargets, crack_initiation_ratio_of

#: the recovery's targets: E (set by similarity), UCS and peak strain (together they fix both thresholds where both
#: terms of the breakage measure act) and the lateral strain at the peak (the one that sees the Weibull modulus,
#: weakly).  The post-peak modulus is left out: the mean over seeds of each seed's post-peak secant is heavy-tailed
#: (a seed that drops within one curve point has a huge one), measured to move by 2.6 -> 10 tolerances (15 %) under a
#: float32 re-run at a similar point, so it misleads the steps.
KEYS = ("young_gpa", "ucs_mpa", "peak_strain", "peak_lateral_strain", "crack_initiation_ratio")
#: the summary targets beside a synthetic lab curve: those a lab curve gives (``targets_from_curve``, no lateral strain)
CURVE_KEYS = ("young_gpa", "ucs_mpa", "peak_strain")
#: the keys a recovery may target: KEYS, and the Brazilian tensile strength (``calibrate.tension``: the truth's is the
#: Brazilian check over the truth's seeds on the config's disc, and every check of the fit runs one more).  Measured
#: at the recovery's truth (the default parameters with eps_th x 0.3, the config's 96-sphere disc, 8 seeds,
#: ``benchmarks/bench_tension.py --point recovery-truth``): d log BTS / d log eps_th = 0.015 +- 0.035 (per seed),
#: d log BTS / d log theta_th = 0.959 +- 0.050: the disc fails under its platens on the bending term, not by splitting
#: at its centre, so BTS does not see the strain threshold.  It does tell apart points that trade theta_th against m
#: to meet the UCS figures: at the default specimen's recovered points BTS was 15-27 % below the truth's, at the one
#: recovered within 10 % +4.5 % (``bench_tension.py --recovered``).  The direct tensile strength (``direct_tension_mpa``,
#: ``calibrate.tension.DirectTensionCheck`` on the fit's own specimen) is the tensile target that sees eps_th: d log T /
#: d log eps_th = 0.975 at the same truth (8 seeds).  One tensile key per recovery, as per fit.
TARGET_KEYS = KEYS + TENSILE
#: the report's entry for the tensile target's truth and fitted figures
TENSILE_REPORT = {"bts_mpa": "bts", "direct_tension_mpa": "direct_tension"}
FITTED = ("youngs_modulus", "strain_threshold", "angle_threshold", "weibull_modulus")


def _probe(specimen, config, options=None, tensile: str | None = None) -> Fitter:
    """A fitter of ``config`` on ``specimen`` for its set-ups, its starting values and (``tensile``: a TENSILE key) the
    tensile check of that target (its target values unused)."""
    extra = {tensile: 1.0} if tensile else {}
    return Fitter(SummaryTargets(young_gpa=1.0, ucs_mpa=1.0, **extra), config=config, specimen=specimen,
                  options=options or FitOptions(), log=lambda *a: None)


def tensile_key(keys) -> str | None:
    """The tensile target among ``keys`` (``calibrate.targets.TENSILE``), None without one."""
    found = [k for k in keys if k in TENSILE]
    return found[0] if found else None


def config_values(specimen, config, **factors) -> dict:
    """The physical parameters a fit of ``config`` on ``specimen`` starts from (``Fitter.values``), each one named in
    ``factors`` multiplied by its factor (``strain_threshold=0.3``: a truth where both breakage terms act)."""
    values = dict(_probe(specimen, config).values)
    for k, f in factors.items():
        values[k] = values[k] * f
    return values


def synthetic_targets(fitter: Fitter, truth: dict, seeds, keys=KEYS, tolerance: dict | None = None) -> tuple:
    """(SummaryTargets, the ensemble's summary): the seed means over ``seeds`` of the hard UCS test at ``truth``
    (``fitter``'s config and specimen, its platen speed), as targets with ``tolerance`` (relative, per key; 3 %
    where not given)."""
    targets, res = _synthetic(fitter, truth, seeds, keys, tolerance)
    return targets, res.summary


def synthetic_curve(fitter: Fitter, result) -> LabCurve:
    """A seed ensemble's mean curve as a lab curve: stress against the metrics' strain measure at the points that each
    reach a new largest strain (the gauge stalls and unloads at stress drops), the first (zero) point left out."""
    eps = np.asarray(metric_strain(fitter.base_config, result.curve), np.float64)
    sig = np.asarray(result.curve["axial_stress_MPa"], np.float64)
    rising = rising_points(eps)
    sd = result.curve.get("axial_stress_sd_MPa")
    n = len(result.summary.get("seeds", ())) or 1
    return LabCurve(axial_strain=eps[rising][1:], axial_stress_mpa=sig[rising][1:],
                    stress_sd_mpa=None if sd is None else np.asarray(sd, np.float64)[rising][1:] / math.sqrt(n),
                    source="synthetic: the model's mean curve at known parameters")


def brazilian(check, values: dict, seeds, what: str) -> dict:
    """The tensile check ``check`` (as ``Fitter.tension_check``: the Brazilian ``calibrate.tension.TensionCheck`` or
    the ``DirectTensionCheck``) at ``values`` over ``seeds``: its summary.  Raises ValueError for ``what`` (the truth)
    where a member reached no peak (no strength) or the check is not quasi-static."""
    r = check.run(values, list(seeds))
    if not r["peak_reached"]:
        raise ValueError(f"the tensile check at {what} has no strength: {r['status']}")
    if not r["quasi_static"]:
        raise ValueError(f"the tensile check at {what} is not quasi-static: its two ends' loads differ by "
                         f"{r['quasi_static_error'] * 100:.1f} % (issue #14 item 0: every truth run is quasi-static)")
    return r


def predicted_bts(at_truth: dict, at_fit: dict) -> dict:
    """The fitted point's BTS against the truth's, from their Brazilian checks' summaries (BTS not a target)."""
    return {"target": False, "truth_mpa": at_truth["bts_mpa"], "fitted_mpa": at_fit["bts_mpa"],
            "relative_error": at_fit["bts_mpa"] / at_truth["bts_mpa"] - 1.0,
            "truth_seed_spread_mpa": at_truth["seed_spread"]["bts_mpa"],
            "fitted_seed_spread_mpa": at_fit["seed_spread"]["bts_mpa"],
            "truth_quasi_static_error": at_truth["quasi_static_error"],
            "fitted_quasi_static_error": at_fit["quasi_static_error"]}


def at_truth(fitter: Fitter, truth: dict, keys) -> dict:
    """The fit's own check at the truth, over the fit's seeds at the config's platen speed, after the fit (its
    Brazilian check joining where BTS is judged): the figures' relative errors against the targets and
    ``Fitter.misfit``.
    The noise floor of a recovery whose truth's seeds are not the fit's: a cost the fit's answer need not beat, and
    figures that miss their tolerance here cannot be met at the truth by any fit with these seeds (not counted in
    the fit's runs)."""
    s = fitter.hard_run(truth).summary
    achieved = {k: fitter.achieved(s, k) for k in keys}
    curve = s.get("curve_rms_fraction") if fitter.curve_judged else None
    return {"relative_error": {k: a / getattr(fitter.targets, k) - 1.0 for k, a in achieved.items()},
            **({"curve_rms_fraction": curve} if curve is not None else {}),
            **fitter.misfit({**achieved, "curve_rms_fraction": curve}, keys), "within": bool(fitter.score(s) <= 1.0),
            "quasi_static_error": float(s["quasi_static_error"])}


def _synthetic(fitter: Fitter, truth: dict, seeds, keys, tolerance):
    """(SummaryTargets, the ensemble's result; with a tensile key among ``keys`` its summary carries the tensile check's
    strength, ``Fitter._merged``; ``fitter``'s tension check is that key's, ``_probe``) of ``synthetic_targets``."""
    unknown = set(keys) - set(TARGET_KEYS)
    if unknown:
        raise ValueError(f"a recovery targets {', '.join(TARGET_KEYS)}; not {', '.join(sorted(unknown))}")
    try:  # a truth with a dynamic offset in its figures: the fit, once it slows, cannot meet them
        res = SeedEnsemble(fitter.ucs_setup(truth), list(seeds), fitter.options.threads).run(quasi_static="raise")
    except QuasiStaticError as e:
        raise ValueError(f"the truth's ensemble is not quasi-static: {e} (issue #14 item 0: every truth run is "
                         f"quasi-static)") from e
    if tensile_key(keys):
        res.summary = fitter._merged(res.summary, brazilian(fitter.tension_check, truth, seeds, "the truth"))
    s = res.summary
    values = {k: float(crack_initiation_ratio_of(s) if k == "crack_initiation_ratio" else s[k]) for k in keys}
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if bad:
        raise ValueError(f"the truth's ensemble gives no {', '.join(bad)} (a member that never fell to 70 % of its "
                         f"peak has no post-peak modulus): choose other parameters or a longer strain limit")
    tol = {k: (tolerance or {}).get(k, 0.03) for k in keys}
    return SummaryTargets(**values, tolerance=tol, spread=target_noise(fitter, s, keys),
                          source="synthetic: the model's seed mean at known parameters"), res


def target_noise(fitter: Fitter, summary: dict, keys) -> dict:
    """{key: the standard error of the truth's seed mean of that figure} (seed sd / sqrt(seeds)): a synthetic target's
    own noise, given as its ``spread`` (the lab scatter of a lab target), so that the fit's Laplace covariance adds it
    to the fit's seed noise (``Fitter.noise``): the fitted parameters' error against the truth carries both means'
    noise.  Without it, the default specimen's recovery with direct tension (session 18, 8 fit seeds, 16 truth seeds)
    put the truth 2.9 and 2.0 sd from the fitted thresholds."""
    n = len(summary["seeds"])
    out = {}
    for k in keys:
        sd = fitter.seed_spread(summary, k)
        if sd is not None and math.isfinite(sd) and n > 1:
            out[k] = float(sd) / math.sqrt(n)
    return out


def recover(specimen, config, truth: dict, start_factors: dict, *, seeds: int = 8, truth_seeds=range(100, 116),
            tolerance: dict | None = None, feature_runs: int = 24, iterations: int = 12, out_dir: str, log=print,
            threads=None, uncertainty: bool = False, curve: bool = False,
            curve_tolerance: float = 0.05, keys=None, bts_check: bool = False, truth_check: bool = False) -> dict:
    """Fit the synthetic targets of ``truth`` from ``truth`` x ``start_factors`` ({name: factor}) and report:
    {"truth", "start", "fitted", "parameter_error" {name: relative}, "metrics" (the fit's summary entries),
    "status", "converged", "checks", "member_runs", "forward_equivalents", "wall_seconds", "targets", and with
    ``uncertainty`` "identifiable" / "sigma_relative" {name: ...} from the fit's Laplace covariance}.  ``curve``: the
    truth's mean curve is the lab curve too, and the summary targets are CURVE_KEYS (the report adds "curve", the
    fit's curve entry).  ``keys``: the summary targets, replacing KEYS or CURVE_KEYS (with ``curve``, the figures a lab
    test gives beside its curve: CURVE_KEYS plus the crack initiation ratio and the lateral strain at the peak of a
    test with lateral gauges and acoustic emission; ``bts_mpa`` among them: the fit runs its Brazilian check at every
    check).  The report's "bts" {truth_mpa, fitted_mpa, relative_error, their seed spreads, "target"}: the fit's BTS
    against the truth's where BTS is a target, and with ``bts_check`` where it is not (the Brazilian check at the
    truth over its seeds and at the fitted point over the fit's, after the fit: a prediction, not in its cost).  The
    report's "fitted_misfit": the returned point's ``Fitter.misfit``; with ``truth_check`` "at_truth" (``at_truth``: the fit's
    own check at the truth, the noise floor; not counted in "checks")."""
    options = FitOptions(fit=FITTED, seeds=seeds, uncertainty=uncertainty, feature_runs=feature_runs, threads=threads,
                         iterations=iterations, method="gauss-newton",
                         curve_tolerance=curve_tolerance)
    tk = tensile_key(keys or ())
    probe = _probe(specimen, config, options, tk)
    t0 = time.perf_counter()
    keys = tuple(keys) if keys else (CURVE_KEYS if curve else KEYS)
    targets, truth_result = _synthetic(probe, truth, truth_seeds, keys, tolerance)
    truth_summary = truth_result.summary
    lab = synthetic_curve(probe, truth_result) if curve else None
    truth_wall = time.perf_counter() - t0
    f = Fitter(targets, curve=lab, config=config, specimen=specimen, options=options, log=log)
    if tk:
        f.tension_check = probe.tension_check  # the test the truth's strength came from, built and compiled once
    start = dict(truth)
    for k, factor in start_factors.items():
        start[k] = truth[k] * factor
    f.values = start
    t0 = time.perf_counter()
    summary, params, final = f.run(out_dir, progress=False, overwrite=True)
    wall = time.perf_counter() - t0
    fitted = {k: float(params[k]["value"]) for k in FITTED}
    extra = {}
    if tk:
        m = summary["metrics"][tk]
        spread = truth_summary["seed_spread"][tk]
        extra[TENSILE_REPORT[tk]] = {"target": True, "truth_mpa": m["target"], "fitted_mpa": m["achieved"],
                        "relative_error": m["relative_error"], "truth_seed_spread_mpa": spread,
                        "fitted_seed_spread_mpa": m.get("seed_spread")}
    elif bts_check:
        t0 = time.perf_counter()
        truth_bts = brazilian(f.tension_check, truth, truth_seeds, "the truth")
        extra["bts"] = {**predicted_bts(truth_bts, f.tension_check.run({**truth, **fitted}, f.seeds())),
                        "wall_seconds": time.perf_counter() - t0}
    metrics = {k: summary["metrics"][k] for k in keys}
    extra["fitted_misfit"] = f.misfit({**{k: m["achieved"] for k, m in metrics.items()},
                                       "curve_rms_fraction": summary["curve"]["rms_misfit_fraction"] if curve else None},
                                      keys)
    if truth_check:
        t0 = time.perf_counter()
        extra["at_truth"] = {**at_truth(f, truth, keys), "wall_seconds": time.perf_counter() - t0}
    if uncertainty:
        extra |= {"identifiable": {k: params[k].get("identifiable") for k in FITTED},
                  "sigma_relative": {k: params[k].get("sigma_relative") for k in FITTED},
                  "sensitivity": summary.get("sensitivity")}
    return {**extra, "truth": dict(truth), "start": start, "fitted": fitted,
            "parameter_error": {k: fitted[k] / truth[k] - 1.0 for k in FITTED},
            "threshold_ratio_error": (fitted["angle_threshold"] / fitted["strain_threshold"])
                                     / (truth["angle_threshold"] / truth["strain_threshold"]) - 1.0,
            "metrics": metrics,
            **({"curve": summary["curve"]} if curve else {}),
            "targets": targets.values(), "tolerance": dict(targets.tolerance),
            "truth_seeds": list(truth_seeds), "seeds": seeds, "status": summary["status"],
            "converged": bool(summary["converged"]), "checks": len(summary["checks"]),
            "member_runs": int(summary["simulations"]) * seeds,
            "forward_equivalents": float(summary["forward_equivalents"]), "wall_seconds": wall,
            "truth_wall_seconds": truth_wall,
            "truth_spread": {k: truth_summary["seed_spread"].get(k) for k in keys if k in truth_summary["seed_spread"]}}
