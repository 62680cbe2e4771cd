"""Calibration: gradients vs finite differences, the similarity shortcut, unreachable targets, resume."""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.packing.specimen import pack
from bpmjax.scenes.ucs import load_config, replace_config
from calibrate.defaults import DEFAULT_CONFIG
from calibrate.fit import FitOptions, Fitter
from calibrate.simulator import to_physical, to_unconstrained
from calibrate.targets import SummaryTargets, TargetError

TINY = {
    "platens": {"speed": 0.4},
    "simulation": {"precision": "float64", "output_every": 1000},
    "loading": {"strain_limit": 0.012, "stop_fraction": 0.6},
}


# the fits run the CLI's default problem (calibrate/data/default.toml: float32, 0.4 m/s) on a
# 10 mm x 20 mm specimen of 242 spheres (the CLI's 12 mm x 24 mm has 412); at 84 spheres (3 across)
# the "UCS test" is no longer one: measured Poisson's ratio -0.37..-0.08 and E jumping by 20 %
# between threshold scalings
FIT = load_config(DEFAULT_CONFIG)
# the same at 0.15 m/s: quasi-static on the 242-sphere specimen from the first check (the CLI's 0.4 m/s is
# not: its fits go through the quasi-static pass, which the fast stand-in tests below cover)
SLOWER = replace_config(FIT, {"platens": {"speed": 0.15}})


@pytest.fixture(scope="module")
def specimen():
    """For the gradient checks (float64): small, since they differentiate a whole run."""
    return pack("cylinder", diameter=0.007, height=0.014, r_min=0.8e-3, r_max=1.0e-3, seed=1, gap_tolerance=0.2, refill=False)


@pytest.fixture(scope="module")
def medium():
    return pack("cylinder", diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3, gap_tolerance=0.2, refill=False)


def fitter(specimen, targets, curve=None, config=None, **opts):
    return Fitter(targets, curve=curve, config=config or load_config(overrides=TINY), specimen=specimen,
                  options=FitOptions(**{"n_points": 12, "seeds": 1, "uncertainty": False, **opts}), log=lambda *a: None)


def test_similarity_stress_scales_exactly_with_beam_modulus(specimen):
    f = fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0))
    prob = f._problem(f.values, "soft")
    base = {k: jnp.asarray(f.values[k]) for k in ("strain_threshold", "angle_threshold")}
    e0 = f.values["youngs_modulus"]
    curve = jax.jit(prob.curve)
    a = curve({**base, "youngs_modulus": jnp.asarray(e0)})
    b = curve({**base, "youngs_modulus": jnp.asarray(3.0 * e0)})
    assert float(jnp.max(a["axial_stress_MPa"])) > 0
    np.testing.assert_allclose(np.asarray(b["axial_stress_MPa"]) / 3.0, np.asarray(a["axial_stress_MPa"]), rtol=1e-9, atol=1e-9)
    # Poisson's ratio (lateral strain) does not depend on the modulus at all
    np.testing.assert_allclose(np.asarray(b["lateral_strain"]), np.asarray(a["lateral_strain"]), rtol=1e-9, atol=1e-15)


@pytest.mark.slow  # 183 s beside another test file (a reverse-mode gradient compiles in ~55 s); benchmarks/validation.py runs it
def test_loss_gradient_matches_finite_differences(specimen):
    """d(loss)/d(u) of the soft-mode loss against central differences (float64, relative 1e-4).

    The run stops at 60 % of the target peak strain: that is where the first beams break
    (the thresholds matter) while the soft model is still smooth at temperature 0.5; at
    lower temperatures the FD quotient itself is not stable in h (each beam's sigmoid is a
    near-step). Measured: AD/FD - 1 = -6e-5 (strain threshold), 4e-7 (angle threshold).
    """
    f = fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0))
    # a strain threshold low enough that tension breaks beams too: with the default one (6.8e-3)
    # no beam stretches near it before the peak and its derivative is ~1e-7 of the loss
    f.values["strain_threshold"] = 1.5e-3
    prob = f._problem(f.values, "soft", strain_end=0.6 * f.peak_target)
    loss = f.loss_fn(prob)
    names = f.fitted_names()
    u0 = jnp.asarray([to_unconstrained(k, f.values[k]) for k in names])
    temperature = jnp.asarray(0.5)
    value_and_grad = jax.jit(jax.value_and_grad(lambda u: loss(u, temperature)[0]))
    value, grad = value_and_grad(u0)
    assert float(value) > 0
    lf = jax.jit(lambda u: loss(u, temperature)[0])
    h = 1e-4
    for i in range(len(names)):
        e = jnp.zeros_like(u0).at[i].set(h)
        fd = (lf(u0 + e) - lf(u0 - e)) / (2 * h)
        assert abs(float(fd)) > 1e-5 * abs(float(value)), names[i]  # the parameter really acts on the loss
        np.testing.assert_allclose(float(grad[i]), float(fd), rtol=1e-4, err_msg=names[i])


def test_bounded_transform_round_trips():
    for name, v in (("strain_threshold", 3e-3), ("angle_threshold", 0.02), ("youngs_modulus", 7e12)):
        assert float(to_physical(name, to_unconstrained(name, v))) == pytest.approx(v, rel=1e-9)


@pytest.mark.slow  # 154 s (a whole fit with the Poisson bisection); benchmarks/validation.py runs it
def test_unreachable_poisson_is_reported_and_the_rest_still_fitted(medium, tmp_path):
    targets = SummaryTargets(young_gpa=50.0, poisson=0.45, ucs_mpa=150.0)
    f = fitter(medium, targets, config=SLOWER, iterations=2, check_every=2)
    summary, params, final = f.run(str(tmp_path), progress=False)
    nu = summary["metrics"]["poisson"]
    assert nu["status"].startswith("unreachable")
    lo, hi = nu["reachable_range"]
    assert lo < hi < 0.45
    # E is matched by the similarity factor whatever the thresholds: within 3 % of the target in the hard re-run
    assert summary["metrics"]["young_gpa"]["relative_error"] == pytest.approx(0.0, abs=0.03)
    for name in ("params.json", "summary.json", "history.csv", "fit.png", "calibrated.toml"):
        assert (tmp_path / name).exists(), name
    saved = json.loads((tmp_path / "params.json").read_text())
    assert saved["youngs_modulus"]["unit"] == "Pa"


@pytest.mark.slow  # 245 s on 2 cores (three fits with gradient iterations): run with -m slow
def test_resume_continues_at_the_right_iteration(medium, tmp_path):
    targets = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0)
    # scale_runs=0: the gradient stage from the first iteration (the one that has iterations to resume)
    kw = dict(check_every=10, fit=("strain_threshold", "angle_threshold"), scale_runs=0, method="gradient")
    straight = fitter(medium, targets, config=SLOWER, iterations=2, **kw)
    s_summary, s_params, _ = straight.run(str(tmp_path / "a"), progress=False)
    first = fitter(medium, targets, config=SLOWER, iterations=1, **kw)
    first.run(str(tmp_path / "b"), progress=False)  # "stopped" after iteration 1
    resumed = fitter(medium, targets, config=SLOWER, iterations=2, **kw)
    r_summary, r_params, _ = resumed.run(str(tmp_path / "b"), resume=True, progress=False)
    rows = (tmp_path / "b" / "history.csv").read_text().strip().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [1, 2]  # no iteration lost or repeated
    for k in ("youngs_modulus", "strain_threshold", "angle_threshold"):
        # float32 runs: the resumed problem is rebuilt, equal to rounding (measured 4.6e-7)
        assert r_params[k]["value"] == pytest.approx(s_params[k]["value"], rel=1e-5)
    assert r_summary["iterations"] == s_summary["iterations"] == 2


def _rising(x) -> np.ndarray:
    """Where ``x`` reaches a new largest value (a gauge strain stalls and unloads at stress drops, before the peak
    too: its rising points are where the stress is a function of it)."""
    x = np.asarray(x)
    return np.concatenate([[True], x[1:] > np.maximum.accumulate(x)[:-1]])


@pytest.mark.slow  # ~60 s (the scalings meet it; the Gauss-Newton stage runs only where they do not)
def test_parameter_recovery_from_a_hard_curve(medium, tmp_path):
    """A curve simulated by the hard model at chosen parameters (one seed; the lab strain the gauge's rising points,
    through the peak), fitted from E_b off by 2 and both thresholds off by 1.5: E within 2 %, UCS within 3 %, the
    curve judged and met, its misfit small at every lab point to the peak (computed here), and the parameters back
    within 10 %.  (Until session 13 this test cut the lab curve where the gauge first stalled, before the peak, and
    failed.)"""
    from calibrate.targets import LabCurve

    base = fitter(medium, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0), config=SLOWER)
    truth = dict(base.values)
    lab = base.hard_run(truth).curve
    gauge, stress = np.asarray(lab["gauge_axial_strain"]), np.asarray(lab["axial_stress_MPa"])
    up = _rising(gauge)
    curve = LabCurve(axial_strain=gauge[up][1:], axial_stress_mpa=stress[up][1:])
    assert curve.reached_peak and curve.axial_stress_mpa.max() >= 0.98 * stress.max()
    from bpmjax.scenes.metrics import ucs_metrics

    m = ucs_metrics(curve.axial_strain, curve.axial_stress_mpa)
    targets = SummaryTargets(young_gpa=m["young_tangent"] / 1e3, ucs_mpa=m["ucs"], tolerance={"young_gpa": 0.02, "ucs_mpa": 0.03})
    f = fitter(medium, targets, config=SLOWER, curve=curve, iterations=2, fit=("youngs_modulus", "strain_threshold", "angle_threshold"))
    f.values.update(youngs_modulus=2.0 * truth["youngs_modulus"], strain_threshold=1.5 * truth["strain_threshold"],
                    angle_threshold=1.5 * truth["angle_threshold"])
    summary, params, final = f.run(str(tmp_path), progress=False)
    assert summary["converged"], summary["status"]
    got = summary["metrics"]
    assert abs(got["young_gpa"]["relative_error"]) <= 0.02
    assert abs(got["ucs_mpa"]["relative_error"]) <= 0.03
    assert summary["curve"]["rms_misfit_fraction"] <= summary["curve"]["tolerance"] == 0.05
    # the misfit at every lab point up to its peak, relative to the peak stress, on the returned run's rising points
    c = final.curve
    k = curve.peak_index
    sim_up = _rising(c["gauge_axial_strain"])
    sim = np.interp(curve.axial_strain[: k + 1], c["gauge_axial_strain"][sim_up], c["axial_stress_MPa"][sim_up])
    misfit = np.sqrt(np.mean((sim - curve.axial_stress_mpa[: k + 1]) ** 2)) / m["ucs"]
    assert misfit < 0.05
    # and the parameters themselves come back (the scalings are exact up to the network's nonlinearity)
    for name in ("youngs_modulus", "strain_threshold", "angle_threshold"):
        assert params[name]["value"] == pytest.approx(truth[name], rel=0.1), name


