"""What the targets determine: the sensitivity matrix of the seed-mean features and the Laplace covariance.

The derivative (issue #14 item 2, chosen by measurement): the straight-through derivative of the hard
run explodes at the first broken beam (1e5-1e79 against a finite-difference reference of ~470 MPa per
unit log threshold, see docs/calibration.md), and a single seed's finite difference is noise (cosine
0.60-0.96 to a 7-seed one).  What is right is the derivative of the model itself, the mean over the
fit's disorder seeds: a difference in log parameter of the seed ensemble (``calibrate.ensemble``) with
the same seeds at every point (common random numbers: the seed noise cancels in the difference),
``h`` = 0.1 (a 10 % step).  Central differences (+-h) are the default of ``mean_curve_derivative``:
the seed-mean response is strongly curved in the threshold (breakage grows fast as the threshold falls),
so a forward difference is biased low (measured on the test's 242-sphere specimen, float64, the angle
threshold, 400 random disjoint splits of 40 seeds: the 8-seed forward difference's magnitude is a median
0.56x a 16-seed central reference's, cosine median 0.74; the 8-seed central one 0.96x, cosine 0.90, which is
what seed noise alone leaves, see docs/calibration.md) and, standing alone, costs the same two ensembles.
``sensitivity`` takes the checks at e^-h too (``lower``) for a central column (bias of d log UCS / d log
theta_th, 8 seeds: -0.002 against -0.138 forward; rms error 0.17 against 0.30), at the price of one more
K-seed check per parameter; without ``lower`` it is the forward difference the fit uses.  The beam
modulus needs no run: by similarity (exact) every stress scales with E_b and no strain moves, so its
column is 1 for E and UCS and 0 for strains, ratios and Poisson's ratio.

Features (rows, logs): E (the target's kind), Poisson's ratio, UCS, peak strain, the crack
initiation ratio sigma_ci / UCS, (when the fit runs the Brazilian check) BTS, the lateral strain at the peak
(its magnitude) and the post-peak modulus.  ``S[i, j] = d log f_i / d log p_j``.

Laplace / Gauss-Newton covariance of the log parameters: ``C = (J^T W J + I / prior^2)^-1`` over the
targeted rows, with ``W^-1`` the covariance of the target misfit: the seed covariance of the seed-mean
features (the members' covariance / K) plus the lab scatter of each target (its published spread,
when the targets give one).  ``prior`` (1: a factor e either way) only keeps ``C`` finite; a parameter
whose posterior standard deviation is more than half the prior's was not determined by the targets
(they shrank its uncertainty by less than half) and is reported *not identifiable*, never as fitted;
so is every direction of parameter space along which the same holds (e.g. the ratio of the two
thresholds when only E and UCS are targets).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_triangular

from bpmjax.scenes.ucs import candidate_params

from .ensemble import SeedEnsemble

FEATURES = ("young", "poisson", "ucs_mpa", "peak_strain", "crack_initiation_ratio", "bts_mpa", "peak_lateral_strain",
            "post_peak_modulus_gpa", "direct_tension_mpa")
#: the target (``SummaryTargets`` attribute) of each feature that has one
TARGET_OF = {"young": "young_gpa", "poisson": "poisson", "ucs_mpa": "ucs_mpa", "peak_strain": "peak_strain",
             "crack_initiation_ratio": "crack_initiation_ratio", "bts_mpa": "bts_mpa",
             "peak_lateral_strain": "peak_lateral_strain", "post_peak_modulus_gpa": "post_peak_modulus_gpa",
             "direct_tension_mpa": "direct_tension_mpa"}
#: the row of S of each target key
ROW = {TARGET_OF[f]: i for i, f in enumerate(FEATURES)}
#: features that scale with the beam modulus (stresses and moduli); the rest do not move with it
STRESSES = ("young", "ucs_mpa", "bts_mpa", "post_peak_modulus_gpa", "direct_tension_mpa")
STEP = 0.1  # log step of the differences (forward: +h; central: +-h)
SCHEMES = ("central", "forward")
CURVE_SCHEME = "central"  # the default of mean_curve_derivative (measured better, see the module docstring)
PRIOR = 1.0  # prior standard deviation of each log parameter (keeps C finite)
IDENTIFIED = 0.5  # posterior / prior standard deviation above which a parameter is not identifiable


def _values(summary: dict, young_key: str, per_seed: bool):
    """The features of a hard check's summary: (F,) of the means, or (K, F) of the seeds."""
    if per_seed:
        sm = summary.get("seed_metrics")
        if not sm:
            return None
        ucs = np.asarray(sm["ucs_mpa"], float)
        nan = np.full_like(ucs, np.nan)
        # the lateral strain at the peak is extension negative: its magnitude, so that its log is defined
        cols = [np.asarray(sm[young_key]), np.asarray(sm["poisson"]), ucs, np.asarray(sm["peak_strain"]),
                np.asarray(sm["crack_initiation_mpa"]) / ucs, np.asarray(sm.get("bts_mpa", nan)),
                -np.asarray(sm.get("peak_lateral_strain", nan), float), np.asarray(sm.get("post_peak_modulus_gpa", nan), float),
                np.asarray(sm.get("direct_tension_mpa", nan), float)]
        return np.stack(cols, axis=1)
    return np.array([summary[young_key], summary["poisson"], summary["ucs_mpa"], summary["peak_strain"],
                     summary["crack_initiation_mpa"] / summary["ucs_mpa"], summary.get("bts_mpa", math.nan),
                     -summary.get("peak_lateral_strain", math.nan), summary.get("post_peak_modulus_gpa", math.nan),
                     summary.get("direct_tension_mpa", math.nan)], float)


