"""Scene files, run.h5 / run.xdmf output and the ``bpmjax run`` command."""
import json
import os
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from bpmjax.cli import main
from bpmjax.io.scene import parse_scene

BASE = """
[simulation]
dt = "auto"
steps = 40
output_every = 10
precision = "float64"

[particles]
positions = [[0.0, 0.0, 0.0], [1.0e-3, 0.0, 0.0], [2.0e-3, 0.0, 0.0]]
radii = [5.0e-4, 5.0e-4, 5.0e-4]
density = 2650.0

[beams]
pairs = "auto"
youngs_modulus = 1.0e10
strain_threshold = 2.0e-3
angle_threshold = 2.0e-2

[[groups]]
name = "left"
indices = [0]
fixed = true

[[groups]]
name = "right"
indices = [2]
velocity = [0.5, 0.0, 0.0]
"""


def write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_run_writes_the_output_contract(tmp_path):
    scene = write(tmp_path, BASE)
    out = tmp_path / "out"
    assert main(["run", scene, "--out", str(out), "--quiet"]) == 0
    with h5py.File(out / "run.h5") as f:
        t = f["time"].shape[0]
        assert t == 5  # t = 0 and after each of 4 chunks
        assert f["positions"].shape == (t, 3, 3)
        assert f["quaternions"].shape == (t, 3, 4)
        assert f["velocities"].shape == (t, 3, 3)
        assert f["angular_velocities"].shape == (t, 3, 3)
        assert f["beam_broken"].shape == (t, 2)
        np.testing.assert_array_equal(f["beam_pairs"][()], [[0, 1], [1, 2]])
        assert f["energy/kinetic"].shape == (t,) and f["energy/beam"].shape == (t,)
        assert f.attrs["scene"] == BASE
        assert f.attrs["status"] == "complete"
        dt = f.attrs["dt"]
        # the prescribed end moved exactly v * t
        np.testing.assert_allclose(f["positions"][-1, 2, 0] - 2e-3, 0.5 * 40 * dt, rtol=1e-12)
        # the scene can be re-run from the output alone
        rerun = parse_scene("from-run.h5", text=f.attrs["scene"])
        assert rerun.simulation["steps"] == 40
    root = ET.parse(out / "run.xdmf").getroot()
    assert len(root.findall(".//Time")) == 5
    assert json.loads((out / "summary.json").read_text())["n_beams"] == 2
    assert not any(p.endswith(".tmp") for p in os.listdir(out))