def test_summary_targets_of_a_shipped_rock(medium, tmp_path):
    """E and UCS of a shipped rock within 3 % (hard re-run) on a small specimen."""
    from calibrate.targets import rock_targets

    rock = rock_targets("lac_du_bonnet")
    targets = SummaryTargets(young_gpa=rock.young_gpa, ucs_mpa=rock.ucs_mpa)
    f = fitter(medium, targets, config=SLOWER, iterations=2, check_every=1, fit=("youngs_modulus", "strain_threshold", "angle_threshold"))
    summary, params, final = f.run(str(tmp_path), progress=False)
    for key in ("young_gpa", "ucs_mpa"):
        assert abs(summary["metrics"][key]["relative_error"]) <= 0.03, (key, summary["metrics"][key])
    assert summary["converged"] and summary["status"].startswith("converged")
    # the answer is the best of the hard checks, and a quasi-static run
    best = min(summary["checks"], key=lambda c: c["score"])
    assert summary["best_check"] == best["source"] and final.summary["quasi_static"]
    assert summary["metrics"]["ucs_mpa"]["achieved"] == final.summary["ucs_mpa"] == best["achieved"]["ucs_mpa"]
    assert params["strain_threshold"]["value"] == best["values"]["strain_threshold"]


def _parabola_curve(n=160):
    """A synthetic UCS curve: sigma = E eps (1 - eps / (2 eps_p)) to the peak, then a brittle drop.
    Its secant at 50 % (0.854 E) and tangent at 50 % (0.707 E) differ by 17 %."""
    young, eps_p = 40e3, 4e-3  # MPa, 1
    strain = np.linspace(0.0, 1.5 * eps_p, n + 1)[1:]
    rise = young * strain * (1.0 - strain / (2.0 * eps_p))
    drop = 0.5 * young * eps_p * (1.0 - 4.0 * (strain - eps_p) / eps_p)
    stress = np.maximum(np.where(strain <= eps_p, rise, drop), 0.0)
    return strain, stress, -0.2 * strain


def test_soft_secant_modulus_matches_the_hard_definition():
    """soft_metrics' secant (weighted mean of stress/strain over the Gaussian window around 50 % of
    the softmax peak) against bpmjax.scenes.metrics' secant (sigma_50 / eps_50, first crossing)."""
    from bpmjax.scenes.metrics import ucs_metrics
    from calibrate.fit import soft_metrics

    strain, stress, lateral = _parabola_curve()
    hard = ucs_metrics(strain, stress, lateral)
    soft = soft_metrics(jnp.asarray(strain), jnp.asarray(stress), jnp.asarray(lateral))
    assert abs(hard["young_tangent"] / hard["young_secant"] - 1.0) > 0.1  # the two kinds really differ here
    assert float(soft["young_secant"]) == pytest.approx(hard["young_secant"], rel=0.02)
    assert float(soft["young"]) == pytest.approx(hard["young_tangent"], rel=0.03)
    # differentiable, with a finite derivative (stress scaled by c: the secant scales by c)
    d = jax.grad(lambda c: soft_metrics(jnp.asarray(strain), c * jnp.asarray(stress), jnp.asarray(lateral))["young_secant"])(1.0)
    assert float(d) == pytest.approx(float(soft["young_secant"]), rel=1e-6)


def test_young_kind_picks_the_modulus_judged(specimen):
    summary = {"young_gpa": 40.0, "young_secant_gpa": 36.0, "ucs_mpa": 150.0, "poisson": 0.2, "peak_strain": 4e-3}
    tangent = fitter(specimen, SummaryTargets(young_gpa=40.0, ucs_mpa=150.0))
    secant = fitter(specimen, SummaryTargets(young_gpa=40.0, ucs_mpa=150.0, young_kind="secant"))
    assert tangent.achieved(summary, "young_gpa") == 40.0 and secant.achieved(summary, "young_gpa") == 36.0
    assert tangent.within_tolerance(summary) and not secant.within_tolerance(summary)


def test_fit_state_round_trips_whole(specimen, tmp_path):
    """save_state / load_state: every field of the FitState comes back, the optax state in its tree."""
    import optax

    from calibrate.fit import FitState, initial_state, load_state, save_state

    f = fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0))
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.1))
    u = jnp.asarray([0.3, -1.2])
    opt_state = opt.update(jnp.asarray([0.5, 0.25]), opt.init(u))[1]
    state = initial_state(f.values)._replace(
        reachable={"poisson": [0.1, 0.2]}, history=[{"iteration": 1, "loss": 0.5}], iteration=1, simulations=4,
        forward_equivalents=3.5, scale_history=[{"run": 1, "young_gpa": 49.0}], bias=[1.01, 0.98],
        problem_values=dict(f.values), e_corr=1.02, forward_seconds=0.25, u=np.asarray(u), opt_state=opt_state,
        stage="gradient", converged=False)
    path = str(tmp_path / "fit_state.npz")
    save_state(path, state)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit_state.npz"]  # the temporary file is gone
    back = load_state(path, opt_template=opt.init(u))
    assert isinstance(back, FitState)
    for name in FitState._fields:
        if name not in ("u", "opt_state"):
            assert getattr(back, name) == getattr(state, name), name
    np.testing.assert_array_equal(back.u, np.asarray(u))
    assert jax.tree_util.tree_structure(back.opt_state) == jax.tree_util.tree_structure(opt_state)
    for a, b in zip(jax.tree_util.tree_leaves(back.opt_state), jax.tree_util.tree_leaves(opt_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    save_state(str(tmp_path / "fresh.npz"), initial_state(f.values))
    assert load_state(str(tmp_path / "fresh.npz")) == initial_state(f.values)  # u and the optax state: None


@pytest.mark.slow  # 155 s (a whole fit); the fast young_kind and soft-secant tests stay; benchmarks/validation.py runs it
def test_a_secant_target_is_judged_against_the_secant_modulus(medium, tmp_path):
    """young_kind = "secant": the scaling stage, the tolerance and the report use the hard run's
    secant modulus (young_secant_gpa), not its tangent (young_gpa)."""
    targets = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, young_kind="secant")
    # the 242-sphere specimen at 0.15 m/s (quasi-static from the first check): on the 84-sphere one the scaling
    # wandered through dynamic runs (platen stresses 143-200 % apart) to thresholds 50x smaller and a run stopped
    # by the energy check at its first contact (session 8)
    f = fitter(medium, targets, config=SLOWER, iterations=0, fit=("youngs_modulus", "strain_threshold", "angle_threshold"))
    summary, params, final = f.run(str(tmp_path), progress=False)
    e = summary["metrics"]["young_gpa"]
    s = final.summary
    assert e["kind"] == "secant"
    assert e["achieved"] == s["young_secant_gpa"]
    assert e["relative_error"] == pytest.approx(s["young_secant_gpa"] / 50.0 - 1.0)
    assert abs(s["young_gpa"] / s["young_secant_gpa"] - 1.0) > 1e-3  # the two moduli differ on this specimen
    best = min(summary["checks"], key=lambda c: c["score"])  # the returned check
    assert summary["best_check"] == best["source"] and best["achieved"]["young_gpa"] == pytest.approx(s["young_secant_gpa"], rel=1e-6)
    # the scaling steered the secant modulus onto its target
    assert abs(e["relative_error"]) <= e["tolerance"], summary


class _StandIn:
    """A hard run's result in closed form (no simulation): E = c E_b, UCS = c E_b k^0.9 (k the angle threshold's
    scale: on the real specimen UCS does not move with the strain threshold),
    plus a dynamic offset: the platen-stress error is 0.2 x the speed factor (quasi-static below 0.25).
    Its curve is a parabola through the peak; its set-up (for the report) is the fitter's, built when asked."""

    def __init__(self, fitter, values, speed_factor, e0, t0):
        k = values["angle_threshold"] / t0
        young = 40.0 * values["youngs_modulus"] / e0
        qs = 0.2 * speed_factor
        ucs, peak = 100.0 * young / 40.0 * k ** 0.9, 3e-3 * k
        self.summary = {"young_gpa": young, "young_secant_gpa": 0.9 * young, "ucs_mpa": ucs,
                        "poisson": 0.15, "peak_strain": peak, "crack_initiation_mpa": 0.4 * ucs,
                        "quasi_static_error": qs, "quasi_static": qs <= 0.05,
                        "n_particles": 84, "n_beams": 200, "steps": 1000}
        eps = np.linspace(0.0, 1.5 * peak, 31)
        self.curve = {"axial_strain": eps, "axial_stress_MPa": ucs * (1.0 - (eps / peak - 1.0) ** 2),
                      "gauge_axial_strain": eps}
        self._fitter, self._values, self._speed_factor = fitter, values, speed_factor

    @property
    def setup(self):
        return self._fitter.ucs_setup(self._values, "hard", self._speed_factor)


def _stand_in_fitter(specimen, targets, runs, interrupt_after=None, setups=None, stand_in=None, curve=None, **opts):
    """A fitter whose hard runs are ``_StandIn`` (counted in ``f.calls``; the call after ``interrupt_after``
    raises KeyboardInterrupt, as Ctrl-C would); ``setups``: another stand-in fitter's built set-ups; ``stand_in``:
    another class of the same signature; ``curve``: a lab curve."""
    stand_in = stand_in or _StandIn
    f = fitter(specimen, targets, curve=curve, iterations=0, scale_runs=runs,
               fit=("youngs_modulus", "strain_threshold", "angle_threshold"), **opts)
    e0, t0 = f.values["youngs_modulus"], f.values["angle_threshold"]
    f.calls = 0
    if setups is not None:
        f._setups = setups

    def simulate_hard(values, speed_factor=1.0):
        if f.calls == interrupt_after:
            raise KeyboardInterrupt
        f.calls += 1
        return stand_in(f, values, speed_factor, e0, t0)

    f.simulate_hard = simulate_hard
    return f


def test_checks_are_quasi_static_and_the_best_one_is_returned(specimen):
    """The scaling stage's hard checks against a closed-form stand-in: a check that fails the quasi-static
    test is rerun slower (and the lower speed kept); the fit returns its best check, not its last."""
    from calibrate.fit import QS_SPEED_EXPONENT, QS_TARGET, best_check, initial_state

    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0), runs=4)
    state, res = f.fit_scales(initial_state(f.values))
    fast = [c for c in state.checks if c["speed_factor"] == 1.0]
    slow = [c for c in state.checks if c["speed_factor"] != 1.0]
    # the first pass (config speed, error 20 %) gets near; none of its checks counts as met
    assert fast and not any(c["quasi_static"] or c["within"] for c in fast)
    # the second pass starts from its best and slows the platens by (QS_TARGET / 20 %)^(1/a), at most x1/8
    assert slow and all(c["quasi_static"] for c in slow)
    assert state.speed_factor == pytest.approx(max(1.0 / 8.0, (QS_TARGET / 0.2) ** (1.0 / QS_SPEED_EXPONENT)))
    assert slow[0]["values"] == min(fast, key=lambda c: c["score"])["values"]
    assert state.simulations == len(state.checks)  # the speed law hit at once: no rerun
    assert state.converged and best_check(state.checks) in slow and best_check(state.checks)["within"]
    # the best check is returned even when later points are worse: append a worse, unverified one
    worse = dict(state.checks[-1], source="iteration 4, E_b by similarity", score=5.0, within=False, verified=False)
    state2, final = f.final_check(state._replace(checks=[*state.checks, worse]))
    assert final is res and state2.simulations == state.simulations  # nothing rerun: the best ran in this process
    # an unverified best is run before it is returned, and replaced by its real figures
    good = dict(state.checks[-1], source="iteration 8, E_b by similarity", score=0.0, verified=False)
    state3, final3 = f.final_check(state._replace(checks=[*state.checks, good]))
    assert state3.simulations == state.simulations + 1
    assert [c["source"] for c in state3.checks][-1] == "iteration 8, E_b run" and state3.checks[-1]["verified"]
    assert final3.summary == f.hard_run(good["values"], state.speed_factor).summary


class _StaticOffset(_StandIn):
    """A stand-in whose platen stresses differ by 6 % whatever the speed: not a dynamic offset."""

    def __init__(self, fitter, values, speed_factor, e0, t0):
        super().__init__(fitter, values, speed_factor, e0, t0)
        self.summary.update(quasi_static_error=0.06, quasi_static=False)


