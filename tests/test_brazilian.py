# The Brazilian (splitting) tensile test (bpmjax.scenes.brazilian) and the bts_mpa target.
# Time: measured 30-34 s for the whole file (pytest's own figure 30.3 s, 32.6 s with the start-up) on the
# shared 2-core machine: one 104-sphere float64 disc run through the command's handler at the default speed
# (module fixture, about 23 s of it), a 4 m/s run of the same disc for exit code 4 (the same compiled step).
# test_slow_float32_disc_names_the_rounding_of_its_positions adds 31 s (its float32 step's compile; measured with
# the whole file, 16 tests in 70.6 s).
import dataclasses
import json
import math
import os

import h5py
import numpy as np
import pytest

from bpmjax.cli import main as cli_main
from bpmjax.scenes import brazilian as bz
from bpmjax.scenes.ucs import QS_WARN
from calibrate.targets import METRICS, ROCKS, SummaryTargets, TargetError, read_targets, rock_targets

# a disc of 104 spheres (8 across its diameter, as the default disc): it fails as the default one does
TINY = """
[specimen]
diameter = 0.012
thickness = 0.006
r_min = 0.8e-3
r_max = 1.1e-3

[simulation]
precision = "float64"
"""


def _strict_json(path):
    def refuse(name):
        raise ValueError(f"{path}: {name} is not JSON")

    with open(path) as fh:
        return json.load(fh, parse_constant=refuse)


def _curve(path):
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, k] for k, name in enumerate(header)}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny disc at the default platen speed, run once through the command's handler."""
    root = tmp_path_factory.mktemp("brazilian")
    config = root / "tiny.toml"
    config.write_text(TINY)
    out = root / "out"
    rc = cli_main(["brazilian", "--config", str(config), "--out", str(out), "--quiet"])
    return {"rc": rc, "out": out, "config": config, "root": root}


def test_outputs_and_strict_summary(tiny):
    assert tiny["rc"] == 0
    out = tiny["out"]
    for name in bz.OUTPUTS:
        assert os.path.getsize(out / name) > 0, name
    s = _strict_json(out / "summary.json")
    for key in ("bts_mpa", "peak_force_kn", "diameter_m", "thickness_m", "quasi_static_error", "quasi_static",
                "status", "units"):
        assert key in s, key
    assert s["status"] == "complete" and s["quasi_static"] is True
    assert s["peak_reached"] is True and s["end"] == "stop criterion" and s["largest_force_kn"] == s["peak_force_kn"]
    assert s["diameter_m"] == pytest.approx(0.012, rel=0.05) and s["thickness_m"] == pytest.approx(0.006, rel=0.05)
    assert "MPa" in s["units"] and "kN" in s["units"]
    curve = _curve(out / "curve.csv")
    assert list(curve) == bz.CURVE_COLUMNS
    with h5py.File(out / "run.h5") as f:
        assert f.attrs["status"] == "complete"
        assert f["positions"].shape[1] == s["n_particles"]


def test_bts_is_the_splitting_formula_of_the_peak_load(tiny):
    """bts_mpa = 2 P_max / (pi D t), P the mean of the two platens, from curve.csv's own numbers."""
    s = _strict_json(tiny["out"] / "summary.json")
    c = _curve(tiny["out"] / "curve.csv")
    np.testing.assert_allclose(c["force_kN"], 0.5 * (c["force_top_kN"] + c["force_bottom_kN"]), rtol=1e-8)
    p_max = float(np.max(c["force_kN"])) * 1e3  # N; the run stops after the peak: the curve's peak is the first branch's
    d, t = s["diameter_m"], s["thickness_m"]
    assert s["bts_mpa"] == pytest.approx(2.0 * p_max / (math.pi * d * t) / 1e6, rel=1e-6)
    assert s["peak_force_kn"] == pytest.approx(p_max / 1e3, rel=1e-6)
    np.testing.assert_allclose(c["bts_stress_MPa"], 2.0 * c["force_kN"] * 1e3 / (math.pi * d * t) / 1e6, rtol=1e-6)
    # the geometry is the disc's own: D from the spheres' extent in the face, t along the axis (y)
    with h5py.File(tiny["out"] / "run.h5") as f:
        x, r = f["positions"][0], f["radii"][()]
    assert 2.0 * np.max(np.hypot(x[:, 0], x[:, 2]) + r) == pytest.approx(d, rel=1e-6)
    assert np.max(x[:, 1] + r) - np.min(x[:, 1] - r) == pytest.approx(t, rel=1e-6)
    # the run ended as the UCS run does: after the peak, below stop_fraction x the peak, with beams broken
    assert c["force_kN"][-1] < 0.5 * p_max / 1e3 and c["broken_beams"][-1] > 0


