"""Seed ensembles (calibrate.ensemble): each member is the `bpmjax ucs` run of its seed, the ensemble's figures
are the means over those independent single runs, and a fit judges the mean (threads change nothing)."""
import dataclasses
import json
import math

import numpy as np
import pytest

from bpmjax.packing.specimen import pack
from bpmjax.scenes.ucs import QuasiStaticError, build_ucs, load_config, replace_config, run_ucs
from calibrate.defaults import DEFAULT_CONFIG
from calibrate.ensemble import SPREAD_METRICS, SeedEnsemble, seed_model
from calibrate.fit import FitOptions, Fitter
from calibrate.targets import SummaryTargets

# the calibration's default problem in float64, at 0.15 m/s: quasi-static on this 242-sphere specimen
CONFIG = replace_config(load_config(DEFAULT_CONFIG), {"platens": {"speed": 0.15}, "simulation": {"precision": "float64"}})
SEEDS = [0, 1, 2]


@pytest.fixture(scope="module")
def specimen():
    return pack("cylinder", diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3, gap_tolerance=0.2,
                refill=False)


def seeded(specimen, seed):
    return build_ucs(replace_config(CONFIG, {"beams": {"seed": seed}}), specimen=specimen)


@pytest.fixture(scope="module")
def singles(specimen):
    """The independent road: `bpmjax ucs` (run_ucs) of each seed, built from its own config."""
    return [run_ucs(seeded(specimen, s), quasi_static="ignore") for s in SEEDS]


@pytest.fixture(scope="module")
def ensemble(specimen):
    return SeedEnsemble(seeded(specimen, SEEDS[0]), SEEDS, threads=2).run()


def test_a_member_has_the_draws_of_a_build_with_its_seed(specimen):
    base = seeded(specimen, 0)
    for s in (1, 7):
        own = seeded(specimen, s).model.topology
        member = seed_model(base.model, s).topology
        np.testing.assert_array_equal(np.asarray(member.beam_u_strain), np.asarray(own.beam_u_strain))
        np.testing.assert_array_equal(np.asarray(member.beam_u_angle), np.asarray(own.beam_u_angle))
    assert not np.array_equal(np.asarray(seed_model(base.model, 1).topology.beam_u_strain),
                              np.asarray(base.model.topology.beam_u_strain))


def test_each_member_is_the_single_run_of_its_seed(ensemble, singles):
    """Member k's curve is run_ucs's for seed k, built from a config with that seed, and its metrics are that run's."""
    assert len({round(r.summary["ucs_mpa"], 6) for r in singles}) == len(SEEDS)  # the seeds do differ
    for k, r in enumerate(singles):
        n = len(r.curve["axial_stress_MPa"])
        assert len(ensemble.members[k]["axial_stress_MPa"]) >= n
        for col in ("axial_strain", "axial_stress_MPa", "lateral_strain", "broken_beams"):
            np.testing.assert_allclose(ensemble.members[k][col][:n], r.curve[col], rtol=1e-9, atol=1e-12)
        for m in SPREAD_METRICS:
            a, b = ensemble.summary["seed_metrics"][m][k], r.summary[m]
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9), m


def test_the_figures_are_means_over_the_seeds_with_their_spread(ensemble, singles):
    s = ensemble.summary
    assert s["seeds"] == SEEDS
    for m in ("young_gpa", "poisson", "ucs_mpa", "peak_strain"):
        own = np.array([r.summary[m] for r in singles])
        assert s[m] == pytest.approx(own.mean(), rel=1e-9)
        assert s["seed_spread"][m] == pytest.approx(own.std(ddof=1), rel=1e-9)
    # the worst seed's quasi-static error is the ensemble's
    assert s["quasi_static_error"] == pytest.approx(max(r.summary["quasi_static_error"] for r in singles), rel=1e-9)
    assert s["quasi_static"] == all(r.summary["quasi_static"] for r in singles)
    # the mean curve: point by point over the members, with its band
    c = ensemble.curve
    n = min(len(m["axial_stress_MPa"]) for m in ensemble.members)  # the points every seed has
    assert len(c["axial_stress_MPa"]) == n
    members = np.array([m["axial_stress_MPa"][:n] for m in ensemble.members])
    np.testing.assert_allclose(c["axial_stress_MPa"], members.mean(0), rtol=1e-12)
    np.testing.assert_allclose(c["axial_stress_sd_MPa"], members.std(0, ddof=1), rtol=1e-9, atol=1e-12)
    # its peak is below the mean of the peaks (the seeds peak at different strains)
    assert s["mean_curve"]["ucs_mpa"] <= s["ucs_mpa"] + 1e-9