def test_a_check_whose_error_does_not_fall_with_the_speed_is_not_slowed_again(specimen):
    """Found with a direct tension target far below the model's reach (the main job's targets and 6.9 MPa): at a low
    strain threshold the UCS check's platen stresses differed by 6.7, 5.4 and 6.0 % at x1, x0.42 and x0.16 of the
    speed, and the next slow-down (x0.04) stopped the float32 run on the rounding of its positions (exit 3).  A
    slow-down that does not lower the error by a tenth (QS_MIN_FALL) ends the retries: one slower run per point, the
    check kept as not quasi-static and the fit's outcome a miss, not a crash."""
    from calibrate.fit import QS_MIN_FALL, initial_state

    assert QS_MIN_FALL == 0.9
    lines = []
    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0), runs=1, stand_in=_StaticOffset)
    f.log = lines.append
    state, _ = f.fit_scales(initial_state(f.values))
    # scale run 1 at the config's speed; scale run 2 at it, then once slower (the error 6 % again): no third run
    assert f.calls == 3 and state.simulations == 3
    assert sum("run again" in line for line in lines) == 1
    # the slower speed did not help, so it is not kept (measured: the next check at x0.16 stopped on the rounding of
    # its float32 positions at step 10)
    assert state.speed_factor == 1.0 and state.checks[-2]["static_offset"]
    assert not state.converged and not any(c["quasi_static"] for c in state.checks)
    assert any("not a dynamic offset" in line for line in lines)


def test_a_float32_check_is_not_slowed_below_what_float32_resolves(specimen):
    """Found with the same out-of-reach target: the next point's check, 12 % at the config's speed and 6.0 % at x0.16,
    was slowed to x0.054, where its float32 platen moved 0.33 spacings of its coordinates per step, and the run stopped
    on "energy growth" at step 5 (exit 3).  The slow-downs stop at ``slowest_speed_factor`` (the platen moving
    MIN_TRAVEL_SPACINGS spacings per step): the check is kept as not quasi-static, and the log says why."""
    from calibrate.fit import MIN_TRAVEL_SPACINGS, initial_state

    lines = []
    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0), runs=1)
    f.log = lines.append
    assert f.slowest_speed_factor(f.values) == 0.0  # these tests' config is float64: no floor
    f32 = Fitter(f.targets, config=replace_config(f.base_config, {"simulation": {"precision": "float32"}}),
                 specimen=specimen, log=lambda *a: None)
    setup = f32.ucs_setup(f32.values)
    x = np.asarray(setup.state.position)
    travel = f32.slowest_speed_factor(f32.values) * setup.speed * float(setup.params.dt)  # m per step at the floor
    assert x.dtype == np.float32
    assert travel == pytest.approx(MIN_TRAVEL_SPACINGS * float(np.spacing(np.max(np.abs(x)))), rel=1e-6)
    f.slowest_speed_factor = lambda values: 0.5  # the stand-in's error (0.2 x the factor) needs x0.2
    state, _ = f.fit_scales(initial_state(f.values))
    assert min(c["speed_factor"] for c in state.checks) == 0.5 and not state.converged
    assert any("cannot go slower in float32" in line for line in lines)


def test_a_fit_that_misses_says_so(specimen):
    """One scaling run cannot meet a far target: not converged, and the score says how far (x tolerance)."""
    from calibrate.fit import best_check, initial_state

    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=80.0, ucs_mpa=150.0), runs=1)
    state, _ = f.fit_scales(initial_state(f.values))
    best = best_check(state.checks)
    assert not state.converged and not best["within"]
    run = [c for c in state.checks if c["verified"]][-1]
    assert run["score"] == pytest.approx(abs(40.0 / 80.0 - 1.0) / 0.03)  # the run's E: -50 % at a 3 % tolerance
    # better: its similarity-corrected point (E exact, UCS x the same factor), unverified, still far on UCS
    assert not best["verified"] and best["achieved"]["young_gpa"] == pytest.approx(80.0)
    ucs = run["achieved"]["ucs_mpa"] * 80.0 / run["achieved"]["young_gpa"]
    assert best["score"] == pytest.approx(abs(ucs / 150.0 - 1.0) / 0.03)


def test_an_interrupted_fit_resumes_to_the_same_result(specimen, tmp_path):
    """Ctrl-C in the scaling stage, then --resume: the recorded runs are read back, the rest run, and every
    output equals the uninterrupted fit's; a resume with other targets and a silent overwrite are refused."""
    from bpmjax.core.errors import InputError
    from calibrate.fit import RUNS_FILE

    targets = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0)
    straight = _stand_in_fitter(specimen, targets, runs=4)
    s_summary, s_params, _ = straight.run(str(tmp_path / "a"), progress=False)
    assert straight.calls >= 3  # fast pass and quasi-static pass: something left to run after 2
    cut = _stand_in_fitter(specimen, targets, runs=4, interrupt_after=2, setups=straight._setups)
    with pytest.raises(KeyboardInterrupt):
        cut.run(str(tmp_path / "b"), progress=False)
    assert len(json.loads((tmp_path / "b" / RUNS_FILE).read_text())) == 2  # both finished runs kept
    resumed = _stand_in_fitter(specimen, targets, runs=4, setups=straight._setups)
    r_summary, r_params, _ = resumed.run(str(tmp_path / "b"), resume=True, progress=False)
    assert resumed.calls == straight.calls - 2  # nothing run twice, nothing lost
    s_summary.pop("wall_seconds"), r_summary.pop("wall_seconds")
    assert r_summary == s_summary and r_params == s_params
    for name in ("calibrated.toml", "history.csv", "params.json"):
        assert (tmp_path / "b" / name).read_text() == (tmp_path / "a" / name).read_text(), name
    # the parameters carry the particle size they were fitted at; another size is warned about
    from bpmjax.scenes.ucs import RESOLUTION_TOLERANCE, resolution_warning

    cal = load_config(str(tmp_path / "a" / "calibrated.toml"))
    assert cal["calibration"]["mean_radius_m"] == pytest.approx(float(np.mean(specimen.radii)), rel=1e-12)
    assert cal["calibration"]["n_spheres"] == len(specimen.radii)
    assert resolution_warning(cal, specimen) is None
    finer = type(specimen)(positions=specimen.positions * 0.5, radii=specimen.radii * (1 - 2 * RESOLUTION_TOLERANCE),
                           layer=specimen.layer, beam_pairs=specimen.beam_pairs)
    message = resolution_warning(cal, finer)
    assert message is not None and "calibrate at this particle size" in message
    # and the specimen size: the same spheres in a specimen 1.5x as large (positions stretched about the centre)
    from bpmjax.scenes.ucs import specimen_size

    d, h = specimen_size(specimen)
    assert cal["calibration"]["diameter_m"] == pytest.approx(d, rel=1e-12)
    assert cal["calibration"]["height_m"] == pytest.approx(h, rel=1e-12)
    mid = 0.5 * (specimen.positions.min(0) + specimen.positions.max(0))
    larger = type(specimen)(positions=mid + 1.5 * (specimen.positions - mid), radii=specimen.radii,
                            layer=specimen.layer, beam_pairs=specimen.beam_pairs)
    message = resolution_warning(cal, larger)
    assert message is not None and "calibrate on this specimen" in message and "mm x" in message

    def strict(token):  # NaN / Infinity are not JSON
        raise AssertionError(f"summary.json holds {token}")

    json.loads((tmp_path / "b" / "summary.json").read_text(), parse_constant=strict)
    other = _stand_in_fitter(specimen, SummaryTargets(young_gpa=60.0, ucs_mpa=150.0), runs=4, setups=straight._setups)
    with pytest.raises(InputError, match="the targets"):
        other.run(str(tmp_path / "b"), resume=True, progress=False)
    with pytest.raises(InputError, match="--overwrite"):
        other.run(str(tmp_path / "b"), progress=False)
    with pytest.raises(InputError, match="nothing to resume"):
        other.run(str(tmp_path / "c"), resume=True, progress=False)
    other.run(str(tmp_path / "b"), progress=False, overwrite=True)
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["metrics"]["young_gpa"]["target"] == 60.0


class _StandInTension:
    """The Brazilian check in closed form: BTS = 8 MPa x (E_b / e0) x (eps_th / s0)^a (a = 0.8), quasi-static."""

    def __init__(self, e0, s0, a=0.8):
        self.e0, self.s0, self.a, self.calls = e0, s0, a, 0

    def run(self, values, seeds, speed_factor=1.0):
        self.calls += 1
        bts = 8.0 * values["youngs_modulus"] / self.e0 * (values["strain_threshold"] / self.s0) ** self.a
        return {"bts_mpa": bts, "quasi_static": True, "quasi_static_error": 0.01, "seeds": list(seeds)}


def test_a_bts_target_is_met_by_the_strain_threshold(specimen, tmp_path):
    """E, UCS and BTS (stand-ins in closed form): the scaling stage meets E and UCS with the angle threshold alone,
    the tension stage then moves the strain threshold until BTS is met (secant steps in log), and the returned
    check carries all three; the uncertainty stage finds every parameter determined."""
    targets = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, bts_mpa=12.0)
    f = _stand_in_fitter(specimen, targets, runs=4, uncertainty=True)
    s0 = f.values["strain_threshold"]
    f._tension = _StandInTension(f.values["youngs_modulus"], s0)
    summary, params, _ = f.run(str(tmp_path), progress=False)
    assert summary["converged"], summary["status"]
    m = summary["metrics"]
    for key in ("young_gpa", "ucs_mpa", "bts_mpa"):
        assert m[key]["status"] == "within tolerance", (key, m[key])
    # the closed form at the returned point: BTS = 8 x (E/40 GPa) x (eps_th/s0)^0.8
    e_factor = m["young_gpa"]["achieved"] / 40.0
    expect = 8.0 * e_factor * (params["strain_threshold"]["value"] / s0) ** 0.8
    assert m["bts_mpa"]["achieved"] == pytest.approx(expect, rel=1e-9)
    # every Brazilian point is run once (the records replay it), and there are as many as the tension stage's
    # secant steps plus the uncertainty stage's four perturbed points (central differences, e^+-h per threshold;
    # the final UCS check reuses the stage's last)
    with open(tmp_path / "fit_runs.json") as fh:
        points = [k for k in json.load(fh) if json.loads(k)[0] == "tension"]
    assert f._tension.calls == len(points)
    assert 3 <= len(points) <= f.options.tension_runs + 4
    assert all(params[n]["identifiable"] for n in ("youngs_modulus", "strain_threshold", "angle_threshold"))


class _BothThresholds(_StandIn):
    """UCS in closed form where both terms of the breakage measure act: UCS = c E_b (eps_th / s0)^0.5 (theta_th / t0)^0.5,
    the exponents summing to 1 as threshold scaling says (measured at the recovery's truth: 0.49 and 0.59); the strain
    term acting only below ``cap`` x s0 (eps_th capped there)."""
    cap = math.inf

    def __init__(self, fitter, values, speed_factor, e0, t0):
        super().__init__(fitter, values, speed_factor, e0, t0)
        eps = min(values["strain_threshold"], self.cap * fitter.e_th0)
        k = (eps / fitter.e_th0) ** 0.5 * (values["angle_threshold"] / t0) ** 0.5
        self.summary.update(ucs_mpa=100.0 * self.summary["young_gpa"] / 40.0 * k, crack_initiation_mpa=40.0 * k)


