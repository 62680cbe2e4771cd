# The direct tension test (bpmjax.scenes.direct_tension, `bpmjax direct-tension`): a closed form on a chain of
# spheres in float64 and float32, the strength's dependence on the two thresholds on the calibration's specimen, and
# the command's outputs and exit codes.
import json
import math

import numpy as np
import pytest

from bpmjax.cli import main as cli_main
from bpmjax.packing.specimen import Specimen
from bpmjax.scenes import direct_tension as dtn
from bpmjax.scenes.ucs import load_config, replace_config

R = 1.0e-3  # m, the chain's spheres
SMALL = """
[specimen]
diameter = 0.008
height = 0.016
r_min = 0.8e-3
r_max = 1.1e-3

[platens]
speed = 0.05
"""


def _chain(n=3):
    """n touching spheres of radius R along z, bonded in a row: the grips take the two end spheres."""
    x = np.zeros((n, 3))
    x[:, 2] = 2.0 * R * np.arange(n)
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    return Specimen(x, np.full(n, R), np.zeros(n, int), pairs)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_a_chain_breaks_at_the_closed_form_strength(precision):
    """Three spheres in a row, the end ones gripped: the two beams (length L = 2R, diameter L/6, no disorder) carry
    the same axial force and nothing bends, so both reach eps_th together and the chain fails at the beams' axial
    force F = E_b (pi d^2 / 4) eps_th.  Over the chain's cross-section pi D^2 / 4 (D = 2R) that is the strength; the
    grips are rigid, so the growth of their separation is the two beams' stretch, 2 L eps_th at the peak, and the
    strain over H0 = 6R is (2/3) eps_th; the secant modulus is the chain's stiffness E_b A_b / (2L) x H0 / A0."""
    cfg = load_config(overrides={"platens": {"speed": 0.01}, "simulation": {"precision": precision}})
    cfg.sections["beams"]["weibull_modulus"] = None  # every beam at the thresholds themselves
    setup = dtn.build_tension(cfg, specimen=_chain())
    assert [len(g) for g in setup.grips] == [1, 1]
    res = dtn.run_tension(setup, quasi_static="raise")
    s = res.summary
    beams = cfg["beams"]
    e_b, eps = float(beams["youngs_modulus"]), float(beams["strain_threshold"])
    length = 2.0 * R
    a_beam = math.pi * (float(beams["diameter_ratio"]) * length) ** 2 / 4.0
    a0 = math.pi * (2.0 * R) ** 2 / 4.0
    assert s["peak_reached"] and s["broken_at_peak"] == 0
    # the record is made of chunk means, so its largest point lies up to a chunk before the break: measured -0.12 %
    # (float64) and -0.10 % (float32) in strength and peak strain, the modulus to 2e-14 and 1.4e-5
    assert s["direct_tension_mpa"] == pytest.approx(e_b * a_beam * eps / a0 / 1e6, rel=3e-3)
    assert s["peak_strain"] == pytest.approx(2.0 / 3.0 * eps, rel=3e-3)
    assert s["young_secant_gpa"] == pytest.approx(e_b * a_beam / (2.0 * length) * 6.0 * R / a0 / 1e9, rel=3e-3)
    assert s["height_m"] == pytest.approx(6.0 * R) and s["diameter_m"] == pytest.approx(2.0 * R)


def test_the_strength_follows_the_strain_threshold_not_the_angle_threshold():
    """Why the test exists: on the calibration's specimen (the shipped default, 412 spheres) at the recovery's truth
    (the thresholds where both breakage terms act in the UCS test), the direct tensile strength moves with eps_th
    nearly in proportion and hardly with theta_th, where the UCS test and the Brazilian disc move with theta_th
    (docs/tension.md).  One seed, float32, the strain and the angle threshold each x 0.7."""
    from calibrate.defaults import DEFAULT_CONFIG

    base = replace_config(load_config(DEFAULT_CONFIG), {"platens": {"speed": 0.05},
                                                        "beams": {"diameter_ratio": 1.0 / 6.0}})
    eps, theta = 0.3 * float(base["beams"]["strain_threshold"]), float(base["beams"]["angle_threshold"])

    def strength(e, t):
        cfg = replace_config(base, {"beams": {"strain_threshold": e, "angle_threshold": t}})
        return dtn.run_tension(dtn.build_tension(cfg), quasi_static="raise").summary["direct_tension_mpa"]

    t0 = strength(eps, theta)
    slope_eps = math.log(strength(0.7 * eps, theta) / t0) / math.log(0.7)
    slope_theta = math.log(strength(eps, 0.7 * theta) / t0) / math.log(0.7)
    assert slope_eps > 0.5, slope_eps
    assert abs(slope_theta) < 0.2, slope_theta


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("direct_tension")
    config = root / "small.toml"
    config.write_text(SMALL)
    out = root / "out"
    rc = cli_main(["direct-tension", "--config", str(config), "--out", str(out), "--quiet"])
    return {"rc": rc, "out": out, "config": config, "root": root}