def test_the_seeds_of_an_ensemble_are_distinct(specimen):
    with pytest.raises(ValueError, match="distinct"):
        SeedEnsemble(seeded(specimen, 0), [1, 1])


def test_a_fit_judges_the_mean_of_its_seeds(specimen, singles, ensemble, tmp_path):
    """One scaling run with three seeds: what the fit reports as achieved is the mean of the three single runs at
    the checked point, with their spread; fit.png shows the band.  The fit runs its seeds one at a time
    (threads=1), the ensemble fixture two at a time: the same curve bit for bit."""
    young = float(np.mean([r.summary["young_gpa"] for r in singles]))
    ucs = float(np.mean([r.summary["ucs_mpa"] for r in singles]))
    # targets the first check meets (the config's own parameters): no second run
    f = Fitter(SummaryTargets(young_gpa=young, ucs_mpa=ucs), config=CONFIG, specimen=specimen,
               options=FitOptions(fit=("youngs_modulus", "strain_threshold", "angle_threshold"), seeds=3, scale_runs=1,
                                  iterations=1, threads=1, uncertainty=False), log=lambda *a: None)
    assert f.seeds() == SEEDS
    summary, _, final = f.run(str(tmp_path))
    assert summary["seeds"] == SEEDS
    assert summary["converged"], summary["status"]
    e = summary["metrics"]["ucs_mpa"]
    assert e["achieved"] == pytest.approx(ucs, rel=1e-9)
    spread = float(np.std([r.summary["ucs_mpa"] for r in singles], ddof=1))
    assert e["seed_spread"] == pytest.approx(spread, rel=1e-9)
    assert e["standard_error"] == pytest.approx(spread / math.sqrt(3), rel=1e-9)
    assert (tmp_path / "fit.png").stat().st_size > 0
    for col in ensemble.curve:
        np.testing.assert_array_equal(final.curve[col], ensemble.curve[col])
    with open(tmp_path / "summary.json") as fh:
        assert json.load(fh)["metrics"]["young_gpa"]["seed_spread"] > 0


def test_an_ensemble_asked_to_raise_raises_on_its_worst_seed(specimen, singles):
    """run(quasi_static="raise") raises QuasiStaticError, with the ensemble's result, when one seed's platen stresses
    disagree beyond the UCS scene's limit (here the seeds' own runs, one marked 20 % off), as run_ucs does; "ignore"
    returns the same verdict in the summary."""
    ens = SeedEnsemble(seeded(specimen, SEEDS[0]), SEEDS)
    assert ens._result(singles, 0.0, "raise").summary["quasi_static"]  # the runs themselves are quasi-static
    fast = [dataclasses.replace(r, summary={**r.summary, "quasi_static_error": 0.2 if k == 1 else
                                            r.summary["quasi_static_error"]}) for k, r in enumerate(singles)]
    with pytest.raises(QuasiStaticError, match="differ by 20.0 %") as e:
        ens._result(fast, 0.0, "raise")
    assert not e.value.result.summary["quasi_static"] and e.value.result.summary["quasi_static_error"] == 0.2
    assert not ens._result(fast, 0.0, "ignore").summary["quasi_static"]
