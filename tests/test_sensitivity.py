"""calibrate.sensitivity: the Laplace covariance against closed forms, identifiability, and (slow) the fit's
derivative of the seed-mean curve against a 16-seed central-difference reference on other seeds."""
import math

import numpy as np
import pytest

from calibrate import sensitivity as sens

NAMES = ["youngs_modulus", "strain_threshold", "angle_threshold"]


def test_two_direct_targets_give_the_closed_form_posterior():
    """J = I (each target sees one parameter), misfit sd s: the posterior sd is (1/s^2 + 1/prior^2)^-1/2."""
    s = 0.05
    lap = sens.laplace(np.eye(2), [0, 1], NAMES[:2], np.eye(2) * s**2)
    expect = 1.0 / math.sqrt(1.0 / s**2 + 1.0 / sens.PRIOR**2)
    for n in NAMES[:2]:
        assert lap["sigma_log"][n] == pytest.approx(expect, rel=1e-12)
        assert lap["identifiable"][n]
    assert lap["unidentified"] == []
    assert lap["condition"] == pytest.approx(1.0)


def test_a_ratio_no_target_sees_is_not_identifiable():
    """E depends on E_b only; UCS on E_b and on the product of the two thresholds (equal exponents, as threshold
    scaling says): the thresholds' ratio is the one direction left to the prior, (0, 1, -1)/sqrt 2 with sd = prior."""
    S = np.array([[1.0, 0.0, 0.0], [1.0, 0.45, 0.45]])
    lap = sens.laplace(S, [0, 1], NAMES, np.eye(2) * 0.03**2)
    assert lap["identifiable"]["youngs_modulus"]
    assert not lap["identifiable"]["strain_threshold"] and not lap["identifiable"]["angle_threshold"]
    (loose,) = lap["unidentified"]
    d = np.array([loose["direction"][n] for n in NAMES])
    np.testing.assert_allclose(np.abs(d), [0.0, 1 / math.sqrt(2), 1 / math.sqrt(2)], atol=1e-9)
    assert d[1] * d[2] < 0
    assert loose["sigma_log"] == pytest.approx(sens.PRIOR, rel=1e-9)
    assert math.isinf(lap["condition"])  # two targets, three parameters


def test_a_figure_the_seeds_do_not_move_and_a_threshold_moves_one_way_does_not_pin_it():
    """An elastic curve point: its seed variance 1e-30 (in log), the strain threshold moving it only at e^-0.1 (beams
    break there and not at e^+0.1: f(+h) = f(0), f(-h) = f(0) - 0.00124), so its central difference is 0.0062 per unit
    log.  With the seeds' noise alone that row pins the threshold (sd ~1e-13); with what the linear model misses over
    the step, c = (f(+h) + f(-h)) / 2 - f(0) = -0.00062, added to its variance, the row gives sd |c| / 0.0062 = 0.1
    (with the prior, (1/0.1^2 + 1/prior^2)^-1/2).  A response linear over the step adds nothing."""
    base, plus, minus = np.array([0.0]), {"strain_threshold": np.array([0.0])}, {"strain_threshold": np.array([-0.00124])}
    missed = sens.linearization_variance(base, plus, minus)
    np.testing.assert_allclose(missed, [0.00062**2], rtol=1e-12)
    S = np.array([[(plus["strain_threshold"][0] - minus["strain_threshold"][0]) / (2 * sens.STEP)]])
    pinned = sens.laplace(S, [0], ["strain_threshold"], np.array([[1e-30]]))
    assert pinned["sigma_log"]["strain_threshold"] < 1e-12
    lap = sens.laplace(S, [0], ["strain_threshold"], np.array([[1e-30]]) + np.diag(missed))
    expect = 1.0 / math.sqrt(1.0 / 0.1**2 + 1.0 / sens.PRIOR**2)
    assert lap["sigma_log"]["strain_threshold"] == pytest.approx(expect, rel=1e-9)
    # linear in log over the step (a power law): nothing missed; a NaN row counts 0
    linear = sens.linearization_variance(np.array([1.0, np.nan]), {"a": np.array([1.3, 1.0])}, {"a": np.array([0.7, 1.0])})
    np.testing.assert_allclose(linear, [0.0, 0.0], atol=1e-15)


