"""Calibration by gradients: fit beam stiffness and strength to a lab UCS test.

The fit runs in three stages, each using what the physics gives for free:

1. **Poisson's ratio -> diameter ratio** (when ``diameter_ratio`` is fitted and a
   Poisson target is given).  In the elastic network nu depends on the geometry and
   the diameter ratio beta only, not on E_b: a bisection in beta over elastic runs
   (breakage off) finds it, and the reachable range [nu(beta_lo), nu(beta_hi)] is
   reported.  A target outside it is reported as unreachable and beta is left at
   the nearest bound while the rest is still fitted.
2. **Modulus and strength by scaling** (hard runs, no gradient).  Similarity (exact,
   tested): every stress scales with E_b, so E_b sets E.  Threshold scaling (exact for
   a linear quasi-static network): with both thresholds times k the curve up to failure
   becomes k sigma(eps/k), so k sets UCS.  Broyden's method in (log E_b, log k) on the
   hard model, starting from that Jacobian, meets E and UCS in a few hard runs (the
   Jacobian only has to learn how far pre-peak damage couples E to k), first at the config's
   platen speed, then quasi-statically from the best point found.
3. **What the scalings leave, summary targets: Gauss-Newton on the seed mean** (``Fitter.fit_features``;
   ``FitOptions.method`` "auto" or "gauss-newton").  Damped Gauss-Newton in the logs of E_b, the thresholds and
   the Weibull modulus on every judged target but Poisson's ratio (peak strain, the crack initiation ratio, the
   lateral strain at the peak, ...), in units of their tolerances, with the derivative chosen by measurement:
   central differences of the K-seed mean with common seeds (E_b's column by similarity, no run), then Broyden
   updates; every run a hard check.  A lab curve's points join the residuals (the mean stress at CURVE_FRACTIONS of
   the lab's peak strain, ``Fitter.curve_residuals``), and the curve is judged by its RMS misfit
   (``FitOptions.curve_tolerance``).
3'. **Shape by gradients** (only with ``method="gradient"``).
   Adam (optax, clipped) on the unconstrained thresholds (and optionally the Weibull
   modulus) through the UCS run, E_b kept at the best closed-form factor inside the loss
   (E target: E_b * E_t/E_sim; curve: the least-squares stress factor) and corrected by
   similarity after every hard check.  By default the run is the hard model forward with
   the soft model's derivative backward (straight-through, ``bpmjax.beams.effective_damage``):
   the pure soft model's curve peaks at a much lower strain and stress than the hard re-run
   of the same parameters, so a fit of it misses the truth.  Known limit: the backward pass through a hard run past crack initiation is
   chaotic (AD and a finite difference of the same curve point can differ in sign or size,
   and single gradients can be non-finite); non-finite gradients are skipped, never applied.
   Every ``check_every`` iterations the hard model is re-run (``bpmjax.ucs``); the fit stops
   when every target is within its tolerance there.

Young's modulus is compared with its target as the target says (``SummaryTargets.young_kind``):
the tangent at 50 % of the peak (``young_gpa`` of ``bpmjax.scenes.ucs.summarize``) or the secant
0-50 % (``young_secant_gpa``), in the scaling stage, the tolerance checks, the loss and the report.

The fit's evolving state is one value, :class:`FitState`: each stage takes it and returns the
next one, and ``DIR/fit_state.npz`` holds it whole (``save_state`` / ``load_state``), so that
``run(resume=True)`` continues at the stage and iteration it stopped at.

The truth is the hard model, run quasi-statically: every hard run is a *check*, scored by its worst
target error in units of the tolerance (``Fitter.score``); the fit returns its best check, never its
last iterate, and only a check that passes the UCS scene's quasi-static test can be met (the scaling
stage's second pass slows the platens until it does, ``Fitter._hard``).  The report (``summary.json``)
gives the status, target, achieved and relative error from that check, and every check; the command's
exit code says whether every reachable target was met.

A crack initiation ratio target (``crack_initiation_ratio``, sigma_ci / UCS; achieved: the mean over the seeds of
each seed's ``crack_initiation_mpa / ucs_mpa``) is judged like the others (report, status, exit code) and only the
Gauss-Newton stage aims at it (``JUDGED_ONLY``: the scalings and the gradient loss have no term for it); a miss is
reported as one.  Its seed spread and its row of the sensitivity matrix are in the report; it enters the Laplace
covariance through that row.
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import time
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.linalg import block_diag
from tqdm import tqdm

from bpmjax.core.errors import InputError
from bpmjax.io.jsonfile import write_json
from bpmjax.io.plots import save_figure, subplots
from bpmjax.packing.specimen import write_specimen
from bpmjax.scenes.metrics import rising_points, ucs_metrics
from bpmjax.scenes.ucs import (QS_WARN, STRAIN_COLUMN, build_ucs, candidate_params, config_of, config_toml, load_config,
                               metric_strain, replace_config, run_ucs)

from . import sensitivity as sens
from .ensemble import SeedEnsemble
from .tension import DirectTensionCheck, TensionCheck
from .simulator import BOUNDS, UCSProblem, to_physical, to_unconstrained
from .targets import METRICS, TENSILE, TargetError, crack_initiation_ratio_of, seed_crack_initiation_ratios

NOT_FITTED = ()  # targets a fit accepts but cannot run the test of yet
# targets that are judged (report, status, exit code) but that only the Gauss-Newton stage aims at: sigma_ci / UCS
# does not move with E_b (similarity: every stress alike), would not move with both thresholds x k in a linear
# network (sigma_ci and UCS alike), and the gradient stage's loss has no term for it; what moves it on the real
# specimen (the angle threshold: measured d log(sigma_ci/UCS) / d log theta_th = 0.42 at the main job's point, the
# strain threshold -0.006) is set by UCS already when only E and UCS are fitted.  A check that misses one scores by
# the other targets alone, plus 1 (``Fitter.score``):
# among the checks that miss it the best on E, UCS, ... is returned, not the one seed noise brought closest to it.
# It enters the Laplace covariance through its sensitivity row (``calibrate.sensitivity``).
JUDGED_ONLY = ("crack_initiation_ratio",)
# the figures of a summary that scale with E_b (similarity: every stress alike; strains and ratios do not move)
SIMILAR_STRESSES = ("young_gpa", "young_secant_gpa", "ucs_mpa", "bts_mpa", "crack_initiation_mpa", "post_peak_modulus_gpa",
                    "direct_tension_mpa")
QS_TARGET = 0.8 * QS_WARN  # a hard check that failed the quasi-static test is rerun aiming at this error
QS_RETRIES = 3
QS_MIN_FALL = 0.9  # a slow-down that leaves the quasi-static error above this fraction of the last one ends the retries
# the slowest float32 UCS check: its top platen moves this many float32 spacings of the specimen's coordinates per step.
# Measured on the default specimen (12 mm x 24 mm, spacing 1.86e-9 m at 24 mm) at diameter ratio 0.3275 (the main job's
# Poisson point): 0.96 spacings per step ran (x0.158 of the config's speed), 0.33 and 0.25 (x0.054, x0.042) stopped on
# "energy growth" at steps 5 and 4: the rounding of the positions heats the specimen faster than the platen works on it
# (as the Brazilian disc's, docs/brazilian.md)
MIN_TRAVEL_SPACINGS = 0.8
MAX_FEATURE_STEP = 0.7  # the most a Gauss-Newton step moves a log parameter (a factor 2)
# the least |d log BTS / d log strain_threshold - d log UCS / d log strain_threshold| the tension stage steps on (below
# it the two tests see the thresholds alike and do not determine them; d log BTS / d log eps_th alone without a UCS
# target)
MIN_TENSION_SLOPE = 0.1
# The tension stage's reach probe (``Fitter._tension_reach``).  Both tests' strengths scale with both thresholds
# (threshold scaling), so UCS / T depends on the thresholds' ratio alone; measured on the default specimen at Lac du
# Bonnet's E and Poisson point (session 18's tension stage, 8 seeds), it rises with theta_th / eps_th and levels off:
# 0.56, 1.08, 2.4, 3.2, 3.7, 3.5 at ratios 3.6, 9.7, 37, 215, 710 and 1850 (the last with the angle threshold at its
# bound, where the bending term no longer breaks beams).  So the most UCS / T the model gives is near that end, and one
# probe there tells whether the targets' ratio is within reach.  It runs when the targets' UCS / T is above
# REACH_PROBE_RATIO x the first tension run's (below, the stage's own steps get there: the recoveries' were x2.0 and
# x1.6).  A targets' ratio is out of reach above the probe's by more than both tolerances, the probe's quasi-static
# errors and REACH_SCATTER, the scatter of the level end (3.2-3.7 above: +-7 % about its mean, x2 for safety).
REACH_PROBE_RATIO = math.e
REACH_PROBE_SOURCE = "tension reach probe"  # the probe's check's source (its report entry and fit.png find it by it)
REACH_SCATTER = 1.15
# the probe's strain threshold: UCS / (PURE_STRAIN_UCS_PER_E x E) (the UCS target, E achieved), so that its UCS run
# is near the target's strength and no longer than a check: with the bending term off UCS = 3.2 E eps_th, measured
# there (59.6 MPa at eps_th 2.7e-4, E 69 GPa).  The probe's UCS / T does not depend on it (threshold scaling).
PURE_STRAIN_UCS_PER_E = 3.2
#: where a lab curve is compared with the simulated mean curve: these fractions of the lab's peak strain, on its rising
#: branch.  The post-peak is left out: on the gauge (the default strain measure) the simulated strain unloads after the
#: peak when the fracture localises outside the central half, so there stress is not a function of strain; the
#: post-peak is judged by post_peak_modulus_gpa (platen strain) where a target gives it
CURVE_FRACTIONS = tuple(np.round(np.linspace(0.2, 1.0, 9), 3))
QS_SPEED_EXPONENT = 0.6  # error ~ speed^a assumed for the first slow-down (the slowest rate measured, 0.56-0.66)
PLOT_LABELS = {"young_gpa": "E", "poisson": "Poisson's ratio", "ucs_mpa": "UCS", "peak_strain": "peak strain",
               "bts_mpa": "BTS", "crack_initiation_ratio": "crack initiation / UCS",
               "peak_lateral_strain": "lateral strain at the peak", "post_peak_modulus_gpa": "post-peak modulus",
               "direct_tension_mpa": "direct tension"}
#: how the tension stage's log names each tensile target's figure
TENSILE_NAMES = {"bts_mpa": "BTS", "direct_tension_mpa": "the direct tensile strength"}
TENSILE_SYMBOLS = {"bts_mpa": "BTS", "direct_tension_mpa": "T"}
# the diameter ratios the Poisson stage searches (beam diameter / length; the seed article's 1/6 inside)
# measured on the gauge, the default job's specimen gives Poisson's ratios 0.37 (1/12) to 0.24 (1/3) and 0.14 (1/2);
# 1/2 is the stubbiest beam kept (Euler-Bernoulli beams neglect shear deformation, which grows with d/L)
DIAMETER_RATIO_RANGE = (1.0 / 12.0, 1.0 / 2.0)
HISTORY_COLUMNS = ("iteration", "loss", "grad_norm", "seconds", "temperature", "youngs_modulus_pa", "strain_threshold",
                   "angle_threshold", "diameter_ratio", "ucs_mpa", "young_gpa", "poisson", "peak_strain")


@dataclasses.dataclass
class FitOptions:
    """How the fit runs. ``fit`` names the fitted parameters (a mask over FITTABLE)."""

    fit: Sequence[str] = ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio")
    iterations: int = 20
    learning_rate: float = 0.15
    clip: float = 1.0
    temperature_start: float = 0.1
    temperature_end: float = 0.01
    n_points: int = 60
    past_peak: float = 1.5  # simulate to this multiple of the target peak strain
    check_every: int = 4
    beta_iterations: int = 6
    scale_runs: int = 8  # hard runs at most for the modulus / threshold scaling (stage 2); 0: none
    breakage: str = "straight_through"  # the gradient model: "straight_through" (hard forward) or "soft"
    # disorder realisations of every hard check (calibrate.ensemble): the model is their mean; 1: one seed
    seeds: int = 8
    threads: int | None = None  # members run at once (default: one per core); results do not depend on it
    # after the fit: the sensitivity matrix and the Laplace covariance at the best check (calibrate.sensitivity;
    # one hard check per fitted threshold / Weibull parameter)
    uncertainty: bool = True
    # Brazilian checks at most for a BTS target (calibrate.tension), each with its UCS check: the tension stage's start,
    # its probes (the strain threshold alone, then up to two in the thresholds' ratio) and its Newton steps
    tension_runs: int = 6
    # what fits the targets the scalings leave (stage 3): "gauss-newton" on the seed mean (summary targets and a lab
    # curve's points), "gradient" (Adam through the run: its derivative is wrong past crack initiation), or "auto"
    # (Gauss-Newton)
    method: str = "auto"
    feature_runs: int = 24  # hard checks (K-seed ensembles) at most for the Gauss-Newton stage
    # a lab curve is met when the RMS misfit of the mean simulated stress at CURVE_FRACTIONS of the lab's peak strain
    # (its rising branch) is at most this fraction of the lab's peak stress (> 0)
    curve_tolerance: float = 0.05


def _weight(targets, key) -> float:
    return float(targets.weight.get(key, 1.0))


def _fmt(v, spec: str) -> str:
    """``v`` formatted, or "unknown" where it is None or not finite."""
    return format(v, spec) if v is not None and math.isfinite(v) else "unknown"


def _tolerance(targets, key) -> float:
    return float(targets.tolerance.get(key, 0.03))


#: platen travel per gauge strain at the peak assumed before a hard run has measured it (3: above the 2.8 of
#: the default job's specimen, so that the run reaches the peak)
PLATEN_PER_GAUGE = 3.0
DERIVED_PEAK_WEIGHT = 0.3  # a peak strain not given is estimated (1.2 UCS/E) and only nudges the fit


def _residual_scale(targets, key) -> float:
    """The log misfit of target ``key`` that counts as one unit in the Gauss-Newton stage: its tolerance over the
    square root of its weight."""
    return _tolerance(targets, key) / math.sqrt(_weight(targets, key))


def seeds_for_tolerance(spread: float, seeds: int, achieved: float, tolerance: float) -> dict | None:
    """Where the seeds' standard error of a seed-mean figure, ``spread`` / sqrt(``seeds``) relative to ``achieved``,
    exceeds its relative ``tolerance``: {"standard_error_relative", "seeds_needed" (the fewest seeds whose standard
    error, at this spread, is within the tolerance), "note"}; None where it does not (or with one seed).  A fit that
    meets such a tolerance fits the noise of its seeds' draws, not the model."""
    if seeds < 2 or not (math.isfinite(spread) and math.isfinite(achieved) and achieved != 0 and tolerance > 0):
        return None
    rel = spread / math.sqrt(seeds) / abs(achieved)
    if rel <= tolerance:
        return None
    needed = math.ceil((spread / abs(achieved) / tolerance) ** 2)
    return {"standard_error_relative": rel, "seeds_needed": needed,
            "note": f"the seeds' standard error of this mean is {rel * 100:.1f} % of it, above its tolerance "
                    f"({tolerance * 100:g} %): meeting it fits the draws of these {seeds} seeds; --seeds {needed} "
                    f"would bring the standard error within it"}


def _weighted_slope(x, y, w):
    sw = jnp.sum(w)
    mx, my = jnp.sum(w * x) / sw, jnp.sum(w * y) / sw
    return jnp.sum(w * (x - mx) * (y - my)) / jnp.maximum(jnp.sum(w * (x - mx) ** 2), 1e-30)


def soft_metrics(strain, stress, lateral):
    """Differentiable UCS (MPa), E tangent and secant at 50 % (MPa), nu and peak strain of a curve.

    The same definitions as ``bpmjax.scenes.metrics`` with the hard peak and window replaced by a
    softmax peak and a Gaussian window around 50 % of it (weights zero after the peak):
    ``young`` is the tangent (the weighted least-squares slope over the window), ``young_secant``
    the secant sigma_50 / eps_50 as the weighted mean of stress / strain over the same window
    (points at zero strain weigh nothing).  On a curve through the origin that is straight near
    50 % both are exact; where the curve bends, stress / strain varies slowly and smoothly
    through the window, so its mean is close to the value at 50 %, and smooth in the parameters
    where the hard definition (the first crossing of 50 %, interpolated) jumps between points.
    """
    top = jnp.max(stress)  # not stop_gradient: the loss must be the function its gradient is of
    k = jnp.argmax(stress)
    soft = jax.nn.softmax(stress / (0.01 * top))
    ucs = jnp.sum(soft * stress)
    peak_strain = jnp.sum(soft * strain)
    pre = (jnp.arange(stress.shape[0]) <= k).astype(stress.dtype)
    w = pre * jnp.exp(-(((stress / ucs) - 0.5) / 0.12) ** 2)
    pos = strain > 0
    ws = jnp.where(pos, w, 0.0)
    secant = jnp.sum(ws * stress / jnp.where(pos, strain, 1.0)) / jnp.maximum(jnp.sum(ws), 1e-30)
    return {"ucs": ucs, "young": _weighted_slope(strain, stress, w), "young_secant": secant,
            "poisson": -_weighted_slope(strain, lateral, w), "peak_strain": peak_strain}