class _CrushingDisc(_StandInTension):
    """The Brazilian check of a disc that crushes under its platens (as measured at the recovery's truth: d log BTS /
    d log theta_th = 0.96, eps_th 0.015): BTS = 8 MPa x (E_b / e0) x theta_th / t0, the strain threshold unseen."""

    def __init__(self, e0, t0):
        super().__init__(e0, None, a=0.0)
        self.t0 = t0

    def run(self, values, seeds, speed_factor=1.0):
        self.calls += 1
        bts = 8.0 * values["youngs_modulus"] / self.e0 * values["angle_threshold"] / self.t0
        return {"bts_mpa": bts, "quasi_static": True, "quasi_static_error": 0.01, "seeds": list(seeds)}


class _StrainTermBelow(_BothThresholds):
    """UCS whose strain term acts only below 1.5 x the truth's strain threshold s0 (as measured on the default specimen:
    d log UCS / d log eps_th 0.49 at the truth, 0.033 at 2 s0 and above)."""
    cap = 1.5


def _crushing_disc_fit(specimen, tmp_path, stand_in, tolerance):
    """E, UCS and BTS from eps_th x 2 with ``stand_in``'s UCS and the crushing disc: (truth, summary, params, the log's
    lines, the disc)."""
    targets = SummaryTargets(young_gpa=40.0, ucs_mpa=100.0, bts_mpa=8.0,
                             tolerance={"young_gpa": tolerance, "ucs_mpa": tolerance, "bts_mpa": tolerance})
    lines = []
    f = _stand_in_fitter(specimen, targets, runs=4, stand_in=stand_in)
    f.log = lines.append
    truth = dict(f.values)
    f.e_th0 = truth["strain_threshold"]
    f._tension = _CrushingDisc(truth["youngs_modulus"], truth["angle_threshold"])
    f.values = dict(truth, strain_threshold=2.0 * truth["strain_threshold"])
    summary, params, _ = f.run(str(tmp_path), progress=False)
    return truth, summary, params, lines, f


def test_bts_and_ucs_together_set_both_thresholds_where_ucs_sees_the_strain_threshold(specimen, tmp_path):
    """Found on the default specimen's recovery with BTS (session 17): where the strain term acts in compression, UCS
    moves with both thresholds while the crushing disc's BTS sees the angle threshold alone.  From the strain threshold
    x 2 the scalings meet UCS by halving the angle threshold, which leaves BTS 50 % low; stepping the strain threshold
    alone on BTS (the stage before) measured a slope of 0 and gave up.  The stage now measures both tests' slopes in
    eps_th on its first step, takes the angle threshold's from threshold scaling, and Newton steps on (BTS, UCS) land
    on the truth (the power laws are exact in logs)."""
    truth, summary, params, lines, f = _crushing_disc_fit(specimen, tmp_path, _BothThresholds, 0.005)
    assert summary["converged"], summary["status"]
    for k in ("youngs_modulus", "strain_threshold", "angle_threshold"):
        assert params[k]["value"] == pytest.approx(truth[k], rel=1e-3), k
    bts = summary["metrics"]["bts_mpa"]
    assert bts["d_log_bts_d_log_strain_threshold"] == pytest.approx(0.0, abs=1e-9)
    assert bts["d_log_ucs_d_log_strain_threshold"] == pytest.approx(0.5, rel=1e-6)
    # the scalings: UCS ~ (2 theta_th / t0)^0.5 met at theta_th / 2, BTS half its target; then the strain threshold x 2
    # (BTS ~ eps_th assumed), and the Newton step to eps_th / 4 shortened to a factor e, then the truth
    assert any(line.startswith("tension run 1: BTS = 4.00 MPa (target 8), UCS = 100.0 MPa") for line in lines), lines
    assert f._tension.calls == 4, lines


def test_the_tension_stage_tries_the_other_side_where_the_strain_term_is_off(specimen, tmp_path):
    """From eps_th x 2, where UCS no longer sees the strain threshold: the first probe (eps_th up, BTS ~ eps_th assumed)
    finds both tests flat in eps_th; the stage then raises the thresholds' ratio by e (theta_th scaled for BTS, eps_th
    with it and down by e), where UCS does see eps_th, and its Newton steps meet E, UCS and BTS (the stage before gave
    up after the first probe)."""
    truth, summary, params, lines, f = _crushing_disc_fit(specimen, tmp_path, _StrainTermBelow, 0.03)  # the recovery's
    assert any("the thresholds' ratio tried higher by x2.72" in line for line in lines), lines
    assert summary["converged"], (summary["status"], lines)
    # BTS sets theta_th exactly; UCS then needs min(eps_th, 1.5 s0) = s0, within twice UCS's tolerance (UCS ~ eps_th^0.5)
    assert params["angle_threshold"]["value"] == pytest.approx(truth["angle_threshold"], rel=0.01)
    assert params["strain_threshold"]["value"] == pytest.approx(truth["strain_threshold"], rel=0.06)
    assert f._tension.calls <= f.options.tension_runs


def test_a_bts_the_strain_threshold_does_not_move_is_reported_missed(specimen, tmp_path):
    """As measured at the main job's point (d log BTS / d log eps_th = 0.000, UCS 0.006; the small disc crushes, BTS ~
    theta_th): the tension stage probes eps_th, then the thresholds' ratio the other way twice, finds both tests flat
    in eps_th every time, stops, keeps the scaling stage's point, and the fit says BTS is missed (exit code 4's status)
    with the slope it measured."""
    targets = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, bts_mpa=20.0)  # 12.25 MPa after the scalings
    f = _stand_in_fitter(specimen, targets, runs=4)
    s0 = f.values["strain_threshold"]
    f._tension = _CrushingDisc(f.values["youngs_modulus"], f.values["angle_threshold"])
    summary, params, _ = f.run(str(tmp_path), progress=False)
    assert not summary["converged"] and "bts_mpa" in summary["status"]
    bts = summary["metrics"]["bts_mpa"]
    assert bts["status"] == "outside tolerance" and bts["d_log_bts_d_log_strain_threshold"] == pytest.approx(0.0, abs=1e-12)
    assert params["strain_threshold"]["value"] == s0  # the first step reverted
    assert summary["metrics"]["ucs_mpa"]["status"] == "within tolerance"


def test_a_check_with_its_bts_ranks_before_one_without(specimen, tmp_path):
    """Found on the default specimen's recovery with BTS (session 16): the scaling stage's checks have no BTS (its
    test not yet run) and score 1 + the rest; the tension stage's check at the same point measured BTS 30 % low (5
    tolerances) and scored worse, so the best check, where the Gauss-Newton stage starts and what the fit returns,
    was one without BTS: its residual NaN, the stage stopped at once ("0 hard checks").  A check that ran every judged
    test now ranks first; here BTS (a stand-in that only E_b moves) is 50 % low after the tension stage."""
    from calibrate.fit import best_check

    assert best_check([{"score": 5.5, "measured": False}, {"score": 6.0, "measured": True}])["score"] == 6.0
    assert best_check([{"score": 5.5}, {"score": 6.0}])["score"] == 5.5  # checks saved before the flag: measured
    lines = []
    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, bts_mpa=20.0), runs=4)
    f.options.iterations, f.options.feature_runs, f.log = 2, 12, lines.append
    f._tension = _StandInTension(f.values["youngs_modulus"], f.values["strain_threshold"], a=0.0)
    summary, _, _ = f.run(str(tmp_path), progress=False)
    assert not summary["converged"] and "bts_mpa" in summary["status"]
    assert math.isfinite(summary["metrics"]["bts_mpa"]["achieved"]), summary["best_check"]
    assert not summary["best_check"].startswith("scale run"), summary["best_check"]
    assert any(line.startswith("Gauss-Newton 1: step") for line in lines), lines
    assert not any("no step, since the centre" in line for line in lines)


def test_a_bts_target_without_the_strain_threshold_is_reported_not_fitted(specimen, tmp_path):
    """BTS among the targets but the strain threshold left out of ``fit``: nothing can move it, so it is reported
    as not fitted, never 'met', and no Brazilian test is run."""
    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, bts_mpa=8.8), runs=4)
    f.options.fit = ("youngs_modulus", "angle_threshold")
    f._tension = _StandInTension(f.values["youngs_modulus"], f.values["strain_threshold"])
    summary, _, _ = f.run(str(tmp_path), progress=False)
    bts = summary["metrics"]["bts_mpa"]
    assert bts["target"] == 8.8 and bts["status"].startswith("not fitted")
    assert "bts_mpa not fitted" in summary["status"] and f._tension.calls == 0


def test_a_target_whose_parameter_is_not_fitted_is_reported_not_judged(specimen, tmp_path):
    """Poisson's ratio with the diameter ratio left out of ``fit``: nothing can move it, so it is neither met
    nor missed: its status says which parameter it needs, and the fit's status lists it as not fitted."""
    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, poisson=0.25), runs=4)
    assert "diameter_ratio" not in f.options.fit
    summary, _, _ = f.run(str(tmp_path), progress=False)
    nu = summary["metrics"]["poisson"]
    assert nu["target"] == 0.25 and nu["status"].startswith("not fitted: diameter_ratio")
    assert summary["status"].startswith("converged") and "poisson not fitted" in summary["status"]


def test_the_uncertainty_stage_reports_what_the_targets_determine(specimen, tmp_path):
    """Against the closed-form stand-in (UCS ~ E_b k^0.9 with k the angle threshold's scale, nothing depends on the
    strain threshold, as measured on the real specimen): the sensitivity matrix is read back exactly, the strain
    threshold is reported not identifiable (never as fitted), and the others carry the Laplace standard deviation
    (J^T W J + I)^-1 of the closed form, W = 1 / (tolerance^2 + log(1 + tolerance)^2 / 3): one seed, no published
    spread, so the tolerance stands for the noise, plus the slack the tolerance lets pass (uniform in it)."""
    from calibrate import sensitivity as sens

    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0), runs=4, uncertainty=True)
    summary, params, _ = f.run(str(tmp_path), progress=False)
    assert summary["converged"]
    u = summary["sensitivity"]
    S = np.array(u["matrix"])
    ucs, peak = sens.FEATURES.index("ucs_mpa"), sens.FEATURES.index("peak_strain")
    assert u["parameters"] == ["youngs_modulus", "strain_threshold", "angle_threshold"]
    assert S[ucs, 2] == pytest.approx(0.9, rel=1e-9) and S[peak, 2] == pytest.approx(1.0, rel=1e-9)
    np.testing.assert_allclose(S[:5, 1], 0.0, atol=1e-12)
    J = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.9]])
    cov = np.linalg.inv(J.T @ J / (0.03**2 + math.log1p(0.03) ** 2 / 3) + np.eye(3))
    assert params["angle_threshold"]["sigma_relative"] == pytest.approx(math.sqrt(cov[2, 2]), rel=1e-6)
    assert params["youngs_modulus"]["sigma_relative"] == pytest.approx(math.sqrt(cov[0, 0]), rel=1e-6)
    assert params["strain_threshold"]["identifiable"] is False and params["strain_threshold"]["sigma"] is None
    assert params["strain_threshold"]["fitted"].startswith("not identifiable")
    assert "strain_threshold not identifiable" in summary["status"]


class _StandInCracking(_StandIn):
    """The stand-in with sigma_ci / UCS = 0.4 k^0.5 (k the angle threshold's scale), so that the ratio moves."""

    def __init__(self, fitter, values, speed_factor, e0, t0):
        super().__init__(fitter, values, speed_factor, e0, t0)
        self.summary["crack_initiation_mpa"] = 0.4 * (values["angle_threshold"] / t0) ** 0.5 * self.summary["ucs_mpa"]