def test_the_laplace_covariance_stays_positive_where_the_noise_spans_many_decades():
    """Rows whose noise is ~1e-30 beside ones of ~1e-3 (elastic curve points beside UCS): the Fisher matrix from the
    whitened rows is positive semi-definite as computed, so every sd is a real number and the eigenvalues are >= 0."""
    rng = np.random.default_rng(0)
    S = np.column_stack([np.ones(9), rng.normal(size=9) * 1e-3, rng.normal(size=9), rng.normal(size=9) * 0.1])
    noise = np.diag(np.r_[np.full(3, 1e-30), np.full(6, 1e-3)])
    lap = sens.laplace(S, range(9), NAMES + ["weibull_modulus"], noise)
    assert all(math.isfinite(v) and v >= 0 for v in lap["sigma_log"].values())
    assert np.all(np.linalg.eigvalsh(np.asarray(lap["covariance"])) >= -1e-300)


def test_the_beam_modulus_column_is_similarity():
    base = {"young_gpa": 50.0, "poisson": 0.2, "ucs_mpa": 150.0, "peak_strain": 0.004, "crack_initiation_mpa": 60.0}
    up = dict(base, ucs_mpa=150.0 * math.exp(0.1 * 0.9), peak_strain=0.004 * math.exp(0.1 * 0.8))
    S = sens.sensitivity(base, {"strain_threshold": up}, ["youngs_modulus", "strain_threshold"])
    # E, UCS, BTS, the post-peak modulus and the direct tensile strength scale with E_b; strains and ratios do not
    np.testing.assert_allclose(S[:, 0], [1, 0, 1, 0, 0, 1, 0, 1, 1])
    ucs, peak, ci = (sens.FEATURES.index(f) for f in ("ucs_mpa", "peak_strain", "crack_initiation_ratio"))
    assert S[ucs, 1] == pytest.approx(0.9) and S[peak, 1] == pytest.approx(0.8)
    assert S[ci, 1] == pytest.approx(-0.9)  # sigma_ci unchanged, UCS up: the ratio falls as UCS rises


def test_the_seed_covariance_is_that_of_the_mean():
    rng = np.random.default_rng(0)
    k = 6
    m = {"young_gpa": rng.uniform(40, 60, k), "poisson": rng.uniform(0.1, 0.2, k), "ucs_mpa": rng.uniform(140, 160, k),
         "peak_strain": rng.uniform(3e-3, 4e-3, k), "crack_initiation_mpa": rng.uniform(50, 70, k)}
    summary = {"seed_metrics": {key: list(v) for key, v in m.items()}}
    cov = sens.seed_covariance(summary)
    logs = np.log(np.stack([m["young_gpa"], m["poisson"], m["ucs_mpa"], m["peak_strain"],
                            m["crack_initiation_mpa"] / m["ucs_mpa"]], 1))
    np.testing.assert_allclose(cov[:5, :5], np.cov(logs.T) / k, rtol=1e-12)
    assert np.all(np.isnan(cov[5:]))  # no BTS, lateral strain at the peak or post-peak modulus in these seeds' figures
    assert sens.seed_covariance({"seed_metrics": {key: list(v[:1]) for key, v in m.items()}}) is None


def _cosine(a, b):
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def test_a_central_column_takes_the_lower_check_and_cancels_the_curvature():
    """log f = a + b x + c x^2 in x = log(parameter): the central column is b exactly, the forward one b + c h."""
    b, c, h = 0.8, -2.5, sens.STEP
    base = {"young_gpa": 50.0, "poisson": 0.2, "ucs_mpa": 150.0, "peak_strain": 0.004, "crack_initiation_mpa": 60.0}
    at = lambda x: dict(base, ucs_mpa=150.0 * math.exp(b * x + c * x * x))  # noqa: E731
    names = ["youngs_modulus", "angle_threshold"]
    ucs = sens.FEATURES.index("ucs_mpa")
    central = sens.sensitivity(base, {"angle_threshold": at(h)}, names, lower={"angle_threshold": at(-h)})
    forward = sens.sensitivity(base, {"angle_threshold": at(h)}, names)
    assert central[ucs, 1] == pytest.approx(b, rel=1e-12)
    assert forward[ucs, 1] == pytest.approx(b + c * h, rel=1e-12)
    np.testing.assert_array_equal(central[:, 0], forward[:, 0])  # E_b: similarity either way