def test_the_command_writes_its_outputs_with_units(small):
    assert small["rc"] == 0
    out = small["out"]
    for name in dtn.OUTPUTS:
        assert (out / name).exists(), name
    with open(out / "summary.json") as fh:
        s = json.load(fh, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert s["peak_reached"] and s["quasi_static"] and s["direct_tension_mpa"] > 0
    assert "MPa" in s["units"] and "GPa" in s["units"]
    header = (out / "curve.csv").read_text().splitlines()[0].split(",")
    assert header == dtn.CURVE_COLUMNS
    data = np.loadtxt(out / "curve.csv", delimiter=",", skiprows=1)
    k = int(np.argmax(data[:, 1]))
    assert data[k, 1] == pytest.approx(s["direct_tension_mpa"]) and data[k, 0] == pytest.approx(s["peak_strain"])


def test_a_run_cut_off_before_its_peak_says_so_and_exits_4(small, capsys):
    cfg = small["root"] / "short.toml"
    cfg.write_text(SMALL + "\n[loading]\nstrain_limit = 1e-4\n")
    out = small["root"] / "short"
    rc = cli_main(["direct-tension", "--config", str(cfg), "--out", str(out), "--quiet"])
    assert rc == dtn.EXIT_NOT_QUASI_STATIC
    with open(out / "summary.json") as fh:
        s = json.load(fh)
    assert not s["peak_reached"] and s["direct_tension_mpa"] is None and s["status"].startswith("no peak")
    assert "strain_limit" in capsys.readouterr().err


def test_bad_input_names_the_file_and_key(small, capsys):
    cfg = small["root"] / "bad.toml"
    cfg.write_text(SMALL.replace("speed = 0.05", "speed = -1"))
    rc = cli_main(["direct-tension", "--config", str(cfg), "--out", str(small["root"] / "bad"), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "speed" in err


def test_the_calibration_check_is_the_command_run_seed_by_seed(small, tmp_path):
    """Two roads to one number: the calibration's direct tension check (``calibrate.tension.DirectTensionCheck``: the
    config's candidate values, each seed's Weibull draws put into one build) over seeds 0 and 1, against
    `bpmjax direct-tension` run once per seed with ``[beams] seed = s`` in its config file; the check's mean is the
    mean of the two commands' strengths."""
    from calibrate.tension import DIRECT_SPEED, DirectTensionCheck, REFERENCE_MODULUS

    cfg = load_config(str(small["config"]))
    beams = cfg["beams"]
    values = {k: float(beams[k]) for k in ("youngs_modulus", "strain_threshold", "angle_threshold", "weibull_modulus",
                                           "diameter_ratio")}
    assert DIRECT_SPEED * math.sqrt(values["youngs_modulus"] / REFERENCE_MODULUS) == pytest.approx(0.05)  # SMALL's speed
    check = DirectTensionCheck(cfg, threads=1)
    out = check.run(values, [0, 1])
    assert out["peak_reached"] and out["quasi_static"]
    strengths = []
    for seed in (0, 1):
        path = tmp_path / f"seed{seed}.toml"
        path.write_text(SMALL + f"\n[beams]\nseed = {seed}\n")
        rc = cli_main(["direct-tension", "--config", str(path), "--out", str(tmp_path / f"out{seed}"), "--quiet"])
        assert rc == 0
        with open(tmp_path / f"out{seed}" / "summary.json") as fh:
            strengths.append(json.load(fh)["direct_tension_mpa"])
    assert strengths[0] != strengths[1]  # the seeds' draws differ
    np.testing.assert_allclose(out["seed_metrics"]["direct_tension_mpa"], strengths, rtol=1e-6)
    assert out["direct_tension_mpa"] == pytest.approx(np.mean(strengths), rel=1e-6)
