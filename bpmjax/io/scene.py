"""Scene files (TOML, SI units) -> model, parameters, initial state.

The key names are a public contract (docs/scene-files.md).  Every key is checked:
an unknown key, a wrong type, a value out of its range (NaN, infinite, negative where a
positive number is needed) or a missing required key raises ``SceneError`` naming the
file, the section, the key and what is expected.

A scene models only what it needs: without a ``[beams]`` table (or with ``pairs = []``, or
when ``pairs = "auto"`` bonds nothing) it has no beams, a granular scene of contacts only.
"""
from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import numpy as np

from bpmjax.core.build import Group
from bpmjax.core.model import BREAKAGE_MODES
from bpmjax.io.config import (
    _REQUIRED,
    MAX_MATERIALS,
    MAX_RECORD_BYTES,
    SceneError,
    _check,
    _show,
    _where,
    read_toml,
    record_step_limit,
    validate_section,
)
from bpmjax.packing.bonding import bond_pairs
from bpmjax.packing.specimen import SpecimenError, read_specimen
from bpmjax.scenes.plan import Plan, build

SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    "simulation": {
        "dt": ("dt", "auto"),
        "dt_safety": ("positive", 0.5),
        "steps": ("natural", _REQUIRED),
        "output_every": ("count", None),
        "precision": ("str", "float64"),
        "gravity": ("vector", None),
        "rotation": ("bool", True),
        # checks between chunks (bpmjax.runner.run): 0 turns the energy check off, "off" the domain
        "energy_tolerance": ("nonnegative", 0.5),
        "domain": ("domain", "auto"),
    },
    "particles": {
        "positions": ("any", None),
        "radii": ("any", None),
        "file": ("str", None),
        "density": ("material:positive", 2650.0),
        "material": ("any", None),
    },
    # a scene without a [beams] table has no beams (a granular, contacts-only scene); with one,
    # youngs_modulus is required as soon as there is a beam (scene_plan says so)
    "beams": {
        "pairs": ("any", "auto"),
        "gap_tolerance": ("fraction", 0.05),
        "youngs_modulus": ("material:positive", None),
        "poisson": ("material:poisson", 0.25),
        "diameter_ratio": ("material:positive", 1.0 / 6.0),
        "strain_threshold": ("material:positive", 1e-3),
        "angle_threshold": ("material:positive", 1e-2),
        "weibull_modulus": ("material:positive", None),
        "seed": ("natural", 0),
        "breakage": ("str", "hard"),
        "twist_in_angle": ("bool", False),
        "soft_temperature": ("positive", 0.02),
        # kappa of the many-body volumetric term, K_v = kappa E_b (docs/physics.md); 0: off, not compiled
        "volumetric_stiffness": ("material:nonnegative", 0.0),
    },
    "damping": {"local": ("local_damping", 0.0), "viscous": ("nonnegative", 0.0)},
    "contacts": {
        "youngs_modulus": ("positive", _REQUIRED),
        "poisson": ("poisson", 0.25),
        "restitution": ("restitution", 0.5),
        "friction": ("nonnegative", 0.5),
        "skin": ("nonnegative", None),
        "capacity_factor": ("capacity_factor", 1.5),
        "max_speed": ("positive", 1.0),
        "steps_per_contact": ("positive", 20.0),
    },
}
WALL_KEYS = {
    "name": ("str", _REQUIRED),
    "point": ("vector", _REQUIRED),
    "normal": ("vector", _REQUIRED),
    "velocity": ("vector", [0.0, 0.0, 0.0]),
    "youngs_modulus": ("modulus", _REQUIRED),
    "poisson": ("poisson", 0.25),
    "friction": ("nonnegative", 0.5),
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


def _array_of_tables(path, data, name):
    entries = data.get(name, [])
    if not isinstance(entries, list):
        raise SceneError(f"{path}: [[{name}]] must be an array of tables: write each entry under its own [[{name}]] line")
    return entries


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
    if "beams" not in data:
        out["beams"]["pairs"] = []  # no [beams] table: no beams (a contacts-only scene)
    groups = []
    for k, g in enumerate(_array_of_tables(path, data, "groups")):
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
    for k, wdef in enumerate(_array_of_tables(path, data, "walls")):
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
    limit = record_step_limit(len(groups), len(walls))
    if sim["steps"] > limit:
        raise SceneError(f"{_where(path, 'simulation', 'steps')}: {sim['steps']} steps is more than one run records "
                         f"(every step's energies and forces are kept in memory, at most {MAX_RECORD_BYTES // 2**30} GiB: "
                         f"{limit} steps with {len(groups)} groups and {len(walls)} walls); run fewer steps")
    if isinstance(sim["domain"], list) and not np.all(np.less(*sim["domain"])):
        raise SceneError(f"{_where(path, 'simulation', 'domain')}: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max (m)")
    if bm["breakage"] not in BREAKAGE_MODES:
        raise SceneError(f"{_where(path, 'beams', 'breakage')}: expected one of {', '.join(BREAKAGE_MODES)}, got {bm['breakage']!r}")
    has_inline = parts["positions"] is not None or parts["radii"] is not None
    if has_inline == (parts["file"] is not None):
        raise SceneError(f"{path}: [particles] needs either 'positions' and 'radii', or 'file' (a specimen HDF5), not both")
    if parts["file"] is not None and not os.path.isabs(parts["file"]):
        parts["file"] = os.path.join(os.path.dirname(os.path.abspath(path)), parts["file"])
    return Scene(path, text, sim, parts, bm, out["damping"], groups, out["contacts"], walls)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _load_particles(scene: Scene):
    p, path = scene.particles, scene.path
    if p["file"] is not None:
        try:
            spec = read_specimen(p["file"])
        except SpecimenError as e:
            raise SceneError(f"{path}: [particles] file: {e}") from None
        return np.asarray(spec.positions), np.asarray(spec.radii), np.asarray(spec.layer), np.asarray(spec.beam_pairs)
    where = f"{path}: [particles]"
    x, r = p["positions"], p["radii"]
    if x is None or r is None:
        raise SceneError(f"{where} needs both 'positions' (a list of [x, y, z], m) and 'radii' (a list of numbers, m)")
    if not isinstance(x, list) or not x:
        raise SceneError(f"{where} positions: expected a non-empty list of [x, y, z] (m), got {_show(x)}")
    for k, c in enumerate(x):
        if not (isinstance(c, list) and len(c) == 3 and all(_finite(v) for v in c)):
            raise SceneError(f"{where} positions: entry {k} is {_show(c)}; expected [x, y, z], three finite numbers (m)")
    if not isinstance(r, list) or len(r) != len(x):
        got = f"{len(r)} values" if isinstance(r, list) else _show(r)
        raise SceneError(f"{where} radii: expected {len(x)} numbers (one per position), got {got}")
    for k, v in enumerate(r):
        if not (_finite(v) and v > 0):
            raise SceneError(f"{where} radii: particle {k} has radius {_show(v)}; every radius must be a positive finite "
                             f"number (m)")
    x = np.asarray(x, np.float64)
    r = np.asarray(r, np.float64)
    mat = p["material"]
    if mat is None:
        mat = np.zeros(len(x), np.int32)
    else:
        if not (isinstance(mat, list) and len(mat) == len(x)):
            got = f"{len(mat)} values" if isinstance(mat, list) else _show(mat)
            raise SceneError(f"{where} material: expected {len(x)} integer tags (one per position), got {got}")
        for k, v in enumerate(mat):
            if not (_is_int(v) and 0 <= v < MAX_MATERIALS):
                raise SceneError(f"{where} material: particle {k} has tag {_show(v)}; tags are integers from 0 to "
                                 f"{MAX_MATERIALS - 1}")
        mat = np.asarray(mat, np.int32)
    return x, r, mat, None


def _beam_pairs(scene: Scene, x, r, file_pairs):
    bm, path = scene.beams, scene.path
    where = _where(path, "beams", "pairs")
    pairs = bm["pairs"]
    n = len(x)
    if isinstance(pairs, str):
        if pairs != "auto":
            raise SceneError(f'{where}: expected "auto" or a list of [i, j], got {_show(pairs)}')
        return file_pairs if file_pairs is not None else bond_pairs(x, r, bm["gap_tolerance"])
    if not isinstance(pairs, list):
        raise SceneError(f'{where}: expected "auto" or a list of [i, j] index pairs (possibly empty), got {_show(pairs)}')
    for k, pr in enumerate(pairs):
        if not (isinstance(pr, list) and len(pr) == 2 and all(_is_int(v) for v in pr)):
            raise SceneError(f"{where}: entry {k} is {_show(pr)}; expected [i, j], two particle indices")
        if not all(0 <= v < n for v in pr) or pr[0] == pr[1]:
            raise SceneError(f"{where}: entry {k} is {pr}; a beam joins two different particles 0..{n - 1}")
    return np.asarray(pairs, np.int64).reshape(-1, 2)


def scene_plan(scene: Scene):
    """The plan of a validated scene (particles, beam pairs, groups, walls, sections): see ``bpmjax.scenes.plan``."""

    x, r, mat, file_pairs = _load_particles(scene)
    bm, path = scene.beams, scene.path
    pairs = np.asarray(_beam_pairs(scene, x, r, file_pairs), np.int64).reshape(-1, 2)
    if len(pairs) and bm["youngs_modulus"] is None:
        raise SceneError(f"{_where(path, 'beams', 'youngs_modulus')}: required key is missing (the scene has {len(pairs)} "
                         f"beams); give the beams' modulus in Pa, or pairs = [] for a scene without beams")
    groups = []
    for g in scene.groups:
        if "box" in g:
            lo, hi = g["box"]
            idx = np.nonzero(np.all((x >= lo) & (x <= hi), axis=1))[0].tolist()
            if not idx:
                raise SceneError(f"{path}: [[groups]] {g['name']!r}: the box {g['box'].tolist()} holds no particle centre")
        else:
            idx = list(range(len(x))) if g["indices"] == "all" else g["indices"]
            bad = [i for i in idx if not 0 <= i < len(x)]
            if bad:
                raise SceneError(f"{path}: [[groups]] {g['name']!r} indices: {bad[0]} is not a particle index (0..{len(x) - 1})")
        groups.append(Group(**{**{k: v for k, v in g.items() if k not in ("indices", "box")}, "indices": idx}))
    return Plan(positions=x, radii=r, material=mat, beam_pairs=pairs, beams=bm, damping=scene.damping,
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