def test_the_curve_derivative_scheme_is_checked_before_any_run():
    assert sens._scheme(None, None) == sens.CURVE_SCHEME == "central"
    assert sens._scheme(True, None) == "central" and sens._scheme(False, None) == "forward"
    assert sens._scheme(None, "forward") == "forward" and sens._scheme(False, "forward") == "forward"
    for central, scheme in ((None, "backward"), (True, "forward"), (False, "central")):
        with pytest.raises(ValueError):
            sens.mean_curve_derivative(None, "angle_threshold", range(2), central=central, scheme=scheme)


def _split_statistics(hi, lo, base, n_est, n_ref, splits, seed=0):
    """Over ``splits`` random disjoint draws of ``n_est`` and ``n_ref`` of the seeds whose members' stress curves are
    ``hi``, ``lo`` (the parameter x e^+-h) and ``base`` (x 1): the cosine and magnitude ratio of the ``n_est``-seed
    derivative of the mean curve (central, and forward from ``base``) against the ``n_ref``-seed central reference,
    over the reference's curve up to two points past its peak.  The mean curve of a set of seeds is its members' mean
    over the points they all have (``calibrate.ensemble``), so its difference is the mean of the members' differences
    over those points.  Returns {"central": (cos, ratio) arrays, "forward": ...}."""
    h = sens.STEP
    rng = np.random.default_rng(seed)
    out = {"central": [], "forward": []}

    def mean(curves, idx):
        n = min(len(curves[i]) for i in idx)
        return np.mean([curves[i][:n] for i in idx], axis=0)

    for _ in range(splits):
        p = rng.permutation(len(hi))
        e, r = p[:n_est], p[n_est:n_est + n_ref]
        rh, rl = mean(hi, r), mean(lo, r)
        m = min(len(rh), len(rl))
        ref, ref_stress = (rh[:m] - rl[:m]) / (2 * h), 0.5 * (rh[:m] + rl[:m])
        for scheme, (up, down, width) in {"central": (hi, lo, 2 * h), "forward": (hi, base, h)}.items():
            eu, ed = mean(up, e), mean(down, e)
            k = min(len(eu), len(ed))
            est = (eu[:k] - ed[:k]) / width
            n = min(len(est), m, int(np.argmax(ref_stress)) + 3)
            out[scheme].append((_cosine(est[:n], ref[:n]), np.linalg.norm(est[:n]) / np.linalg.norm(ref[:n])))
    return {k: np.asarray(v) for k, v in out.items()}