def features(summary: dict, young_key: str = "young_gpa") -> dict:
    """{feature: value} of a hard check (moduli GPa, UCS MPa, strains and ratios as fractions)."""
    return dict(zip(FEATURES, (float(v) for v in _values(summary, young_key, False))))


def _log(v):
    v = np.asarray(v, float)
    return np.where(v > 0, np.log(np.where(v > 0, v, 1.0)), np.nan)


def sensitivity(base: dict, perturbed: dict, names, young_key: str = "young_gpa", step: float = STEP,
                lower: dict | None = None) -> np.ndarray:
    """S (F, P): d log feature / d log parameter for ``names``; ``perturbed[name]`` is the summary of the check at
    that parameter times e^step (the same seeds as ``base``).  ``youngs_modulus`` needs none (similarity).
    ``lower[name]`` (optional), the check at e^-step: that column is the central difference
    (log f(+h) - log f(-h)) / 2h instead of the forward one (log f(+h) - log f(0)) / h; one more K-seed check per
    parameter (forward: one run of K seeds per parameter besides the base; central: two, the base unused)."""
    f0 = _log(_values(base, young_key, False))
    cols = []
    for name in names:
        if name == "youngs_modulus":
            cols.append(np.array([1.0 if f in STRESSES else 0.0 for f in FEATURES]))
        elif lower is not None and name in lower:
            cols.append((_log(_values(perturbed[name], young_key, False)) - _log(_values(lower[name], young_key, False)))
                        / (2.0 * step))
        else:
            cols.append((_log(_values(perturbed[name], young_key, False)) - f0) / step)
    return np.stack(cols, axis=1)


def linearization_variance(base_log: np.ndarray, plus_log: dict, minus_log: dict) -> np.ndarray:
    """(rows,) the variance a row's linear model misses over the difference step, to be added to its noise: the sum
    over the parameters differenced both ways (``plus_log[name]``, ``minus_log[name]``: the rows' logs at e^+-step;
    ``base_log`` at the point) of c^2, c = (f(+h) + f(-h)) / 2 - f(0), by which the central-difference line through
    f(0) misses the response at +-h.  A NaN is 0.  Why: a figure the seeds hardly move (an elastic curve point, its
    seed variance ~1e-30 in log) and that a threshold moves one way only (beams break at e^-0.1 and not at e^+0.1:
    found on the default specimen's recovery, d log / d log eps_th 0.006 there) would otherwise pin that threshold
    to 1e-14 in the Laplace covariance (16 seeds: eps_th +- 0.0 % with the truth 9.4 % off).  Counting the linear
    model's own error at the step (10 % of a parameter, the issue's recovery tolerance) is conservative where the
    response is smoothly curved."""
    out = np.zeros(np.shape(base_log))
    for name, plus in plus_log.items():
        if name in minus_log:
            c = 0.5 * (np.asarray(plus) + np.asarray(minus_log[name])) - np.asarray(base_log)
            out += np.where(np.isfinite(c), c, 0.0) ** 2
    return out


def feature_logs(summary: dict, young_key: str = "young_gpa") -> np.ndarray:
    """(F,) the logs of a check's features (``FEATURES``; NaN where not defined)."""
    return _log(_values(summary, young_key, False))


def seed_covariance(summary: dict, young_key: str = "young_gpa") -> np.ndarray | None:
    """(F, F) covariance of the seed-mean log features: the seeds' covariance / K (None with one seed)."""
    per = _values(summary, young_key, True)
    if per is None or per.shape[0] < 2:
        return None
    return np.cov(_log(per), rowvar=False, ddof=1) / per.shape[0]


