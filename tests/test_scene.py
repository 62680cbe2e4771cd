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
