"""The Brazilian check of a UCS calibration (calibrate.tension): each member is the `bpmjax brazilian` run of its
seed built from a config carrying the candidate's values, BTS scales exactly with E_b, the check's figures are
the means and spreads of those separate runs, and the disc belongs to the UCS config."""
import math

import numpy as np
import pytest

from bpmjax.scenes import brazilian as bz
from bpmjax.scenes.ucs import load_config, replace_config
from calibrate.defaults import DEFAULT_CONFIG
from calibrate.tension import REFERENCE_MODULUS, SPEED, SPREAD_METRICS, TensionCheck, brazilian_config

# the calibration's default problem in float64: a 12 mm x 6 mm disc of 96 spheres
CONFIG = replace_config(load_config(DEFAULT_CONFIG), {"simulation": {"precision": "float64"}})
E0 = float(CONFIG["beams"]["youngs_modulus"])
# a candidate away from the config's parameters (E_b x 2: lambda = 2), near the main job's fitted thresholds
VALUES = {"youngs_modulus": 2.0 * E0, "strain_threshold": 4.5e-3, "angle_threshold": 0.022, "weibull_modulus": 5.0}
SEEDS = [0, 1, 2]
# 40 x the quasi-static speed: a short run (the exactness checked here does not need a quasi-static test)
FAST = 40.0


@pytest.fixture(scope="module")
def check():
    return TensionCheck(CONFIG, threads=2)


@pytest.fixture(scope="module")
def result(check):
    return check.run(VALUES, SEEDS, speed_factor=FAST)


@pytest.fixture(scope="module")
def singles(check):
    """The independent road: `bpmjax brazilian` (run_brazilian) of each seed, built from a Brazilian config with the
    candidate's values written out by the similarity rules (E_b x lambda, dt / sqrt(lambda), platen speed and viscous
    damping x sqrt(lambda); the contact modulus is the beam modulus), one after the other in this thread."""
    lam = VALUES["youngs_modulus"] / E0
    cfg0 = brazilian_config(CONFIG)
    dt0 = float(bz.build_brazilian(cfg0, specimen=check.disc).params.dt)  # the disc's own step at the config
    runs = []
    for s in SEEDS:
        cfg = brazilian_config(CONFIG, overrides={
            "beams": {**VALUES, "seed": s},
            "platens": {"speed": cfg0["platens"]["speed"] * FAST * math.sqrt(lam)},
            "damping": {"viscous": CONFIG["damping"]["viscous"] * math.sqrt(lam)},
            "simulation": {"dt": dt0 / math.sqrt(lam)},
        })
        runs.append(bz.run_brazilian(bz.build_brazilian(cfg, specimen=check.disc), quasi_static="ignore",
                                     write_h5=False))
    return runs


def test_a_member_is_the_brazilian_run_of_its_seed(check, singles):
    """Member seed s: the check's set-up with seed_model's draws, run by run_brazilian, equals the run built from
    a config with [beams] seed = s and the candidate's values: the same curve, point for point."""
    assert len({round(r.summary["bts_mpa"], 9) for r in singles}) == len(SEEDS)  # the seeds do differ
    setup = check.setup(VALUES, speed_factor=FAST)
    for k in (0, 2):
        member = check.member(setup, SEEDS[k])
        own = singles[k]
        assert member.steps == own.steps
        for col in bz.CURVE_COLUMNS:
            np.testing.assert_allclose(member.curve[col], own.curve[col], rtol=1e-9, atol=1e-12, err_msg=col)
        assert member.summary["bts_mpa"] == pytest.approx(own.summary["bts_mpa"], rel=1e-9)
    # the candidate's parameters are the config road's
    assert float(setup.params.dt) == pytest.approx(own.summary["dt_s"], rel=1e-12)
    assert setup.speed == pytest.approx(own.setup.speed, rel=1e-12)


def test_the_figures_are_means_over_the_seeds_with_their_spread(result, singles):
    assert result["seeds"] == SEEDS
    for m in SPREAD_METRICS:
        own = np.array([r.summary[m] for r in singles])
        np.testing.assert_allclose(result["seed_metrics"][m], own, rtol=1e-9)
        assert result[m] == pytest.approx(own.mean(), rel=1e-9)
        assert result["seed_spread"][m] == pytest.approx(own.std(ddof=1), rel=1e-9)
    assert result["quasi_static_error"] == pytest.approx(max(r.summary["quasi_static_error"] for r in singles),
                                                         rel=1e-9)
    assert result["quasi_static"] == all(r.summary["quasi_static_error"] <= 0.05 for r in singles)
    assert result["seed_steps"] == [r.steps for r in singles] and result["steps"] == max(r.steps for r in singles)
    assert result["n_particles"] == singles[0].summary["n_particles"] and result["wall_seconds"] > 0


