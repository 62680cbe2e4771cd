"""run.xdmf read by a reader that is not ours (meshio): at every frame its points, cells and arrays are run.h5's.

Three small scenes run by ``bpmjax run`` (float64): beams that stay intact, beams that break, and no beams
at all (contacts only). meshio's XDMF time-series reader opens each ``run.xdmf``; every array it reads is
compared with the run.h5 dataset it shows, and the arrays declared are compared with the per-frame (and
per-particle) datasets that run.h5 has, so that a dataset added to run.h5 and not shown fails here until
it is shown (or named in ``NOT_SHOWN`` with its reason).
"""
import xml.etree.ElementTree as ET

import h5py
import meshio
import numpy as np
import pytest

from bpmjax.cli import main

# what ParaView / meshio show, {array name in run.xdmf: its run.h5 dataset}: the contract of run.xdmf,
# written out here on its own (not imported from bpmjax.io.output) so that a change to either is seen
SHOWN = {
    "radius": "radii",
    "velocity": "velocities",
    "angular_velocity": "angular_velocities",
    "orientation": "quaternions",
    "damage": "beam_damage",
}
# run.h5 datasets with a value per particle or per beam that are not arrays of run.xdmf, and why
NOT_SHOWN = {
    "positions": "the geometry (checked as the points)",
    "point_ids": "the vertex cells of a scene without beams (checked as the cells)",
    "beam_broken": "damage >= 0.5 (a boolean: XDMF has no such number type)",
}


def lattice(nx, ny, nz, spacing=1.0e-3, z0=0.0):
    return [[i * spacing, j * spacing, z0 + k * spacing] for k in range(nz) for j in range(ny) for i in range(nx)]


def bonded(positions, *, steps, every, top_velocity) -> str:
    top = max(p[2] for p in positions)
    return f"""
[simulation]
dt = "auto"
steps = {steps}
output_every = {every}
precision = "float64"

[particles]
positions = {positions}
radii = {[5.0e-4] * len(positions)}
density = 2650.0

[beams]
pairs = "auto"
gap_tolerance = 0.05
youngs_modulus = 1.0e10
poisson = 0.25
strain_threshold = 2.0e-3
angle_threshold = 2.0e-2
weibull_modulus = 6.0
seed = 1
breakage = "hard"

[damping]
local = 0.3

[[groups]]
name = "bottom"
box = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0e-4]]
fixed = true

[[groups]]
name = "top"
box = [[-1.0, -1.0, {top - 1e-4}], [1.0, 1.0, 1.0]]
velocity = {top_velocity}
"""


