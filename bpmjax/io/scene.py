"""Scene files (TOML, SI units) -> model, parameters, initial state.

The key names are a public contract (README, "Scene files").  Every key is checked:
an unknown key, a wrong type or a missing required key raises ``SceneError`` naming
the file, the section, the key and what is expected.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

from bpmjax.core.build import Group
from bpmjax.core.model import BREAKAGE_MODES
from bpmjax.io.config import _REQUIRED, SceneError, _check, _where, read_toml, validate_section
from bpmjax.packing.bonding import bond_pairs
from bpmjax.packing.specimen import read_specimen
from bpmjax.scenes.plan import Plan, build

SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    "simulation": {
        "dt": ("dt", "auto"),
        "dt_safety": ("number", 0.5),
        "steps": ("int", _REQUIRED),
        "output_every": ("int", None),
        "precision": ("str", "float64"),
        "gravity": ("vector", None),
        "rotation": ("bool", True),
        # checks between chunks (bpmjax.runner.run): 0 turns the energy check off, "off" the domain
        "energy_tolerance": ("number", 0.5),
        "domain": ("domain", "auto"),
    },
    "particles": {
        "positions": ("any", None),
        "radii": ("any", None),
        "file": ("str", None),
        "density": ("material", 2650.0),
        "material": ("any", None),
    },
    "beams": {
        "pairs": ("any", "auto"),
        "gap_tolerance": ("number", 0.05),
        "youngs_modulus": ("material", _REQUIRED),
        "poisson": ("material", 0.25),
        "diameter_ratio": ("material", 1.0 / 6.0),
        "strain_threshold": ("material", 1e-3),
        "angle_threshold": ("material", 1e-2),
        "weibull_modulus": ("material", None),
        "seed": ("int", 0),
        "breakage": ("str", "hard"),
        "twist_in_angle": ("bool", False),
        "soft_temperature": ("number", 0.02),
    },
    "damping": {"local": ("number", 0.0), "viscous": ("number", 0.0)},
    "contacts": {
        "youngs_modulus": ("number", _REQUIRED),
        "poisson": ("number", 0.25),
        "restitution": ("number", 0.5),
        "friction": ("number", 0.5),
        "skin": ("number", None),
        "capacity_factor": ("number", 1.5),
        "max_speed": ("number", 1.0),
        "steps_per_contact": ("number", 20.0),
    },
}
WALL_KEYS = {
    "name": ("str", _REQUIRED),
    "point": ("vector", _REQUIRED),
    "normal": ("vector", _REQUIRED),
    "velocity": ("vector", [0.0, 0.0, 0.0]),
    "youngs_modulus": ("number", _REQUIRED),
    "poisson": ("number", 0.25),
    "friction": ("number", 0.5),
}
GROUP_KEYS = {
    "name": "str",
    "indices": "indices",
    "box": "box",
    "fixed": "bool",
    "velocity": "vector",
    "angular_velocity": "vector",
    "initial_velocity": "vector",
    "initial_angular_velocity": "vector",
    "force": "vector",
    "torque": "vector",
}


@dataclasses.dataclass
class Scene:
    """A validated scene: sections as dicts with defaults filled in."""

    path: str
    text: str
    simulation: dict
    particles: dict
    beams: dict
    damping: dict
    groups: list
    contacts: dict | None = None  # None: no contacts compiled
    walls: list = dataclasses.field(default_factory=list)


def parse_scene(path: str | os.PathLike, text: str | None = None) -> Scene:
    """Read and validate a scene file (or its text)."""
    path = str(path)
    text, data = read_toml(path, text)
    known = set(SCHEMA) | {"groups", "walls"}
    for section in data:
        if section not in known:
            raise SceneError(f"{path}: unknown section [{section}]; known sections: {', '.join(sorted(known))}")
    out = {}
    for section, keys in SCHEMA.items():
        if section == "contacts" and section not in data:
            out[section] = None
            continue
        out[section] = validate_section(path, section, data.get(section, {}), keys)
    groups = []
    for k, g in enumerate(data.get("groups", [])):
        if not isinstance(g, dict):
            raise SceneError(f"{path}: [[groups]] entry {k + 1} must be a table")
        for key in g:
            if key not in GROUP_KEYS:
                raise SceneError(f"{path}: [[groups]] entry {k + 1}: unknown key {key!r}; known keys: {', '.join(GROUP_KEYS)}")
        if "name" not in g:
            raise SceneError(f"{path}: [[groups]] entry {k + 1}: required key 'name' is missing")
        if ("indices" in g) == ("box" in g):
            raise SceneError(f"{path}: [[groups]] entry {k + 1} ({g['name']!r}): give either 'indices' or 'box'")
        groups.append({key: _check(path, f"groups #{k + 1}", key, GROUP_KEYS[key], v) for key, v in g.items()})

    walls = []
    for k, wdef in enumerate(data.get("walls", [])):
        where = f"walls #{k + 1}"
        if not isinstance(wdef, dict):
            raise SceneError(f"{path}: [[walls]] entry {k + 1} must be a table")
        wall = validate_section(path, where, wdef, WALL_KEYS)
        if np.linalg.norm(wall["normal"]) == 0:
            raise SceneError(f"{_where(path, where, 'normal')}: must not be the zero vector")
        walls.append(wall)
    if walls and out["contacts"] is None:
        raise SceneError(f"{path}: [[walls]] need a [contacts] section (the particles' contact modulus and friction)")
    names = [w["name"] for w in walls]
    if len(set(names)) != len(names):
        raise SceneError(f"{path}: [[walls]] names must be unique, got {names}")

    sim, parts, bm = out["simulation"], out["particles"], out["beams"]
    if sim["precision"] not in ("float32", "float64"):
        raise SceneError(f"{_where(path, 'simulation', 'precision')}: expected \"float32\" or \"float64\", got {sim['precision']!r}")
    if sim["steps"] < 0:
        raise SceneError(f"{_where(path, 'simulation', 'steps')}: expected a non-negative integer")
    if sim["energy_tolerance"] < 0:
        raise SceneError(f"{_where(path, 'simulation', 'energy_tolerance')}: expected a positive fraction (0 turns the check off)")
    if isinstance(sim["domain"], list) and not np.all(np.less(*sim["domain"])):
        raise SceneError(f"{_where(path, 'simulation', 'domain')}: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max (m)")
    if sim["output_every"] is not None and sim["output_every"] <= 0:
        raise SceneError(f"{_where(path, 'simulation', 'output_every')}: expected a positive integer")
    if bm["breakage"] not in BREAKAGE_MODES:
        raise SceneError(f"{_where(path, 'beams', 'breakage')}: expected one of {', '.join(BREAKAGE_MODES)}, got {bm['breakage']!r}")
    has_inline = parts["positions"] is not None or parts["radii"] is not None
    if has_inline == (parts["file"] is not None):
        raise SceneError(f"{path}: [particles] needs either 'positions' and 'radii', or 'file' (a specimen HDF5), not both")
    if parts["file"] is not None and not os.path.isabs(parts["file"]):
        parts["file"] = os.path.join(os.path.dirname(os.path.abspath(path)), parts["file"])
    return Scene(path, text, sim, parts, bm, out["damping"], groups, out["contacts"], walls)


def _load_particles(scene: Scene):
    p, path = scene.particles, scene.path
    if p["file"] is not None:

        spec = read_specimen(p["file"])
        return np.asarray(spec.positions), np.asarray(spec.radii), np.asarray(spec.layer), np.asarray(spec.beam_pairs)
    try:
        x = np.asarray(p["positions"], np.float64)
        r = np.asarray(p["radii"], np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{path}: [particles] positions must be a list of [x, y, z] and radii a list of numbers (m)") from None
    if x.ndim != 2 or x.shape[1] != 3:
        raise SceneError(f"{path}: [particles] positions: expected a list of [x, y, z] (m), got shape {x.shape}")
    if r.shape != (len(x),):
        raise SceneError(f"{path}: [particles] radii: expected {len(x)} numbers (one per position), got shape {r.shape}")
    if np.any(r <= 0) or not np.all(np.isfinite(x)):
        raise SceneError(f"{path}: [particles] radii must be positive and positions finite")
    mat = p["material"]
    mat = np.zeros(len(x), np.int32) if mat is None else np.asarray(mat, np.int32)
    if mat.shape != (len(x),):
        raise SceneError(f"{path}: [particles] material: expected {len(x)} integer tags, got shape {mat.shape}")
    return x, r, mat, None


def scene_plan(scene: Scene):
    """The plan of a validated scene (particles, beam pairs, groups, walls, sections): see ``bpmjax.scenes.plan``."""

    x, r, mat, file_pairs = _load_particles(scene)
    bm, path = scene.beams, scene.path
    if isinstance(bm["pairs"], str):
        if bm["pairs"] != "auto":
            raise SceneError(f'{_where(path, "beams", "pairs")}: expected "auto" or a list of [i, j]')
        pairs = file_pairs if file_pairs is not None else bond_pairs(x, r, bm["gap_tolerance"])
    else:
        pairs = np.asarray(bm["pairs"], np.int64)
        if pairs.ndim != 2 or (len(pairs) and pairs.shape[1] != 2):
            raise SceneError(f"{_where(path, 'beams', 'pairs')}: expected a list of [i, j] index pairs")
    groups = []
    for g in scene.groups:
        if "box" in g:
            lo, hi = g["box"]
            idx = np.nonzero(np.all((x >= lo) & (x <= hi), axis=1))[0].tolist()
            if not idx:
                raise SceneError(f"{path}: [[groups]] {g['name']!r}: the box {g['box'].tolist()} holds no particle centre")
        else:
            idx = list(range(len(x))) if g["indices"] == "all" else g["indices"]
        groups.append(Group(**{**{k: v for k, v in g.items() if k not in ("indices", "box")}, "indices": idx}))
    return Plan(positions=x, radii=r, material=mat, beam_pairs=pairs.reshape(-1, 2), beams=bm, damping=scene.damping,
                simulation=scene.simulation, density=scene.particles["density"], contacts=scene.contacts,
                walls=scene.walls, groups=groups, source=path)


def build_scene(scene: Scene):
    """(model, params, state, info) from a validated scene; ``info`` holds dt choice and group names."""

    b = build(scene_plan(scene))
    info = {
        "dt": b.dt,
        "critical_time_step": b.critical_time_step,
        "group_names": [g.name for g in b.groups],
        "groups": b.groups,
        "wall_names": [w["name"] for w in scene.walls],
    }
    return b.model, b.params, b.state, info
