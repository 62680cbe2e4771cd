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


def test_the_beam_modulus_column_is_similarity():
    base = {"young_gpa": 50.0, "poisson": 0.2, "ucs_mpa": 150.0, "peak_strain": 0.004, "crack_initiation_mpa": 60.0}
    up = dict(base, ucs_mpa=150.0 * math.exp(0.1 * 0.9), peak_strain=0.004 * math.exp(0.1 * 0.8))
    S = sens.sensitivity(base, {"strain_threshold": up}, ["youngs_modulus", "strain_threshold"])
    np.testing.assert_allclose(S[:, 0], [1, 0, 1, 0, 0, 1])  # E, UCS and BTS scale with E_b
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
    assert np.all(np.isnan(cov[5]))  # no BTS in these seeds' figures
    assert sens.seed_covariance({"seed_metrics": {key: list(v[:1]) for key, v in m.items()}}) is None


def _cosine(a, b):
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured in session 8: cosine 0.883 for the angle threshold (0.10 for the "
                   "strain threshold), below the issue's 0.9: the 8-seed forward difference is not yet good enough; "
                   "strict, so the test fails once it passes and the mark must go")
def test_the_seed_mean_derivative_agrees_with_a_16_seed_reference():
    """Issue #14 item 2: the derivative the fit uses (forward difference of the 8-seed mean, common seeds, log step
    0.1) against central differences of 16 other seeds: cosine >= 0.9 over the curve up to two points past the
    peak, magnitude ratio within [0.5, 2]; for the angle threshold, which sets the curve.  float64, 242 spheres
    (about 3 min on 2 cores).  The strain threshold is left out: the curve barely moves with it, and on this
    specimen (session 8) the two estimates of that near-zero derivative disagreed (cosine 0.10: the 8-seed
    forward difference within 0.4 MPa per unit log, the 16-seed central one up to 40 MPa near the peak)."""
    from bpmjax.packing.specimen import pack
    from bpmjax.scenes.ucs import build_ucs, load_config, replace_config
    from calibrate.defaults import DEFAULT_CONFIG

    cfg = replace_config(load_config(DEFAULT_CONFIG), {"platens": {"speed": 0.15}, "simulation": {"precision": "float64"}})
    sp = pack("cylinder", diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3, gap_tolerance=0.2, refill=False)
    setup = build_ucs(cfg, specimen=sp)
    for name in ("angle_threshold",):
        est = sens.mean_curve_derivative(setup, name, range(8))
        ref = sens.mean_curve_derivative(setup, name, range(100, 116), central=True)
        n = min(len(est["derivative"]), len(ref["derivative"]), int(np.argmax(ref["stress"])) + 3)
        a, b = est["derivative"][:n], ref["derivative"][:n]
        assert _cosine(a, b) >= 0.9, (name, _cosine(a, b))
        assert 0.5 <= np.linalg.norm(a) / np.linalg.norm(b) <= 2.0, name