def test_quasi_static_at_the_default_speed(tiny):
    s = _strict_json(tiny["out"] / "summary.json")
    assert s["parameters"]["platens"]["speed"] == bz.BRAZILIAN_SCHEMA["platens"]["speed"][1]
    assert s["quasi_static_error"] is not None and s["quasi_static_error"] <= QS_WARN
    # the window judged is the UCS one: pre-peak points between 10 % and 90 % of the peak, before cracking
    c = _curve(tiny["out"] / "curve.csv")
    k = int(np.argmax(c["force_kN"]))
    window = bz.loading_window(c["force_kN"], c["broken_beams"], k)
    assert window.sum() >= 10
    err = np.abs(c["force_top_kN"] - c["force_bottom_kN"])[window] / c["force_kN"][window]
    assert s["quasi_static_error"] == pytest.approx(float(err.max()), rel=1e-6)


def test_beams_break_along_the_loaded_diameter(tiny):
    """More broken-beam midpoints per unit face area within |x| < D/4 than outside (from run.h5's last frame)."""
    s = _strict_json(tiny["out"] / "summary.json")
    with h5py.File(tiny["out"] / "run.h5") as f:
        x = f["positions"][-1]
        broken = f["beam_broken"][-1].astype(bool)
        pairs = f["beam_pairs"][()][broken]
    assert len(pairs) > 0
    mid = 0.5 * (x[pairs[:, 0]] + x[pairs[:, 1]])
    radius, a = 0.5 * s["diameter_m"], 0.25 * s["diameter_m"]
    band_area = 2.0 * (a * math.sqrt(radius**2 - a**2) + radius**2 * math.asin(a / radius))
    inside = int(np.count_nonzero(np.abs(mid[:, 0]) < a))
    outside = len(mid) - inside
    assert inside / band_area > outside / (math.pi * radius**2 - band_area)
    assert s["central_band_ratio"] == pytest.approx(inside / len(mid) / (band_area / (math.pi * radius**2)))


def test_centre_is_in_tension(tiny):
    """Hertz's solution: the platens compress the disc and its centre is in horizontal tension; before
    cracking the measured centre stress is positive wherever the load is (ratio reported, not matched:
    at 8 spheres across it is 0.40; 1.29 at 244 spheres, 1.15 at 973, docs/brazilian.md)."""
    s = _strict_json(tiny["out"] / "summary.json")
    c = _curve(tiny["out"] / "curve.csv")
    k = int(np.argmax(c["force_kN"]))
    window = bz.loading_window(c["force_kN"], c["broken_beams"], k)
    assert np.all(c["centre_stress_MPa"][window] > 0)
    assert 0.2 < s["centre_stress_ratio"] < 2.0