#: the soft metric (``soft_metrics``) and the hard summary key (``bpmjax.scenes.ucs.summarize``) of
#: each kind of Young's modulus target (``SummaryTargets.young_kind``)
YOUNG_KEYS = {"tangent": ("young", "young_gpa"), "secant": ("young_secant", "young_secant_gpa")}

#: the fit's stages in order; ``FitState.stage`` is the last one done
STAGES = ("start", "poisson", "scales", "tension", "gradient", "done")
STATE_FILE = "fit_state.npz"
# every simulation of a fit, kept as it ends (its figures and curve), so that a resumed fit replays the
# stage it was interrupted in from these records instead of running them again: the same steps, the
# same result as an uninterrupted fit (the runs repeat bit for bit, so their keys match)
RUNS_FILE = "fit_runs.json"
# the fit's inputs (targets, lab curve, config, specimen, fitted names): a resume with other inputs is refused
INPUTS_FILE = "fit_inputs.json"
# what a fit writes in its output folder (a new fit refuses a folder holding one without overwrite)
OUTPUT_FILES = (STATE_FILE, RUNS_FILE, INPUTS_FILE, "params.json", "summary.json", "history.csv", "fit.png",
                "calibrated.toml", "specimen.h5")


class FitState(NamedTuple):
    """Everything of a fit that changes while it runs; each stage maps one to the next.

    values: the five physical parameters now (youngs_modulus Pa, strain_threshold,
    angle_threshold rad, diameter_ratio, weibull_modulus).  reachable: metric -> [lo, hi] the
    network can give (the Poisson stage's).  history: one row per gradient iteration (keys of
    ``HISTORY_COLUMNS``, ``hard_*`` at the hard checks).  iteration: gradient iterations done.
    simulations / forward_equivalents: the cost so far.  scale_history: one row per hard run of
    the scaling stage.  bias: the soft metrics' corrections [E, UCS] to the hard run's (None until
    the gradient stage sets them).  problem_values: the values the gradient problem is built at
    (None until it is built; a resume rebuilds it there).  e_corr: the product of the similarity
    corrections of E_b from the hard checks.  forward_seconds: one forward run of the problem (the
    unit of forward_equivalents; None until timed).  u / opt_state: the unconstrained fitted
    parameters and Adam's state (None until the gradient stage starts).  stage: the last stage
    done (``STAGES``).  converged: every target within tolerance at the best hard check.  checks: every
    hard-checked point (``values``, ``score``, ``source``, ``quasi_static``, ``within``, ``achieved``,
    ``verified``; see ``Fitter.score``): the fit returns the best of them (``best_check``), never its last
    iterate; ``verified`` is False for a point whose figures follow from a checked one by similarity
    (exact), which the final check runs before it is returned.  speed_factor: the platen speed of every
    run, as a multiple of the config's (lowered
    when a hard run fails the UCS scene's quasi-static check; kept for the rest of the fit).
    """

    values: dict
    reachable: dict
    history: list
    iteration: int
    simulations: int
    forward_equivalents: float
    scale_history: list
    bias: list | None
    problem_values: dict | None
    e_corr: float
    forward_seconds: float | None
    u: np.ndarray | None
    opt_state: Any
    stage: str
    converged: bool
    checks: list
    speed_factor: float


_ARRAYS = ("u", "opt_state")  # saved as arrays; the rest of a FitState as JSON


def predicted_band(curve: dict, perturbed: dict, names, covariance: np.ndarray, step: float, strain_measure: str,
                   lower: dict | None = None) -> dict:
    """The mean curve's standard deviation predicted by the parameters' covariance (Laplace, of their logs):
    sd(eps) = sqrt(g C g^T) with g_p = d (mean stress) / d log p at each point, by similarity for E_b (the stress
    itself) and for a threshold by the forward difference of the perturbed check's mean curve (``perturbed[name]``,
    at e^step, the same seeds, the same strain points), or the central one where ``lower[name]`` (at e^-step) is
    given.  Returns {"strain" (of ``strain_measure``), "stress", "sd"} (MPa) on the points every curve has."""
    lower = lower or {}
    stress = np.asarray(curve["axial_stress_MPa"], float)
    n = min([len(stress)] + [len(c[k]["axial_stress_MPa"]) for c in (perturbed, lower) for k in names if k in c])
    g = []
    for k in names:
        if k == "youngs_modulus":
            g.append(stress[:n])
        elif k in lower:
            g.append((np.asarray(perturbed[k]["axial_stress_MPa"], float)[:n]
                      - np.asarray(lower[k]["axial_stress_MPa"], float)[:n]) / (2.0 * step))
        else:
            g.append((np.asarray(perturbed[k]["axial_stress_MPa"], float)[:n] - stress[:n]) / step)
    g = np.stack(g, axis=1) if g else np.zeros((n, 0))
    var = np.einsum("ip,pq,iq->i", g, covariance, g) if g.shape[1] else np.zeros(n)
    strain = np.asarray(curve[STRAIN_COLUMN[strain_measure]], float)[:n]
    return {"strain": strain, "stress": stress[:n], "sd": np.sqrt(np.maximum(var, 0.0))}


def _curve_logs(summary: dict) -> np.ndarray:
    """The logs of a check's mean stress at the lab grid's strains (``curve_stress_mpa``); NaN where a point is not
    positive or the check has none (its row left out)."""
    v = np.asarray(summary.get("curve_stress_mpa", np.full(len(CURVE_FRACTIONS), np.nan)), np.float64)
    return np.log(np.where(v > 0, v, np.nan))


def best_check(checks: list) -> dict | None:
    """The checked point with the lowest score (the earliest of equals), or None; a check that ran every judged
    test (``measured``) before any that did not, whatever their scores (``Fitter.score`` counts a test not run as
    one tolerance, so a check before the tension stage, without its BTS, could outrank the same point with its BTS
    measured and missed: found on the default specimen's recovery with BTS, where the Gauss-Newton stage then
    started from a check without BTS and stopped at once on its NaN residual)."""
    return min(checks, key=lambda c: (not c.get("measured", True), c["score"])) if checks else None


def initial_state(values: dict) -> FitState:
    """The state of a fit that has not started, at physical ``values``."""
    return FitState(values={k: float(v) for k, v in values.items()}, reachable={}, history=[], iteration=0,
                    simulations=0, forward_equivalents=0.0, scale_history=[], bias=None, problem_values=None,
                    e_corr=1.0, forward_seconds=None, u=None, opt_state=None, stage="start", converged=False,
                    checks=[], speed_factor=1.0)