SCENES = {
    # examples/block.toml shortened: a 3 x 3 x 3 block (27 spheres, 54 beams), its top sheared slowly (every
    # beam stays intact, the spheres turn a little) or pulled apart fast; one model, so compiled once
    "intact": bonded(lattice(3, 3, 3), steps=200, every=25, top_velocity=[0.0, 0.0, 0.0005]),
    "breaking": bonded(lattice(3, 3, 3), steps=200, every=25, top_velocity=[0.0, 0.0, 0.5]),
    # 8 unbonded spheres falling onto a floor: no [beams] table, contacts only (docs/scene-files.md)
    "no beams": f"""
[simulation]
dt = "auto"
steps = 60
output_every = 20
precision = "float64"
gravity = [0.0, 0.0, -9.81]

[particles]
positions = {lattice(2, 2, 2, spacing=1.1e-3, z0=0.6e-3)}
radii = {[5.0e-4] * 8}
density = 2650.0

[contacts]
youngs_modulus = 1.0e8

[[walls]]
name = "floor"
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
youngs_modulus = 1.0e8
""",
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{scene name: its --out folder}, each scene run once by the command."""
    out = {}
    for name, text in SCENES.items():
        d = tmp_path_factory.mktemp(name.replace(" ", "_"))
        (d / "scene.toml").write_text(text)
        assert main(["run", str(d / "scene.toml"), "--out", str(d / "out"), "--quiet"]) == 0
        out[name] = d / "out"
    return out


def shown_datasets(f) -> set:
    """The run.h5 datasets with one value per particle or per beam (per frame or fixed), less ``NOT_SHOWN``."""
    t, n, b = f["time"].shape[0], f["radii"].shape[0], f["beam_pairs"].shape[0]
    assert t not in (n, b), "the scene must have a frame count unlike its particle and beam counts"
    names = set()
    for name, d in f.items():
        if not isinstance(d, h5py.Dataset) or name in NOT_SHOWN:
            continue
        per_frame = d.ndim >= 2 and d.shape[0] == t and d.shape[1] in (n, b)
        fixed = d.ndim == 1 and d.shape[0] == n
        if (per_frame or fixed) and d.size:  # zero width (beam data without beams): nothing to show
            names.add(name)
    return names


def expected(f, dataset, k):
    d = f[dataset]
    return d[k] if d.ndim >= 2 and d.shape[0] == f["time"].shape[0] else d[()]


@pytest.mark.parametrize("scene", list(SCENES))
def test_meshio_reads_every_frame_as_run_h5(runs, scene):
    out = runs[scene]
    with h5py.File(out / "run.h5") as f, meshio.xdmf.TimeSeriesReader(str(out / "run.xdmf")) as reader:
        t, n, b = f["time"][()], f["radii"].shape[0], f["beam_pairs"].shape[0]
        broken = f["beam_broken"][()]
        if scene == "intact":
            assert b > 0 and not broken.any()
        elif scene == "breaking":
            assert not broken[0].any() and 0 < broken[-1].sum() < b, broken.sum(axis=1)
            for name in ("positions", "velocities", "angular_velocities", "quaternions"):  # a frame mix-up shows
                assert np.all(np.abs(np.diff(f[name][()], axis=0)).max(axis=(1, 2)) > 0), name
        else:
            assert b == 0 and f["beam_damage"].shape == (len(t), 0)
        assert reader.num_steps == len(t)
        # meshio's own mesh: the first frame's
        points, cells = reader.read_points_cells()
        np.testing.assert_array_equal(points, f["positions"][0])
        for k in range(len(t)):
            # meshio's time series keeps one mesh for every step; our particles move, so each step's grid is
            # read as that step's mesh (by meshio's own reader of a grid's Topology and Geometry)
            reader.mesh_grid = reader.collection[k]
            points, cells = reader.read_points_cells()
            time, point_data, cell_data = reader.read_data(k)
            assert time == t[k]  # written exactly
            np.testing.assert_array_equal(points, f["positions"][k])
            assert points.shape == (n, 3) and points.dtype == np.float64
            if b:
                assert [c.type for c in cells] == ["line"]
                np.testing.assert_array_equal(cells[0].data, f["beam_pairs"][()])
            else:
                assert [c.type for c in cells] == ["vertex"]
                np.testing.assert_array_equal(cells[0].data.reshape(-1), np.arange(n))
            declared = set(point_data) | set(cell_data)
            assert declared <= set(SHOWN), f"run.xdmf shows {declared - set(SHOWN)}: add them to SHOWN"
            assert {SHOWN[a] for a in declared} == shown_datasets(f), "a run.h5 dataset is not in run.xdmf"
            for name, values in point_data.items():
                assert len(values) == n, name
                np.testing.assert_array_equal(values, expected(f, SHOWN[name], k), err_msg=f"{name}, frame {k}")
            for name, blocks in cell_data.items():
                values = np.concatenate(blocks)
                assert len(values) == b, name
                np.testing.assert_array_equal(values, expected(f, SHOWN[name], k), err_msg=f"{name}, frame {k}")


@pytest.mark.parametrize("scene", list(SCENES))
def test_every_data_item_declares_its_dataset_as_it_is(runs, scene):
    """meshio reads HDF5 data as stored; ParaView's readers go by the declared Dimensions, NumberType and
    Precision: they must be the dataset's own shape and type."""
    out = runs[scene]
    root = ET.parse(out / "run.xdmf").getroot()
    assert root.get("Version") == "3.0"
    items = root.findall(".//DataItem")
    assert items
    with h5py.File(out / "run.h5") as f:
        for item in items:
            assert item.get("Format") == "HDF" and item.get("ItemType") is None  # whole datasets, no HyperSlab
            file, path = item.text.strip().split(":")
            assert file == "run.h5"
            d = f[path]
            assert tuple(int(x) for x in item.get("Dimensions").split()) == d.shape, path
            kind = {"f": "Float", "i": "Int", "u": "UInt"}[d.dtype.kind]
            assert (item.get("NumberType"), int(item.get("Precision"))) == (kind, d.dtype.itemsize), path