@pytest.mark.parametrize(
    "edit, words",
    [
        (("youngs_modulus = 1.0e10", 'youngs_modulus = "stiff"'), ["[beams] youngs_modulus", "number"]),
        (("steps = 40", "steps = 4.5"), ["[simulation] steps", "integer"]),
        (("steps = 40", ""), ["[simulation] steps", "missing"]),
        (("pairs = \"auto\"", "pairs = \"auto\"\nstiffness = 3"), ["[beams] stiffness", "unknown key"]),
        (('precision = "float64"', 'precision = "half"'), ["precision", "float32"]),
        (('dt = "auto"', "dt = -1.0"), ["[simulation] dt", "positive"]),
        (('dt = "auto"', "dt = 1.0"), ["[simulation] dt", "critical step"]),
        (("velocity = [0.5, 0.0, 0.0]", "velocity = [0.5, 0.0]"), ["velocity", "three numbers"]),
        (("[beams]", "[beam]"), ["unknown section [beam]"]),
        (("radii = [5.0e-4, 5.0e-4, 5.0e-4]", "radii = [5.0e-4, 5.0e-4]"), ["radii", "3 numbers"]),
        (("indices = [0]", "indices = [0]\nfixed = false"), ["not valid TOML"]),
        (("indices = [2]", "indices = [0]"), ["already belongs", "left"]),
    ],
)
def test_malformed_scene_gets_one_clear_message(tmp_path, capsys, edit, words):
    old, new = edit
    assert old in BASE
    scene = write(tmp_path, BASE.replace(old, new, 1))
    out = tmp_path / "out"
    assert main(["run", scene, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert scene in err
    for w in words:
        assert w in err, err
    assert not (out / "run.h5").exists()
    assert "Traceback" not in err


def test_missing_scene_file(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_shipped_example_parses():
    here = os.path.dirname(__file__)
    scene = parse_scene(os.path.join(here, "..", "examples", "block.toml"))
    assert len(scene.particles["positions"]) == 216


# ---------------------------------------------------------------- contacts-only (granular) scenes
def granular_scene(beams: str = "") -> str:
    """45 unbonded spheres (a 3 x 3 x 5 lattice with gaps) falling onto a floor: contacts only."""
    pos = [[i * 1.1e-3, j * 1.1e-3, 0.6e-3 + k * 1.1e-3] for i in range(3) for j in range(3) for k in range(5)]
    return f"""
[simulation]
dt = "auto"
steps = 120
output_every = 40
precision = "float64"
gravity = [0.0, 0.0, -9.81]

[particles]
positions = {pos}
radii = {[5e-4] * len(pos)}
density = 2650.0
{beams}
[contacts]
youngs_modulus = 1.0e8

[[walls]]
name = "floor"
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
youngs_modulus = 1.0e8
"""


@pytest.mark.parametrize("beams", ["", "[beams]\npairs = []\n"], ids=["no [beams] table", "pairs = []"])
def test_contacts_only_scene_runs_and_writes_empty_beam_data(tmp_path, beams):
    scene = write(tmp_path, granular_scene(beams))
    out = tmp_path / "out"
    assert main(["run", scene, "--out", str(out), "--quiet"]) == 0
    with h5py.File(out / "run.h5") as f:
        t = f["time"].shape[0]
        assert t == 4 and f.attrs["status"] == "complete"
        assert f["positions"].shape == (t, 45, 3)
        assert f["beam_pairs"].shape == (0, 2)
        assert f["beam_broken"].shape == (t, 0) and f["beam_damage"].shape == (t, 0)
        assert np.all(f["energy/beam"][()] == 0.0)
        # the step came from the contacts; gravity moved the spheres down
        assert 0 < f.attrs["dt"] < np.inf
        assert np.all(f["positions"][-1, :, 2] < f["positions"][0, :, 2])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_beams"] == 0 and summary["broken_beams"] == 0
    assert not any(p.endswith(".tmp") for p in os.listdir(out))


def test_zero_beams_found_and_the_beam_modulus(tmp_path):
    from bpmjax.io.scene import scene_plan

    # pairs = "auto" bonds nothing here (the gaps are wider than gap_tolerance): no modulus needed
    plan = scene_plan(parse_scene("g.toml", text=granular_scene("[beams]\npairs = \"auto\"\n")))
    assert plan.beam_pairs.shape == (0, 2) and plan.beams["youngs_modulus"] is None
    # a beam needs its modulus: the message names the key
    bonded = BASE.replace("youngs_modulus = 1.0e10\n", "")
    with pytest.raises(ValueError, match=r"\[beams\] youngs_modulus: required key is missing \(the scene has 2 beams\)"):
        scene_plan(parse_scene("b.toml", text=bonded))


def test_auto_time_step_without_beams_or_contacts_asks_for_dt(tmp_path, capsys):
    text = granular_scene().split("[contacts]")[0]  # no beams, no contacts, no walls: nothing sets a step
    scene = write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["run", scene, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "[simulation] dt" in err and "give dt in seconds" in err
    assert not (out / "run.h5").exists() and not (out / "run.h5.tmp").exists()
    # with dt given it runs (free fall)
    scene = write(tmp_path, text.replace('dt = "auto"', "dt = 1.0e-6"), "given.toml")
    assert main(["run", scene, "--out", str(out), "--quiet"]) == 0