def test_too_fast_exits_4_with_outputs(tiny, capsys):
    config = tiny["root"] / "fast.toml"
    config.write_text(TINY + "\n[platens]\nspeed = 4.0\n")
    out = tiny["root"] / "fast"
    assert cli_main(["brazilian", "--config", str(config), "--out", str(out), "--quiet"]) == bz.EXIT_NOT_QUASI_STATIC
    err = capsys.readouterr().err
    assert "too fast" in err and "--allow-dynamic" in err
    s = _strict_json(out / "summary.json")
    assert s["quasi_static"] is False and s["status"].startswith("not quasi-static")
    # a finished test is not overwritten without --overwrite
    assert cli_main(["brazilian", "--config", str(config), "--out", str(out), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_no_peak_within_max_steps_exits_4_without_a_bts(tiny, capsys):
    """Cut off by [loading] max_steps long before the peak (the default run's peak takes thousands of steps): the
    command writes its outputs, prints no BTS and exits 4 (goal not reached), naming the limit to raise.
    (--allow-dynamic: 200 steps are too few for the platens' forces to agree, which alone would also exit 4.)"""
    config = tiny["root"] / "short.toml"
    config.write_text(TINY + "\n[loading]\nmax_steps = 200\n")
    out = tiny["root"] / "short"
    assert cli_main(["brazilian", "--config", str(config), "--out", str(out), "--quiet",
                     "--allow-dynamic"]) == bz.EXIT_NOT_QUASI_STATIC
    captured = capsys.readouterr()
    assert "no peak" in captured.err and "[loading] max_steps" in captured.err and "BTS =" not in captured.out
    s = _strict_json(out / "summary.json")
    assert s["peak_reached"] is False and s["bts_mpa"] is None and s["end"] == "step limit"


def _slow_disc(precision, spacings_per_step):
    """The tiny disc in ``precision`` with its top platen moving ``spacings_per_step`` x the float32 spacing of
    the disc's largest coordinate per step (the calibration's Brazilian check moves it 0.65 spacings a step)."""
    from bpmjax.core import engine

    cfg = bz.load_config(text=TINY, overrides={"simulation": {"precision": precision}, "loading": {"max_steps": 200}})
    setup = bz.build_brazilian(cfg)
    x = np.asarray(setup.state.position, np.float64)
    spacing = float(np.spacing(np.float32(np.max(np.abs(x)))))
    speed = spacings_per_step * spacing / float(setup.params.dt)
    walls = setup.params.walls
    params = setup.params._replace(walls=walls._replace(velocity=walls.velocity * (speed / setup.speed)))
    return dataclasses.replace(setup, params=params, speed=speed,
                               state=engine.init(setup.model, params, setup.state.position)), spacing


def test_slow_float32_disc_names_the_rounding_of_its_positions():
    """A float32 disc whose platen moves less than the float32 spacing of its coordinates per step heats up
    from the rounding of its positions and stops with "energy growth" within its first steps (the calibration's
    Brazilian check at its fitted point: step 4); the error says so, and names float64, instead of only blaming
    the time step (a smaller one makes it worse).  The same disc and platen in float64 runs clean."""
    from bpmjax.core.errors import SimulationError

    setup, spacing = _slow_disc("float32", 0.5)
    assert bz.position_resolution(setup) == pytest.approx((spacing, 0.5 * spacing), rel=1e-6)
    with pytest.raises(SimulationError) as info:
        bz.run_brazilian(setup, quasi_static="ignore", write_h5=False)
    err = info.value
    assert err.quantity == "energy growth" and err.step is not None and err.step < 50
    assert "float32 spacing" in str(err) and "float64" in str(err) and err.result is not None
    # the note is only for a float32 disc moved less than ROUNDOFF_TRAVEL spacings per step
    fast = dataclasses.replace(setup, speed=bz.ROUNDOFF_TRAVEL * spacing / float(setup.params.dt))
    assert bz.roundoff_note(fast) is None
    exact, _ = _slow_disc("float64", 0.5)
    assert bz.roundoff_note(exact) is None
    res = bz.run_brazilian(exact, quasi_static="ignore", write_h5=False)
    assert res.steps == 200
    # cut off by [loading] max_steps long before any beam breaks: no peak, so no BTS, and the status says so
    s = res.summary
    assert s["peak_reached"] is False and s["end"] == "step limit" and s["broken_fraction"] == 0.0
    assert math.isnan(s["bts_mpa"]) and math.isnan(s["peak_force_kn"]) and s["largest_force_kn"] > 0.0
    assert s["status"].startswith("no peak") and "[loading] max_steps" in s["status"]


@pytest.mark.parametrize("text, words", [
    ("[specimen]\nthickness = -1.0\n", ["[specimen] thickness", "positive"]),
    ("[specimen]\nheight = 0.01\n", ["[specimen] height", "unknown key"]),
    ("[platen]\nspeed = 0.1\n", ["unknown section [platen]"]),
    ("[loading]\nstop_fraction = 1.5\n", ["[loading] stop_fraction"]),
    ("[specimen]\nr_min = 2e-3\nr_max = 1e-3\n", ["[specimen] r_min", "r_max"]),
])
def test_bad_config_is_one_line_naming_the_file_and_key(tmp_path, capsys, text, words):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    assert cli_main(["brazilian", "--config", str(config), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(config) in err
    for w in words:
        assert w in err


def test_defaults_and_paper_preset():
    cfg = bz.load_config()
    assert (cfg["specimen"]["diameter"], cfg["specimen"]["thickness"]) == (0.02, 0.01)
    assert cfg["specimen"]["r_min"] == 1.0e-3 and cfg["platens"]["friction"] == 0.5
    paper = bz.load_config(overrides=bz.PAPER_PRESET)
    assert (paper["specimen"]["diameter"], paper["specimen"]["thickness"]) == (0.05, 0.025)


def test_disc_turns_the_cylinder_axis_to_y():
    rng = np.random.default_rng(0)
    x = rng.uniform([0.0, 0.0, 0.0], [0.02, 0.02, 0.01], (50, 3)) + [0.1, 0.2, 0.3]
    r = np.full(50, 1e-3)
    d = bz.disc_positions(x, r)
    centred = x - 0.5 * ((x - 1e-3).min(0) + (x + 1e-3).max(0))
    np.testing.assert_allclose(d, np.stack([centred[:, 0], -centred[:, 2], centred[:, 1]], 1), atol=1e-15)
    # a proper rotation: distances kept
    np.testing.assert_allclose(np.linalg.norm(d[1:] - d[0], axis=1), np.linalg.norm(x[1:] - x[0], axis=1))


# ---------------------------------------------------------------- the bts_mpa target
def test_bts_target_in_targets_toml(tmp_path):
    assert "bts_mpa" in METRICS
    p = tmp_path / "t.toml"
    p.write_text("[targets]\nbts_mpa = { value = 8.8, tolerance = 0.1, weight = 0.5 }\nucs_mpa = 200.0\n")
    t = read_targets(p)
    assert t.bts_mpa == 8.8 and t.tolerance["bts_mpa"] == 0.1 and t.weight["bts_mpa"] == 0.5
    assert t.relative_errors({"bts_mpa": 9.68, "ucs_mpa": 200.0})["bts_mpa"] == pytest.approx(0.1)
    assert read_targets(_write(tmp_path, t.to_toml())) == t
    with pytest.raises(TargetError, match="looks like Pa"):
        SummaryTargets(bts_mpa=8.8e6)


def _write(tmp_path, text):
    p = tmp_path / "round.toml"
    p.write_text(text)
    return p


def test_rock_table_has_lac_du_bonnet_bts():
    r = ROCKS["lac_du_bonnet"]
    assert r.bts_mpa == 8.8 and "10.1007/s00603-019-01946-x" in r.bts_source
    assert "BTS 8.8 MPa" in r.line() and ROCKS["seeberger_sandstone"].bts_mpa is None
    assert rock_targets("lac_du_bonnet").bts_mpa is None  # the UCS fit's targets stay E, nu, UCS
    t = rock_targets("lac_du_bonnet", bts=True)
    assert t.bts_mpa == 8.8 and "10.1007/s00603-019-01946-x" in t.source
    # its direct tensile strength, from the same source: the tensile target of a fit of the rock (--rock)
    assert r.direct_tension_mpa == 6.9 and "direct tension 6.9 MPa" in r.line()
    d = rock_targets("lac_du_bonnet", direct_tension=True)
    assert d.direct_tension_mpa == 6.9 and d.bts_mpa is None and "10.1007/s00603-019-01946-x" in d.source
    assert rock_targets("seeberger_sandstone", direct_tension=True).direct_tension_mpa is None