def test_bts_scales_exactly_with_the_beam_modulus(check, result):
    """Similarity: E_b x 3 (every stiffness x 3, dt / sqrt 3, platen speed and damping x sqrt 3) takes the same
    steps and every force is 3 x larger: BTS x 3; the travel at the peak is the same.  One seed: no spread."""
    stiff = check.run({**VALUES, "youngs_modulus": 3.0 * VALUES["youngs_modulus"]}, SEEDS[:1], speed_factor=FAST)
    assert stiff["steps"] == result["seed_steps"][0]
    assert stiff["bts_mpa"] == pytest.approx(3.0 * result["seed_metrics"]["bts_mpa"][0], rel=1e-9)
    assert stiff["peak_force_kn"] == pytest.approx(3.0 * result["seed_metrics"]["peak_force_kn"][0], rel=1e-9)
    assert stiff["peak_displacement_mm"] == pytest.approx(result["seed_metrics"]["peak_displacement_mm"][0], rel=1e-9)
    assert stiff["dt_s"] == pytest.approx(result["dt_s"] / math.sqrt(3.0), rel=1e-12)
    assert stiff["speed_m_s"] == pytest.approx(result["speed_m_s"] * math.sqrt(3.0), rel=1e-12)
    assert stiff["seed_spread"]["bts_mpa"] == 0.0


def test_the_disc_belongs_to_the_ucs_config(check):
    cfg = check.config
    sp, usp = cfg["specimen"], CONFIG["specimen"]
    for k in ("r_min", "r_max", "seed", "refill", "gap_tolerance"):
        assert sp[k] == usp[k], k
    assert sp["file"] is None and sp["diameter"] == usp["diameter"] and sp["thickness"] == 0.5 * usp["diameter"]
    for section in ("beams", "contacts", "damping"):
        assert cfg[section] == CONFIG[section], section
    for k in ("precision", "curve_every", "dt_safety"):
        assert cfg["simulation"][k] == CONFIG["simulation"][k], k
    assert cfg["simulation"]["dt"] == "auto"  # the disc's own critical step
    assert cfg["platens"]["friction"] == bz.BRAZILIAN_SCHEMA["platens"]["friction"][1]
    assert cfg["platens"]["speed"] == pytest.approx(SPEED * math.sqrt(E0 / REFERENCE_MODULUS))
    # the packed disc: the config's spheres, D across and D/2 thick
    r = np.asarray(check.disc.radii)
    assert usp["r_min"] <= r.min() and r.max() <= usp["r_max"]
    base = check.base()
    assert base.diameter == pytest.approx(usp["diameter"], rel=0.05)
    assert base.thickness == pytest.approx(0.5 * usp["diameter"], rel=0.05)
    assert base.model.spec.disorder
    # no disorder stays none (a None key is kept), and overrides come last
    plain = brazilian_config(replace_config(CONFIG, {"beams": {"weibull_modulus": None}}),
                             overrides={"platens": {"friction": 0.3}})
    assert plain["beams"]["weibull_modulus"] is None and plain["platens"]["friction"] == 0.3
    with pytest.raises(ValueError, match="unknown candidate"):
        check.setup({"youngs_modulus": E0, "speed": 1.0})


def test_a_float32_check_runs_its_disc_in_float64_where_float32_cannot_resolve_its_platen(check):
    """The calibration's config is float32; at the check's quasi-static speed its disc's platen moves less per step
    than ROUNDOFF_TRAVEL float32 spacings of the disc's coordinates (position_resolution of the float32 build), so
    the check builds the disc in float64 and says why; at a speed ROUNDOFF_TRAVEL spacings per step and more the
    float32 disc resolves it and stays float32.  64-bit JAX off: the float64 disc is refused, not made float32."""
    import jax

    cfg32 = load_config(DEFAULT_CONFIG)
    assert cfg32["simulation"]["precision"] == "float32"
    c32 = TensionCheck(cfg32, disc=check.disc, threads=1)
    own = bz.build_brazilian(c32.config, specimen=check.disc)  # the config's own precision
    assert np.dtype(own.model.spec.dtype) == np.float32
    spacing, travel = bz.position_resolution(own)
    assert travel < bz.ROUNDOFF_TRAVEL * spacing
    base = c32.base()
    assert np.dtype(base.model.spec.dtype) == np.float64 and c32.precision_note is not None
    assert "float32 spacing" in c32.precision_note
    assert float(base.params.dt) == pytest.approx(float(own.params.dt), rel=1e-5)  # the same disc and step
    fast = 1.01 * bz.ROUNDOFF_TRAVEL * spacing / travel
    assert np.dtype(c32.base(speed_factor=fast).model.spec.dtype) == np.float32
    assert np.dtype(c32.setup(VALUES, speed_factor=fast).model.spec.dtype) == np.float32
    assert np.dtype(c32.setup(VALUES).model.spec.dtype) == np.float64
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match="jax_enable_x64"):
            c32.base()
    finally:
        jax.config.update("jax_enable_x64", True)