#: the seeds of ``_StandInSeeds``: each seed's UCS factor and sigma_ci / UCS
SEED_UCS, SEED_RATIO = (0.9, 1.0, 1.1), (0.3, 0.4, 0.5)


class _StandInSeeds(_StandIn):
    """The stand-in as a seed ensemble of three: seed i has UCS x SEED_UCS[i] and sigma_ci / UCS = SEED_RATIO[i];
    the summary's crack_initiation_mpa and ucs_mpa are the seed means (their ratio, 0.4067, is not the mean of the
    ratios, 0.4)."""

    def __init__(self, fitter, values, speed_factor, e0, t0):
        super().__init__(fitter, values, speed_factor, e0, t0)
        s = self.summary
        ucs = [s["ucs_mpa"] * u for u in SEED_UCS]
        ci = [u * r for u, r in zip(ucs, SEED_RATIO)]
        s.update(seeds=[0, 1, 2], ucs_mpa=float(np.mean(ucs)), crack_initiation_mpa=float(np.mean(ci)),
                 seed_metrics={"ucs_mpa": ucs, "crack_initiation_mpa": ci},
                 seed_spread={"ucs_mpa": float(np.std(ucs, ddof=1)), "crack_initiation_mpa": float(np.std(ci, ddof=1))})


def test_a_crack_initiation_ratio_target_is_judged(specimen, tmp_path):
    """sigma_ci / UCS as a target (stand-in: 0.4 at every point, as crack_initiation_mpa / ucs_mpa of its summary):
    met, the fit converges and reports it; missed, the fit fails, says so in its status (exit code 4) and still
    returns the point it returns without that target (a ratio no stage aims at does not pick the point)."""
    from calibrate.fit import best_check

    base = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0)
    f0 = _stand_in_fitter(specimen, base, runs=4)
    s0, p0, _ = f0.run(str(tmp_path / "none"), progress=False)
    assert s0["converged"] and s0["metrics"]["crack_initiation_ratio"]["target"] is None
    assert s0["metrics"]["crack_initiation_ratio"]["achieved"] == pytest.approx(0.4, rel=1e-12)  # reported anyway

    f = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, crack_initiation_ratio=0.4),
                         runs=4, setups=f0._setups)
    summary, params, _ = f.run(str(tmp_path / "met"), progress=False)
    m = summary["metrics"]["crack_initiation_ratio"]
    assert summary["converged"], summary["status"]
    assert m["status"] == "within tolerance" and m["target"] == 0.4 and m["tolerance"] == 0.03
    assert m["achieved"] == pytest.approx(0.4, rel=1e-12) and abs(m["relative_error"]) < 1e-12
    assert m["fitted_by"].startswith("the Gauss-Newton stage only")
    assert all(c["achieved"]["crack_initiation_ratio"] == pytest.approx(0.4, rel=1e-12) for c in summary["checks"])

    f2 = _stand_in_fitter(specimen, SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, crack_initiation_ratio=0.5),
                          runs=4, setups=f0._setups)
    summary2, params2, _ = f2.run(str(tmp_path / "missed"), progress=False)
    m2 = summary2["metrics"]["crack_initiation_ratio"]
    assert not summary2["converged"] and summary2["status"].startswith("failed: outside tolerance: crack_initiation_ratio")
    assert "crack_initiation_ratio: only the Gauss-Newton stage fits it" in summary2["status"]  # (iterations=0: none ran)
    assert m2["status"] == "outside tolerance" and m2["relative_error"] == pytest.approx(0.4 / 0.5 - 1.0, rel=1e-12)
    for key in ("young_gpa", "ucs_mpa"):
        assert summary2["metrics"][key]["status"] == "within tolerance"
        assert summary2["metrics"][key]["achieved"] == s0["metrics"][key]["achieved"]
    assert summary2["best_check"] == s0["best_check"] and params2 == p0
    best = best_check(summary2["checks"])
    assert not best["within"] and best["score"] > 1.0
    # the score of a miss: 1 + the largest error of the other targets, which the run without the ratio gives
    assert best["score"] == pytest.approx(1.0 + best_check(s0["checks"])["score"], rel=1e-12)
    with open(tmp_path / "missed" / "summary.json") as fh:
        assert json.load(fh)["metrics"]["crack_initiation_ratio"]["status"] == "outside tolerance"


def test_the_crack_initiation_ratio_is_the_mean_of_the_seeds_ratios(specimen, tmp_path):
    """Achieved = the mean over the seeds of each seed's sigma_ci / UCS (0.4), not the ratio of the seed means
    (0.4067, which misses a 1 % tolerance); its seed spread and standard error are those of the seeds' ratios."""
    ratio_of_means = float(np.mean([u * r for u, r in zip(SEED_UCS, SEED_RATIO)]) / np.mean(SEED_UCS))
    assert abs(ratio_of_means / 0.4 - 1.0) > 0.01  # the two definitions differ by more than the tolerance below
    targets = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, crack_initiation_ratio=0.4,
                             tolerance={"crack_initiation_ratio": 0.01})
    f = _stand_in_fitter(specimen, targets, runs=4, stand_in=_StandInSeeds)
    summary, _, _ = f.run(str(tmp_path), progress=False)
    m = summary["metrics"]["crack_initiation_ratio"]
    assert summary["converged"] and m["status"] == "within tolerance", summary["status"]
    assert m["achieved"] == pytest.approx(float(np.mean(SEED_RATIO)), rel=1e-12)
    assert m["seed_spread"] == pytest.approx(float(np.std(SEED_RATIO, ddof=1)), rel=1e-12)
    assert m["standard_error"] == pytest.approx(m["seed_spread"] / math.sqrt(3), rel=1e-12)
    assert all(c["achieved"]["crack_initiation_ratio"] == pytest.approx(0.4, rel=1e-12) for c in summary["checks"])


def test_a_crack_initiation_ratio_enters_the_laplace_covariance(specimen, tmp_path):
    """A ratio that moves with the angle threshold (sigma_ci / UCS = 0.4 k^0.5): its row of S is read back (0.5 for
    the angle threshold, 0 for the others), the report gives it, and the Laplace covariance of the closed form has
    it as a third row, (J^T W J + I)^-1, W = 1 / tolerance^2; the ratio, far from 0.2, is reported missed."""
    targets = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, crack_initiation_ratio=0.2,
                             tolerance={"crack_initiation_ratio": 0.05})
    f = _stand_in_fitter(specimen, targets, runs=4, uncertainty=True, stand_in=_StandInCracking)
    t0 = f.values["angle_threshold"]
    summary, params, _ = f.run(str(tmp_path), progress=False)
    m = summary["metrics"]["crack_initiation_ratio"]
    assert not summary["converged"] and m["status"] == "outside tolerance"
    k = params["angle_threshold"]["value"] / t0
    assert m["achieved"] == pytest.approx(0.4 * k**0.5, rel=1e-9)
    u = summary["sensitivity"]
    assert "crack_initiation_ratio" in u["targets"]
    assert m["d_log_d_log_parameter"] == pytest.approx({"youngs_modulus": 0.0, "strain_threshold": 0.0,
                                                        "angle_threshold": 0.5}, abs=1e-9)
    J = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.9], [0.0, 0.0, 0.5]])
    W = np.diag([1 / (t**2 + math.log1p(t) ** 2 / 3) for t in (0.03, 0.03, 0.05)])  # noise and tolerance slack
    cov = np.linalg.inv(J.T @ W @ J + np.eye(3))
    assert params["angle_threshold"]["sigma_relative"] == pytest.approx(math.sqrt(cov[2, 2]), rel=1e-6)
    assert params["youngs_modulus"]["sigma_relative"] == pytest.approx(math.sqrt(cov[0, 0]), rel=1e-6)


class _PowerLaws(_StandIn):
    """A stand-in whose figures are power laws of the three strength parameters (kε, kθ, km: the values over the
    start's), with exponents like those measured on 242 spheres where both terms of the breakage measure act:
    log-linear, so central differences are exact and Gauss-Newton lands on the answer."""

    def __init__(self, fitter, values, speed_factor, e0, t0):
        super().__init__(fitter, values, speed_factor, e0, t0)
        ke = values["strain_threshold"] / fitter.e_th0
        kt = values["angle_threshold"] / t0
        km = values["weibull_modulus"] / fitter.m0
        young = self.summary["young_gpa"]
        ucs = 100.0 * young / 40.0 * ke ** 0.45 * kt ** 0.5 * km ** 0.06
        self.summary.update(ucs_mpa=ucs, peak_strain=3e-3 * ke ** 0.06 * kt ** 0.72 * km ** 0.11,
                            crack_initiation_mpa=ucs * 0.6 * ke ** 0.54 * kt ** -0.42,
                            peak_lateral_strain=-1.2e-3 * ke ** -0.02 * kt ** 0.87 * km ** 0.28)


#: the Gauss-Newton tests' start: E_b x 1.3, the strain threshold x 2 (the threshold ratio off by 2), the Weibull modulus x 1.5
START_FACTORS = {"youngs_modulus": 1.3, "strain_threshold": 2.0, "weibull_modulus": 1.5}


def _strength_fitter(specimen, targets, stand_in, iterations, feature_runs, **opts):
    """A stand-in fitter of E_b, both thresholds and the Weibull modulus (the Gauss-Newton stage), its truth its
    starting values (kept as ``f.e_th0``, ``f.m0`` for the stand-ins' power laws)."""
    f = _stand_in_fitter(specimen, targets, runs=4, stand_in=stand_in, **opts)
    f.options.fit = ("youngs_modulus", "strain_threshold", "angle_threshold", "weibull_modulus")
    f.options.iterations, f.options.feature_runs = iterations, feature_runs
    f.e_th0, f.m0 = f.values["strain_threshold"], f.values["weibull_modulus"]
    return f


def _started(truth: dict) -> dict:
    """``truth`` moved to the Gauss-Newton tests' start (START_FACTORS)."""
    return {k: v * START_FACTORS.get(k, 1.0) for k, v in truth.items()}


def test_gauss_newton_recovers_the_strength_parameters_of_power_laws(specimen, tmp_path):
    """The Gauss-Newton stage (summary targets) on closed-form figures: from E_b x 1.3, the strain threshold x 2 and
    the Weibull modulus x 1.5 it comes back to the truth (1 %), meets every target, and returns a checked point."""
    targets = SummaryTargets(young_gpa=40.0, ucs_mpa=100.0, peak_strain=3e-3, crack_initiation_ratio=0.6,
                             peak_lateral_strain=-1.2e-3, tolerance={k: 0.005 for k in (
                                 "young_gpa", "ucs_mpa", "peak_strain", "crack_initiation_ratio", "peak_lateral_strain")})
    f = _strength_fitter(specimen, targets, _PowerLaws, iterations=8, feature_runs=30)
    truth = dict(f.values)
    f.values = _started(truth)
    assert f.stage3() == "gauss-newton"
    summary, params, _ = f.run(str(tmp_path), progress=False)
    assert summary["converged"], summary["status"]
    for k in ("youngs_modulus", "strain_threshold", "angle_threshold", "weibull_modulus"):
        assert params[k]["value"] == pytest.approx(truth[k], rel=0.01), k
    assert any(c["source"].startswith("Gauss-Newton") for c in summary["checks"])
    assert f.calls <= 4 + 2 + 6 + 4  # scaling (two passes), one Jacobian of three thresholds, a few steps