def laplace(S: np.ndarray, rows, names, noise: np.ndarray, prior: float = PRIOR) -> dict:
    """The covariance of the log parameters from the targeted ``rows`` of ``S`` and their misfit covariance ``noise``
    (len(rows) square): {"covariance", "sigma_log" {name: sd}, "identifiable" {name: bool}, "unidentified"
    [{"direction" {name: weight}, "sigma_log"}], "condition"}."""
    rows = list(rows)
    J = S[rows][:, :]
    ok = np.all(np.isfinite(J), axis=1)
    J, noise = J[ok], noise[np.ix_(ok, ok)]
    P = len(names)
    if not np.all(np.isfinite(noise)):
        bad = [r for r, good in zip(np.asarray(rows)[ok], np.all(np.isfinite(noise), axis=1)) if not good]
        raise ValueError(f"the misfit covariance has non-finite entries in rows {bad} (of S's)")
    # whitened: noise = L L^T, white = L^-1 J, so J^T noise^-1 J = white^T white is positive semi-definite as computed
    # (J^T solve(noise, J) is not, to rounding, where the noise spans many decades: elastic curve points that the seeds
    # hardly move sit ~1e-12 beside a UCS's 1e-3)
    white = solve_triangular(np.linalg.cholesky(0.5 * (noise + noise.T)), J, lower=True) if len(J) else J
    fisher = white.T @ white if len(J) else np.zeros((P, P))
    cov = np.linalg.inv(fisher + np.eye(P) / prior**2)
    cov = 0.5 * (cov + cov.T)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    lam, vec = np.linalg.eigh(cov)
    lam = np.maximum(lam, 0.0)  # the inverse of a positive definite matrix: a negative eigenvalue is rounding
    unidentified = []
    for k in range(P):
        if math.sqrt(lam[k]) > IDENTIFIED * prior:
            v = vec[:, k] * np.sign(vec[np.argmax(np.abs(vec[:, k])), k])
            unidentified.append({"direction": {n: float(w) for n, w in zip(names, v)}, "sigma_log": float(math.sqrt(lam[k]))})
    sv = np.linalg.svd(white, compute_uv=False) if len(J) else np.zeros(0)
    sv = np.concatenate([sv, np.zeros(P - len(sv))])  # fewer targets than parameters: zero singular values
    return {"covariance": cov.tolist(), "sigma_log": {n: float(s) for n, s in zip(names, sd)},
            "identifiable": {n: bool(s <= IDENTIFIED * prior) for n, s in zip(names, sd)},
            "unidentified": unidentified,
            "singular_values": sv.tolist(),
            "condition": float(sv[0] / sv[-1]) if len(sv) and sv[-1] > 0 else float("inf")}


def _scheme(central, scheme) -> str:
    """The difference scheme of ``mean_curve_derivative`` from its ``central`` (old, bool) and ``scheme`` keywords."""
    if scheme is None:
        return CURVE_SCHEME if central is None else ("central" if central else "forward")
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}; got {scheme!r}")
    if central is not None and bool(central) != (scheme == "central"):
        raise ValueError(f"central={central!r} contradicts scheme={scheme!r}")
    return scheme


def mean_curve_derivative(setup, name: str, seeds, step: float = STEP, central: bool | None = None, threads=None, *,
                          scheme: str | None = None) -> dict:
    """d (mean stress, MPa) / d log ``name`` at every point of the seed-mean curve of ``setup`` (hard breakage): a
    ``scheme`` "central" (the default: the set-up's value times e^(+-step)) or "forward" (times e^step and 1)
    difference of the ensemble over ``seeds``, the same seeds at both points; either costs two ensembles of
    len(seeds) runs.  ``central`` (bool) is the older spelling of the scheme (True: central, False: forward).
    Returns {"axial_strain", "derivative", "stress" (the mean curve at the set-up's value, or the mean of the two for
    a central difference), "scheme"} on the points all the runs share."""
    scheme = _scheme(central, scheme)
    central = scheme == "central"
    v0 = float(np.asarray(getattr(setup.params, name))[0])

    def curve(factor):
        s = setup if factor == 1.0 else setup.with_params(candidate_params(setup, {name: v0 * factor}))
        return SeedEnsemble(s, seeds, threads).run().curve

    hi = curve(math.exp(step))
    lo = curve(math.exp(-step) if central else 1.0)
    n = min(len(hi["axial_stress_MPa"]), len(lo["axial_stress_MPa"]))
    d = (hi["axial_stress_MPa"][:n] - lo["axial_stress_MPa"][:n]) / ((2.0 if central else 1.0) * step)
    stress = 0.5 * (hi["axial_stress_MPa"][:n] + lo["axial_stress_MPa"][:n]) if central else lo["axial_stress_MPa"][:n]
    return {"axial_strain": lo["axial_strain"][:n], "derivative": d, "stress": stress, "scheme": scheme}
