"""Runs repeat bit for bit: the same breaking scene, run twice as ``python -m bpmjax run`` (two processes,
different hash seeds), gives the same run.h5, every dataset and attribute but the wall-clock ones.

What makes it so: the automatic time step's Lanczos solve starts from a seeded vector
(``bpmjax.core.timestep.LANCZOS_SEED``; ARPACK's own start differed between processes and fracture
amplified the 12th-digit difference: 94 against 91 broken beams); XLA's CPU reductions and scatter-adds
run in a fixed order.  On GPU, scatter-adds use atomics and may not repeat (docs/stability.md).
"""
import os
import subprocess
import sys

import h5py
import numpy as np

# a 4 x 4 x 4 bonded block pulled apart (bottom layer fixed, top layer at 0.05 m/s): beams break from
# about step 100 on (measured on the shipped 6 x 6 x 6 example), so 400 steps include fracture
N, SPACING = 4, 1.0e-3
WALL_CLOCK = {"wall_seconds"}  # attributes that measure the machine, not the run


def _scene() -> str:
    g = np.arange(N) * SPACING
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    top = (N - 1) * SPACING
    return f"""
[simulation]
dt = "auto"
steps = 400
output_every = 100
precision = "float64"

[particles]
density = 2650.0
radii = {[0.5 * SPACING] * len(x)}
positions = {x.tolist()}

[beams]
pairs = "auto"
gap_tolerance = 0.05
youngs_modulus = 1.0e10
poisson = 0.25
strain_threshold = 2.0e-3
angle_threshold = 2.0e-2
weibull_modulus = 6.0
seed = 1

[damping]
local = 0.3

[[groups]]
name = "bottom"
box = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0e-4]]
fixed = true

[[groups]]
name = "top"
box = [[-1.0, -1.0, {top - 1e-4}], [1.0, 1.0, 1.0]]
velocity = [0.0, 0.0, 0.05]
"""


def _contents(path):
    out = {}

    def visit(name, obj):
        for k, v in obj.attrs.items():
            if k not in WALL_CLOCK:
                out[f"{name}@{k}"] = v
        if isinstance(obj, h5py.Dataset):
            out[name] = obj[()]

    with h5py.File(path, "r") as f:
        for k, v in f.attrs.items():
            if k not in WALL_CLOCK:
                out[f"@{k}"] = v
        f.visititems(visit)
    return out


def test_a_breaking_scene_repeats_bit_for_bit(tmp_path):
    scene = tmp_path / "block.toml"
    scene.write_text(_scene())
    runs = []
    for seed in ("1", "2"):
        out = tmp_path / f"run{seed}"
        env = dict(os.environ, PYTHONHASHSEED=seed)
        p = subprocess.run([sys.executable, "-m", "bpmjax", "run", str(scene), "--out", str(out), "--quiet"],
                           capture_output=True, text=True, env=env, timeout=600)
        assert p.returncode == 0, p.stderr
        runs.append(_contents(out / "run.h5"))
    a, b = runs
    assert a.keys() == b.keys()
    assert a["beam_broken"][-1].sum() > 0  # the run breaks beams: fracture would amplify any difference
    def same(x, y):
        x, y = np.asarray(x), np.asarray(y)
        return np.array_equal(x, y, equal_nan=x.dtype.kind in "fc")

    differ = [k for k in a if not same(a[k], b[k])]
    assert not differ, differ
