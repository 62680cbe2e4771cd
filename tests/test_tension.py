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