def test_a_candidates_critical_step_is_its_own(check):
    """At lambda = E_b / E_b,config = 4 every stiffness is 4 x larger and the masses the same: the candidate's
    critical steps (quoted against its dt in the runner's messages) are half the base's, as its dt is, and equal
    the critical steps of the disc built from a config with that modulus and the similarity's other rules: viscous
    damping x 2 and every speed x 2, the contacts' design impact speed max_speed included (the contact limit is
    the Hertz time of an impact at max_speed, ~ E^-0.4 v^-0.2: x 4^-0.5 only with v x 2)."""
    base = check.base()
    cand = check.setup({**VALUES, "youngs_modulus": 4.0 * E0})
    assert set(cand.critical_time_step) == set(base.critical_time_step)
    for k, v in base.critical_time_step.items():
        assert cand.critical_time_step[k] == pytest.approx(0.5 * v, rel=1e-12), k
    assert float(cand.params.dt) == pytest.approx(0.5 * float(base.params.dt), rel=1e-12)
    own = bz.build_brazilian(brazilian_config(CONFIG, overrides={
        "beams": {"youngs_modulus": 4.0 * E0}, "damping": {"viscous": 2.0 * CONFIG["damping"]["viscous"]},
        "contacts": {"max_speed": 2.0 * CONFIG["contacts"]["max_speed"]}}), specimen=check.disc)
    for k, v in own.critical_time_step.items():
        assert cand.critical_time_step[k] == pytest.approx(v, rel=1e-6), k


def test_a_member_cut_off_before_its_peak_has_no_bts_and_the_budget_reaches_the_peak(check, result):
    """The derived step budget (D x max(PEAK_TRAVEL_FACTOR eps_th, ANGLE_TRAVEL_FACTOR theta_th) of platen travel) takes every seed of the small
    disc to its stop criterion, the peak inside the budget; the same member stopped at a step limit one curve
    point before its peak reports no peak, no BTS, and says which limit to raise; so does the check."""
    from calibrate.tension import ANGLE_TRAVEL_FACTOR, PEAK_TRAVEL_FACTOR, step_budget

    setup = check.setup(VALUES, speed_factor=FAST)
    steps, travel = step_budget(setup)
    assert travel == pytest.approx(max(PEAK_TRAVEL_FACTOR * VALUES["strain_threshold"],
                                       ANGLE_TRAVEL_FACTOR * VALUES["angle_threshold"]) * setup.diameter, rel=1e-12)
    assert steps == setup.steps_to(travel)
    assert result["step_budget"] == steps and result["budget_travel_mm"] == pytest.approx(travel * 1e3)
    assert result["peak_reached"] and all(result["seed_peak_reached"])
    assert max(result["seed_steps"]) <= steps
    assert max(result["seed_metrics"]["peak_displacement_mm"]) < travel * 1e3
    assert math.isfinite(result["bts_mpa"]) and not result["status"].startswith("no peak")  # (FAST: not quasi-static)
    # one curve point before seed 0's peak
    every = setup.curve_every
    per_step = setup.speed * float(setup.params.dt) * 1e3  # mm
    peak_step = result["seed_metrics"]["peak_displacement_mm"][0] / per_step
    cut = int(peak_step // every) * every - every
    assert cut > 0
    short = check.member(setup, SEEDS[0], max_steps=cut)
    s = short.summary
    assert short.steps == cut and s["peak_reached"] is False and s["end"] == "step limit"
    assert math.isnan(s["bts_mpa"]) and math.isnan(s["peak_force_kn"]) and math.isnan(s["peak_displacement_mm"])
    assert s["status"].startswith("no peak") and "max_steps" in s["status"]
    assert s["largest_force_kn"] < result["seed_metrics"]["peak_force_kn"][0]
    out = check.run(VALUES, SEEDS[:1], speed_factor=FAST, max_steps=cut)
    assert out["peak_reached"] is False and math.isnan(out["bts_mpa"]) and out["status"].startswith("no peak")