class _PowerLawsSlowed(_PowerLaws):
    """The power laws with a quasi-static error that grows as the Weibull modulus falls (0.2 x speed factor x km^-4)
    and a dynamic offset in every stress (x (1 + qs)): a Gauss-Newton step towards the truth (m falling) fails the
    quasi-static test at the speed the scalings chose, and the platens are slowed in the middle of the stage."""

    def __init__(self, fitter, values, speed_factor, e0, t0):
        super().__init__(fitter, values, speed_factor, e0, t0)
        qs = 0.2 * speed_factor * (values["weibull_modulus"] / fitter.m0) ** -4.0
        s = self.summary
        s.update(quasi_static_error=qs, quasi_static=qs <= 0.05, ucs_mpa=s["ucs_mpa"] * (1.0 + qs),
                 crack_initiation_mpa=s["crack_initiation_mpa"] * (1.0 + qs))


def test_gauss_newton_compares_checks_at_one_platen_speed(specimen, tmp_path):
    """When a check inside the Gauss-Newton stage has to be run with slower platens, the centre it is compared with is
    checked again at the new speed (and the Jacobian measured afresh): every step is judged against a centre run at
    its own speed, so the stage does not compare dynamic offsets (on 412 spheres it stalled so: every step refused,
    the damping growing until the steps vanished).  The offset at the end's speed, at most 0.05, is inside the
    tolerance of the UCS it biases, so the fit still meets every target."""
    targets = SummaryTargets(young_gpa=40.0, ucs_mpa=100.0, peak_strain=3e-3, crack_initiation_ratio=0.6,
                             peak_lateral_strain=-1.2e-3, tolerance={"young_gpa": 0.005, "ucs_mpa": 0.06,
                                                                     "peak_strain": 0.005, "crack_initiation_ratio": 0.005,
                                                                     "peak_lateral_strain": 0.005})
    lines = []
    f = _strength_fitter(specimen, targets, _PowerLawsSlowed, iterations=12, feature_runs=40)
    f.log = lines.append
    f.values = _started(f.values)
    summary, params, _ = f.run(str(tmp_path), progress=False)
    again = [c for c in summary["checks"] if c["source"].endswith("the centre again")]
    assert again, "the platens were never slowed inside the stage: the stand-in does not test what it is for"
    assert any("checked again at that speed" in line for line in lines)
    # each re-check is the centre's values at the speed the step before it had to take
    steps = {c["source"]: c for c in summary["checks"]}
    for c in again:
        step = steps[c["source"][:-len(": the centre again")]]
        assert c["speed_factor"] == step["speed_factor"] and c["values"] != step["values"]
    # the fit meets every target at the slowed speed, and the point it returns was checked there
    assert summary["converged"], summary["status"]
    assert steps[summary["best_check"]]["speed_factor"] == again[-1]["speed_factor"]


class _CurveShape(_StandIn):
    """A stand-in whose peak strain also moves with the strain threshold (x kε^0.5) and whose curve's shape only the
    Weibull modulus sets: σ = UCS (1 - (1 - ε/ε_p)^n), n = 2 km, to the peak, then a linear drop.  E, UCS and peak
    strain leave m free; the curve's points determine it."""

    def __init__(self, fitter, values, speed_factor, e0, t0):
        super().__init__(fitter, values, speed_factor, e0, t0)
        ke = values["strain_threshold"] / fitter.e_th0
        n = 2.0 * values["weibull_modulus"] / fitter.m0
        ucs, peak = self.summary["ucs_mpa"], self.summary["peak_strain"] * ke ** 0.5
        self.summary["peak_strain"] = peak
        eps = np.linspace(0.0, 1.3 * peak, 61)
        x = eps / peak
        stress = np.where(x <= 1.0, ucs * (1.0 - np.abs(1.0 - x) ** n), ucs * (1.0 - 1.5 * (x - 1.0)))
        self.curve = {"axial_strain": eps, "axial_stress_MPa": stress, "gauge_axial_strain": eps}


def _curve_shape_fitter(specimen, curve=None):
    targets = SummaryTargets(young_gpa=40.0, ucs_mpa=100.0, peak_strain=3e-3,
                             tolerance={k: 0.005 for k in ("young_gpa", "ucs_mpa", "peak_strain")})
    f = _strength_fitter(specimen, targets, _CurveShape, iterations=10, feature_runs=30, curve=curve,
                         curve_tolerance=0.005)
    f.options.uncertainty = True
    return f


def test_gauss_newton_fits_a_lab_curve_whose_shape_only_it_determines(specimen, tmp_path):
    """A lab curve (the stand-in at the truth) among the Gauss-Newton residuals: from E_b x 1.3, the strain threshold
    x 2 and the Weibull modulus x 1.5 the fit meets E, UCS, peak strain and the curve, and comes back to the truth
    (1 %, or 3 sd of its own Laplace covariance), the Weibull modulus included, and the Laplace covariance (the curve's rows in it) calls m identifiable; with
    the same summary targets and no curve it does not come back and is reported not identifiable."""
    from calibrate.targets import LabCurve

    probe = _curve_shape_fitter(specimen)
    truth = dict(probe.values)
    lab = probe.simulate_hard(truth).curve
    curve = LabCurve(axial_strain=lab["axial_strain"][1:], axial_stress_mpa=lab["axial_stress_MPa"][1:])
    start = _started(truth)
    got = {}
    for name, c in (("curve", curve), ("summary", None)):
        f = _curve_shape_fitter(specimen, c)
        f.values = start
        assert f.stage3() == "gauss-newton" and f.curve_judged == (c is not None)
        got[name] = f.run(str(tmp_path / name), progress=False) + (f.calls,)
    summary, params, final, calls = got["curve"]
    assert summary["converged"], summary["status"]
    assert summary["curve"]["status"] == "within tolerance" and summary["curve"]["rms_misfit_fraction"] <= 0.005
    assert summary["curve"]["simulated_stress_mpa"] == pytest.approx(final.summary["curve_stress_mpa"])
    # back to the truth within what the tolerances leave: 1 %, or three of the Laplace sd the fit reports (the stage
    # stops at the first point that meets every tolerance; the curve's 0.5 % leaves m +-1.5 %)
    for k in ("youngs_modulus", "strain_threshold", "angle_threshold", "weibull_modulus"):
        assert abs(params[k]["value"] / truth[k] - 1.0) <= max(0.01, 3.0 * params[k]["sigma_relative"]), k
    assert calls <= 30 + 6  # the fit, then the sensitivity's two checks per threshold
    assert params["weibull_modulus"]["identifiable"] and summary["sensitivity"]["targets"][-1] == "curve"
    assert np.asarray(summary["sensitivity"]["curve_rows"]["matrix"]).shape == (9, 4)
    # the tolerance slack in each row's noise: log(1 + 0.005) / sqrt 3 for the three targets; for the curve's nine
    # points, uniform in the ball RMS misfit <= 0.005 x the lab peak: radius 0.005 peak sqrt 9, / sqrt(9 + 2) per
    # point, over the lab's stress there (in log)
    slack = summary["sensitivity"]["tolerance_slack_sd_log"]
    lab, peak = np.asarray(summary["curve"]["lab_stress_mpa"]), summary["curve"]["lab_peak_mpa"]
    np.testing.assert_allclose(slack[:3], math.log1p(0.005) / math.sqrt(3.0), rtol=1e-12)
    np.testing.assert_allclose(slack[3:], 0.005 * peak * 3.0 / math.sqrt(11.0) / lab, rtol=1e-12)
    # the curve's misfit is one-sided in the plot's and the checks' figures: the first check's is large
    assert summary["checks"][0]["achieved"]["curve_rms_fraction"] > summary["curve"]["tolerance"]
    summary, params, _, _ = got["summary"]
    assert "curve" not in summary
    assert abs(params["weibull_modulus"]["value"] / truth["weibull_modulus"] - 1.0) > 0.1
    assert params["weibull_modulus"]["identifiable"] is False


def test_the_curve_points_noise_is_the_seeds_covariance_made_invertible(specimen):
    """The lab curve's rows in the Laplace covariance: from K = 8 seeds' points (9 points: a singular sample
    covariance) the noise is that covariance / K shrunk halfway to its diagonal, invertible, its diagonal the seeds'
    variance / K; with one seed, each point's variance is the tolerance squared x the points; a curve with lab
    scatter adds each point's (sd / stress)^2."""
    from calibrate.targets import LabCurve

    eps = np.linspace(1e-4, 3e-3, 40)
    f = _curve_shape_fitter(specimen, LabCurve(axial_strain=eps, axial_stress_mpa=1e5 * eps * (1.0 - eps / 6e-3)))
    rng = np.random.default_rng(0)
    per = 50.0 * np.exp(rng.normal(0.0, 0.05, (8, 1)) + rng.normal(0.0, 0.01, (8, 9)))  # correlated points
    noise = f.curve_noise({"seed_curve_stress_mpa": per.tolist()})
    sample = np.cov(np.log(per), rowvar=False, ddof=1) / 8
    assert np.linalg.matrix_rank(sample) <= 7 and np.linalg.matrix_rank(noise) == 9
    np.testing.assert_allclose(np.diag(noise), np.diag(sample), rtol=1e-12)
    np.testing.assert_allclose(noise - np.diag(np.diag(noise)), 0.5 * (sample - np.diag(np.diag(sample))), rtol=1e-12)
    np.testing.assert_allclose(f.curve_noise({"seed_curve_stress_mpa": per[:1].tolist()}), np.eye(9) * 0.005**2 * 9)
    # several specimens' mean curve: each point's lab scatter (its relative sd squared) joins the diagonal
    lab = 1e5 * eps * (1.0 - eps / 6e-3)
    g = _curve_shape_fitter(specimen, LabCurve(axial_strain=eps, axial_stress_mpa=lab, stress_sd_mpa=0.1 * lab))
    np.testing.assert_allclose(g.curve_noise({"seed_curve_stress_mpa": per.tolist()}), noise + np.eye(9) * 0.1**2,
                               rtol=1e-12, atol=1e-18)


@pytest.mark.slow  # 222 s on 2 cores at 0.15 m/s (session 15); benchmarks/bench_recovery.py measures the rest
def test_gauss_newton_meets_what_the_scalings_leave_on_the_hard_model(medium, tmp_path):
    """The hard model (242 spheres, 8 seeds, float32): targets from the model's own seed mean at known parameters (the
    strain threshold x 0.3, where both terms of the breakage measure act), the fit started from the strain threshold
    x 2 and the Weibull modulus x 1.5.  The scalings meet E and UCS but not the crack initiation ratio; the
    Gauss-Newton stage then meets every target within 3 % (its own best check).  It does not assert the parameters:
    measured, these UCS figures are met within 3 % far from the truth (bench_recovery: the strain threshold x 10).
    With 4 seeds it missed the crack initiation ratio (3 %) after 46 checks: that figure's seed noise is larger."""
    from calibrate.recovery import config_values, recover

    truth = config_values(medium, SLOWER, strain_threshold=0.3)  # the truth must be quasi-static: not at FIT's 0.4 m/s
    out = recover(medium, SLOWER, truth, START_FACTORS,
                  seeds=8, truth_seeds=range(8), out_dir=str(tmp_path), log=lambda *a: None,
                  tolerance={"peak_lateral_strain": 0.06})
    assert out["converged"], out["status"]
    for k, m in out["metrics"].items():
        assert abs(m["relative_error"]) <= m["tolerance"], (k, m)
    with open(tmp_path / "summary.json") as fh:
        summary = json.load(fh)
    scaled = [c for c in summary["checks"] if c["source"].startswith("scale run") and c["verified"]]
    assert scaled and not any(c["within"] for c in scaled)  # the scalings alone did not get there
    assert summary["best_check"].startswith("Gauss-Newton")