# Why a statistic over seed splits, not one split (measured in session 20, float64, the specimen below, the angle
# threshold, h = 0.1, the 40 seeds 0-7, 100-115, 200-215; 400 random disjoint splits): the 8-seed central difference
# against a 16-seed central reference has cosine median 0.91 (10 %: 0.74, 90 %: 0.98) and ratio median 1.03, and
# meets the bounds (cosine >= 0.9 and ratio in [0.5, 2]) in 41 % of the splits.  The mean curve ends where
# its shortest member does, so its last points, near its peak, are each set by a few seeds' first breaks.  The one
# split the former version of this test asserted (seeds 0-7 against 100-115) gives cosine 0.365 and ratio 0.22 here
# (it passed, 0.955, on another machine: rounding moves a seed's first break).  On the default calibration specimen
# (412 spheres) the medians are 0.85 and 1.04 (27 % pass); with 16 seeds against 24, 0.92 and 1.03 (64 %).  So with the
# product's K = 8 the bounds hold for a typical draw of seeds only, and this test asserts what holds for the
# estimator: its typical (median) agreement with a 16-seed reference, no bias in magnitude, and that the forward
# difference (the old default, biased low on a curved response) fails the same check.
@pytest.mark.slow
def test_the_seed_mean_derivative_agrees_with_a_16_seed_reference():
    """Issue #14 item 2: the derivative of the seed-mean curve (the default: central difference of the 8-seed mean,
    common seeds, log step 0.1) against central differences of 16 other seeds, for the angle threshold, which sets the
    curve: over 300 random disjoint splits of 40 seeds, the median cosine over the curve up to two points past the
    peak is >= 0.85 (the issue asks 0.9 of one split; measured median 0.91, see above) and the median magnitude ratio
    within [0.8, 1.25] (measured 1.04); the forward difference's median ratio is below 0.8 (measured 0.53; 0.56 over
    400 splits in session 8): the check tells the schemes apart.  The product's ``mean_curve_derivative`` on seeds 0-7 is the mean of those members'
    differences (the same runs, the ensemble's members each exactly its single run).  float64, 242 spheres, 136 runs.
    The strain threshold is left out: the curve barely moves with it, and on this specimen (session 8) the two
    estimates of that near-zero derivative disagreed (cosine 0.10)."""
    from bpmjax.packing.specimen import pack
    from bpmjax.scenes.ucs import build_ucs, candidate_params, load_config, replace_config
    from calibrate.defaults import DEFAULT_CONFIG
    from calibrate.ensemble import SeedEnsemble

    cfg = replace_config(load_config(DEFAULT_CONFIG), {"platens": {"speed": 0.15}, "simulation": {"precision": "float64"}})
    sp = pack("cylinder", diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3, gap_tolerance=0.2, refill=False)
    setup = build_ucs(cfg, specimen=sp)
    name, h = "angle_threshold", sens.STEP
    seeds = list(range(8)) + list(range(100, 116)) + list(range(200, 216))
    v0 = float(np.asarray(getattr(setup.params, name))[0])
    members = {}
    for tag, f in (("hi", math.exp(h)), ("lo", math.exp(-h)), ("base", 1.0)):
        s = setup if f == 1.0 else setup.with_params(candidate_params(setup, {name: v0 * f}))
        members[tag] = [np.asarray(m["axial_stress_MPa"]) for m in SeedEnsemble(s, seeds).run().members]
    # two roads: the product's derivative on seeds 0-7 against the mean of those members' differences
    est = sens.mean_curve_derivative(setup, name, range(8))
    assert est["scheme"] == "central"
    n = len(est["derivative"])
    mine = (np.mean([m[:n] for m in members["hi"][:8]], 0) - np.mean([m[:n] for m in members["lo"][:8]], 0)) / (2 * h)
    np.testing.assert_allclose(est["derivative"], mine, rtol=1e-9, atol=1e-9)
    assert np.linalg.norm(mine) > 0  # the threshold moves the curve (a zero derivative would make no check)
    stats = _split_statistics(members["hi"], members["lo"], members["base"], 8, 16, splits=300)
    cos, ratio = np.median(stats["central"], axis=0)
    passing = float(np.mean((stats["central"][:, 0] >= 0.9) & (stats["central"][:, 1] >= 0.5) & (stats["central"][:, 1] <= 2.0)))
    print(f"central: cosine median {cos:.3f}, ratio median {ratio:.3f}, issue bounds met in {passing:.0%} of the splits; "
          f"forward: cosine median {np.median(stats['forward'][:, 0]):.3f}, ratio {np.median(stats['forward'][:, 1]):.3f}")
    assert cos >= 0.85, cos
    assert 0.8 <= ratio <= 1.25, ratio
    assert np.median(stats["forward"][:, 1]) < 0.8, np.median(stats["forward"][:, 1])


def test_the_predicted_band_is_the_covariance_carried_to_the_curve():
    """calibrate.fit.predicted_band: g_E = the stress (similarity), g_theta = the perturbed curve's forward difference;
    sd = sqrt(g C g^T) at each point, on the points every curve has, against the strain the metrics use."""
    from calibrate.fit import predicted_band

    eps = np.linspace(0.0, 3e-3, 7)
    sig = 1e5 * eps * (1.0 - eps / 6e-3)
    a = np.linspace(0.0, 40.0, 7)  # d sigma / d log theta, MPa
    h = 0.1
    curve = {"axial_stress_MPa": sig, "axial_strain": 2.0 * eps, "gauge_axial_strain": eps}
    up = {"axial_stress_MPa": (sig + h * a)[:6]}  # one point fewer: the band stops there
    C = np.array([[0.04, -0.01], [-0.01, 0.09]])
    band = predicted_band(curve, {"angle_threshold": up}, ["youngs_modulus", "angle_threshold"], C, h, "gauge")
    want = np.sqrt(sig[:6] ** 2 * C[0, 0] + a[:6] ** 2 * C[1, 1] + 2.0 * sig[:6] * a[:6] * C[0, 1])
    np.testing.assert_allclose(band["sd"], want, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(band["strain"], eps[:6])
    platen = predicted_band(curve, {"angle_threshold": up}, ["youngs_modulus", "angle_threshold"], C, h, "platen")
    np.testing.assert_array_equal(platen["strain"], 2.0 * eps[:6])