def save_state(path: str, state: FitState) -> None:
    """Write ``state`` whole to ``path`` (.npz), atomically: u and the optax state's leaves as
    arrays, every other field as JSON in ``meta``."""
    meta = {k: v for k, v in state._asdict().items() if k not in _ARRAYS}
    meta["has_u"], meta["has_opt_state"] = state.u is not None, state.opt_state is not None
    leaves = [] if state.opt_state is None else jax.tree_util.tree_leaves(state.opt_state)
    u = np.zeros(0) if state.u is None else np.asarray(state.u)
    tmp = path + ".tmp.npz"
    np.savez(tmp, u=u, meta=json.dumps(meta), **{f"opt_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
    os.replace(tmp, path)


def load_state(path: str, opt_template=None) -> FitState:
    """The FitState ``save_state`` wrote to ``path``.  The optax state comes back in the tree
    structure of ``opt_template`` (any optax state of the same optimiser), else as its list of leaves."""
    with np.load(path, allow_pickle=False) as saved:
        meta = json.loads(str(saved["meta"]))
        u = np.asarray(saved["u"])
        leaves = [np.asarray(saved[f"opt_{i}"]) for i in range(len([k for k in saved.files if k.startswith("opt_")]))]
    missing = [k for k in FitState._fields if k not in _ARRAYS and k not in meta]
    if missing or "has_u" not in meta:
        raise InputError(f"{path}: not a fit state of this version (missing {', '.join(missing) or 'has_u'}); "
                         f"rerun the fit without resuming")
    opt_state = None
    if meta["has_opt_state"]:
        opt_state = leaves
        if opt_template is not None:
            opt_state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(opt_template), leaves)
    return FitState(**{k: meta[k] for k in FitState._fields if k not in _ARRAYS},
                    u=u if meta["has_u"] else None, opt_state=opt_state)


def _run_key(kind: str, values: dict, *extra: float) -> str:
    """The record key of a simulation: its kind, the physical values and the extra numbers (speed factor, ...),
    exactly (floats by repr: a replayed fit computes the same values bit for bit)."""
    return json.dumps([kind, sorted((k, float(v)) for k, v in values.items()), [float(e) for e in extra]])


class _Recalled:
    """A hard run read back from the fit's records: ``summary`` and ``curve`` as the run gave them;
    ``setup`` (the UCS set-up of its values) built when asked for."""

    def __init__(self, fitter, values: dict, speed_factor: float, entry: dict):
        self._fitter, self._values, self._speed_factor = fitter, dict(values), speed_factor
        self.summary = entry["summary"]
        self.curve = None if entry["curve"] is None else {k: np.asarray(v, np.float64) for k, v in entry["curve"].items()}

    @property
    def setup(self):
        return self._fitter.ucs_setup(self._values, "hard", self._speed_factor)


# what a resume compares with the inputs the fit started with, and how the message names each
_INPUT_NAMES = {"targets": "the targets (--rock / --targets)", "curve": "the lab curve (--curve)",
                "config": "the UCS config (--config)", "specimen": "the specimen (--specimen)",
                "fit": "the fitted parameters (--fit)", "options": "the fit's options",
                "start": "the starting parameter values"}


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is not None:
            a = np.ascontiguousarray(a)
            h.update(str((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
    return h.hexdigest()[:16]


class Fitter:
    """Holds the problem, the targets and the options; ``run`` does the three stages.

    What changes during a fit is ``state`` (a :class:`FitState`), passed through the stages
    (``fit_poisson``, ``fit_scales``, ``fit_gradients``: each ``state -> state`` or
    ``(state, hard result)``); ``values`` are its parameters.
    """

    def __init__(self, targets, curve=None, config=None, specimen=None, options: FitOptions | None = None, log=print):

        self.options = options or FitOptions()
        self.targets = targets
        self.curve = curve
        self.log = log
        self.base_config = config or load_config()
        self.specimen = specimen
        t = self.targets
        self.peak_target = t.peak_strain
        if self.peak_target is None and t.ucs_mpa and t.young_gpa:
            self.peak_target = t.ucs_mpa / (t.young_gpa * 1e3) * 1.2  # a damaged curve peaks later than UCS/E
        self._lab = None  # (strains, lab stresses MPa, lab peak stress MPa) where a lab curve is compared
        self._lab_sd = None
        if curve is not None:
            if not self.options.curve_tolerance > 0:
                raise ValueError(f"FitOptions.curve_tolerance must be > 0; got {self.options.curve_tolerance!r}")
            m = ucs_metrics(curve.axial_strain, curve.axial_stress_mpa)
            self.peak_target = m["peak_strain"]
            k = curve.peak_index
            grid = float(curve.axial_strain[k]) * np.asarray(CURVE_FRACTIONS)
            self._lab = (grid, np.interp(grid, curve.axial_strain[:k + 1], curve.axial_stress_mpa[:k + 1]),
                         float(curve.axial_stress_mpa[k]))
            # the lab scatter of the grid's points, as a relative sd (several specimens' curves: ``joint_curves``)
            self._lab_sd = (None if curve.stress_sd_mpa is None else
                            np.interp(grid, curve.axial_strain[:k + 1], curve.stress_sd_mpa[:k + 1]) / self._lab[1])
        if self.peak_target is None:
            raise TargetError("the targets need a peak strain, or both E and UCS, or a curve")
        self.soft_young, self.young_key = YOUNG_KEYS[t.young_kind]  # the E compared with the target
        # targets of tests the fit does not run yet (a Brazilian test: ``bpmjax brazilian``) are reported as
        # not fitted, never judged as met
        self.not_fitted = [k for k in NOT_FITTED if getattr(t, k, None) is not None]
        for k in self.not_fitted:
            log(f"note: target {k} = {getattr(t, k):g} is not fitted: the fit runs UCS tests only "
                f"(measure it with bpmjax brazilian); it is reported as not fitted")
        self.state = initial_state({k: self._config_value(k) for k in ("youngs_modulus", "strain_threshold",
                                                                      "angle_threshold", "diameter_ratio",
                                                                      "weibull_modulus")})
        self._setups = {}  # (breakage, diameter ratio) -> base UCSSetup
        self._results = {}  # check source -> its hard run's UCSResult (this process's checks)
        self._runs = {}  # run key -> record of a finished simulation (RUNS_FILE; a resume replays them)
        self._runs_path = None  # where ``run`` keeps them
        self._tension = None  # calibrate.tension.TensionCheck, built when first needed
        self._tension_stage = False  # set by the tension stage (and a resume past it): checks include BTS
        self._tension_counted = set()  # the Brazilian checks counted in the fit's cost (each once)
        self.tension_slope = None  # d log BTS / d log strain_threshold as the tension stage measured it
        self.tension_ucs_slope = None  # and d log UCS / d log strain_threshold, at the same step

    @property
    def values(self) -> dict:
        """The physical parameters of the fit's state (a fit starts from them: set them before ``run``)."""
        return self.state.values

    @values.setter
    def values(self, values: dict):
        self.state = self.state._replace(values=dict(values))

    # ------------------------------------------------------------ helpers
    def _config_value(self, name):
        v = self.base_config["beams"][name]
        return float(v[0] if isinstance(v, list) else v)

    def ucs_setup(self, values: dict, breakage: str = "hard", speed_factor: float = 1.0):
        """The UCS test at physical ``values``: ``bpmjax.scenes.ucs.build_ucs`` (candidate parameters by
        similarity), on a base set-up built once per breakage mode and diameter ratio; the platens at
        ``speed_factor`` times the config's speed (at the config's modulus; similarity scales it)."""
        key = (breakage, float(values["diameter_ratio"]))
        base = self._setups.get(key)
        if base is None:
            cfg = replace_config(self.base_config, {"beams": {"breakage": breakage}})
            base = self._setups[key] = build_ucs(cfg, specimen=self.specimen,
                                                 values={"diameter_ratio": values["diameter_ratio"]})
        cand = {k: values[k] for k in ("youngs_modulus", "strain_threshold", "angle_threshold")}
        if base.model.spec.disorder:
            cand["weibull_modulus"] = values["weibull_modulus"]
        if speed_factor != 1.0:
            cand["platen_speed"] = base.speed * speed_factor
        return base.with_params(candidate_params(base, cand))

    def hard_run(self, values: dict, speed_factor: float = 1.0):
        """The truth: a hard-breakage UCS run to softening (``simulate_hard``); returns its result.  A run
        recorded already (this fit's ``RUNS_FILE``: a resumed fit replaying its interrupted stage) is read
        back instead.  (Not counted in any state: the stages count theirs, ``_hard``.)"""
        key = _run_key("hard", values, speed_factor)
        entry = self._runs.get(key)
        if entry is not None:
            res = _Recalled(self, values, speed_factor, entry)
        else:
            res = self.simulate_hard(values, speed_factor)
            if self._lab is not None and getattr(res, "members", None):  # each seed's curve points (the covariance)
                res.summary = {**res.summary, "seed_curve_stress_mpa": [self.curve_stress(m).tolist() for m in res.members]}
            curve = getattr(res, "curve", None)
            self._record(key, {"summary": res.summary,
                               "curve": None if curve is None else {k: np.asarray(v).tolist() for k, v in curve.items()}})
        if self.tension_on:  # the Brazilian check at the same point joins the UCS one (its own record)
            res.summary = self._merged(res.summary, self.tension_run(values))
        if self._lab is not None and getattr(res, "curve", None) is not None:
            res.summary = {**res.summary, **self.curve_figures(self.curve_stress(res.curve))}
        return res

    # ------------------------------------------------------------ a lab curve
    @property
    def curve_judged(self) -> bool:
        """Whether a lab curve is judged (score, status, exit code) and fitted (the Gauss-Newton stage): one is given."""
        return self._lab is not None

    def curve_stress(self, curve: dict) -> np.ndarray:
        """A simulated curve's stress (MPa) at the lab grid's strains (CURVE_FRACTIONS of the lab's peak strain), on the
        metrics' strain measure and its rising part (the points that each reach a new largest strain: the gauge
        unloads after the peak).  A grid strain the run never reached takes the stress at the largest strain it
        reached (continuous as that strain crosses a grid point)."""
        eps = np.asarray(metric_strain(self.base_config, curve), np.float64)
        sig = np.asarray(curve["axial_stress_MPa"], np.float64)
        rising = rising_points(eps)
        return np.interp(self._lab[0], eps[rising], sig[rising])

    def curve_figures(self, stress) -> dict:
        """A check's curve figures: ``curve_stress_mpa`` (the mean curve at the lab grid's strains) and
        ``curve_rms_fraction`` (the RMS of its difference from the lab's stresses there over the lab's peak stress)."""
        _, lab, peak = self._lab
        stress = np.asarray(stress, np.float64)
        return {"curve_stress_mpa": [float(v) for v in stress],
                "curve_rms_fraction": float(np.sqrt(np.mean((stress - lab) ** 2)) / peak)}

    def curve_residuals(self, summary: dict) -> tuple:
        """The Gauss-Newton rows of a lab curve at a check: (residuals, their derivative by log E_b), each point's stress
        difference over (lab peak x curve tolerance x sqrt(points)), so that their sum of squares is (RMS misfit /
        (peak x tolerance))^2, the curve counting as one target; empty without a judged curve.  E_b's column is exact
        (similarity: every stress x the factor)."""
        if not self.curve_judged:
            return np.zeros(0), np.zeros(0)
        _, lab, peak = self._lab
        stress = np.asarray(summary.get("curve_stress_mpa", np.full(len(lab), np.nan)), np.float64)
        unit = peak * self.options.curve_tolerance * math.sqrt(len(lab))
        return (stress - lab) / unit, stress / unit

    def tension_run(self, values: dict) -> dict:
        """The Brazilian check at ``values`` (``calibrate.tension.TensionCheck``: the mean BTS over the fit's seeds, at
        the disc's own quasi-static platen speed), read back from the fit's records when it ran already."""
        key = _run_key("tension", values)
        entry = self._runs.get(key)
        if entry is None:
            entry = {"summary": self.tension_check.run(values, self.seeds())}
            self._record(key, entry)
        return entry["summary"]

    @property
    def tension_key(self) -> str:
        """The tensile target the tension stage fits (``calibrate.targets.TENSILE``, one per fit): direct_tension_mpa
        where it is given, else bts_mpa."""
        return "direct_tension_mpa" if self.targets.direct_tension_mpa is not None else "bts_mpa"

    @property
    def tension_check(self):
        """The fit's tensile check, built when first needed: for bts_mpa the Brazilian check
        (``calibrate.tension.TensionCheck`` of its config: its disc packed, its model built and compiled once), for
        direct_tension_mpa the direct tension check of the fit's own specimen (``DirectTensionCheck``); settable, to
        share one between fitters of one config."""
        if self._tension is None:
            if self.tension_key == "direct_tension_mpa":
                self._tension = DirectTensionCheck(self.base_config, specimen=self.specimen, threads=self.options.threads)
            else:
                self._tension = TensionCheck(self.base_config, threads=self.options.threads)
        return self._tension

    @tension_check.setter
    def tension_check(self, check):
        self._tension = check

    def _merged(self, ucs: dict, tension: dict) -> dict:
        """A UCS check's summary with the tensile check's strength (``tension_key``: the mean over the seeds, its seed
        figures and quasi-static verdict apart: the UCS platen speed is judged on the UCS test alone)."""
        key = self.tension_key
        out = dict(ucs)
        out[key] = tension[key]
        for k in ("seed_metrics", "seed_spread"):
            if k in ucs and k in tension:
                out[k] = {**ucs[k], key: tension[k][key]}
        out["tension_quasi_static"] = bool(tension["quasi_static"])
        out["tension_quasi_static_error"] = float(tension["quasi_static_error"])
        return out

    def _count_tension(self, values: dict) -> int:
        """1 the first time a fit uses the Brazilian check at ``values`` (then it is counted), else 0."""
        key = _run_key("tension", values)
        if not self.tension_on or key in self._tension_counted:
            return 0
        self._tension_counted.add(key)
        return 1

    @property
    def tension_on(self) -> bool:
        """Whether every hard check includes the tensile check: a judged tensile target, from the tension stage on."""
        return self._tension_stage and self.tension_key in self._judged()

    def seeds(self) -> list:
        """The disorder seeds of every hard check: the config's [beams] seed and the next ``options.seeds - 1``."""
        s0 = int(self.base_config["beams"]["seed"])
        return list(range(s0, s0 + max(1, int(self.options.seeds))))

    def simulate_hard(self, values: dict, speed_factor: float = 1.0):
        """A hard-breakage UCS test at ``values`` to softening: with ``options.seeds`` > 1 the seed ensemble
        (``calibrate.ensemble.SeedEnsemble``: metrics are the means over the seeds, the curve the mean curve),
        else one run (``bpmjax.scenes.ucs.run_ucs``)."""
        setup = self.ucs_setup(values, "hard", speed_factor)
        if self.options.seeds > 1 and setup.model.spec.disorder:
            return SeedEnsemble(setup, self.seeds(), self.options.threads).run()
        return run_ucs(setup, quasi_static="ignore")

    def _record(self, key: str, entry: dict):
        """Keep a finished simulation's record (and write the records out, atomically, when ``run`` keeps them)."""
        self._runs[key] = entry
        if self._runs_path is not None:
            tmp = self._runs_path + ".tmp"
            with open(tmp, "w") as fh:
                json.dump(self._runs, fh, default=float)  # NaN kept as NaN: this file is read back only by the fit
            os.replace(tmp, self._runs_path)

    def _hard(self, state: FitState, values: dict, source: str, quasi_static: bool = True):
        """A hard check at ``values``, counted in ``state``: (next state, result).

        With ``quasi_static`` the check must pass the UCS scene's own quasi-static test
        (``summary["quasi_static"]``): when it does not, the platens are slowed and the run repeated,
        up to QS_RETRIES times, aiming at QS_TARGET.  The dynamic stress offset falls with the speed,
        but not at one rate (measured error ~ speed^0.56 and ^0.66 on the 412-sphere default specimen,
        ~ speed^1.5 on a 242-sphere one): the first slow-down assumes the slow rate QS_SPEED_EXPONENT
        (from the last check at the config's speed, if any: one slow run rather than two), the next
        ones the rate measured between the last two runs.  The lower
        speed is kept for the rest of the fit (``state.speed_factor``).  Without ``quasi_static`` the run
        is at ``state.speed_factor`` as it is (it scores as not quasi-static when it is not).  Every check
        is scored (``score``) and kept in ``state.checks``."""
        factor = start = state.speed_factor
        seen = [(c["speed_factor"], c["quasi_static_error"]) for c in state.checks[-1:]
                if not c["quasi_static"] and c["speed_factor"] == factor and not c.get("static_offset")]
        if quasi_static and seen:
            factor = max(self._slower(seen, factor), min(factor, self.slowest_speed_factor(values)))
        static = False  # slowing down did not lower the error
        for attempt in range(QS_RETRIES + 1):
            res = self.hard_run(values, factor)
            n = 1 + self._count_tension(values)  # the Brazilian check counts as a run of its own
            state = state._replace(simulations=state.simulations + n, forward_equivalents=state.forward_equivalents + n)
            qs = res.summary["quasi_static_error"]
            seen.append((factor, qs))
            if not quasi_static or res.summary["quasi_static"] or attempt == QS_RETRIES:
                break
            if attempt and not qs < QS_MIN_FALL * seen[-2][1]:
                # slower platens did not lower the error: it is not a dynamic offset (found on the default specimen at
                # a strain threshold x 0.37 of the main job's: 6.7, 5.4, 6.0 % at x1, x0.42, x0.16 of the speed), and
                # a still slower float32 platen stops on the rounding of its positions (x0.04: "energy growth" at step 4)
                # (and the next one at x0.16 stopped at step 10): so the fit goes on at the speed it had before
                self.log(f"{source}: slower platens did not lower the platen stresses' difference ({seen[-2][1] * 100:.1f} "
                         f"-> {qs * 100:.1f} %): it is not a dynamic offset; this check is kept as not quasi-static, "
                         f"and the next ones run at x{start:.3g} of the config's speed again")
                static = True
                break
            new = max(self._slower(seen, factor), self.slowest_speed_factor(values))
            if not new < factor:
                self.log(f"{source}: not quasi-static (platen stresses differ by {qs * 100:.1f} %), and the platens cannot "
                         f"go slower in float32 (at x{factor:.3g} of the config's speed they move "
                         f"{MIN_TRAVEL_SPACINGS:g} spacings of its coordinates per step or less); this check is kept as "
                         f"not quasi-static (a float64 config, [simulation] precision, can go slower)")
                break
            self.log(f"{source}: not quasi-static (platen stresses differ by {qs * 100:.1f} %, limit "
                     f"{QS_WARN * 100:.0f} %): platen speed x{new:.3g} of the config's, run again")
            factor = new
        state = state._replace(speed_factor=factor)
        self._results[source] = res
        state = self._add_check(state, values, res.summary, source)
        if static:
            state.checks[-1]["static_offset"] = True
            state = state._replace(speed_factor=start)
        return state, res

    def slowest_speed_factor(self, values: dict) -> float:
        """The lowest platen speed factor whose float32 UCS check at ``values`` resolves its platen's motion: the top
        platen moving MIN_TRAVEL_SPACINGS float32 spacings of the specimen's largest coordinate per step (speed x dt
        does not depend on the candidate: similarity); 0 for a float64 config."""
        setup = self.ucs_setup(values, "hard", 1.0)
        x = np.asarray(setup.state.position)
        if x.dtype != np.float32:
            return 0.0
        spacing = float(np.spacing(np.max(np.abs(x))))
        return MIN_TRAVEL_SPACINGS * spacing / (setup.speed * float(setup.params.dt))

    @staticmethod
    def _slower(seen, factor):
        """The next platen speed factor from (factor, quasi-static error) pairs: error ~ factor^a with
        a = QS_SPEED_EXPONENT from one pair, from the last two otherwise (within [0.3, 3]); at least x0.7,
        at most x1/8."""
        (f1, e1) = seen[-1]
        a = QS_SPEED_EXPONENT
        if len(seen) >= 2:
            (f0, e0) = seen[-2]
            if f0 != f1 and e0 > 0 and e1 > 0:
                a = float(np.clip(math.log(e0 / e1) / math.log(f0 / f1), 0.3, 3.0))
        return factor * float(np.clip((QS_TARGET / e1) ** (1.0 / a), 1.0 / 8.0, 0.7))

    def score(self, summary: dict, reachable=None) -> float:
        """How far a hard run is from the targets: the largest |achieved / target - 1| / tolerance over
        the targets ``within_tolerance`` judges (<= 1: every one met).  A run that is not quasi-static
        scores no better than 1 + its error (it cannot be the answer while a quasi-static one exists).  A judged
        target whose test did not run at the point (BTS, before the tension stage) adds 1: the point ranks by the
        rest, below any point where every target was measured and met (and ``best_check`` ranks it after every
        point where the test ran).  A judged target no stage aims at
        (``JUDGED_ONLY``: the crack initiation ratio) enters the largest error while it is met; missed (or not
        defined) it adds 1 instead, as an unmeasured one does: the point is not met and ranks by the other
        targets, so that among the points that miss a ratio no stage aims at, the best on the others is returned."""
        return self._score(self.score_inputs(summary), reachable)

    def score_inputs(self, summary: dict) -> dict:
        """What a hard run's score depends on, kept with its check (``_add_check``) so that every check can be scored
        again when the judged targets change (``rescored``: a tensile target found out of reach): the achieved figure
        of each target (None for a tensile one whose test did not run at the point) and the run's verdicts."""
        achieved = {k: None if (k in TENSILE and k not in summary) else self.achieved(summary, k) for k in METRICS}
        return {"achieved": achieved, "peak_reached": summary.get("peak_reached"),
                "curve_rms_fraction": summary.get("curve_rms_fraction"),
                "quasi_static": bool(summary.get("quasi_static", True)),
                "quasi_static_error": float(summary.get("quasi_static_error", 0.0)),
                "tension_quasi_static": bool(summary.get("tension_quasi_static", True)),
                "tension_quasi_static_error": float(summary.get("tension_quasi_static_error", 0.0))}

    def _score(self, inputs: dict, reachable=None) -> float:
        """``score`` from a check's ``score_inputs``."""
        worst, unmeasured = 0.0, False
        achieved = inputs["achieved"]
        for key in self._judged(reachable):
            if achieved.get(key) is None:  # its test not run at this point (before the tension stage): ranked
                unmeasured = True          # after every measured miss
                continue
            err = abs(achieved[key] / getattr(self.targets, key) - 1.0) / _tolerance(self.targets, key)
            if key in JUDGED_ONLY and not err <= 1.0:  # missed or NaN: not met, ranked by the rest
                unmeasured = True
                continue
            worst = max(worst, err if math.isfinite(err) else math.inf)
        if inputs["peak_reached"] is False:  # its UCS and peak strain are lower bounds: not met, ranked after
            unmeasured = True
        if self.curve_judged:
            if inputs["curve_rms_fraction"] is None:  # a check without its curve: ranked after every measured one
                unmeasured = True
            else:
                err = inputs["curve_rms_fraction"] / self.options.curve_tolerance
                worst = max(worst, err if math.isfinite(err) else math.inf)
        if not inputs["quasi_static"]:
            worst = max(worst, 1.0 + inputs["quasi_static_error"])
        if not inputs["tension_quasi_static"]:
            worst = max(worst, 1.0 + inputs["tension_quasi_static_error"])
        # strictly above 1 (not met) even where every other target is met exactly (an E_b-by-similarity point)
        return max(1.0 + worst, math.nextafter(1.0, math.inf)) if unmeasured else worst

    def _measured(self, inputs: dict, reachable) -> bool:
        """Whether a check ran every judged test (its tensile one included, where a tensile target is judged)."""
        return not (self.tension_key in self._judged(reachable) and inputs["achieved"].get(self.tension_key) is None)

    def rescored(self, state: FitState) -> FitState:
        """``state`` with every check scored again on the targets judged now (``state.reachable``), ``converged``
        from the best: after a target is found out of reach, the checks are ranked on the others."""
        checks = []
        for c in state.checks:
            inputs = c.get("inputs")
            if inputs is None:  # a check of a state from before score_inputs: kept as scored
                checks.append(c)
                continue
            score = self._score(inputs, state.reachable)
            checks.append({**c, "score": score, "within": bool(score <= 1.0),
                           "measured": self._measured(inputs, state.reachable)})
        return state._replace(checks=checks, converged=bool(checks) and best_check(checks)["within"])

    def _add_check(self, state: FitState, values: dict, summary: dict, source: str, verified: bool = True) -> FitState:
        """``state`` with one more checked point (its hard run's ``summary``; ``verified`` False: figures
        predicted by similarity from a checked run), ``converged`` from the best one."""
        inputs = self.score_inputs(summary)
        score = self._score(inputs, state.reachable)
        check = {"source": source, "values": dict(values), "score": score, "within": bool(score <= 1.0),
                 "measured": self._measured(inputs, state.reachable), "inputs": inputs,
                 "quasi_static": bool(summary["quasi_static"]), "quasi_static_error": float(summary["quasi_static_error"]),
                 "speed_factor": state.speed_factor, "verified": verified,
                 "achieved": {k: self.achieved(summary, k) for k in METRICS}}
        if "curve_rms_fraction" in summary:
            check["achieved"]["curve_rms_fraction"] = summary["curve_rms_fraction"]
        checks = [*state.checks, check]
        return state._replace(checks=checks, converged=best_check(checks)["within"])

    def _by_similarity(self, state: FitState, summary: dict, source: str, young_t: float, values: dict | None = None):
        """The point E_b x young_t / E of a hard run ``summary`` at ``values`` (default ``state.values``: the run's
        parameters, which the Gauss-Newton stage's checks are not), added as an unverified check
        (similarity, exact: every stress scales with E_b, the run takes the same steps and stays as quasi-static;
        the final check runs it before it can be returned): (next state, the factor, its check), or
        (state, 1.0, None) when E is met already or not defined."""
        young = self.achieved(summary, "young_gpa")
        if not (young_t is not None and math.isfinite(young) and young > 0) or abs(young_t / young - 1.0) <= 1e-6:
            return state, 1.0, None
        fix = young_t / young
        run = state.values if values is None else values
        values = dict(run, youngs_modulus=run["youngs_modulus"] * fix)
        predicted = dict(summary)
        for k in SIMILAR_STRESSES:
            if k in summary:
                predicted[k] = summary[k] * fix
        if "curve_stress_mpa" in summary and self._lab is not None:
            predicted.update(self.curve_figures(np.asarray(summary["curve_stress_mpa"]) * fix))
        state = self._add_check(state, values, predicted, f"{source}, E_b by similarity", verified=False)
        return state, fix, state.checks[-1]

    def seed_spread(self, summary: dict, key: str) -> float | None:
        """The seeds' sd (ddof 1) about the mean figure that ``achieved`` compares with target ``key``: for the crack
        initiation ratio that of each seed's ratio (0 with one seed); None where the summary has no seed figures."""
        if key == "crack_initiation_ratio":
            per = seed_crack_initiation_ratios(summary)
            return None if per is None else (float(np.std(per, ddof=1)) if len(per) > 1 else 0.0)
        return summary.get("seed_spread", {}).get(self.young_key if key == "young_gpa" else key)

    def achieved(self, summary: dict, key: str) -> float:
        """The figure of a hard run's summary that is compared with target ``key`` (``METRICS``):
        for young_gpa the tangent or the secant modulus, as ``targets.young_kind`` says; for
        crack_initiation_ratio the mean over the seeds of each seed's crack_initiation_mpa / ucs_mpa, or the
        summary's own ratio for one run (``calibrate.targets.crack_initiation_ratio_of``; NaN where one is missing)."""
        if key == "crack_initiation_ratio":
            return crack_initiation_ratio_of(summary)
        return float(summary.get(self.young_key if key == "young_gpa" else key, math.nan))

    def _platen_end(self, state: FitState) -> float:
        """The platen strain a gradient-stage run goes to: ``past_peak`` x the peak target, which is a strain of
        the metrics' measure (the gauge's by default), times the platen travel per gauge strain at the peak of
        the scale stage's last hard run (the end layers take a share of the travel that depends on the
        specimen: 2.8x the gauge's on the default job), or ``PLATEN_PER_GAUGE`` before any."""
        end = self.options.past_peak * self.peak_target
        if self.base_config["loading"]["strain_measure"] == "platen":
            return end
        h = state.scale_history[-1] if state.scale_history else None
        if h is not None and h.get("platen_peak_strain", 0) > 0 and h["peak_strain"] > 0:
            return end * h["platen_peak_strain"] / h["peak_strain"]
        return end * PLATEN_PER_GAUGE

    def _problem(self, values, breakage="soft", strain_end=None, speed_factor=1.0):
        setup = self.ucs_setup(values, breakage, speed_factor)
        end = strain_end or self.options.past_peak * self.peak_target
        every = max(1, int(math.ceil(end / setup.strain_per_step / self.options.n_points)))
        return UCSProblem(setup, self.options.n_points, every)

    # ------------------------------------------------------------ stage 1: Poisson -> beta
    def fit_poisson(self, state: FitState) -> FitState:
        """Stage 1: the diameter ratio by bisection on Poisson's ratio (elastic runs); the next state."""
        t = self.targets
        state = state._replace(stage="poisson")
        if t.poisson is None or "diameter_ratio" not in self.options.fit:
            return state
        lo, hi = DIAMETER_RATIO_RANGE
        cost = {"simulations": state.simulations, "forward_equivalents": state.forward_equivalents}

        def nu_at(beta):
            v = dict(state.values, diameter_ratio=beta)
            cost["simulations"] += 1
            cost["forward_equivalents"] += 0.5 / self.options.past_peak
            key = _run_key("elastic", v, self.peak_target)
            if key in self._runs:  # a resumed fit replaying this stage
                return tuple(self._runs[key]["poisson_and_modulus"])
            prob = self._problem(v, "off", strain_end=0.5 * self.peak_target)
            out = jax.jit(prob.curve)({"youngs_modulus": jnp.asarray(v["youngs_modulus"])})
            eps = np.asarray(prob.metric_strain(out))
            stress, lat = np.asarray(out["axial_stress_MPa"]), np.asarray(out["lateral_strain"])
            sel = eps > 0.2 * eps[-1]
            found = float(-np.polyfit(eps[sel], lat[sel], 1)[0]), float(np.polyfit(eps[sel], stress[sel], 1)[0])
            self._record(key, {"poisson_and_modulus": list(found)})
            return found

        nu_lo, _ = nu_at(lo)
        nu_hi, _ = nu_at(hi)
        reachable = {**state.reachable, "poisson": sorted([nu_lo, nu_hi])}
        self.log(f"Poisson's ratio reachable with diameter ratio {lo:.3f}..{hi:.3f}: {min(nu_lo, nu_hi):.3f}..{max(nu_lo, nu_hi):.3f}")
        if not (min(nu_lo, nu_hi) <= t.poisson <= max(nu_lo, nu_hi)):
            beta = lo if abs(nu_lo - t.poisson) < abs(nu_hi - t.poisson) else hi
            self.log(f"target Poisson's ratio {t.poisson:.3f} is unreachable: diameter ratio set to {beta:.3f}")
        else:
            a, b, fa = lo, hi, nu_lo - t.poisson
            for _ in range(self.options.beta_iterations):
                m = 0.5 * (a + b)
                fm = nu_at(m)[0] - t.poisson
                if (fm < 0) == (fa < 0):
                    a, fa = m, fm
                else:
                    b = m
            beta = 0.5 * (a + b)
            self.log(f"diameter ratio {beta:.4f} for Poisson's ratio {t.poisson:.3f}")
        return state._replace(values={**state.values, "diameter_ratio": float(beta)}, reachable=reachable, **cost)

    # ------------------------------------------------------------ stage 2: scales
    def scale_targets(self):
        """E (GPa, of ``targets.young_kind``) and UCS (MPa) to match by the closed-form scalings:
        the targets', else the curve's."""

        young, ucs = self.targets.young_gpa, self.targets.ucs_mpa
        if self.curve is not None and (young is None or ucs is None):
            m = ucs_metrics(self.curve.axial_strain, self.curve.axial_stress_mpa)
            young = young if young is not None else m[f"young_{self.targets.young_kind}"] / 1e3
            ucs = ucs if ucs is not None else m["ucs"]
        return young, ucs

    def fit_scales(self, state: FitState):
        """Stage 2: the beam modulus by similarity and the strength by threshold scaling, hard runs.

        Similarity (exact): every stress is proportional to E_b, so E_b <- E_b E_t / E.
        Threshold scaling (exact for a linear, quasi-static network, approximate beyond): the
        Kun-Herrmann measure (eps/eps_th)^2 + theta/theta_th is unchanged when the deformation
        and both thresholds are multiplied by k, so the curve up to failure becomes
        k sigma(eps/k): UCS and peak strain scale by k, E not at all. The two are solved
        together (E at 50 % of the peak feels pre-peak damage, the network is not exactly
        linear) until E (tangent or secant, as the target says) and UCS are within tolerance or
        ``scale_runs`` hard runs are spent.  Returns (next state, the last hard run or None);
        the state is ``converged`` when that run meets every target.
        """
        young_t, ucs_t = self.scale_targets()
        fit = self.options.fit
        scale_e = young_t is not None and "youngs_modulus" in fit
        # the thresholds k scales: the fitted ones, less the strain threshold when a BTS target sets it (stage 2b)
        bts = self.tension_key in self._judged(state.reachable)
        scaled_k = tuple(n for n in ("strain_threshold", "angle_threshold") if n in fit and not (bts and n == "strain_threshold"))
        scale_k = ucs_t is not None and bool(scaled_k)
        state = state._replace(stage="scales", scale_history=[])
        if not (scale_e or scale_k):
            return state, None
        # Broyden's method in logs: x = (log E_b, log k), r = (log E/E_t, log UCS/UCS_t); the
        # first Jacobian is what the two scalings say ([[1, 0], [1, 1]]: E ~ E_b, UCS ~ E_b k),
        # the updates learn how far pre-peak damage couples E to k on this specimen.
        # Two passes: first at the config's platen speed (fast, usually not quasi-static: cheap runs
        # to get near), then, unless its best check already was, quasi-static checks (slower platens,
        # ``_hard``) from that best point on, with the Jacobian learnt so far.
        jac = np.array([[1.0, 0.0], [1.0, 1.0]])
        scaled = ("youngs_modulus", "strain_threshold", "angle_threshold")
        base = {k: state.values[k] for k in scaled}
        rows, res = [], None
        on = np.array([scale_e, scale_k])
        for quasi_static in (False, True):
            best = best_check(state.checks)
            if quasi_static and best is not None:
                if best["quasi_static"]:
                    break
                state = state._replace(values=dict(best["values"]))
                res = None
                # a fresh Jacobian: the fast runs' coupling is not the quasi-static one (measured on
                # the default job: the same point gave UCS 198.8 MPa fast and 170.7 MPa quasi-static);
                # d log UCS / d log k = 0.89 measured over disorder seeds
                jac = np.array([[1.0, 0.0], [1.0, 0.89]])
            x = np.array([math.log(state.values["youngs_modulus"] / base["youngs_modulus"]),
                          math.log(state.values[scaled_k[0]] / base[scaled_k[0]]) if scaled_k else 0.0])
            x_prev = r_prev = None
            for n in range(self.options.scale_runs):
                label = f"scale run {len(rows) + 1}"
                state, res = self._hard(state, state.values, label, quasi_static=quasi_static)
                s = res.summary
                young = self.achieved(s, "young_gpa")
                row = {"run": len(rows) + 1, **{k: state.values[k] for k in scaled},
                       **{k: float(s[k]) for k in dict.fromkeys(("young_gpa", self.young_key, "ucs_mpa", "peak_strain",
                                                                 "poisson", "quasi_static_error"))},
                       "platen_speed_factor": state.speed_factor,
                       # the platen's strain at the peak (the gradient stage's run must reach it: _platen_end)
                       "platen_peak_strain": float(s.get("platen_strain_metrics", s)["peak_strain"])}
                rows.append(row)
                state = state._replace(scale_history=list(rows))
                self.log(f"{label}: E = {young:.2f} GPa ({self.targets.young_kind}), UCS = {s['ucs_mpa']:.1f} MPa, "
                         f"platen stresses within {s['quasi_static_error'] * 100:.1f} %")
                if not (math.isfinite(young) and young > 0 and s["ucs_mpa"] > 0):
                    break
                r = np.array([math.log(young / young_t) if scale_e else 0.0,
                              math.log(s["ucs_mpa"] / ucs_t) if scale_k else 0.0])
                e_ok = not scale_e or self._within("young_gpa", young, young_t)
                u_ok = not scale_k or self._within("ucs_mpa", s["ucs_mpa"], ucs_t)
                if quasi_static and scale_e and not e_ok:
                    # E off but exactly correctable: E_b x E_t / E gives E = E_t and UCS x the same factor; when
                    # that meets UCS too, the point is the answer (the final check runs it to verify)
                    state, _, check = self._by_similarity(state, s, label, young_t)
                    if check is not None and check["within"]:
                        break
                if (e_ok and u_ok) or n + 1 == self.options.scale_runs:
                    break
                if x_prev is not None:
                    dx, dr = x - x_prev, r - r_prev
                    if dx @ dx > 0:
                        jac = jac + np.outer(dr - jac @ dx, dx) / (dx @ dx)
                step = np.zeros(2)
                sub = jac[np.ix_(on, on)]
                try:
                    step[on] = -np.linalg.solve(sub, r[on])
                except np.linalg.LinAlgError:
                    step[on] = -r[on]
                # never more than a factor e^5 in one run (e^0.5 in the quasi-static pass: near already)
                step = np.clip(step, -0.5, 0.5) if quasi_static else np.clip(step, -5.0, 5.0)
                x_prev, r_prev, x = x, r, x + step
                values = dict(state.values, youngs_modulus=base["youngs_modulus"] * math.exp(x[0]))
                for name in scaled_k:
                    values[name] = float(np.clip(base[name] * math.exp(x[1]), *BOUNDS[name]))
                state = state._replace(values=values)
        return state, res

    # ------------------------------------------------------------ stage 2b: tension
    def fit_tension(self, state: FitState) -> FitState:
        """Stage 2b (a BTS target): the two thresholds for BTS and UCS together, E_b kept from the scaling stage's best
        check (which met E and UCS with the angle threshold alone).  Newton steps in the logs of (eps_th, theta_th) on
        (log BTS / target, log UCS / target), each point's UCS check carrying its Brazilian check (``tension_runs`` of
        them at most).  The Jacobian comes from one probe from the start and threshold scaling (both thresholds x k
        => every strength x k, exact for a linear network: J (1, 1) = (1, 1); ``_tension_jacobian``), then Broyden
        updates.  The first probe moves the strain threshold alone (BTS ~ eps_th assumed).  The two tests determine
        the thresholds as far as their slopes in eps_th differ (with the scaling, that difference is the Jacobian's
        determinant).  Where it is below MIN_TENSION_SLOPE the thresholds' ratio is tried the other way, by e and then
        e^2, the angle threshold scaled for BTS (measured on the default specimen from the recovery's start: UCS's
        slope 0.03-0.05 on both sides of the scalings' point, 0.49 at the truth: the strain term acts in compression
        only near the truth's ratio); flat every time (measured at the main job's point: d log BTS / d log eps_th =
        0.000, UCS 0.006, the small disc crushing under its platens on the bending term) the stage stops and keeps
        the scaling stage's point.  Without a UCS target or with the angle threshold not fitted, secant steps in the
        strain threshold alone on BTS.  The next state, at the stage's best point (squared misfits in tolerances).

        The same stage fits a direct tension target (``direct_tension_mpa``, ``tension_key``) with the direct tension
        check in the Brazilian check's place: there the first probe's slope is the test's own (measured at the
        recovery's truth, 8 seeds: d log T / d log eps_th 0.975, against BTS's 0.015), so the two tests determine the two
        thresholds where BTS and UCS did not."""
        state = state._replace(stage="tension")
        self._tension_stage = True
        key = self.tension_key
        if key not in self._judged(state.reachable):
            return state
        what = TENSILE_NAMES[key]
        best = best_check(state.checks)
        start = dict(best["values"]) if best is not None else dict(state.values)
        if best is not None:
            state = state._replace(speed_factor=best["speed_factor"])
        ucs_t = self.scale_targets()[1]
        joint = ucs_t is not None and "angle_threshold" in self.options.fit
        names = ("strain_threshold", "angle_threshold") if joint else ("strain_threshold",)
        keys = (key, "ucs_mpa") if joint else (key,)
        goals = np.array([getattr(self.targets, key), ucs_t][:len(keys)])
        scale = np.array([_residual_scale(self.targets, k) for k in keys])
        jac = np.eye(len(names))  # BTS ~ eps_th, UCS ~ theta_th: the main job's picture, until measured
        values, x_prev, r_prev, tried = start, None, None, []
        probes, measured = [], False  # the steps from the start that measure the Jacobian (log); whether one has
        x_start = r_start = None
        for n in range(max(1, self.options.tension_runs)):
            label = f"tension run {n + 1}"
            t = self.tension_run(values)
            n_new = self._count_tension(values)
            state = state._replace(simulations=state.simulations + n_new, forward_equivalents=state.forward_equivalents + n_new)
            if not (math.isfinite(t[key]) and t[key] > 0):
                # a test cut off before its peak (calibrate.tension: no peak, no strength) gives nothing to step on
                self.log(f"{label}: no {what} (its test reached no peak within its step budget: {t.get('status')}); "
                         f"the scaling stage's point is kept")
                break
            state, res = self._check_at(state, values, f"{label}: UCS and {what}")
            s = res.summary
            got = np.array([s[k] for k in keys], np.float64)
            if not np.all(np.isfinite(got) & (got > 0)):
                break
            r, x = np.log(got / goals), np.array([math.log(values[k]) for k in names])
            tried.append((float(np.sum((r / scale) ** 2)), values))
            self.log(f"{label}: {what} = {got[0]:.2f} MPa (target {goals[0]:g})"
                     + (f", UCS = {got[1]:.1f} MPa (target {goals[1]:g})" if joint else "")
                     + " at " + ", ".join(f"{k} {values[k]:.4g}" for k in names)
                     + f"; its two ends' loads within {t['quasi_static_error'] * 100:.1f} %")
            if n == 0 and joint:
                state, out_of_reach = self._tension_reach(state, values, got, goals, self.achieved(s, "young_gpa"))
                if out_of_reach:
                    tried = []
                    break
            if all(self._within(k, g, goal) for k, g, goal in zip(keys, got, goals)) or n + 1 == self.options.tension_runs:
                break
            if measured:
                dx, dr = x - x_prev, r - r_prev
                if dx @ dx > 0:  # Broyden: the Jacobian learns from the step taken
                    jac = jac + np.outer(dr - jac @ dx, dx) / (dx @ dx)
            elif probes:  # a probe from the start: the Jacobian from it and (joint) threshold scaling
                jac = self._tension_jacobian(x - x_start, r - r_start, joint)
                self.tension_slope = float(jac[0, 0])
                if joint:
                    self.tension_ucs_slope = float(jac[1, 0])
                det = float(np.linalg.det(jac))  # joint: d log BTS / d log eps_th - UCS's
                said = (f"d log {what} / d log strain_threshold = {jac[0, 0]:.3f}"
                        + (f", d log UCS / d log strain_threshold = {jac[1, 0]:.3f}" if joint else ""))
                if abs(det) >= MIN_TENSION_SLOPE:
                    measured = True
                elif joint and len(probes) < 3 and n + 2 < self.options.tension_runs:
                    # measured on the default specimen from the recovery's start (eps_th x 2, after the scalings
                    # theta_th / eps_th 4x below the truth's): UCS's slope in eps_th 0.033 with eps_th x 1.43 and 0.045
                    # with eps_th / 1.43, 0.49 at the truth: the strain term acts in compression only near the truth's
                    # ratio.  So the ratio is searched the other way, by e, then e^2: the angle threshold scaled for
                    # BTS (flat in eps_th, by threshold scaling BTS ~ theta_th), the strain threshold with it and by
                    # the ratio's step
                    turn = math.copysign(float(len(probes)), probes[0][0])  # the first probe moved the ratio by -d_eps
                    k = float(np.clip(-r_start[0], -1.0, 1.0))
                    d = np.array([k - turn, k])
                    probes.append(d)
                    self.log(f"{label}: {said}; the thresholds' ratio tried {'higher' if turn > 0 else 'lower'} by "
                             f"x{math.exp(abs(turn)):.3g}, both thresholds x{math.exp(k):.3g} for {what}")
                    values = dict(start, **{nm: float(np.clip(start[nm] * math.exp(di), *BOUNDS[nm]))
                                            for nm, di in zip(names, d)})
                    continue
                else:
                    self.log(f"{what} does not move with the strain threshold here ({said}"
                             + (": the two tests move alike, so together they do not determine the two thresholds"
                                if joint else "") + f"): the {key} target cannot be met by it; the scaling stage's point "
                             "is kept")
                    tried = []
                    break
            if not probes:  # the first probe: the strain threshold alone, BTS ~ eps_th assumed
                step = np.zeros(len(names))
                step[0] = float(np.clip(-r[0], -1.0, 1.0))
                probes.append(step)
                x_start, r_start = x, r
            else:
                try:
                    step = -np.linalg.solve(jac, r)
                except np.linalg.LinAlgError:
                    break
                step *= min(1.0, 1.0 / max(float(np.max(np.abs(step))), 1e-300))  # at most a factor e, direction kept
            x_prev, r_prev = x, r
            values = dict(values, **{k: float(np.clip(math.exp(xi + d), *BOUNDS[k])) for k, xi, d in zip(names, x, step)})
        values = min(tried, key=lambda c: c[0])[1] if tried else start
        return state._replace(values=dict(values))

    def _tension_reach(self, state: FitState, values: dict, got: np.ndarray, goals: np.ndarray, young_gpa: float):
        """Whether the targets' UCS / T (``goals``: tensile, UCS) is within the model's reach, from the first tension
        run (``got`` at ``values``): where it is above REACH_PROBE_RATIO x that run's, one probe with the bending term
        off (the angle threshold at its upper bound; the strain threshold for UCS near its target,
        PURE_STRAIN_UCS_PER_E) gives about the most UCS / T the model has.  A targets' ratio above it by more than the
        tolerances of both, the probe's quasi-static errors and REACH_SCATTER is out of reach: the tensile target is then reported
        unreachable with its reach at the UCS target (``state.reachable[key]`` = [UCS target / the probe's UCS / T,
        None]: no upper end probed), the checks rescored on the other targets.  (next state, out of reach)."""
        key, what = self.tension_key, TENSILE_NAMES[self.tension_key]
        ratio = f"UCS / {TENSILE_SYMBOLS[key]}"
        q_target, q_first = goals[1] / goals[0], got[1] / got[0]
        if not (q_target > REACH_PROBE_RATIO * q_first and math.isfinite(young_gpa) and young_gpa > 0):
            return state, False
        probe = dict(values, angle_threshold=BOUNDS["angle_threshold"][1],
                     strain_threshold=float(np.clip(goals[1] / (PURE_STRAIN_UCS_PER_E * young_gpa * 1e3),
                                                    *BOUNDS["strain_threshold"])))
        source = f"{REACH_PROBE_SOURCE}: UCS and {what} with the bending term off"
        self.log(f"{ratio} is {q_first:.3g} here against the targets' {q_target:.3g}: {source} (angle_threshold "
                 f"{probe['angle_threshold']:g} rad, its bound; strain_threshold {probe['strain_threshold']:.3g})")
        res = self.hard_run(probe, state.speed_factor)
        n = 1 + self._count_tension(probe)
        state = state._replace(simulations=state.simulations + n, forward_equivalents=state.forward_equivalents + n)
        self._results[source] = res
        state = self._add_check(state, probe, res.summary, source)
        s = res.summary
        q = s["ucs_mpa"] / s[key] if s.get(key, math.nan) > 0 else math.nan
        if not (math.isfinite(q) and q > 0):
            self.log(f"{source}: no {ratio} ({what} {s.get(key)}, UCS {s['ucs_mpa']}); the stage goes on")
            return state, False
        errors = s["quasi_static_error"] + s.get("tension_quasi_static_error", 0.0)
        margin = (1 + _tolerance(self.targets, key)) * (1 + _tolerance(self.targets, "ucs_mpa")) * (1 + errors) * REACH_SCATTER
        self.log(f"{source}: {TENSILE_SYMBOLS[key]} = {s[key]:.2f} MPa, UCS = {s['ucs_mpa']:.1f} MPa: {ratio} = {q:.3g}, about the most "
                 f"the model gives (platen stresses within {s['quasi_static_error'] * 100:.1f} %, the tensile test's "
                 f"ends within {s.get('tension_quasi_static_error', 0.0) * 100:.1f} %)")
        if not q_target > margin * q:
            return state, False
        lowest = goals[1] / q
        self.log(f"the {key} target ({goals[0]:g} MPa) is unreachable: at the UCS target ({goals[1]:g} MPa) this model's "
                 f"{TENSILE_SYMBOLS[key]} is about {lowest:.1f} MPa or more ({ratio} about {q:.3g} at most, the targets' {q_target:.3g}): a "
                 f"bonded-particle model's tensile strength is too high against its UCS; the scaling stage's point is "
                 f"kept and the other targets fitted")
        state = state._replace(reachable={**state.reachable, key: [float(lowest), None]})
        return self.rescored(state), True

    @staticmethod
    def _tension_jacobian(d: np.ndarray, dr: np.ndarray, joint: bool) -> np.ndarray:
        """The tension stage's Jacobian d (log BTS, log UCS) / d (log eps_th, log theta_th) from one probe, the log step
        ``d`` and the residuals' change ``dr``, and threshold scaling (both thresholds x e^t => both strengths x e^t:
        J (1, 1) = (1, 1)); without ``joint`` d log BTS / d log eps_th alone.  NaN where the probe does not tell."""
        if not joint:
            return np.array([[dr[0] / d[0] if d[0] != 0 else math.nan]])
        u = np.ones(2)
        basis = np.column_stack([u, d])
        if abs(np.linalg.det(basis)) < 1e-12:  # a step along the scaling itself (or none): nothing measured
            return np.full((2, 2), math.nan)
        return np.column_stack([u, dr]) @ np.linalg.inv(basis)

    def _check_at(self, state: FitState, values: dict, source: str):
        """``_hard`` at ``values``, except that where this fit has a verified check at ``values`` and the current platen
        speed its UCS run is read back (not run, nor counted, again) and only the tests that join it from here on
        (the Brazilian check) are run and counted: (next state, result)."""
        factor = state.speed_factor
        if not any(c["verified"] and c["values"] == values and c["speed_factor"] == factor for c in state.checks):
            return self._hard(state, values, source)
        res = self.hard_run(values, factor)
        n = self._count_tension(values)
        state = state._replace(simulations=state.simulations + n, forward_equivalents=state.forward_equivalents + n)
        self._results[source] = res
        return self._add_check(state, values, res.summary, source), res

    # ------------------------------------------------------------ stage 3 (summary targets): Gauss-Newton
    def feature_targets(self, reachable=None) -> list:
        """The judged targets the Gauss-Newton stage fits: all but Poisson's ratio (the diameter ratio, stage 1).  The
        crack initiation ratio, which no other stage aims at, is among them: d log(sigma_ci / UCS) / d log eps_th =
        +0.54 and / d log theta_th = -0.42 where both terms of the breakage measure act (measured: 242 spheres, 8
        seeds, eps_th 0.3 x the default), the feature that sees the thresholds' ratio most."""
        return [k for k in self._judged(reachable) if k != "poisson"]

    def stage3(self) -> str:
        """"gauss-newton" or "gradient": the stage that fits what the scalings leave (``options.method``)."""
        m = self.options.method
        if m not in ("auto", "gauss-newton", "gradient"):
            raise ValueError(f"FitOptions.method must be 'auto', 'gauss-newton' or 'gradient'; got {m!r}")
        return "gauss-newton" if m == "auto" else m

    def residuals(self, summary: dict, keys) -> np.ndarray:
        """sqrt(weight) log(achieved / target) / tolerance of the targets ``keys`` in a check's summary (NaN where a
        figure is not defined or has the other sign)."""
        return np.array([self._residual(k, self.achieved(summary, k)) for k in keys])

    def _residual(self, key: str, achieved) -> float:
        ratio = (math.nan if achieved is None else achieved) / getattr(self.targets, key)
        return math.log(ratio) / _residual_scale(self.targets, key) if ratio > 0 else math.nan

    def misfit(self, achieved: dict, keys) -> dict:
        """The Gauss-Newton stage's objective at a point from its figures ``achieved`` {key: figure, and
        "curve_rms_fraction" where a lab curve is judged} (a check's "achieved"): {"in_tolerances" {key: residual
        (``residuals``), "curve": RMS / curve tolerance (the curve's rows sum to its square)}, "cost": their sum of
        squares, NaN where a figure is missing}."""
        r = {k: self._residual(k, achieved.get(k)) for k in keys}
        if self.curve_judged:
            rms = achieved.get("curve_rms_fraction")
            r["curve"] = (math.nan if rms is None else rms) / self.options.curve_tolerance
        return {"in_tolerances": r, "cost": float(sum(x * x for x in r.values()))}

    def fit_features(self, state: FitState) -> FitState:
        """Stage 3 for summary targets: Levenberg-Marquardt (damped Gauss-Newton) in the logs of the fitted
        parameters on the targets' residuals in units of their tolerance, from the check so far whose sum of squared
        residuals is least (``_least_cost_check``).

        The derivative is the one chosen by measurement (issue #14 item 2, ``calibrate.sensitivity``): central
        differences at e^+-h of the seed mean, the same seeds at every point (the straight-through derivative of a
        hard run explodes at the first break, and one seed's difference is noise); E_b's column needs no run
        (similarity, exact: every stress x the factor, strains and ratios unchanged).  The first Jacobian costs two
        checks per threshold or Weibull parameter; later ones are Broyden updates from the accepted steps (E_b's
        column kept), and a step refused after such an update has the Jacobian measured afresh at the centre; a step
        refused with a fresh one is shortened (more damping).  Every run is a hard check, and every check's
        E_b-by-similarity point (E met exactly) a candidate the final check verifies: the fit returns the best check
        (``final_check``).  At most ``options.iterations`` steps and ``options.feature_runs`` checks: the next state."""
        state = state._replace(stage="features")
        keys = self.feature_targets(state.reachable)
        thresholds = [n for n in self.fitted_names()
                      if n != "weibull_modulus" or self.ucs_setup(state.values).model.spec.disorder]
        young_t = self.scale_targets()[0] if "youngs_modulus" in self.options.fit else None
        names = (["youngs_modulus"] if young_t is not None else []) + thresholds
        rows = keys + [f"curve at {f:g} of the lab's peak strain" for f in (CURVE_FRACTIONS if self.curve_judged else ())]
        if state.converged or not thresholds or not rows or self.options.iterations < 1:
            return state
        similar = np.array([1.0 if k in SIMILAR_STRESSES else 0.0 for k in keys])  # d log figure / d log E_b
        tol = np.array([_residual_scale(self.targets, k) for k in keys])
        budget, used, h = max(0, int(self.options.feature_runs)), 0, sens.STEP

        def residuals(summary):
            """(residuals, their derivative by log E_b): the summary targets', then the lab curve's points."""
            curve, curve_e = self.curve_residuals(summary)
            return np.concatenate([self.residuals(summary, keys), curve]), np.concatenate([similar / tol, curve_e])

        def check(values, label, quasi_static):
            nonlocal state, used
            state, res = self._hard(state, values, label, quasi_static=quasi_static)
            used += 1
            state, _, _ = self._by_similarity(state, res.summary, label, young_t, values)
            return residuals(res.summary)

        def cost(r):
            return float(r @ r) if np.all(np.isfinite(r)) else math.inf

        def say(label, r):
            self.log(f"{label}: residuals in tolerances " + ", ".join(f"{k} {x:+.2f}" for k, x in zip(keys, r))
                     + (f", curve RMS {math.sqrt(float(r[len(keys):] @ r[len(keys):])):.2f}" if len(r) > len(keys) else "")
                     + f" (cost {cost(r):.3g})")

        best = self._least_cost_check(state.checks, keys)
        centre = dict(best["values"]) if best is not None else dict(state.values)
        if best is not None:
            state = state._replace(speed_factor=best["speed_factor"])
        known = self._results.get(best["source"]) if best is not None and best["verified"] else None
        if known is not None:  # the best check's own run: not run again
            r0, e0 = residuals(known.summary)
        else:
            r0, e0 = check(centre, "Gauss-Newton 0", True)
        say("Gauss-Newton 0", r0)
        if not math.isfinite(cost(r0)):
            where = best["source"] if best is not None else "the current values"
            self.log(f"Gauss-Newton stage: no step, since the centre ({where}) has no "
                     + ", ".join(r for r, x in zip(rows, r0) if not math.isfinite(x)))
        J, fresh, mu, it = None, False, 1e-3, 0
        while not state.converged and math.isfinite(cost(r0)) and it < self.options.iterations:
            if J is None:
                if used + 2 * len(thresholds) + 1 > budget:
                    break
                cols = [e0] if young_t is not None else []
                for n in thresholds:
                    pair = []
                    for sign in (1.0, -1.0):
                        v = dict(centre)
                        v[n] = float(np.clip(v[n] * math.exp(sign * h), *BOUNDS[n]))
                        pair.append((check(v, f"Gauss-Newton {it}: {n} x{math.exp(sign * h):.3f}", False)[0],
                                     math.log(v[n] / centre[n])))
                    (rp, xp), (rm, xm) = pair
                    cols.append((rp - rm) / (xp - xm) if xp != xm else np.full(len(rows), math.nan))
                J, fresh = np.stack(cols, axis=1), True
                self.log(f"Gauss-Newton {it}: d residual / d log parameter (tolerances), rows {', '.join(rows)}, "
                         f"columns {', '.join(names)}: " + "; ".join(" ".join(f"{x:+.3g}" for x in row) for row in J))
                if state.converged:
                    break
            if used + 1 > budget:
                break
            ok = np.all(np.isfinite(J), axis=1) & np.isfinite(r0)
            A, b = J[ok], r0[ok]
            if not len(b):
                break
            # damped normal equations (Marquardt's scaling, plus a floor: a direction no target sees stays put, the
            # step lying in the span of the targets' gradients)
            AtA = A.T @ A
            scale = np.diag(AtA) + 1e-2 * max(float(np.mean(np.diag(AtA))), 1e-12)
            step = -np.linalg.solve(AtA + mu * np.diag(scale), A.T @ b)
            step *= min(1.0, MAX_FEATURE_STEP / max(float(np.max(np.abs(step))), 1e-300))  # shortened, not turned
            it += 1
            v = dict(centre)
            for n, d in zip(names, step):
                v[n] = float(np.clip(centre[n] * math.exp(d), *BOUNDS.get(n, (0.0, math.inf))))
            dx = np.array([math.log(v[n] / centre[n]) for n in names])
            label = f"Gauss-Newton {it}"
            speed = state.speed_factor
            r1, e1 = check(v, label, True)
            self.log(f"{label}: step " + ", ".join(f"{n} x{math.exp(d):.3f}" for n, d in zip(names, dx)))
            say(label, r1)
            if state.speed_factor != speed:
                # the platens were slowed for this check (it, or the Jacobian's last check, was not quasi-static): the
                # centre's residuals and the Jacobian belong to the old speed, and comparing across speeds compares
                # the dynamic offsets (measured on 412 spheres: every step refused, the damping growing until the
                # steps vanished).  The centre is checked again at the new speed and the Jacobian measured afresh.
                self.log(f"{label}: the platens were slowed to x{state.speed_factor:.3g} of the config's speed: the "
                         f"centre is checked again at that speed and the Jacobian measured afresh")
                if used + 1 > budget:
                    break
                slowed = state.speed_factor
                r0, e0 = check(centre, f"{label}: the centre again", True)
                say(f"{label}: the centre again", r0)
                J, fresh = None, False
                if state.speed_factor != slowed:  # slowed once more: the step's run belongs to the speed before
                    continue
            if cost(r1) < cost(r0):
                if J is not None and dx @ dx > 0:  # Broyden: the Jacobian learns from the step taken (E_b's column exact)
                    J = J + np.outer((r1 - r0) - J @ dx, dx) / (dx @ dx)
                    if young_t is not None:
                        J[:, 0] = e1
                r0, e0, centre, fresh, mu = r1, e1, v, False, max(mu / 3.0, 1e-6)
            elif fresh:
                mu *= 10.0  # the measured Jacobian over-stepped: a shorter, more gradient-like step
            else:
                J = None  # an updated Jacobian led astray: measure it again at the centre
        self.log(f"Gauss-Newton stage: {used} hard checks" + (" (its budget spent)" if used >= budget else ""))
        return state._replace(values=centre)

    def _least_cost_check(self, checks: list, keys) -> dict | None:
        """Where the Gauss-Newton stage starts: the check with the least sum of squared misfits in tolerances over
        ``keys`` and the lab curve (the stage's own objective, ``residuals``; the curve's rows sum to (RMS / tolerance)^2)
        among those that ran every judged test and passed the quasi-static test; ``best_check`` (the largest single
        misfit) where none has every figure.  Found on the default specimen's recovery with BTS (session 17): the
        tension stage's last check met BTS and UCS, but the scaling stage's check (BTS 6 tolerances off, cost 137)
        had the smaller largest misfit, so the stage started from it and the tension stage's work was lost."""
        pool = [(self.misfit(c["achieved"], keys)["cost"], i) for i, c in enumerate(checks)
                if c.get("measured", True) and c["quasi_static"]]
        pool = [(v, i) for v, i in pool if math.isfinite(v)]
        return checks[min(pool)[1]] if pool else best_check(checks)

    # ------------------------------------------------------------ stage 3: gradients
    def loss_fn(self, prob, curve=None, values=None):
        """The gradient stage's loss ``loss(u, temperature, bias) -> (value, aux)`` on ``prob``; the
        parameters not fitted by gradient are those of ``values`` (default: the state's).  ``curve``: a lab
        curve (``calibrate.targets.LabCurve``) whose stress is compared with the simulated one at the
        simulated curve's own strains (``prob.metric_strain``: the gauge's, traced)."""
        t = self.targets
        names = self.fitted_names()
        fixed = {k: v for k, v in (self.values if values is None else values).items() if k not in names}
        young = self.soft_young  # the soft E of the target's kind (tangent or secant)
        lab = None if curve is None else (jnp.asarray(curve.axial_strain), jnp.asarray(curve.axial_stress_mpa))
        lab_peak = None if curve is None else float(np.nanmax(curve.axial_stress_mpa))

        def loss(u, temperature, bias=(1.0, 1.0)):
            vals = {k: to_physical(k, u[i]) for i, k in enumerate(names)}
            vals["youngs_modulus"] = jnp.asarray(fixed_e)
            vals["soft_temperature"] = temperature
            for k in ("diameter_ratio", "weibull_modulus"):
                if k not in names:
                    vals[k] = fixed[k]
            out = prob.curve(vals)
            stress = out["axial_stress_MPa"]
            strain = prob.metric_strain(out)
            m = soft_metrics(strain, stress, out["lateral_strain"])
            if lab is not None:  # the lab stress at the simulated strains, where the lab curve has them
                mask = (strain >= lab[0][0]) & (strain <= lab[0][-1])
                # clipped into the lab range, so that no NaN reaches the gradient of the points outside it
                lab_at = jnp.where(mask, jnp.interp(jnp.clip(strain, lab[0][0], lab[0][-1]), *lab), 0.0)
            # the best modulus factor for these thresholds (similarity: stress scales with E_b)
            if lab is not None and fit_e:
                lam = jnp.sum(mask * stress * lab_at) / jnp.maximum(jnp.sum(mask * stress**2), 1e-30)
            elif t.young_gpa and fit_e:
                lam = t.young_gpa * 1e3 / (bias[0] * m[young])
            else:
                lam = 1.0
            terms = {}
            if lab is not None:
                terms["curve"] = jnp.sum(mask * (lam * stress - lab_at) ** 2) / jnp.maximum(jnp.sum(mask), 1) / lab_peak**2
            if t.ucs_mpa:
                terms["ucs_mpa"] = _weight(t, "ucs_mpa") * (lam * bias[1] * m["ucs"] / t.ucs_mpa - 1.0) ** 2
            if t.peak_strain:
                terms["peak_strain"] = _weight(t, "peak_strain") * (m["peak_strain"] / t.peak_strain - 1.0) ** 2
            elif lab is None:
                # keeps the peak inside the simulated range when no peak strain is targeted
                terms["peak_strain"] = DERIVED_PEAK_WEIGHT * (m["peak_strain"] / peak_target - 1.0) ** 2
            total = sum(terms.values())
            aux = {"lambda": lam, "ucs": lam * bias[1] * m["ucs"], "young": lam * bias[0] * m[young],
                   "poisson": m["poisson"],
                   "peak_strain": m["peak_strain"], **{f"term_{k}": v for k, v in terms.items()}}
            return total, aux

        fixed_e = prob.ref_modulus  # the stresses below are at the modulus the problem was built with
        fit_e = "youngs_modulus" in self.options.fit  # else E_b stays as given (lambda = 1)
        peak_target = self.peak_target
        return loss

    def fitted_names(self):
        return [k for k in ("strain_threshold", "angle_threshold", "weibull_modulus") if k in self.options.fit]

    def unfitted_targets(self) -> dict:
        """Target -> the parameter it needs that the options leave unfitted (Poisson's ratio is set by the
        diameter ratio alone): such a target is reported, never judged."""
        out = {}
        if self.targets.poisson is not None and "diameter_ratio" not in self.options.fit:
            out["poisson"] = "diameter_ratio"
        if getattr(self.targets, self.tension_key) is not None and "strain_threshold" not in self.options.fit:
            out[self.tension_key] = "strain_threshold"
        return out

    def _judged(self, reachable=None):
        """The targets a fit is judged on: those given, reachable, and fitted."""
        unreachable = self.unreachable(reachable)
        return [key for key in METRICS if getattr(self.targets, key) is not None and key not in unreachable
                and key not in self.unfitted_targets()]

    def within_tolerance(self, summary, reachable=None) -> bool:
        """Whether a hard run's summary meets every judged target (E of the target's kind) and is
        quasi-static; ``reachable``: the Poisson stage's range (default: the state's)."""
        return self.score(summary, reachable) <= 1.0  # one definition of "met": the checks' score

    def _within(self, key, achieved, target) -> bool:
        return abs(achieved / target - 1.0) <= _tolerance(self.targets, key)

    def unreachable(self, reachable=None):
        """Metric -> the range the network can give, for the targets outside it."""
        out = {}
        r = (self.state.reachable if reachable is None else reachable).get("poisson")
        if r is not None and self.targets.poisson is not None and not (r[0] <= self.targets.poisson <= r[1]):
            out["poisson"] = list(r)
        for key in TENSILE:  # the tension stage's reach probe: [lo, hi] at the UCS target, None where not probed
            r = (self.state.reachable if reachable is None else reachable).get(key)
            target = getattr(self.targets, key)
            if r is not None and target is not None and not ((r[0] is None or r[0] <= target) and (r[1] is None or target <= r[1])):
                out[key] = list(r)
        return out

    def _optimiser(self):
        return optax.chain(optax.clip_by_global_norm(self.options.clip), optax.adam(self.options.learning_rate))

    def read_state(self, path: str) -> FitState:
        """The FitState saved at ``path``, its optax state in the tree of this fit's optimiser."""
        template = self._optimiser().init(jnp.zeros(len(self.fitted_names())))
        return load_state(path, opt_template=template)

    # ------------------------------------------------------------ stage 3: the gradient loop
    def fit_gradients(self, state: FitState, save=None, progress: bool = False):
        """Stage 3: Adam through the UCS run from ``state`` (its iteration on) to ``options.iterations``
        or until a hard check meets every target.  ``save(state)`` is called after each iteration.
        Returns (next state, the last hard check's result, or None where none is valid at the
        final values)."""
        opts = self.options
        names = self.fitted_names()
        state = state._replace(stage="gradient")
        if state.converged or state.iteration >= opts.iterations:
            return state, None
        # the problem is built once at these values; a resume rebuilds it at the same ones, so
        # the strain grid and the step count are the same and nothing but the iteration moves
        problem_values = state.problem_values or dict(state.values)
        state = state._replace(problem_values=problem_values)
        prob = self._problem(problem_values, opts.breakage, strain_end=self._platen_end(state),
                             speed_factor=state.speed_factor)
        loss = self.loss_fn(prob, self.curve, values=state.values)
        value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
        optimiser = self._optimiser()
        dtype = prob.setup.params.dt.dtype
        if state.u is None:
            u = jnp.asarray([to_unconstrained(k, state.values[k]) for k in names], dtype)
            opt_state = optimiser.init(u)
        else:
            u = jnp.asarray(state.u, dtype)
            opt_state = jax.tree_util.tree_map(jnp.asarray, state.opt_state)
        # one forward run of the problem: its time is the unit of the gradients' cost, and its
        # curve gives the soft metrics (softmax peak, Gaussian window) at the scale stage's
        # last hard run, whose ratios to the report's metrics (bpmjax.scenes.metrics) correct the
        # loss, so that the gradient stage starts where the scaling left E and UCS
        state, out = self._forward(state, prob, u, opts.temperature_start)
        if state.bias is None:
            bias = [1.0, 1.0]
            h = state.scale_history[-1] if state.scale_history else None
            if h is not None and self.curve is None and h[self.young_key] > 0 and h["ucs_mpa"] > 0:
                raw = soft_metrics(prob.metric_strain(out), out["axial_stress_MPa"], out["lateral_strain"])
                bias = [float(h[self.young_key] * 1e3 / raw[self.soft_young]), float(h["ucs_mpa"] / raw["ucs"])]
                self.log(f"soft-metric corrections from the hard run: E x{bias[0]:.4f}, UCS x{bias[1]:.4f}")
            state = state._replace(bias=bias)
        bias = jnp.asarray(state.bias, dtype)
        e_ref = problem_values["youngs_modulus"]
        young_t = self.scale_targets()[0] if "youngs_modulus" in opts.fit else None
        ratio = opts.temperature_end / opts.temperature_start
        bar = None
        start = state.iteration
        if progress:

            bar = tqdm(total=opts.iterations, initial=start, desc="fit", unit="it", dynamic_ncols=True, mininterval=0.5)
        last_hard = None
        history = list(state.history)
        for it in range(start, opts.iterations):
            temperature = opts.temperature_start * ratio ** (it / max(opts.iterations - 1, 1))
            t0 = time.perf_counter()
            (value, aux), grad = value_and_grad(u, jnp.asarray(temperature, dtype), bias)
            if not bool(jnp.all(jnp.isfinite(grad))):
                # a non-finite gradient (a blow-up of the backward pass) must not poison Adam's state
                self.log(f"iteration {it + 1}: non-finite gradient, step skipped")
                grad = jnp.zeros_like(grad)
            grad_norm = float(jnp.linalg.norm(grad))
            updates, opt_state = optimiser.update(grad, opt_state)
            u_new = optax.apply_updates(u, updates)
            seconds = time.perf_counter() - t0
            lam = float(aux["lambda"])
            row = {"iteration": it + 1, "loss": float(value), "grad_norm": grad_norm, "seconds": seconds,
                   "temperature": temperature, "youngs_modulus_pa": e_ref * lam * state.e_corr,
                   **{f"{k}": float(to_physical(k, u[i])) for i, k in enumerate(names)},
                   "diameter_ratio": state.values["diameter_ratio"],
                   "ucs_mpa": float(aux["ucs"]), "young_gpa": float(aux["young"]) / 1e3,
                   "poisson": float(aux["poisson"]), "peak_strain": float(aux["peak_strain"])}
            u = u_new
            values = dict(state.values)
            for i, k in enumerate(names):
                values[k] = float(to_physical(k, u[i]))
            values["youngs_modulus"] = e_ref * lam * state.e_corr
            # forward-run equivalents: the gradient's time over a forward run's (the first one
            # of a process includes compilation: counted as one)
            step_cost = 1.0 if it == start else seconds / state.forward_seconds
            state = state._replace(values=values, iteration=it + 1, simulations=state.simulations + 1,
                                   forward_equivalents=state.forward_equivalents + step_cost,
                                   u=np.asarray(u), opt_state=opt_state)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"loss={value:.3g} E={row['young_gpa']:.1f} GPa nu={row['poisson']:.3f} UCS={row['ucs_mpa']:.1f} MPa")
            last_hard = None
            if (it + 1) % opts.check_every == 0 or it + 1 == opts.iterations:
                source = f"iteration {it + 1}"
                state, last_hard = self._hard(state, state.values, source)
                hard = dict(last_hard.summary)
                row.update({f"hard_{k}": float(self.achieved(hard, k) if k in JUDGED_ONLY else hard.get(k, math.nan))
                            for k in dict.fromkeys((*METRICS, self.young_key))})
                # the similarity-corrected point (E met exactly) is a check of its own, and the iterate moves there
                state, fix, check = self._by_similarity(state, hard, source, young_t)
                if check is not None:
                    state = state._replace(e_corr=state.e_corr * fix, values=dict(check["values"]))
                    last_hard = None
            history.append(row)
            state = state._replace(history=list(history))
            if save is not None:
                save(state)
            if state.converged:
                break
        if bar is not None:
            bar.close()
        return state, last_hard

    def final_check(self, state: FitState):
        """The best checked point and its hard run: (state, result).  An unverified best (figures by
        similarity) is run first and replaced by its real figures; a best checked in an earlier process
        (a resume) is run again (runs repeat bit for bit).  With no check yet, the current values are run."""
        for _ in range(len(state.checks) + 1):
            best = best_check(state.checks)
            if best is None:
                return self._hard(state, state.values, "final check")
            res = self._results.get(best["source"])
            if res is not None and best["verified"]:
                return state, res
            if best["verified"]:  # checked in an earlier process: its record read back, or the same run again
                recorded = _run_key("hard", best["values"], best["speed_factor"]) in self._runs
                res = self.hard_run(best["values"], best["speed_factor"])
                self._results[best["source"]] = res
                if recorded:
                    return state, res
                return state._replace(simulations=state.simulations + 1,
                                      forward_equivalents=state.forward_equivalents + 1.0), res
            rest = [c for c in state.checks if c is not best]
            state = state._replace(checks=rest)
            state, _ = self._hard(state, best["values"], best["source"].replace("by similarity", "run"))
        raise AssertionError("unreachable: every pass removes or returns a check")

    def _forward(self, state: FitState, prob, u, temperature):
        """One forward run of the problem at ``u`` (compiled first, then timed): (next state, its curve)."""
        names = self.fitted_names()
        vals = {k: to_physical(k, u[i]) for i, k in enumerate(names)}
        dtype = prob.setup.params.dt.dtype
        vals.update({"youngs_modulus": jnp.asarray(prob.ref_modulus, dtype), "soft_temperature": jnp.asarray(temperature, dtype)})
        f = jax.jit(prob.curve)
        jax.block_until_ready(f(vals)["axial_stress_MPa"])
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(vals))
        return state._replace(forward_seconds=time.perf_counter() - t0, simulations=state.simulations + 1,
                              forward_equivalents=state.forward_equivalents + 1.0), out

    # ------------------------------------------------------------ the whole fit
    def inputs(self) -> dict:
        """What the fit's result depends on, as JSON-able values (digests for arrays): a resume must match."""
        c, sp = self.curve, self.specimen
        options = {k: v for k, v in dataclasses.asdict(self.options).items() if k not in ("iterations", "fit", "threads")}
        return {"targets": self.targets.to_toml(),
                "curve": None if c is None else _digest(c.axial_strain, c.axial_stress_mpa, c.lateral_strain),
                "config": config_toml(self.base_config),
                "specimen": None if sp is None else _digest(sp.positions, sp.radii, sp.beam_pairs),
                "fit": list(self.options.fit), "options": json.loads(json.dumps(options, default=list)),
                "start": {k: float(v) for k, v in initial_state(self.values).values.items()}}

    def _open(self, out_dir: str, resume: bool, overwrite: bool):
        """Check the output folder for a new fit or a resume (``InputError`` naming what to change);
        start the record of runs."""
        os.makedirs(out_dir, exist_ok=True)
        inputs_path, runs_path = os.path.join(out_dir, INPUTS_FILE), os.path.join(out_dir, RUNS_FILE)
        state_path = os.path.join(out_dir, STATE_FILE)
        inputs = self.inputs()
        if resume:
            if not os.path.exists(state_path):
                raise InputError(f"{state_path}: nothing to resume (no fit was started in {out_dir}); "
                                 f"run without --resume")
            if os.path.exists(inputs_path):
                with open(inputs_path) as fh:
                    saved = json.load(fh)
                differ = [_INPUT_NAMES[k] for k in _INPUT_NAMES if saved.get(k) != inputs[k]]
                if differ:
                    raise InputError(f"{out_dir}: the fit there was started with other inputs: {'; '.join(differ)} "
                                     f"differ; resume it with the same ones, or start a new fit (another --out, "
                                     f"or --overwrite)")
            if os.path.exists(runs_path):
                with open(runs_path) as fh:
                    self._runs = json.load(fh)
        else:
            present = [name for name in OUTPUT_FILES if os.path.exists(os.path.join(out_dir, name))]
            if present and not overwrite:
                raise InputError(f"{out_dir}: holds a fit already ({', '.join(present)}); pass --resume to continue "
                                 f"it, --overwrite to replace it, or choose another --out")
            for name in present:
                os.remove(os.path.join(out_dir, name))
            self._runs = {}
            tmp = inputs_path + ".tmp"
            with open(tmp, "w") as fh:
                json.dump(inputs, fh, indent=1)
            os.replace(tmp, inputs_path)
        self._runs_path = runs_path

    def run(self, out_dir: str, resume: bool = False, progress: bool = True, overwrite: bool = False):
        """The three stages from ``values`` (or, with ``resume``, from ``out_dir/fit_state.npz``, at
        the stage and iteration saved, replaying the simulations recorded since), the final hard re-run
        and the report: (summary, params, final).  A folder holding a fit is refused without
        ``resume`` or ``overwrite``; a resume with other inputs is refused, naming which."""
        self._open(out_dir, resume, overwrite)
        state_path = os.path.join(out_dir, STATE_FILE)
        t_start = time.perf_counter()
        if resume:
            state = self.read_state(state_path)
            self.log(f"resuming at stage {state.stage!r}, iteration {state.iteration}, from {state_path} "
                     f"({len(self._runs)} simulations recorded)")
        else:
            state = initial_state(self.values)

        def save(s):
            self.state = s
            save_state(state_path, s)

        if not resume:
            save(state)  # resumable from the first simulation on (the records replay what follows)

        if state.stage == "start":
            state = self.fit_poisson(state)
            save(state)
        if state.stage == "poisson":
            state, _ = self.fit_scales(state)
            save(state)  # a resume starts after stages 1-2
        if state.stage == "scales":
            state = self.fit_tension(state)
            save(state)
            if state.converged:
                self.log("every target within tolerance after the scaling stages: no gradient iteration needed")
        self._tension_stage = True  # from here on (a resume included) every check carries its BTS
        if not state.converged:
            if self.stage3() == "gauss-newton" and state.stage != "gradient":
                # not saved until it ends: a resume replays it from its start, its runs read back from the records
                state = self.fit_features(state)
            else:
                state, _ = self.fit_gradients(state, save=save, progress=progress)
        # the answer is the best hard-checked point, never the last iterate
        state, final = self.final_check(state)
        best = best_check(state.checks)
        state = state._replace(values=dict(best["values"]), stage="done")
        save(state)
        self.log(f"best check: {best['source']} (score {best['score']:.3g}; <= 1: every judged target met)")
        uncertainty = None
        if self.options.uncertainty:
            state, uncertainty = self.fit_uncertainty(state, final)
            save(state)
        return self._report(out_dir, final, state, time.perf_counter() - t_start, uncertainty)

    # ------------------------------------------------------------ what the targets determine
    def noise(self, summary: dict, keys) -> np.ndarray:
        """Covariance of the log misfit of targets ``keys`` (``calibrate.sensitivity``): the seed covariance of the
        seed-mean figures plus each target's lab scatter ((spread / value)^2); a target with neither counts with
        its tolerance as its standard deviation."""
        idx = [sens.ROW[k] for k in keys]
        seed = sens.seed_covariance(summary, self.young_key)
        cov = np.zeros((len(keys), len(keys))) if seed is None else seed[np.ix_(idx, idx)]
        for i, k in enumerate(keys):
            spread = self.targets.spread.get(k)
            if spread is not None:
                cov[i, i] += (spread / getattr(self.targets, k)) ** 2
            elif seed is None:
                cov[i, i] += _tolerance(self.targets, k) ** 2
        return cov

    def fit_uncertainty(self, state: FitState, final):
        """The sensitivity matrix d log feature / d log parameter at the best check (central differences of the seed
        ensemble, common seeds; E_b by similarity) and the Laplace covariance of the fitted parameters from the
        judged targets: (next state, report dict)."""
        best = best_check(state.checks)
        names = [n for n in ("youngs_modulus", "strain_threshold", "angle_threshold", "weibull_modulus")
                 if n in self.options.fit and (n != "weibull_modulus" or final.setup.model.spec.disorder)]
        # central differences (the checks at e^+h and e^-h, the same seeds): the seed-mean response bends with the
        # thresholds, so a forward difference is biased (measured, 8 seeds: d log UCS / d log theta_th bias -0.138,
        # rms error 0.30, against -0.002 and 0.17 central; calibrate.sensitivity); one more check per threshold
        perturbed, lower, curves = {}, {}, {}
        for n in names:
            if n == "youngs_modulus":
                continue
            for sign, into in ((1.0, perturbed), (-1.0, lower)):
                v = dict(best["values"])
                v[n] = float(np.clip(v[n] * math.exp(sign * sens.STEP), *BOUNDS[n]))
                res = self.hard_run(v, best["speed_factor"])
                n_new = 1 + self._count_tension(v)
                state = state._replace(simulations=state.simulations + n_new,
                                       forward_equivalents=state.forward_equivalents + n_new)
                into[n] = res.summary
                curves[(n, sign)] = res.curve
                self.log(f"sensitivity: {n} x{math.exp(sign * sens.STEP):.3f}: E = "
                         f"{self.achieved(res.summary, 'young_gpa'):.2f} GPa, UCS = {res.summary['ucs_mpa']:.1f} MPa")
        S = sens.sensitivity(final.summary, perturbed, names, self.young_key, lower=lower)
        keys = [k for k in self._judged(state.reachable) if k in sens.ROW]
        rows = [sens.ROW[k] for k in keys]
        # each row's noise: the seeds' (and the targets' own), plus what its linear model misses over the step
        # (sens.linearization_variance: a figure the seeds do not move and a threshold moves one way only)
        logs = {n: sens.feature_logs(perturbed[n], self.young_key) for n in perturbed}
        missed = sens.linearization_variance(sens.feature_logs(final.summary, self.young_key), logs,
                                             {n: sens.feature_logs(lower[n], self.young_key) for n in lower})[rows]
        # and the tolerance slack (tolerance_slack_variance): the fit stops at a point within every tolerance, not at
        # the noise-weighted optimum, so the returned point is uncertain by what the tolerances let pass
        slack = self.tolerance_slack_variance(keys)
        noise, rows_all, curve_rows = self.noise(final.summary, keys) + np.diag(missed + slack), S, None
        if self.curve_judged:  # the lab curve's points: their rows below the features', their seed covariance apart
            curve_rows = self.curve_sensitivity(final.summary, perturbed, lower, names)
            rows_all = np.vstack([S, curve_rows])
            rows = rows + list(range(len(S), len(rows_all)))
            curve_missed = sens.linearization_variance(_curve_logs(final.summary),
                                                       {n: _curve_logs(perturbed[n]) for n in perturbed},
                                                       {n: _curve_logs(lower[n]) for n in lower})
            curve_slack = self.curve_slack_variance()
            missed, slack = np.concatenate([missed, curve_missed]), np.concatenate([slack, curve_slack])
            noise = block_diag(noise, self.curve_noise(final.summary) + np.diag(curve_missed + curve_slack))
        try:
            lap = sens.laplace(rows_all, rows, names, noise)
        except (ValueError, np.linalg.LinAlgError) as e:  # the fit's answer is not lost to its uncertainty stage
            self.log(f"uncertainty stage: no Laplace covariance ({e}); the fit's answer is reported without its sigma")
            return state, None
        judged = keys + (["curve"] if curve_rows is not None else [])
        for n in names:
            self.log(f"{n}: " + (f"+- {lap['sigma_log'][n] * 100:.1f} % (1 sd)" if lap["identifiable"][n] else
                                 f"not identifiable by the targets {', '.join(judged)} (sd of its log {lap['sigma_log'][n]:.2f})"))
        self._band = predicted_band(final.curve, {n: curves[(n, 1.0)] for n in perturbed}, names,
                                    np.asarray(lap["covariance"]), sens.STEP, self.base_config["loading"]["strain_measure"],
                                    lower={n: curves[(n, -1.0)] for n in lower})
        peak = int(np.argmax(self._band["stress"])) if len(self._band["stress"]) else None
        report = {"features": list(sens.FEATURES), "parameters": names, "matrix": S.tolist(), "log_step": sens.STEP,
                  "scheme": "central differences (+-log_step, the same seeds); E_b by similarity",
                  "predicted_sd_at_peak_mpa": None if peak is None else float(self._band["sd"][peak]),
                  "targets": judged, "seeds": list(final.summary.get("seeds", [])), **lap,
                  "linearization_sd_log": [float(math.sqrt(v)) for v in missed],
                  "tolerance_slack_sd_log": [float(math.sqrt(v)) for v in slack],
                  **({} if curve_rows is None else {"curve_rows": {
                      "strain_fractions_of_lab_peak": list(CURVE_FRACTIONS), "matrix": curve_rows.tolist(),
                      "what": "d log(mean stress at the strain) / d log(parameter), rows below the features' in the "
                              "covariance; their noise is the seeds' covariance of the points / K, shrunk halfway to "
                              "its diagonal (9 points from K seeds: singular otherwise), not correlated with the "
                              "features' (an approximation)"}}),
                  "units": "matrix: d log(feature) / d log(parameter); sigma_log: standard deviation of the log "
                           "parameter (about its relative error); features: young (the target's kind), poisson, UCS, "
                           "peak strain, crack initiation stress / UCS, BTS, |lateral strain at the peak|, post-peak "
                           "modulus"}
        return state, report

    def tolerance_slack_variance(self, keys) -> np.ndarray:
        """(len(keys),) the variance in log of each judged target's misfit that its tolerance lets pass: the fit
        returns the first checked point within every tolerance, not the noise-weighted optimum, so the misfit left
        there is anywhere in +- log(1 + tolerance); uniform, its variance is that squared / 3.  Added to each row's
        noise in the Laplace covariance (since session 20).  Why: on the default specimen's 16-seed recovery the
        elastic curve points, which the seeds do not move (the seeds draw the strengths, not the packing), pinned E_b to
        +- 1e-16 % with the fit 0.26 % off the truth, and eps_th and m were 3.4 and 3.3 sd from the truth."""
        return np.array([math.log1p(_tolerance(self.targets, k)) ** 2 / 3.0 for k in keys])

    def curve_slack_variance(self) -> np.ndarray:
        """(points,) the lab curve's slack in log at each grid point: the curve is met at an RMS misfit (over the lab's
        peak stress) within its tolerance, a ball of radius tolerance x peak x sqrt(n) in the n points' misfits; uniform
        in it, each point's variance is that radius squared / (n + 2), in log divided by the lab's stress there."""
        _, lab, peak = self._lab
        lab = np.asarray(lab, np.float64)
        radius = self.options.curve_tolerance * peak * math.sqrt(len(lab))
        # a point not positive: no information (a variance of about 1e5 in log)
        return np.divide(radius, lab, out=np.full(len(lab), 1e3), where=lab > 0) ** 2 / (len(lab) + 2)

    def curve_sensitivity(self, summary: dict, perturbed: dict, lower: dict, names) -> np.ndarray:
        """(points, parameters): d log(mean stress at each lab grid strain) / d log(parameter) at a check, central
        differences of the checks at e^+-STEP (``perturbed``, ``lower``: their summaries), E_b's column 1
        (similarity)."""
        cols = []
        for n in names:
            if n == "youngs_modulus":
                cols.append(np.ones(len(CURVE_FRACTIONS)))
            elif n in lower:
                cols.append((_curve_logs(perturbed[n]) - _curve_logs(lower[n])) / (2.0 * sens.STEP))
            else:
                cols.append((_curve_logs(perturbed[n]) - _curve_logs(summary)) / sens.STEP)
        return np.stack(cols, axis=1)

    def curve_noise(self, summary: dict) -> np.ndarray:
        """Covariance of the log mean stress at the lab grid's strains: the seeds' covariance / K, shrunk halfway to its
        diagonal (nine points from K seeds is singular for K <= 9); with one seed, or a point not positive, each
        point's variance is the curve's tolerance squared x the points (the curve counting as one target, as in the
        Gauss-Newton residuals).  Plus the lab scatter of each point where the curve has one (several specimens,
        ``joint_curves``): (sd / stress)^2 on the diagonal, as the summary targets add theirs (``noise``)."""
        per = np.asarray(summary.get("seed_curve_stress_mpa", []), np.float64)
        tol = np.eye(len(CURVE_FRACTIONS)) * self.options.curve_tolerance ** 2 * len(CURVE_FRACTIONS)
        lab = 0.0 if self._lab_sd is None else np.diag(self._lab_sd ** 2)
        if per.ndim != 2 or per.shape[0] < 2 or not np.all(per > 0):
            return tol + lab
        cov = np.cov(np.log(per), rowvar=False, ddof=1) / per.shape[0]
        cov = 0.5 * (cov + np.diag(np.diag(cov)))
        return (cov if np.all(np.diag(cov) > 0) else tol) + lab

    def _report(self, out_dir, final, state: FitState, wall, uncertainty: dict | None = None):

        s = final.summary
        t = self.targets
        history = state.history
        unreachable = self.unreachable(state.reachable)
        metrics = {}
        for key in METRICS:
            target = getattr(t, key)
            achieved = self.achieved(s, key)
            entry = {"target": target, "achieved": achieved,
                     "relative_error": None if target is None else achieved / target - 1.0,
                     "tolerance": None if target is None else _tolerance(t, key)}
            if key == "young_gpa":
                entry["kind"] = t.young_kind  # the modulus fitted and reported: tangent or secant
            spread = self.seed_spread(s, key)
            if spread is not None:  # achieved is the mean over the seeds; how far the seeds scatter about it
                entry["seed_spread"] = spread
                entry["standard_error"] = spread / math.sqrt(len(s["seeds"]))
                if target is not None:
                    noisy = seeds_for_tolerance(spread, len(s["seeds"]), achieved, entry["tolerance"])
                    if noisy is not None:
                        entry["seed_noise"] = noisy
            if key in unreachable and key in TENSILE:
                entry.update(self._tension_reach_entry(key, unreachable[key], best_check(state.checks)["values"], s,
                                                       state.checks))
            elif key in unreachable:
                entry["reachable_range"] = unreachable[key]
                entry["status"] = (f"unreachable: this specimen's beam network gives {unreachable[key][0]:.3f} to "
                                   f"{unreachable[key][1]:.3f} over diameter ratios {DIAMETER_RATIO_RANGE[0]:.3f} to "
                                   f"{DIAMETER_RATIO_RANGE[1]:.3f}; the nearest end is kept and the other targets fitted")
            elif key in self.unfitted_targets():
                entry["status"] = (f"not fitted: {self.unfitted_targets()[key]} is not among the fitted parameters "
                                   f"(--fit); reported, not judged")
            elif target is not None:
                entry["status"] = "within tolerance" if abs(entry["relative_error"]) <= entry["tolerance"] else "outside tolerance"
            if key == self.tension_key and self.tension_slope is not None:  # as the tension stage measured it
                entry[f"d_log_{key.removesuffix('_mpa')}_d_log_strain_threshold"] = self.tension_slope
                if self.tension_ucs_slope is not None:
                    entry["d_log_ucs_d_log_strain_threshold"] = self.tension_ucs_slope
            if key in JUDGED_ONLY and target is not None:
                entry["fitted_by"] = ("the Gauss-Newton stage only (summary targets; E_b leaves it unchanged, the "
                                      "scaling stage sets the angle threshold by UCS, the gradient loss has no term "
                                      "for it); it enters the Laplace covariance through its sensitivity row")
                if uncertainty is not None:  # how the fitted parameters move it, at the returned point
                    row = uncertainty["matrix"][uncertainty["features"].index(key)]
                    entry["d_log_d_log_parameter"] = dict(zip(uncertainty["parameters"], row))
            metrics[key] = entry
        for key in self.not_fitted:
            metrics[key] = {"target": getattr(t, key), "achieved": None, "relative_error": None,
                            "tolerance": _tolerance(t, key),
                            "status": "not fitted: the fit runs UCS tests only (bpmjax brazilian measures it)"}
        best = best_check(state.checks)
        missed = [k for k in self._judged(state.reachable) if metrics[k]["status"] != "within tolerance"]
        curve = None
        if self.curve_judged:
            grid, lab, peak = self._lab
            rms = s.get("curve_rms_fraction", math.nan)
            met = rms <= self.options.curve_tolerance
            curve = {"rms_misfit_fraction": rms, "rms_misfit_mpa": rms * peak, "tolerance": self.options.curve_tolerance,
                     "status": "within tolerance" if met else "outside tolerance",
                     "lab_peak_mpa": peak, "strain_fractions_of_lab_peak": list(CURVE_FRACTIONS),
                     "strain": [float(e) for e in grid], "lab_stress_mpa": [float(v) for v in lab],
                     "simulated_stress_mpa": s.get("curve_stress_mpa"),
                     "what": ("the mean simulated stress at these strains of the lab's rising branch (the metrics' strain "
                              "measure); RMS misfit over the lab's peak stress; met when at most the tolerance")}
            if not met:
                missed.append("curve")
        if not s["quasi_static"]:
            status = (f"failed: the best check is not quasi-static (platen stresses differ by "
                      f"{s['quasi_static_error'] * 100:.1f} %) after {QS_RETRIES} slower runs")
        elif missed:
            status = f"failed: outside tolerance: {', '.join(missed)} (best of {len(state.checks)} hard checks: {best['source']})"
            unfitted = [k for k in missed if k in JUDGED_ONLY]
            if unfitted:
                status += (f" ({', '.join(unfitted)}: only the Gauss-Newton stage fits it" +
                           (")" if self.stage3() == "gauss-newton" else "; this fit used the gradient stage)"))
        else:
            status = "converged: every reachable target within tolerance"
            if unreachable:
                status += f" ({', '.join(unreachable)} unreachable)"
            not_fitted = self.not_fitted + list(self.unfitted_targets())
            if not_fitted:
                status += f" ({', '.join(not_fitted)} not fitted)"
        if uncertainty is not None:
            loose = [n for n in uncertainty["parameters"] if not uncertainty["identifiable"][n]]
            if loose:
                status += f" ({', '.join(loose)} not identifiable by these targets)"
        summary = {
            "status": status,
            "metrics": metrics,
            "iterations": state.iteration,
            "simulations": state.simulations,
            "forward_equivalents": round(state.forward_equivalents, 2),
            "wall_seconds": wall,
            "converged": status.startswith("converged"),
            "best_check": best["source"],
            "checks": [{k: v for k, v in c.items() if k != "inputs"} for c in state.checks],
            **({"curve": curve} if curve is not None else {}),
            "platen_speed_factor": best["speed_factor"],
            # every hard check is the mean over these disorder seeds ([beams] seed of each realisation)
            "seeds": list(s.get("seeds", [int(self.base_config["beams"]["seed"])])),
            "scale_runs": state.scale_history,
            "hard_rerun": {k: s[k] for k in ("ucs_mpa", "young_gpa", "young_secant_gpa", "poisson", "peak_strain",
                                              "quasi_static_error", "quasi_static", "n_particles", "n_beams", "steps")},
            "platen_speed_m_s": final.setup.speed,
            "units": "ucs MPa, young GPa, strains as fractions",
        }
        units = {"youngs_modulus": "Pa", "strain_threshold": "1", "angle_threshold": "rad", "diameter_ratio": "1",
                 "weibull_modulus": "1"}
        params = {k: {"value": float(v), "unit": units[k], "fitted": k in self.options.fit,
                      "bounds": list(DIAMETER_RATIO_RANGE if k == "diameter_ratio" else BOUNDS[k])}
                  for k, v in state.values.items()}
        params["youngs_modulus"]["fitted"] = "youngs_modulus" in self.options.fit
        if uncertainty is not None:
            summary["sensitivity"] = uncertainty
            lab_scatter = bool(self.targets.spread) or self._lab_sd is not None
            noise_basis = ("its noise: the seeds' and the lab scatter given" if lab_scatter else
                           "its noise: the seeds' alone, no lab scatter given (no target's spread, not several curves): "
                           "a lower bound")
            for n in uncertainty["parameters"]:
                sd = uncertainty["sigma_log"][n]
                params[n]["identifiable"] = uncertainty["identifiable"][n]
                # +- 1 sd of the value (the log's sd, as a relative error and in the unit), or why none
                params[n]["sigma_relative"] = sd if uncertainty["identifiable"][n] else None
                params[n]["sigma"] = sd * params[n]["value"] if uncertainty["identifiable"][n] else None
                if uncertainty["identifiable"][n]:
                    # every sigma is local; measured on 242 spheres (bench_recovery): E, UCS, peak strain,
                    # sigma_ci/UCS and the lateral strain at the peak were met within 3 % with the strain threshold
                    # 10x the truth's, while the Laplace sd at the returned point was 26 %
                    params[n]["sigma_note"] = ("local (Laplace at the returned point): it cannot see another set of "
                                               "parameters that meets the targets as well; UCS figures alone were met "
                                               "within 3 % with the strain threshold 10x off (docs/calibration.md, "
                                               "Recovery); " + noise_basis)
                if not uncertainty["identifiable"][n]:
                    params[n]["fitted"] = (f"not identifiable: the targets {', '.join(uncertainty['targets'])} do not "
                                           f"determine it (see summary.json sensitivity.unidentified)")
        cfg = config_of(final.setup)  # the parameters, platen speed and time step of the final run, written out
        radii = np.asarray(final.setup.model.topology.radius, np.float64)
        # the particle size these parameters hold for: bpmjax ucs warns on a specimen of another size
        # and the specimen size (UCS moves with it at a few spheres across: bench_resolution)
        cfg.sections["calibration"] = {"mean_radius_m": float(np.mean(radii)), "n_spheres": int(len(radii)),
                                       "diameter_m": float(final.setup.diameter), "height_m": float(final.setup.height)}
        spec_path = os.path.join(out_dir, "specimen.h5")
        if self.specimen is not None:
            write_specimen(spec_path, self.specimen)
            cfg["specimen"]["file"] = "specimen.h5"
        with open(os.path.join(out_dir, "calibrated.toml"), "w") as fh:
            fh.write("# written by bpmjax-calibrate fit; rerun with: bpmjax ucs --config calibrated.toml --out DIR\n")
            fh.write(config_toml(cfg))
        for name, obj in (("params.json", params), ("summary.json", summary)):
            write_json(os.path.join(out_dir, name), obj)  # strict JSON: a figure that is not defined is null
        # written even with no gradient iteration (the scaling stage met every target): header only
        keys = list(dict.fromkeys(k for row in history for k in row)) or list(HISTORY_COLUMNS)
        with open(os.path.join(out_dir, "history.csv"), "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(history)
        try:
            self._plot(out_dir, final, history, state.checks, status)
        except ImportError:
            pass
        return summary, params, final

    def _tension_reach_entry(self, key: str, reach: list, values: dict, summary: dict, checks=()) -> dict:
        """The report's fields of a tensile target found out of reach (``_tension_reach``; ``reach`` its
        [lowest, None] at the UCS target): the figure achieved at the returned point ``values`` (its tensile check as
        recorded, where it ran there; else the final ``summary``'s, null without one), the reach and why, and the
        probe's point among ``checks`` (``nearest_reachable``: the thresholds that bring T nearest the target, and
        their UCS check's figures).

        The probe's point is reported, not returned.  Tried in session 20 on the main job: sent there (the strain
        threshold by secant steps for the UCS target, each check quasi-static), every UCS check's platen stresses
        differed by 5.7-8.3 %, and slower platens (x0.13-x0.44 of the speed) did not lower it (a static offset, the
        brittle failure with the bending term off), so no check there passed the UCS scene's quasi-static test and the
        fit ran past 7 minutes without an answer."""
        sym = TENSILE_SYMBOLS[key]
        target, ucs_t = getattr(self.targets, key), self.scale_targets()[1]
        lowest = reach[0]
        rec = self._runs.get(_run_key("tension", values))
        achieved = rec["summary"][key] if rec is not None else summary.get(key)
        probe = [c for c in checks if c["source"].startswith(REACH_PROBE_SOURCE)]
        nearest = None
        if probe:
            c = probe[-1]
            got = c["achieved"]
            # its other figures too: on the main job E fell to 33 GPa and Poisson's ratio rose to 0.42 there (beams
            # breaking on the strain term alone before half the peak, where E and Poisson's ratio are taken)
            nearest = {"strain_threshold": c["values"]["strain_threshold"], "angle_threshold": c["values"]["angle_threshold"],
                       key: got.get(key), "ucs_mpa": got["ucs_mpa"], "young_gpa": got.get("young_gpa"),
                       "poisson": got.get("poisson"),
                       "quasi_static": c["quasi_static"], "quasi_static_error": c["quasi_static_error"],
                       "what": f"the reach probe's thresholds (E_b and the diameter ratio as returned): the {sym} nearest the "
                               f"target this model gives at about the UCS target, with its UCS check's figures (E of the "
                               f"target's kind, GPa); not returned: the point returned meets the other targets, and this "
                               f"one's UCS check is " + ("" if c["quasi_static"] else "not ") + "quasi-static (platen "
                               f"stresses within {c['quasi_static_error'] * 100:.1f} %)"}
        return {"achieved": achieved, "relative_error": None if achieved is None else achieved / target - 1.0,
                **({"nearest_reachable": nearest} if nearest is not None else {}),
                "reachable_range": [lowest, None], "reachable_ucs_over_tension_max": ucs_t / lowest,
                "target_ucs_over_tension": ucs_t / target,
                "status": (f"unreachable: at the UCS target ({ucs_t:g} MPa) this specimen's beam network gives a {sym} of "
                           f"about {lowest:.1f} MPa or more (its UCS / {sym} is {ucs_t / lowest:.2f} with the bending term "
                           f"off, about the most it gives, against the targets' {ucs_t / target:.1f}): a bonded-particle model's "
                           f"tensile strength is too high against its UCS (docs/tension.md); the point meeting the "
                           f"other targets is kept" + ("" if achieved is None else f" ({sym} {achieved:.1f} MPa there)")
                           + ("" if nearest is None or nearest.get(key) is None else
                              f"; the nearest this model gets: {sym} {nearest[key]:.1f} MPa at UCS {nearest['ucs_mpa']:.1f} "
                              f"MPa with strain_threshold {nearest['strain_threshold']:.4g} and angle_threshold "
                              f"{nearest['angle_threshold']:.4g}, where E is {_fmt(nearest['young_gpa'], '.1f')} GPa and "
                              f"Poisson's ratio {_fmt(nearest['poisson'], '.3f')} (nearest_reachable)"))}

    def _plot(self, out_dir, final, history, checks, status):
        fig, ax = subplots(1, 2, figsize=(12, 4.6))
        c = final.curve
        best = best_check(checks)
        seeds = final.summary.get("seeds", [])
        what = f"mean of {len(seeds)} seeds" if len(seeds) > 1 else "one seed"
        gauge = self.base_config["loading"]["strain_measure"] == "gauge"
        x = np.asarray(metric_strain(self.base_config, c)) * 100
        sig = np.asarray(c["axial_stress_MPa"])
        pre = slice(0, int(np.argmax(sig)) + 1 if len(sig) else 0)  # after the peak the gauge unloads: drawn thin
        line, = ax[0].plot(x[pre], sig[pre], label=f"simulated, {what}: best check ({best['source']})")
        ax[0].plot(x[pre.stop - 1:], sig[pre.stop - 1:], lw=0.6, alpha=0.6, color=line.get_color())
        if "axial_stress_sd_MPa" in c:
            sd = np.asarray(c["axial_stress_sd_MPa"])[pre]
            ax[0].fill_between(x[pre], sig[pre] - sd, sig[pre] + sd,
                               color=line.get_color(), alpha=0.25, lw=0, label="± 1 standard deviation over the seeds")
        s = final.summary
        if math.isfinite(s.get("ucs_mpa", math.nan)) and math.isfinite(s.get("peak_strain", math.nan)):
            sp = s.get("seed_spread", {})
            ax[0].errorbar([s["peak_strain"] * 100], [s["ucs_mpa"]], xerr=[sp.get("peak_strain", 0.0) * 100],
                           yerr=[sp.get("ucs_mpa", 0.0)], fmt="o", ms=4, capsize=3, color=line.get_color(), zorder=5,
                           label=f"the seeds' peaks: mean ± sd (UCS {s['ucs_mpa']:.1f} MPa; the mean curve peaks lower)")
        band = getattr(self, "_band", None)
        if band is not None and len(band["stress"]):
            k = int(np.argmax(band["stress"])) + 1
            ax[0].fill_between(band["strain"][:k] * 100, (band["stress"] - band["sd"])[:k], (band["stress"] + band["sd"])[:k],
                               facecolor="none", edgecolor="C3", hatch="///", lw=0,
                               label="± 1 sd predicted by the parameters' uncertainty (Laplace)")
        if self.curve is not None:
            ax[0].plot(self.curve.axial_strain * 100, self.curve.axial_stress_mpa, "k--", label="lab curve")
        t = self.targets
        if t.ucs_mpa:
            ax[0].axhline(t.ucs_mpa, color="gray", ls=":", label=f"target UCS {t.ucs_mpa:g} MPa")
        if t.young_gpa:
            e = np.linspace(0, self.peak_target, 10)
            ax[0].plot(e * 100, t.young_gpa * 1e3 * e, ":", color="C2", label=f"target E {t.young_gpa:g} GPa ({t.young_kind})")
        ax[0].set_xlabel("gauge axial strain, central half (%)" if gauge else "axial strain, platen travel (%)")
        ax[0].set_ylabel("axial stress (MPa)")
        ax[0].legend(fontsize=8, loc="lower right")  # the curves rise from the lower left
        # every hard check: each judged target's error in units of its tolerance (the band is +-1)
        judged = [k for k in METRICS if getattr(t, k) is not None]
        xs = np.arange(1, len(checks) + 1)
        qs = np.array([ch["quasi_static"] for ch in checks])
        run = np.array([ch.get("verified", True) for ch in checks])  # False: predicted by similarity, not run
        judged = [k for k in judged if k in METRICS]  # targets of other tests (not fitted) have no figures here
        out_of_reach = self.unreachable()
        for j, key in enumerate(judged):
            err = np.array([(ch["achieved"][key] / getattr(t, key) - 1.0) / _tolerance(t, key) for ch in checks])
            ax[1].plot(xs, err, "-", color=f"C{j}", label=PLOT_LABELS[key] + (" (unreachable)" if key in out_of_reach else ""))
            ax[1].plot(xs[qs & run], err[qs & run], "o", color=f"C{j}")
            ax[1].plot(xs[~qs & run], err[~qs & run], "o", mfc="none", color=f"C{j}")
            ax[1].plot(xs[~run], err[~run], "x", color=f"C{j}")
        if self.curve_judged:  # the lab curve: its RMS misfit in units of the tolerance (one-sided: >= 0)
            err = np.array([ch["achieved"].get("curve_rms_fraction", math.nan) for ch in checks]) / self.options.curve_tolerance
            ax[1].plot(xs, err, "-", color="k", label="lab curve (RMS misfit)")
            ax[1].plot(xs[run], err[run], "o", color="k")
            ax[1].plot(xs[~run], err[~run], "x", color="k")
        if not qs.all():
            ax[1].plot([], [], "o", mfc="none", color="0.3", label="not quasi-static (cannot be returned)")
        if not run.all():
            ax[1].plot([], [], "x", color="0.3", label="predicted by similarity (E_b x E_t/E), not run")
        ax[1].axhspan(-1, 1, color="0.9", label="within tolerance")
        k = checks.index(best) + 1
        ax[1].axvline(k, color="k", lw=0.8, ls="--", label="returned (best)")
        def tick(source):
            base = (source.replace("scale run ", "s").replace("iteration ", "it").replace("tension run ", "t")
                    .replace(REACH_PROBE_SOURCE, "reach").split(",")[0].split(":")[0])
            return base + ("E" if "E_b" in source else "")

        ax[1].set_xticks(xs, [tick(ch["source"]) for ch in checks], fontsize=7)
        ax[1].set_xlabel("hard check (s: scaling, t: tension, it: gradient iteration; E: E_b x E_t/E by similarity)")
        ax[1].set_ylabel("(achieved / target - 1) / tolerance")
        ax[1].set_yscale("symlog", linthresh=1.0)
        ax[1].set_yticks([-100, -10, -1, 0, 1, 10, 100], ["-100", "-10", "-1", "0", "1", "10", "100"])
        ax[1].legend(fontsize=8)
        fig.suptitle(status, fontsize=9, color="C2" if status.startswith("converged") else "C3")
        save_figure(fig, os.path.join(out_dir, "fit.png"))