@pytest.mark.slow  # 570 s on 2 cores (52 forward runs; session 18's bench_recovery run); bench_recovery.py is its benchmark
def test_recovery_of_the_strength_parameters_from_the_platen_curve(medium, tmp_path):
    """Issue #14 item 4 on a small specimen (242 spheres, float32, 0.1 m/s: the truth quasi-static): the targets are a
    16-seed mean that the fit's 8 seeds are not part of (seeds 100-115), on the platen travel, with the figures a
    test with lateral gauges and acoustic emission gives beside its curve (E, UCS, peak strain, sigma_ci/UCS, the
    lateral strain at the peak), the direct tensile strength (the tensile test whose strength sees the strain
    threshold: BTS does not at this particle size, docs/tension.md) and the curve's rising branch, at the issue's 3 %
    (the lateral strain 6 %).  From the issue's start (theta_th/eps_th off by 2, m x 1.5, E_b x 1.3) the fit
    converges, every parameter and the threshold ratio within the issue's 10 %, E, UCS, T and peak strain within its
    3 %, in at most its 60 forward runs (a K-seed check counting as one).  Measured (bench_recovery --specimen small,
    session 18, the same set-up): E_b +0.3 %, eps_th -0.4 %, theta_th +4.3 %, m -7.6 %, T -0.95 %, 52 forward runs.
    Without the direct tension target (session 15) the same fit also converged on this truth, but against the other
    held-out seeds 200-215 it missed narrowly (UCS +3.2 %, the curve 3.09 %) with m -9.1 % and the ratio -33 %; and
    without sigma_ci/UCS and the lateral strain m came out +185 %: the crack initiation ratio is the figure that sees
    the Weibull modulus.  This asserts the capability on one truth, not that every truth is recovered."""
    from calibrate.recovery import FITTED, config_values, recover

    config = replace_config(FIT, {"platens": {"speed": 0.1}, "loading": {"strain_measure": "platen"}})
    truth = config_values(medium, config, strain_threshold=0.3)
    tolerance = {"young_gpa": 0.03, "ucs_mpa": 0.03, "peak_strain": 0.03, "crack_initiation_ratio": 0.03,
                 "peak_lateral_strain": 0.06, "direct_tension_mpa": 0.03}
    out = recover(medium, config, truth, START_FACTORS, seeds=8, truth_seeds=range(100, 116), tolerance=tolerance,
                  out_dir=str(tmp_path), log=lambda *a: None, curve=True, curve_tolerance=0.03, keys=tuple(tolerance))
    assert out["converged"], out["status"]
    for k in FITTED:
        assert abs(out["parameter_error"][k]) <= 0.10, (k, out["parameter_error"])
    assert abs(out["threshold_ratio_error"]) <= 0.10, out["threshold_ratio_error"]
    for k in ("young_gpa", "ucs_mpa", "peak_strain", "direct_tension_mpa"):
        assert abs(out["metrics"][k]["relative_error"]) <= 0.03, (k, out["metrics"][k])
    assert out["curve"]["rms_misfit_fraction"] <= 0.03
    assert out["forward_equivalents"] <= 60


def test_a_recovery_refuses_a_truth_that_is_not_quasi_static(medium, monkeypatch):
    """Issue #14 item 0: every truth run is quasi-static.  A truth ensemble that fails the UCS scene's check (its
    platen stresses differ by more than QS_WARN before the peak: measured 8.5 % for the 242-sphere truth at 0.4 m/s)
    has a dynamic offset in its figures that a fit which slows its platens cannot meet: the recovery raises."""
    import calibrate.recovery as recovery

    from bpmjax.scenes.ucs import QuasiStaticError

    message = "UCS (the worst seed): top and bottom platen stresses differ by 8.5 % before the peak"

    class NotQuasiStatic:  # stands in for the ensemble (test_ensemble checks that its own run raises so)
        def __init__(self, setup, seeds, threads=None):
            pass

        def run(self, quasi_static="ignore"):
            assert quasi_static == "raise"  # the recovery asks for the verdict
            raise QuasiStaticError(message, None)

    monkeypatch.setattr(recovery, "SeedEnsemble", NotQuasiStatic)
    probe = recovery._probe(medium, FIT)
    with pytest.raises(ValueError, match="truth's ensemble is not quasi-static"):
        recovery.synthetic_targets(probe, recovery.config_values(medium, FIT), seeds=range(2))


class _Figures:  # a seed ensemble's result as the recovery reads it
    def __init__(self, summary):
        self.summary = summary


def test_a_recovery_takes_the_truth_bts_from_the_brazilian_check_of_its_seeds(medium, monkeypatch):
    """BTS among a recovery's targets (``calibrate.recovery.TARGET_KEYS``): the truth's BTS is the fit's Brazilian check
    (``Fitter.tension_check``) at the truth over the truth's seeds, its spread carried beside the UCS figures'; a
    check that reached no peak or is not quasi-static is refused, as a UCS truth is, and an unknown key is named."""
    import calibrate.recovery as recovery

    class Ensemble:  # the UCS truth in closed form, quasi-static
        def __init__(self, setup, seeds, threads=None):
            self.seeds = list(seeds)

        def run(self, quasi_static="ignore"):
            assert quasi_static == "raise"
            return _Figures({"young_gpa": 50.0, "ucs_mpa": 150.0, "seeds": self.seeds,
                             "seed_spread": {"young_gpa": 1.0, "ucs_mpa": 5.0}})

    class Disc:  # the Brazilian check: BTS grows with the seed number, so the mean says which seeds it ran
        def __init__(self, **verdict):
            self.verdict, self.calls = {"quasi_static": True, "quasi_static_error": 0.01, "peak_reached": True,
                                        "status": "complete", **verdict}, []

        def run(self, values, seeds):
            self.calls.append((dict(values), list(seeds)))
            per = [10.0 + s for s in seeds]
            return {"bts_mpa": float(np.mean(per)), "seed_metrics": {"bts_mpa": per},
                    "seed_spread": {"bts_mpa": float(np.std(per, ddof=1))}, **self.verdict}

    monkeypatch.setattr(recovery, "SeedEnsemble", Ensemble)
    probe = recovery._probe(medium, FIT)
    truth = recovery.config_values(medium, FIT, strain_threshold=0.3)
    probe.tension_check = Disc()
    targets, summary = recovery.synthetic_targets(probe, truth, seeds=range(100, 104), keys=("young_gpa", "ucs_mpa", "bts_mpa"))
    assert probe.tension_check.calls == [(truth, [100, 101, 102, 103])]
    assert targets.bts_mpa == pytest.approx(10.0 + 101.5) and targets.tolerance["bts_mpa"] == 0.03
    assert targets.ucs_mpa == 150.0
    assert summary["seed_spread"]["bts_mpa"] == pytest.approx(np.std([110, 111, 112, 113], ddof=1))
    assert summary["seed_spread"]["ucs_mpa"] == 5.0
    # each synthetic target carries its own noise, the standard error of the truth's 4-seed mean, as its spread (the
    # Laplace covariance adds it to the fit's seed noise, as it adds a lab target's scatter)
    assert targets.spread == pytest.approx({"young_gpa": 1.0 / 2.0, "ucs_mpa": 5.0 / 2.0,
                                            "bts_mpa": np.std([110, 111, 112, 113], ddof=1) / 2.0}, rel=1e-12)
    for verdict, match in (({"peak_reached": False, "status": "no peak (seeds [101])"}, "has no strength: no peak"),
                           ({"quasi_static": False, "quasi_static_error": 0.12}, "not quasi-static: .* 12.0 %")):
        probe.tension_check = Disc(**verdict)
        with pytest.raises(ValueError, match=match):
            recovery.synthetic_targets(probe, truth, seeds=range(2), keys=("ucs_mpa", "bts_mpa"))
    with pytest.raises(ValueError, match="not poisson"):
        recovery.synthetic_targets(probe, truth, seeds=range(2), keys=("ucs_mpa", "poisson"))


def test_a_recovery_measures_its_noise_floor_as_the_gauss_newton_stage_does(medium, monkeypatch):
    """``calibrate.recovery.at_truth``: the fit's own check at the truth (its seeds), its figures' errors against the
    targets and their cost as the Gauss-Newton stage counts it (``Fitter.residuals``: log misfit over the residual
    scale), and whether the truth itself meets the tolerances (``Fitter.score``)."""
    import calibrate.recovery as recovery

    targets = SummaryTargets(young_gpa=50.0, ucs_mpa=150.0, peak_strain=3.0e-3,
                             tolerance={"young_gpa": 0.03, "ucs_mpa": 0.03, "peak_strain": 0.06})
    f = Fitter(targets, config=FIT, specimen=medium, options=FitOptions(fit=recovery.FITTED), log=lambda *a: None)
    at = {"young_gpa": 51.0, "young_tangent_gpa": 51.0, "young_secant_gpa": 51.0, "ucs_mpa": 140.0,
          "peak_strain": 3.3e-3, "quasi_static": True, "quasi_static_error": 0.01, "peak_reached": True}
    runs = []
    monkeypatch.setattr(f, "hard_run", lambda values, speed_factor=1.0: runs.append(dict(values)) or _Figures(at))
    truth = recovery.config_values(medium, FIT, strain_threshold=0.3)
    keys = ("young_gpa", "ucs_mpa", "peak_strain")
    out = recovery.at_truth(f, truth, keys)
    assert runs == [truth]
    r = f.residuals(at, keys)
    assert out["cost"] == pytest.approx(float(r @ r))
    assert out["in_tolerances"]["ucs_mpa"] == pytest.approx(math.log(140.0 / 150.0) / 0.03)
    assert out["relative_error"]["peak_strain"] == pytest.approx(0.1)
    assert out["within"] is False  # UCS 6.7 % low against 3 %
    at.update(ucs_mpa=151.0, peak_strain=3.1e-3)
    assert recovery.at_truth(f, truth, keys)["within"] is True


def test_a_tolerance_below_the_seed_noise_is_said_with_the_seeds_it_needs():
    """``seeds_for_tolerance``: a target whose tolerance is tighter than the seeds' standard error of its mean (the
    default specimen's peak strain: 14 % per seed, 5 % over 8 seeds, against 3 %) is flagged with the fewest seeds
    whose standard error is within it; one within, or one seed, is not."""
    from calibrate.fit import seeds_for_tolerance

    for spread, achieved, tol in ((0.1, 1.0, 0.03), (0.47e-3, 3.28e-3, 0.03), (8.5, -86.0, 0.03)):
        out = seeds_for_tolerance(spread, 8, achieved, tol)
        rel = spread / abs(achieved)
        assert out["standard_error_relative"] == pytest.approx(rel / math.sqrt(8))
        k = out["seeds_needed"]
        assert rel / math.sqrt(k) <= tol < rel / math.sqrt(k - 1)  # the fewest that suffice
        assert f"--seeds {k}" in out["note"]
    assert seeds_for_tolerance(0.05, 8, 1.0, 0.03) is None  # 1.8 % standard error
    assert seeds_for_tolerance(0.5, 1, 1.0, 0.03) is None
    assert seeds_for_tolerance(math.nan, 8, 1.0, 0.03) is None


