"""UCS metrics of the first loading branch (bpmjax.scenes.metrics), on curves with known answers."""
import numpy as np
import pytest

from bpmjax.scenes.metrics import FAILURE_DROP, first_branch_end, rising_points, ucs_metrics

E1, NU = 20e3, 0.2  # MPa, -


def failed_then_rehardened():
    """Linear to 156 MPa, a drop to 62 % of it with broken beams, then a stiffer debris branch to 176.6 MPa
    (the shipped sweep's member the single-branch metrics got wrong: UCS 176.6, E 2.75 GPa, nu -0.15)."""
    eps1 = np.linspace(0.0, 156.0 / E1, 60)
    sig1 = E1 * eps1
    eps2 = eps1[-1] + np.linspace(1e-5, 4e-4, 10)
    sig2 = np.linspace(150.0, 0.62 * 156.0, 10)
    eps3 = eps2[-1] + np.linspace(1e-5, 1e-3, 30)
    sig3 = sig2[-1] + (176.6 - sig2[-1]) * np.linspace(0, 1, 30)
    eps = np.concatenate([eps1, eps2, eps3])
    sig = np.concatenate([sig1, sig2, sig3])
    lat = np.concatenate([-NU * eps1, -NU * eps1[-1] - 0.5 * (eps2 - eps1[-1]), np.full(30, 0.0)])
    broken = np.concatenate([np.zeros(50), np.linspace(1, 10, 10), np.linspace(20, 200, 40)])
    return eps, sig, lat, broken


def test_first_branch_of_a_rehardened_curve():
    eps, sig, lat, broken = failed_then_rehardened()
    m = ucs_metrics(eps, sig, lat, broken)
    assert m["ucs"] == pytest.approx(156.0)
    assert m["peak_index"] == 59
    assert m["young_tangent"] == pytest.approx(E1, rel=1e-9)
    assert m["young_secant"] == pytest.approx(E1, rel=1e-9)
    assert m["poisson"] == pytest.approx(NU, rel=1e-9)
    # the branch ends at the first point below (1 - drop) x the peak so far
    end = first_branch_end(sig, broken)
    assert sig[end] < (1 - FAILURE_DROP) * 156.0 <= sig[end - 1]


def test_monotone_curve_and_seating_noise():
    eps = np.linspace(0, 1e-2, 101)
    sig = 100.0 * np.sin(np.pi * eps / 1.2e-2)  # one peak, then softening
    assert ucs_metrics(eps, sig)["ucs"] == pytest.approx(sig.max())
    # seating noise at the start of a lab curve (0.5 then 0.2 MPa) is not a peak
    noisy = sig.copy()
    noisy[1], noisy[2] = 0.5, 0.2
    assert first_branch_end(noisy) > 50
    assert ucs_metrics(eps, noisy)["ucs"] == pytest.approx(sig.max())
    # a simulated curve: no broken beam yet means no failure, whatever the stress does
    dip = sig.copy()
    dip[40:45] *= 0.5
    assert first_branch_end(dip, broken=np.zeros_like(dip)) == len(dip) - 1
    assert first_branch_end(dip) == 40


def test_crack_initiation_of_a_specimen_that_fails_at_its_first_crack():
    """Linear to the peak with no beam broken, the beams breaking on the drop after it: crack initiation is the UCS;
    with beams broken before the peak it is the stress where 2 % of the peak's count is reached; with none broken,
    undefined."""
    eps = np.linspace(0.0, 2e-3, 41)
    sig = np.concatenate([E1 * eps[:31], E1 * eps[30] * np.linspace(0.9, 0.3, 10)])  # peak at index 30
    brittle = np.concatenate([np.zeros(31), np.linspace(5, 50, 10)])
    assert ucs_metrics(eps, sig, None, brittle)["crack_initiation_stress"] == pytest.approx(sig[30])
    # 1, 10.9, 20.8, ... 100 broken from index 20 to the peak: 2 % of 100 is first reached at index 21 (10.9)
    gradual = np.concatenate([np.zeros(20), np.linspace(1, 100, 11), np.full(10, 150.0)])
    assert ucs_metrics(eps, sig, None, gradual)["crack_initiation_stress"] == pytest.approx(sig[21])
    assert np.isnan(ucs_metrics(eps, sig, None, np.zeros(41))["crack_initiation_stress"])


def test_lateral_strain_at_the_peak_and_the_post_peak_modulus_of_a_known_curve():
    """Linear to the peak (E1), then a straight fall of slope -E1/4 on the platens' strain while the gauge unloads:
    the lateral strain at the peak is -nu eps_peak, the post-peak modulus E1/4 (the secant from the peak to the first
    point below 70 % of it lies on that straight line), on the platens' strain, not the gauge's."""
    peak = 3e-3
    rise = np.linspace(0.0, peak, 61)
    fall = peak + np.linspace(0.0, 6e-3, 41)[1:]  # down to half the peak
    platen = np.concatenate([rise, fall])
    sig = np.concatenate([E1 * rise, E1 * peak - E1 / 4.0 * (fall - peak)])
    gauge = np.concatenate([rise, peak - 0.1 * (fall - peak)])  # the gauge unloads after the peak
    lat = -NU * gauge
    m = ucs_metrics(platen, sig, lat, gauge_strain=gauge)
    assert m["peak_lateral_strain"] == pytest.approx(-NU * peak, rel=1e-12)
    assert m["post_peak_modulus"] == pytest.approx(E1 / 4.0, rel=1e-9)
    # a run that stops before the stress falls below 70 % of its peak has none
    short = slice(0, 61 + 10)  # to 75 % of the peak
    assert np.isnan(ucs_metrics(platen[short], sig[short], lat[short])["post_peak_modulus"])
    assert np.isnan(ucs_metrics(platen, sig)["peak_lateral_strain"])  # no lateral strain given


def test_rising_points_keep_each_new_largest_strain():
    """A gauge strain that stalls and unloads: only the points that reach a new largest value are kept (the first
    one always), so stress read on them is a function of strain."""
    x = np.array([0.0, 1.0, 1.0, 2.0, 1.5, 1.9, 3.0, 2.0])
    assert rising_points(x).tolist() == [True, True, False, True, False, False, True, False]
    assert np.all(np.diff(x[rising_points(x)]) > 0)
    assert rising_points(np.zeros(0)).tolist() == []