def test_the_gauss_newton_stage_starts_from_its_least_cost_check(specimen):
    """The Gauss-Newton stage minimises the sum of squared misfits in tolerances, so it starts from the check where that
    is least (found on the default specimen's recovery with BTS: it started from the check with the smaller largest
    misfit, BTS 6 tolerances off, and lost the tension stage's point), among the checks that ran every judged test and
    are quasi-static; ``best_check`` (the returned point's rule) is unchanged."""
    from calibrate.fit import best_check

    targets = SummaryTargets(young_gpa=40.0, ucs_mpa=100.0, bts_mpa=10.0,
                             tolerance={"young_gpa": 0.03, "ucs_mpa": 0.03, "bts_mpa": 0.06})
    f = _stand_in_fitter(specimen, targets, runs=4)

    def check(name, e, u, b, score, **kw):
        return {"source": name, "score": score, "measured": True, "quasi_static": True,
                "achieved": {"young_gpa": e, "ucs_mpa": u, "bts_mpa": b}, **kw}

    keys = ["young_gpa", "ucs_mpa", "bts_mpa"]
    spread = check("spread", 41.2, 103.5, 10.7, 1.17)  # three figures about one tolerance off
    one_off = check("one off", 40.0, 100.0, 9.0, 1.67)  # BTS 1.7 tolerances off, the rest met
    assert best_check([spread, one_off])["source"] == "spread"
    cost = {c["source"]: sum((math.log(c["achieved"][k] / getattr(targets, k)) / targets.tolerance[k]) ** 2 for k in keys)
            for c in (spread, one_off)}
    assert cost["one off"] < cost["spread"]  # 3.1 against 3.6
    assert f._least_cost_check([spread, one_off], keys)["source"] == "one off"
    fast = check("fast", 40.0, 100.0, 10.0, 1.2, quasi_static=False)
    no_bts = check("no BTS", 40.0, 100.0, math.nan, 2.0, measured=False)
    assert f._least_cost_check([spread, one_off, fast, no_bts], keys)["source"] == "one off"
    assert f._least_cost_check([fast], keys)["source"] == "fast"  # none has every figure: best_check's


class _StandInDirectTension:
    """The direct tension check in closed form, as measured at the recovery's truth (d log T / d log eps_th 0.975,
    theta_th 0.125): T = 60 MPa x (E_b / e0) x (eps_th / s0)^0.9 x (theta_th / t0)^0.1 (threshold scaling: the exponents
    sum to 1), quasi-static."""

    def __init__(self, e0, s0, t0):
        self.e0, self.s0, self.t0, self.calls = e0, s0, t0, 0

    def run(self, values, seeds, speed_factor=1.0):
        self.calls += 1
        t = (60.0 * values["youngs_modulus"] / self.e0 * (values["strain_threshold"] / self.s0) ** 0.9
             * (values["angle_threshold"] / self.t0) ** 0.1)
        return {"direct_tension_mpa": t, "quasi_static": True, "quasi_static_error": 0.01, "seeds": list(seeds)}


def test_a_direct_tension_target_sets_the_strain_threshold_the_crushing_disc_does_not(specimen, tmp_path):
    """The same start as the crushing disc's fit (eps_th x 2, UCS seeing the angle threshold alone): with a direct
    tension target in BTS's place the tension stage's first probe measures the test's slope in eps_th (0.9 here), the
    two tests' slopes differ by more than MIN_TENSION_SLOPE, and Newton steps on (T, UCS) land on the truth.  The
    report names the target's slope; the check is the direct tension one (``Fitter.tension_key``); the Laplace
    covariance has its row."""
    targets = SummaryTargets(young_gpa=40.0, ucs_mpa=100.0, direct_tension_mpa=60.0,
                             tolerance={"young_gpa": 0.005, "ucs_mpa": 0.005, "direct_tension_mpa": 0.005})
    f = _stand_in_fitter(specimen, targets, runs=4, uncertainty=True)
    assert f.tension_key == "direct_tension_mpa"
    truth = dict(f.values)
    f._tension = _StandInDirectTension(truth["youngs_modulus"], truth["strain_threshold"], truth["angle_threshold"])
    f.values = dict(truth, strain_threshold=2.0 * truth["strain_threshold"])
    summary, params, _ = f.run(str(tmp_path), progress=False)
    assert summary["converged"], summary["status"]
    for k in ("youngs_modulus", "strain_threshold", "angle_threshold"):
        assert params[k]["value"] == pytest.approx(truth[k], rel=2e-3), k
    m = summary["metrics"]["direct_tension_mpa"]
    assert m["status"] == "within tolerance"
    assert m["d_log_direct_tension_d_log_strain_threshold"] == pytest.approx(0.9, abs=0.05)
    # the uncertainty stage has the target's row (calibrate.sensitivity): with it, both thresholds are determined
    assert params["strain_threshold"]["identifiable"] and params["angle_threshold"]["identifiable"]


class _BoundedRatio(_StandIn):
    """Both tests in closed form, each the weaker of a strain and a bending term and both of degree 1 in the thresholds
    (threshold scaling), x = eps_th / s0 and y = theta_th / t0: T = 60 MPa (E_b / e0) / (1/x + 1/y), UCS = a (E_b / e0)
    / (1/x + b/y).  So UCS / T = (a / 60) (1/x + 1/y) / (1/x + b/y) depends on the thresholds' ratio alone and rises
    to a / 60 where the bending term no longer breaks (y >> x): the bound of a bonded-particle model's UCS / T."""
    a, b = 210.0, 3.0

    def __init__(self, fitter, values, speed_factor, e0, t0):
        super().__init__(fitter, values, speed_factor, e0, t0)
        x, y = values["strain_threshold"] / fitter.e_th0, values["angle_threshold"] / t0
        ucs = self.a * values["youngs_modulus"] / e0 / (1.0 / x + self.b / y)
        self.summary.update(ucs_mpa=ucs, crack_initiation_mpa=0.4 * ucs)


class _BoundedTension:
    """The direct tension check of ``_BoundedRatio``, quasi-static."""

    def __init__(self, e0, s0, t0):
        self.e0, self.s0, self.t0, self.calls = e0, s0, t0, 0

    def strength(self, values):
        x, y = values["strain_threshold"] / self.s0, values["angle_threshold"] / self.t0
        return 60.0 * values["youngs_modulus"] / self.e0 / (1.0 / x + 1.0 / y)

    def run(self, values, seeds, speed_factor=1.0):
        self.calls += 1
        return {"direct_tension_mpa": self.strength(values), "quasi_static": True, "quasi_static_error": 0.01,
                "seeds": list(seeds)}


def _bounded_ratio_fit(specimen, tmp_path, tension_mpa, a, b):
    """A fit of E 40 GPa, UCS 100 MPa and a direct tension target on ``_BoundedRatio`` stand-ins (UCS / T at most
    a / 60): (fitter, summary, params)."""
    stand_in = type("_Ratio", (_BoundedRatio,), {"a": a, "b": b})
    targets = SummaryTargets(young_gpa=40.0, ucs_mpa=100.0, direct_tension_mpa=tension_mpa)
    f = _stand_in_fitter(specimen, targets, runs=4, stand_in=stand_in)
    f.e_th0 = f.values["strain_threshold"]
    f._tension = _BoundedTension(f.values["youngs_modulus"], f.values["strain_threshold"], f.values["angle_threshold"])
    summary, params, _ = f.run(str(tmp_path), progress=False)
    return f, summary, params


def test_a_tensile_target_beyond_the_models_ucs_over_t_is_reported_out_of_reach(specimen, tmp_path):
    """A rock's UCS / T (29 for Lac du Bonnet's 200 and 6.9 MPa) against a model whose UCS / T is at most 3.5: the
    first tension run's ratio is below the targets' by more than REACH_PROBE_RATIO, one probe with the angle threshold
    at its bound measures the most the model gives, and the target is reported unreachable with T's least value at the
    UCS target, from that probe's figures.  The tension stage ends there: the scaling stage's point, meeting E and UCS,
    is returned and the fit has converged on the targets within reach (exit 0)."""
    from calibrate.fit import BOUNDS, PURE_STRAIN_UCS_PER_E

    f, summary, params = _bounded_ratio_fit(specimen, tmp_path, tension_mpa=100.0 / 29.0, a=210.0, b=3.0)
    assert summary["converged"] and "direct_tension_mpa unreachable" in summary["status"], summary["status"]
    for key in ("young_gpa", "ucs_mpa"):
        assert summary["metrics"][key]["status"] == "within tolerance"
    probe = [c for c in f.state.checks if c["source"].startswith("tension reach probe")]
    assert len(probe) == 1 and f._tension.calls == 2  # the first tension run and the probe, nothing after
    v = probe[0]["values"]
    assert v["angle_threshold"] == BOUNDS["angle_threshold"][1]
    young = [c for c in f.state.checks if c["source"].startswith("tension run 1")][0]["achieved"]["young_gpa"]
    assert v["strain_threshold"] == pytest.approx(100.0 / (PURE_STRAIN_UCS_PER_E * young * 1e3), rel=1e-12)
    # the probe's UCS / T from the closed forms at its point, and the reach it gives at the UCS target
    x, y = v["strain_threshold"] / f.e_th0, v["angle_threshold"] / f._tension.t0
    q = 210.0 / 60.0 * (1.0 / x + 1.0 / y) / (1.0 / x + 3.0 / y)
    m = summary["metrics"]["direct_tension_mpa"]
    assert m["status"].startswith("unreachable") and m["reachable_range"][1] is None
    assert m["reachable_range"][0] == pytest.approx(100.0 / q, rel=1e-9)
    assert m["reachable_ucs_over_tension_max"] == pytest.approx(q, rel=1e-9) and q < 3.5
    # achieved: T at the returned point (its tensile check, as recorded)
    best = params["strain_threshold"]["value"], params["angle_threshold"]["value"]
    expect = f._tension.strength(dict(f.state.values, strain_threshold=best[0], angle_threshold=best[1],
                                      youngs_modulus=params["youngs_modulus"]["value"]))
    assert m["achieved"] == pytest.approx(expect, rel=1e-9)
    # the probe's point is reported as the nearest the model gets (not returned): its thresholds and figures
    near = m["nearest_reachable"]
    assert (near["strain_threshold"], near["angle_threshold"]) == (v["strain_threshold"], v["angle_threshold"])
    assert near["direct_tension_mpa"] == pytest.approx(f._tension.strength(v), rel=1e-12)
    assert near["ucs_mpa"] == pytest.approx(210.0 * v["youngs_modulus"] / f._tension.e0 / (1.0 / x + 3.0 / y), rel=1e-12)
    assert near["direct_tension_mpa"] < m["achieved"] and "nearest_reachable" in m["status"]
    assert (near["young_gpa"], near["poisson"]) == (probe[0]["achieved"]["young_gpa"], probe[0]["achieved"]["poisson"])
    assert f"E is {near['young_gpa']:.1f} GPa" in m["status"]


def test_a_tensile_target_within_the_probes_reach_is_fitted_on(specimen, tmp_path):
    """The same fit on a model that reaches UCS / T = 10: the targets' 6 is more than REACH_PROBE_RATIO x the first
    run's (about 1.9), so the probe runs, finds it within reach, and the tension stage goes on to meet T and UCS."""
    f, summary, _ = _bounded_ratio_fit(specimen, tmp_path, tension_mpa=100.0 / 6.0, a=600.0, b=30.0)
    assert any(c["source"].startswith("tension reach probe") for c in f.state.checks)
    assert "direct_tension_mpa" not in f.unreachable()
    assert summary["converged"], summary["status"]
    assert summary["metrics"]["direct_tension_mpa"]["status"] == "within tolerance"


def test_a_fit_takes_one_tensile_target():
    with pytest.raises(TargetError, match="keep one of the two"):
        SummaryTargets(ucs_mpa=100.0, bts_mpa=8.0, direct_tension_mpa=6.0)
