"""The blast scene: a borehole in a layered block, its pressure pulse, fragments and flyrock.

A scene is a plan and its measurements (docs/blast.md).

The plan (:func:`blast_plan`): a box ``[specimen] size`` (lx, ly, lz) m, centred on x = y = 0 with
its bottom at z = 0, cut into the ``[[layers]]`` (listed from the top down, as a borehole log; each
its own thickness and beam / density properties), with a blind vertical borehole of ``[borehole]
radius`` from the top surface at ``center`` (x, y) down to ``stemming + charge_length``; the charge
fills the bottom ``charge_length`` of the hole, the stemming above it carries no pressure.  Packed
by the seed expansion packer (``bpmjax.packing``) or read from a specimen file.

* Layers and material tags: tag = the layer's index counted from the bottom (the packer's
  ``layer``), so that a beam across an interface, which takes the lower tag of its two particles
  (``bpmjax.core.build.build_topology``), takes the properties of the **lower (deeper) layer**.
  Outputs name layers by their index in ``[[layers]]`` (0 = the top layer) and their ``name``.
* Gravity: on (``[simulation] gravity``, default -9.81 m/s^2 along z).
* The pulse: ``P(t) = 4 P_max (exp(-B t / sqrt 2) - exp(-sqrt 2 B t))`` (or a table of (t, P)) on
  the particles exposed to the charged wall, each getting ``P(t) A_i n_i``
  (``bpmjax.core.blastload``).  Exposure and shares (:func:`wall_shares`): the charged wall
  (radius r_h, charge length L_c) is cut into patches of about a quarter of the smallest radius; a
  ray from the axis through the middle of each patch goes outward and the first sphere it meets
  takes the patch's area (a ray through a gap: the sphere nearest to it).  So the shares add up
  to the charged wall area 2 pi r_h L_c exactly and a sphere in the shadow of another gets none.
  The set is computed once, at t = 0, and not updated when a wall particle is blown away: the
  pulse law is an empirical wall pressure of the whole event (it already contains the cavity's
  growth and the gas leaking into cracks), and moving it onto the spheres behind would need a
  model of the gas flow that the seed paper does not give.  ``n_i`` follows the particle.
* Boundaries (``[boundaries]``): the top is free; ``sides`` and ``bottom`` each
  ``"non_reflecting"`` (default: Lysmer-Kuhlemeyer dashpots on the outermost particles of each
  face, found by rays as the borehole wall's, coefficients rho_b c_p A_i and rho_b c_s A_i, rho_b
  the bulk density phi rho of the packing; c_p, c_s from ``[[layers]] p_wave_speed`` /
  ``s_wave_speed`` or, when absent, from the affine estimate of the network's E and nu, see
  :func:`wave_speeds`), ``"fixed"`` (the same particles held) or ``"free"``.  A non-reflecting
  bottom also carries the block's weight as constant support forces (shared by face area), so that
  gravity does not sink the block into its dashpots.
* Flyrock: a particle whose centre leaves the flight domain (the block grown by ``[boundaries]
  flight_margin`` m on every side) is frozen there and counted with its launch speed.

Measurements at every ``[output] times`` (s): a frame in run.h5, the fragments (connected
components of the intact beams, :func:`fragment_labels`) in fragments.csv, the flyrock; between
them the broken beams per layer every ``[simulation] chunk_steps``.  summary.json holds the counts,
broken fractions per layer, fragment figures, fly speeds (percentiles; flyrock.png their distribution,
:func:`plot_flyrock`), the crater's depth and radius (:func:`crater`: the lost spheres connected to the
top surface and to the hole's wall, read on their places at t = 0) and the energy balance.

Contacts per layer: ``[[layers]] contact_youngs_modulus``, ``contact_poisson``, ``restitution``,
``friction`` (falling back to ``[contacts]``) fill per-particle contact parameters from each particle's
layer (:func:`contact_values`); a pair across an interface combines them by ``bpmjax.contacts.hertz``
(E*, G*; restitution and friction averaged); the contact step is the lightest sphere's
(``bpmjax.contacts.stage.critical_time_step`` takes the smallest density).
"""
from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from typing import Any

import numpy as np

from bpmjax.core import blastload, engine
from bpmjax.core.blastload import BlastParams, BlastSpec
from bpmjax.core.build import Group
from bpmjax.core.errors import InputError
from bpmjax.core.model import BREAKAGE_MODES
from bpmjax.host import runner
from bpmjax.io.config import _REQUIRED, SceneError, check_number, read_toml, validate_section
from bpmjax.io.jsonfile import write_json
from bpmjax.io.output import RunWriter, prepare_out_dir
from bpmjax.io.plots import save_figure, subplots
from bpmjax.io.scene import SCHEMA
from bpmjax.packing.sdf import Box, Cylinder, Difference, Layered, layer_index
from bpmjax.packing.specimen import Specimen, pack, read_specimen
from bpmjax.scenes.plan import Plan, build

BOUNDARY_KINDS = ("non_reflecting", "fixed", "free")
#: steps per jitted call of a blast run (every call the same length: one compiled program)
CALL_STEPS = 16
#: patch size of the ray casting of exposed areas, in smallest radii
PATCH_RADII = 0.25

_LAYER_KEYS = {
    "name": ("str", None),
    "thickness": ("positive", _REQUIRED),  # m
    "youngs_modulus": ("positive", 7.3e12),  # Pa, beam modulus (the UCS scene's default, granite calibration)
    "poisson": ("poisson", 0.25),
    "diameter_ratio": ("positive", 1.0 / 6.0),
    "strain_threshold": ("positive", 6.8e-3),
    "angle_threshold": ("positive", 3.4e-2),
    "weibull_modulus": ("positive", 6.0),
    "density": ("positive", 2650.0),  # kg/m^3, of the spheres
    "p_wave_speed": ("positive", None),  # m/s, for the dashpots; None: affine estimate
    "s_wave_speed": ("positive", None),
    # the layer's spheres' contact properties; None: the [contacts] value (LAYER_CONTACT_KEYS)
    "contact_youngs_modulus": ("positive", None),  # Pa
    "contact_poisson": ("poisson", None),
    "restitution": ("restitution", None),
    "friction": ("nonnegative", None),
}
#: [[layers]] contact key -> the [contacts] key it falls back to (and the ContactParams field it fills)
LAYER_CONTACT_KEYS = {"contact_youngs_modulus": "youngs_modulus", "contact_poisson": "poisson",
                      "restitution": "restitution", "friction": "friction"}

BLAST_SCHEMA = {
    "specimen": {
        "file": ("str", None),
        "size": ("any", [0.6, 0.6, 0.6]),  # m (lx, ly, lz)
        "r_min": ("positive", 0.015),
        "r_max": ("positive", 0.022),
        "seed": ("natural", 0),
        "refill": ("bool", False),
        "gap_tolerance": ("fraction", 0.2),
    },
    "borehole": {
        "center": ("any", [0.0, 0.0]),  # m (x, y) of the axis
        "direction": ("vector", [0.0, 0.0, -1.0]),  # only vertical, downward, holes
        "radius": ("positive", 0.04),  # m
        "charge_length": ("positive", 0.25),  # m, at the bottom of the hole
        "stemming": ("nonnegative", 0.15),  # m, above the charge, no pressure
    },
    "pulse": {
        "p_max": ("positive", 1.0e9),  # Pa
        "b": ("number", 1.0e4),  # 1/s (checked > 0 below, with its own message)
        "table": ("any", None),  # [[t s, P Pa], ...] instead of p_max and b
    },
    "boundaries": {
        "sides": ("str", "non_reflecting"),
        "bottom": ("str", "non_reflecting"),
        "flight_margin": ("positive", None),  # m; None: half the block height
    },
    "beams": {k: SCHEMA["beams"][k] for k in ("seed", "breakage", "twist_in_angle", "soft_temperature")},
    "contacts": {**SCHEMA["contacts"], "youngs_modulus": ("positive", 6.9e10), "friction": ("nonnegative", 0.5),
                 "max_speed": ("positive", 50.0), "steps_per_contact": ("positive", 8.0)},
    "damping": {"local": ("local_damping", 0.0), "viscous": ("nonnegative", 0.0)},
    "simulation": {
        "dt": ("dt", "auto"),
        "dt_safety": ("positive", 0.5),
        "precision": ("str", "float32"),
        "gravity": ("vector", [0.0, 0.0, -9.81]),
        "chunk_steps": ("count", 200),
        "energy_tolerance": ("nonnegative", 0.5),
    },
    "output": {"times": ("any", [0.8e-3, 2.0e-3, 20.0e-3])},  # s
}

DEFAULT_LAYERS = [
    {"name": "weathered", "thickness": 0.2, "youngs_modulus": 4.4e12, "strain_threshold": 4.1e-3,
     "angle_threshold": 2.0e-2, "density": 2550.0},
    {"name": "granite", "thickness": 0.2},
    {"name": "gneiss", "thickness": 0.2, "youngs_modulus": 9.5e12, "strain_threshold": 8.2e-3,
     "angle_threshold": 4.1e-2, "density": 2750.0},
]

#: ``--paper``: about the seed paper's 405,672 spheres (an estimate from the default block's measured 42,000
#: spheres per m^3 at radii 12-18 mm, scaled by the mean sphere volume: about 420,000); not run here (docs/blast.md)
PAPER_PRESET = {
    "specimen": {"size": [2.0, 2.0, 1.8], "r_min": 0.011, "r_max": 0.016},
    "borehole": {"radius": 0.05, "charge_length": 0.8, "stemming": 0.4},
}
PAPER_LAYERS = [dict(layer, thickness=0.6) for layer in DEFAULT_LAYERS]  # the default's layers, 3x as thick

OUTPUTS = ("summary.json", "fragments.csv", "broken.csv", "section.png", "broken.png", "flyrock.png", "sizes.png", "run.h5",
           "run.xdmf")


# ---------------------------------------------------------------- config
@dataclasses.dataclass
class BlastConfig:
    """A validated blast config: ``path``, ``text``, ``sections`` ({section: dict}), ``layers`` (top down)."""

    path: str
    text: str
    sections: dict
    layers: list

    def __getitem__(self, k):
        return self.sections[k]

    @property
    def interfaces(self) -> list:
        """Interface heights (m, increasing from the bottom)."""
        lz = self.sections["specimen"]["size"][2]
        z, out = lz, []
        for layer in self.layers[:-1]:
            z -= layer["thickness"]
            out.append(z)
        return sorted(out)

    def tag_of_layer(self, k: int) -> int:
        """Material tag of [[layers]] entry k (0 = top): its index counted from the bottom."""
        return len(self.layers) - 1 - k

    def material_values(self, key: str) -> list:
        """Per-material-tag list of a layer key (tag 0 = the bottom layer)."""
        return [self.layers[self.tag_of_layer(t)][key] for t in range(len(self.layers))]


def _vector(path, section, key, value, n, kind="number"):
    where = f"{path}: [{section}] {key}"
    if not (isinstance(value, list) and len(value) == n):
        raise SceneError(f"{where}: expected a list of {n} numbers (m), got {value!r}")
    return [check_number(where, kind, v) for v in value]


def load_config(path: str | None = None, text: str | None = None, overrides: dict | None = None,
                layers: list | None = None) -> BlastConfig:
    """Validate a blast config (every key optional; defaults in ``BLAST_SCHEMA`` and ``DEFAULT_LAYERS``).

    ``overrides``: {section: {key: value}} over the file; ``layers``: the [[layers]] to use when the file
    has none.  Errors are ``SceneError`` lines naming the file, the section and the key."""
    data: dict = {}
    if path is not None or text is not None:
        text, data = read_toml(path or "<config>", text)
    path = path or ("<config>" if text is not None else "<defaults>")
    for section in data:
        if section not in BLAST_SCHEMA and section != "layers":
            raise SceneError(f"{path}: unknown section [{section}]; known sections: {', '.join(BLAST_SCHEMA)}, "
                             f"[[layers]]")
    for section, vals in (overrides or {}).items():
        if not isinstance(data.setdefault(section, {}), dict):
            raise SceneError(f"{path}: [{section}] must be a table")
        data[section].update(vals)
    sections = {s: validate_section(path, s, data.get(s, {}), keys) for s, keys in BLAST_SCHEMA.items()}
    given_layers = data.get("layers", layers if layers is not None else DEFAULT_LAYERS)
    if not isinstance(given_layers, list) or not given_layers or not all(isinstance(x, dict) for x in given_layers):
        raise SceneError(f"{path}: [[layers]] must be one or more tables (the layers from the top down)")
    layer_list = [validate_section(path, f"layers {k}", given, _LAYER_KEYS) for k, given in enumerate(given_layers)]
    for k, layer in enumerate(layer_list):
        if layer["name"] is None:
            layer["name"] = f"layer {k}"
        for key, fallback in LAYER_CONTACT_KEYS.items():
            if layer[key] is None:
                layer[key] = sections["contacts"][fallback]
    sp, bh, pu, bd, sim = (sections[s] for s in ("specimen", "borehole", "pulse", "boundaries", "simulation"))
    sp["size"] = _vector(path, "specimen", "size", sp["size"], 3, "positive")
    bh["center"] = _vector(path, "borehole", "center", bh["center"], 2)
    lx, ly, lz = sp["size"]
    if sp["r_min"] > sp["r_max"]:
        raise SceneError(f"{path}: [specimen] r_min: {sp['r_min']:g} m is above r_max = {sp['r_max']:g} m; give "
                         f"r_min <= r_max")
    total = sum(layer["thickness"] for layer in layer_list)
    if abs(total - lz) > 1e-9 * max(lz, 1.0):
        raise SceneError(f"{path}: [[layers]] thickness: the layers add up to {total:g} m but the block is {lz:g} m "
                         f"high ([specimen] size); make them add up to the block height")
    d = np.asarray(bh["direction"], float)
    if not (np.linalg.norm(d) > 0 and np.allclose(d / np.linalg.norm(d), [0.0, 0.0, -1.0], atol=1e-9)):
        raise SceneError(f"{path}: [borehole] direction: only vertical boreholes drilled down from the top, "
                         f"[0, 0, -1], are supported (the packer cuts vertical holes), got {bh['direction']}")
    cx, cy = bh["center"]
    r = bh["radius"]
    if not (abs(cx) + r < 0.5 * lx and abs(cy) + r < 0.5 * ly):
        raise SceneError(f"{path}: [borehole] center: a borehole of radius {r:g} m at ({cx:g}, {cy:g}) m lies (partly) "
                         f"outside the block, x in [{-0.5 * lx:g}, {0.5 * lx:g}] m, y in [{-0.5 * ly:g}, {0.5 * ly:g}] m; "
                         f"move it inside or make it narrower")
    depth = bh["stemming"] + bh["charge_length"]
    if not depth < lz:
        raise SceneError(f"{path}: [borehole] charge_length: stemming + charge_length = {depth:g} m reaches the block's "
                         f"bottom or beyond it (height {lz:g} m); the hole must end inside the block")
    if pu["table"] is None:
        if not pu["b"] > 0:
            raise SceneError(f"{path}: [pulse] b: the decay constant B must be positive (1/s; the pulse peaks at "
                             f"sqrt(2) ln 2 / B), got {pu['b']!r}")
    else:
        tab = pu["table"]
        ok = (isinstance(tab, list) and len(tab) >= 2 and all(isinstance(p, list) and len(p) == 2 for p in tab))
        arr = np.asarray(tab, float) if ok else None
        if not ok or not np.all(np.isfinite(arr)) or np.any(np.diff(arr[:, 0]) <= 0) or np.any(arr[:, 1] < 0) \
                or arr[0, 0] < 0:
            raise SceneError(f"{path}: [pulse] table: expected two or more [t, P] pairs (s, Pa), t >= 0 increasing, "
                             f"P >= 0, got {tab!r}")
        pu["table"] = arr.tolist()
    for key in ("sides", "bottom"):
        if bd[key] not in BOUNDARY_KINDS:
            raise SceneError(f"{path}: [boundaries] {key}: expected one of {', '.join(BOUNDARY_KINDS)}, got {bd[key]!r}")
    if bd["flight_margin"] is None:
        bd["flight_margin"] = 0.5 * lz
    if sim["precision"] not in ("float32", "float64"):
        raise SceneError(f'{path}: [simulation] precision: expected "float32" or "float64", got {sim["precision"]!r}')
    if sections["beams"]["breakage"] not in BREAKAGE_MODES:
        raise SceneError(f"{path}: [beams] breakage: expected one of {', '.join(BREAKAGE_MODES)}, got "
                         f"{sections['beams']['breakage']!r}")
    times = sections["output"]["times"]
    if not (isinstance(times, list) and times and all(isinstance(t, (int, float)) and not isinstance(t, bool)
                                                      for t in times)):
        raise SceneError(f"{path}: [output] times: expected a list of times in s, e.g. [0.0008, 0.002, 0.02], got "
                         f"{times!r}")
    times = [float(t) for t in times]
    if not all(np.isfinite(times)) or times[0] <= 0 or np.any(np.diff(times) <= 0):
        raise SceneError(f"{path}: [output] times: the times must be positive and increasing (s), got {times}")
    sections["output"]["times"] = times
    if sp["file"] is not None and not os.path.isabs(sp["file"]) and path not in ("<defaults>", "<config>"):
        sp["file"] = os.path.join(os.path.dirname(os.path.abspath(path)), sp["file"])
    return BlastConfig(path, text or "", sections, layer_list)


# ---------------------------------------------------------------- geometry and packing
def hole_bottom(cfg: BlastConfig) -> float:
    """z (m) of the bottom of the borehole."""
    bh = cfg["borehole"]
    return cfg["specimen"]["size"][2] - bh["stemming"] - bh["charge_length"]


def boundary(cfg: BlastConfig):
    """The block's SDF: the layered box less the blind borehole (a cylinder from the hole bottom up past the top)."""
    sp, bh = cfg["specimen"], cfg["borehole"]
    lx, ly, lz = sp["size"]
    body = Box((lx, ly, lz))
    if len(cfg.layers) > 1:
        body = Layered(body, tuple(cfg.interfaces))
    z0 = hole_bottom(cfg)
    hole = Cylinder(2.0 * bh["radius"], lz - z0 + 4.0 * sp["r_max"], tuple(bh["center"]), z0)
    return Difference(body, hole)


def load_specimen(cfg: BlastConfig, specimen_path: str | None = None, progress: bool = False) -> Specimen:
    """The block: ``specimen_path``, [specimen] file, or packed from [specimen] (the packer's layered block
    with the blind borehole, :func:`boundary`)."""
    path = specimen_path or cfg["specimen"]["file"]
    if path is not None:
        spec = read_specimen(path)
        check_specimen(cfg, spec, path)
        return spec
    sp = cfg["specimen"]
    try:
        return pack(boundary(cfg), r_min=sp["r_min"], r_max=sp["r_max"], seed=sp["seed"], refill=sp["refill"],
                    gap_tolerance=sp["gap_tolerance"], progress=progress)
    except InputError as e:
        raise SceneError(f"{cfg.path}: [specimen]: {e}") from None


def check_specimen(cfg: BlastConfig, spec: Specimen, path) -> None:
    """A specimen file must fit the config's block and leave the borehole empty (centres, m)."""
    x, r = np.asarray(spec.positions), np.asarray(spec.radii)
    lx, ly, lz = cfg["specimen"]["size"]
    tol = 1e-9
    out = (np.abs(x[:, 0]) > 0.5 * lx + tol) | (np.abs(x[:, 1]) > 0.5 * ly + tol) | (x[:, 2] < -tol) | (x[:, 2] > lz + tol)
    if np.any(out):
        k = int(np.nonzero(out)[0][0])
        raise SceneError(f"{path}: sphere {k} at {x[k].tolist()} m lies outside the config's block (size {[lx, ly, lz]} m, "
                         f"centred on x = y = 0, bottom at z = 0; {cfg.path} [specimen] size)")
    bh = cfg["borehole"]
    rho = np.hypot(x[:, 0] - bh["center"][0], x[:, 1] - bh["center"][1])
    inside = (rho < bh["radius"]) & (x[:, 2] > hole_bottom(cfg))
    if np.any(inside):
        raise SceneError(f"{path}: {int(inside.sum())} sphere centres lie inside the config's borehole (radius "
                         f"{bh['radius']:g} m at {bh['center']} m); pack the specimen with that hole")
    del r


def first_hits(origins, directions, centres, radii, chunk: int = 1024) -> np.ndarray:
    """(R,) index into ``centres`` of the first sphere each ray meets (origins, directions (R,3), unit
    directions; centres (C,3), radii (C,) m).  A ray that meets none gets the sphere closest to it ahead
    of its origin (the smallest gap |distance to the ray| - radius)."""
    o, d = np.asarray(origins, float), np.asarray(directions, float)
    c, r = np.asarray(centres, float), np.asarray(radii, float)
    out = np.empty(len(o), np.int64)
    for a in range(0, len(o), chunk):
        rel = c[None, :, :] - o[a:a + chunk, None, :]
        s0 = np.einsum("rck,rk->rc", rel, d[a:a + chunk])
        d2 = np.maximum(np.einsum("rck,rck->rc", rel, rel) - s0**2, 0.0)
        ahead = s0 > 0.0
        hit = ahead & (d2 < r[None, :] ** 2)
        dist = np.where(hit, s0 - np.sqrt(np.maximum(r[None, :] ** 2 - d2, 0.0)), np.inf)
        gap = np.where(ahead, np.sqrt(d2) - r[None, :], np.inf)
        out[a:a + chunk] = np.where(np.any(hit, axis=1), np.argmin(dist, axis=1), np.argmin(gap, axis=1))
    return out


def first_hits_along_axis(origins, axis: int, sign: int, centres, radii) -> np.ndarray:
    """:func:`first_hits` for rays along one coordinate axis (direction ``sign`` x e_axis, all starting on the
    same side of every centre): the same answer, from a k-d tree over the centres' other two coordinates
    instead of every ray against every sphere (the faces of the paper-size block cast ~10^5 rays each at
    ~10^4-10^5 spheres, which took tens of minutes).  A ray meets sphere i iff its distance d_i to the
    centre's projection is below r_i, so only spheres within r_max of it are candidates; a ray through a
    gap takes the smallest gap d_i - r_i, which lies within d_1 + r_max - r_min of the ray (d_1 the
    nearest centre), searched for those rays alone."""
    from scipy.spatial import cKDTree  # noqa: PLC0415

    o, c, r = np.asarray(origins, float), np.asarray(centres, float), np.asarray(radii, float)
    uv = [k for k in range(3) if k != axis]
    tree = cKDTree(c[:, uv])
    q = o[:, uv]

    def best(lists, key):
        """Per ray, the candidate with the smallest key(ray, candidate) (-1 where none is finite)."""
        lens = np.fromiter((len(x) for x in lists), np.int64, len(lists))
        out = np.full(len(lists), -1, np.int64)
        if not lens.sum():
            return out
        ray = np.repeat(np.arange(len(lists)), lens)
        cand = np.concatenate([np.asarray(x, np.int64) for x in lists if len(x)])
        k = key(ray, cand)
        order = np.lexsort((cand, k, ray))  # ties: the lower index, as argmin does
        ray, cand, k = ray[order], cand[order], k[order]
        first = np.r_[True, ray[1:] != ray[:-1]]
        out[ray[first]] = np.where(np.isfinite(k[first]), cand[first], -1)
        return out

    def d2_of(ray, cand):
        return np.sum((c[cand][:, uv] - q[ray]) ** 2, axis=1)

    def hit_distance(ray, cand):
        d2 = d2_of(ray, cand)
        along = sign * (c[cand, axis] - o[ray, axis])  # distance to the centre's projection on the ray
        return np.where(d2 < r[cand] ** 2, along - np.sqrt(np.maximum(r[cand] ** 2 - d2, 0.0)), np.inf)

    out = best(tree.query_ball_point(q, float(r.max())), hit_distance)
    miss = np.nonzero(out < 0)[0]
    if len(miss):
        d1, _ = tree.query(q[miss])
        reach = d1 + float(r.max() - r.min()) + 1e-12 * (1.0 + d1)
        out[miss] = best(tree.query_ball_point(q[miss], reach),
                         lambda ray, cand: np.sqrt(d2_of(miss[ray], cand)) - r[cand])
    return out


def wall_shares(positions, radii, center, radius, z_low, z_high, patch=None) -> np.ndarray:
    """(N,) m^2: each sphere's share of the cylindrical wall of ``radius`` m about the vertical axis at
    ``center`` (x, y) m between heights ``z_low`` and ``z_high`` m (ray casting, module docstring).
    The shares add up to 2 pi radius (z_high - z_low) exactly.  ``patch`` m: the patch size (default
    ``PATCH_RADII`` x the smallest radius)."""
    x, r = np.asarray(positions, float), np.asarray(radii, float)
    patch = PATCH_RADII * float(r.min()) if patch is None else float(patch)
    length = z_high - z_low
    n_theta = max(16, int(math.ceil(2.0 * math.pi * radius / patch)))
    n_z = max(2, int(math.ceil(length / patch)))
    rho = np.hypot(x[:, 0] - center[0], x[:, 1] - center[1])
    rmax = float(r.max())
    near = np.nonzero((rho - r < radius + 4.0 * rmax) & (x[:, 2] > z_low - 2.0 * rmax) & (x[:, 2] < z_high + 2.0 * rmax))[0]
    shares = np.zeros(len(x))
    if not len(near):
        return shares
    theta = (np.arange(n_theta) + 0.5) * 2.0 * math.pi / n_theta
    z = z_low + (np.arange(n_z) + 0.5) * length / n_z
    tt, zz = np.meshgrid(theta, z, indexing="ij")
    dirs = np.stack([np.cos(tt.ravel()), np.sin(tt.ravel()), np.zeros(tt.size)], axis=1)
    origins = np.stack([np.full(tt.size, center[0]), np.full(tt.size, center[1]), zz.ravel()], axis=1)
    hit = near[first_hits(origins, dirs, x[near], r[near])]
    np.add.at(shares, hit, 2.0 * math.pi * radius * length / (n_theta * n_z))
    return shares


def face_shares(positions, radii, size, patch=None) -> dict:
    """{face: (N,) m^2} for the faces "x-", "x+", "y-", "y+", "z-" of the box ``size`` (centred on x = y = 0,
    bottom at z = 0): rays from outside along the inward normal on a grid of patches; the first sphere met
    takes the patch's area (each face's shares add up to its area)."""
    x, r = np.asarray(positions, float), np.asarray(radii, float)
    patch = 0.5 * float(r.min()) if patch is None else float(patch)
    lx, ly, lz = size
    lo = np.array([-0.5 * lx, -0.5 * ly, 0.0])
    hi = np.array([0.5 * lx, 0.5 * ly, lz])
    rmax = float(r.max())
    out = {}
    for name, axis, sign in (("x-", 0, -1), ("x+", 0, 1), ("y-", 1, -1), ("y+", 1, 1), ("z-", 2, -1)):
        u, v = [k for k in range(3) if k != axis]
        plane = hi[axis] if sign > 0 else lo[axis]
        depth = sign * (x[:, axis] - plane)  # <= 0 inside
        near = np.nonzero(depth > -4.0 * rmax)[0]
        n_u = max(2, int(math.ceil((hi[u] - lo[u]) / patch)))
        n_v = max(2, int(math.ceil((hi[v] - lo[v]) / patch)))
        gu = lo[u] + (np.arange(n_u) + 0.5) * (hi[u] - lo[u]) / n_u
        gv = lo[v] + (np.arange(n_v) + 0.5) * (hi[v] - lo[v]) / n_v
        uu, vv = np.meshgrid(gu, gv, indexing="ij")
        origins = np.zeros((uu.size, 3))
        origins[:, u], origins[:, v] = uu.ravel(), vv.ravel()
        origins[:, axis] = plane + sign * 2.0 * rmax
        dirs = np.zeros_like(origins)
        dirs[:, axis] = -sign
        shares = np.zeros(len(x))
        hit = near[first_hits_along_axis(origins, axis, -sign, x[near], r[near])]
        np.add.at(shares, hit, (hi[u] - lo[u]) * (hi[v] - lo[v]) / (n_u * n_v))
        out[name] = shares
    return out


FACE_NORMALS = {"x-": (-1, 0, 0), "x+": (1, 0, 0), "y-": (0, -1, 0), "y+": (0, 1, 0), "z-": (0, 0, -1)}


def wave_speeds(cfg: BlastConfig, coordination: float, solid_fraction: float) -> list:
    """[(c_p, c_s) m/s] per material tag: ``[[layers]] p_wave_speed`` / ``s_wave_speed``, or the affine
    estimate of a random isotropic network (docs/physics.md): a = k_s / k_n = 0.75 beta^2,
    E = Z phi E_b beta^2 (2 + 3a) / (4 (4 + a)) (k_n = E_b pi beta^2 R / 2 for L0 = 2R), nu = (1 - a) / (4 + a),
    and rho_b = phi rho; c_p = sqrt(E (1 - nu) / ((1 + nu)(1 - 2 nu) rho_b)), c_s = sqrt(E / (2 (1 + nu) rho_b)).
    Affine theory overestimates E (so the dashpots are somewhat stiff): give the measured speeds when known."""
    out = []
    for t in range(len(cfg.layers)):
        layer = cfg.layers[cfg.tag_of_layer(t)]
        beta = layer["diameter_ratio"]
        a = 0.75 * beta**2
        e = coordination * solid_fraction * layer["youngs_modulus"] * beta**2 * (2 + 3 * a) / (4 * (4 + a))
        nu = (1 - a) / (4 + a)
        rho_b = solid_fraction * layer["density"]
        cp = math.sqrt(e * (1 - nu) / ((1 + nu) * (1 - 2 * nu) * rho_b))
        cs = math.sqrt(e / (2 * (1 + nu) * rho_b))
        out.append((layer["p_wave_speed"] or cp, layer["s_wave_speed"] or cs))
    return out


# ---------------------------------------------------------------- the setup
@dataclasses.dataclass
class BlastSetup:
    """A ready blast: model, parameters, initial state and what the measurements need (SI)."""

    model: Any
    params: Any
    state: Any
    config: BlastConfig
    critical_time_step: dict
    specimen: Specimen
    layer_index: np.ndarray  # (N,) [[layers]] index of each particle (0 = top)
    beam_layer: np.ndarray  # (B,) [[layers]] index of each beam (its material: the lower layer's)
    wall_area: np.ndarray  # (N,) m^2
    charged_area: float  # m^2, 2 pi r_h L_c
    faces: dict  # {face: (N,) m^2}
    wave_speeds: list  # [(c_p, c_s)] m/s per material tag
    solid_fraction: float
    flight_box: np.ndarray  # (2,3) m

    @property
    def dt(self) -> float:
        return float(self.params.dt)

    @property
    def mass(self) -> np.ndarray:
        return np.asarray(engine.particle_mass(self.params, self.model.topology)[0], np.float64)


def blast_plan(cfg: BlastConfig, specimen: Specimen):
    """The plan (``bpmjax.scenes.plan``) of the blast and its geometry: tags, wall and face shares, groups."""
    x = np.asarray(specimen.positions, np.float64)
    r = np.asarray(specimen.radii, np.float64)
    n_layers = len(cfg.layers)
    tags = layer_index(x[:, 2], cfg.interfaces) if n_layers > 1 else np.zeros(len(x), np.int64)
    bh, sp, bd = cfg["borehole"], cfg["specimen"], cfg["boundaries"]
    z0 = hole_bottom(cfg)
    wall = wall_shares(x, r, bh["center"], bh["radius"], z0, z0 + bh["charge_length"])
    faces = face_shares(x, r, sp["size"])
    groups = []
    fixed = set()
    for name, shares in faces.items():
        kind = bd["bottom"] if name == "z-" else bd["sides"]
        if kind == "fixed":
            fixed.update(np.nonzero(shares > 0)[0].tolist())
    if fixed:
        groups.append(Group("fixed_boundary", sorted(fixed), fixed=True))
    beams = {**cfg["beams"], **{k: cfg.material_values(k) for k in
                                ("youngs_modulus", "poisson", "diameter_ratio", "strain_threshold", "angle_threshold",
                                 "weibull_modulus")}}
    beams["volumetric_stiffness"] = 0.0
    plan = Plan(
        positions=x, radii=r, material=tags, beam_pairs=np.asarray(specimen.beam_pairs), beams=beams,
        damping=cfg["damping"], simulation=cfg["simulation"], density=cfg.material_values("density"),
        contacts=contact_values(cfg, tags), groups=groups, n_materials=n_layers, source=cfg.path,
    )
    return plan, dict(tags=tags, wall=wall, faces=faces)


def contact_values(cfg: BlastConfig, tags) -> dict:
    """The plan's [contacts]: youngs_modulus, poisson, restitution and friction from each particle's layer
    (``[[layers]] contact_youngs_modulus``, ``contact_poisson``, ``restitution``, ``friction``, which fall back
    to ``[contacts]``): one number where all layers agree, else an (N,) array picked by the material tag.
    A pair combines its two particles' values by ``bpmjax.contacts.hertz`` (E* and G* from E and nu;
    restitution and friction averaged)."""
    contacts = dict(cfg["contacts"])
    tags = np.asarray(tags, np.int64)
    for key, field in LAYER_CONTACT_KEYS.items():
        per_tag = np.asarray(cfg.material_values(key), np.float64)
        contacts[field] = float(per_tag[0]) if np.all(per_tag == per_tag[0]) else per_tag[tags]
    return contacts


def _dashpot_stability(c_max_over_m: float, dt_crit: float) -> float:
    """Factor (<= 1) on the critical step of velocity Verlet for a dashpot c/m on the fastest mode:
    the damped oscillator's explicit limit dt <= (2 / omega)(sqrt(1 + zeta^2) - zeta), zeta = c / (2 m omega),
    omega = 2 / dt_crit."""
    zeta = c_max_over_m * dt_crit / 4.0
    return math.sqrt(1.0 + zeta**2) - zeta


def build_blast(cfg: BlastConfig, specimen: Specimen | None = None, specimen_path: str | None = None,
                progress: bool = False) -> BlastSetup:
    """The one road from a blast config to a ready run (SI units)."""
    spec_ = specimen if specimen is not None else load_specimen(cfg, specimen_path, progress)
    plan, geo = blast_plan(cfg, spec_)
    b = build(plan)
    model, params = b.model, b.params
    dtype = np.dtype(model.spec.precision)
    x = np.asarray(plan.positions)
    r = np.asarray(plan.radii)
    n = len(x)
    sp, bh, bd, pu = cfg["specimen"], cfg["borehole"], cfg["boundaries"], cfg["pulse"]
    lx, ly, lz = sp["size"]
    volume = lx * ly * lz - math.pi * bh["radius"] ** 2 * (bh["stemming"] + bh["charge_length"])
    solid = float(np.sum(4.0 / 3.0 * np.pi * r**3) / volume)
    speeds = wave_speeds(cfg, spec_.coordination, solid)
    rho = np.asarray(cfg.material_values("density"))[geo["tags"]]
    cp = np.asarray([s[0] for s in speeds])[geo["tags"]]
    cs = np.asarray([s[1] for s in speeds])[geo["tags"]]
    matrix = np.zeros((n, 3, 3))
    mass = np.asarray(engine.particle_mass(params, model.topology)[0], np.float64)
    weight = float(np.sum(mass)) * float(np.linalg.norm(cfg["simulation"]["gravity"]))
    support = np.zeros((n, 3))
    for name, shares in geo["faces"].items():
        kind = bd["bottom"] if name == "z-" else bd["sides"]
        if kind != "non_reflecting":
            continue
        m = np.asarray(FACE_NORMALS[name], float)
        mm = np.outer(m, m)
        impedance_p = solid * rho * cp * shares
        impedance_s = solid * rho * cs * shares
        matrix += impedance_p[:, None, None] * mm + impedance_s[:, None, None] * (np.eye(3) - mm)
        if name == "z-":
            g = np.asarray(cfg["simulation"]["gravity"], float)
            if np.linalg.norm(g) > 0:
                support += -g[None, :] / np.linalg.norm(g) * weight * (shares / shares.sum())[:, None]
    dashpots = bool(np.any(matrix != 0))
    margin = bd["flight_margin"]
    flight = np.array([[-0.5 * lx - margin, -0.5 * ly - margin, -margin], [0.5 * lx + margin, 0.5 * ly + margin, lz + margin]])
    table = np.asarray(pu["table"] if pu["table"] is not None else [[0.0, 0.0], [1.0, 0.0]], float)
    bp = BlastParams(
        p_max=np.asarray(pu["p_max"], dtype), decay=np.asarray(pu["b"], dtype),
        table_time=table[:, 0].astype(dtype), table_pressure=table[:, 1].astype(dtype),
        axis_point=np.asarray([bh["center"][0], bh["center"][1], lz], dtype),
        axis_direction=np.asarray([0.0, 0.0, -1.0], dtype), wall_area=geo["wall"].astype(dtype),
        dashpot_matrix=matrix.astype(dtype), support=support.astype(dtype),
        flight_low=flight[0].astype(dtype), flight_high=flight[1].astype(dtype),
    )
    import jax.numpy as jnp  # noqa: PLC0415 (the module imports without JAX work)

    bp = BlastParams(*(jnp.asarray(v) for v in bp))
    bspec = BlastSpec(pulse="table" if pu["table"] is not None else "exponential", dashpots=dashpots, flight=True)
    model = dataclasses.replace(model, spec=dataclasses.replace(model.spec, blast=bspec))
    crit = dict(b.critical_time_step)  # its contact limit is the lightest sphere's (contacts.stage)
    dt = b.dt
    if dashpots:
        c_over_m = float(np.max(np.linalg.eigvalsh(matrix).max(axis=1) / mass))
        factor = _dashpot_stability(c_over_m, crit["critical"])
        crit["dashpots"] = crit["critical"] * factor
        limit = crit["dashpots"]
        if cfg["simulation"]["dt"] == "auto":
            dt = min(dt, cfg["simulation"]["dt_safety"] * limit)
        elif dt > limit:
            raise SceneError(f"{cfg.path}: [simulation] dt: {dt:.4g} s is above the critical step with the boundary "
                             f"dashpots, {limit:.4g} s; give a smaller dt or \"auto\"")
        crit["critical"] = min(crit["critical"], limit)
    params = params._replace(dt=params.dt * 0 + dt, blast=bp)
    state = engine.init(model, params, x)
    layer_cfg = np.asarray([cfg.tag_of_layer(int(t)) for t in range(len(cfg.layers))])
    beam_tag = np.asarray(model.topology.beam_material)
    return BlastSetup(model, params, state, cfg, crit, spec_, layer_cfg[geo["tags"]], layer_cfg[beam_tag],
                      geo["wall"], 2.0 * math.pi * bh["radius"] * bh["charge_length"], geo["faces"], speeds, solid,
                      flight)


# ---------------------------------------------------------------- fragments
def fragment_labels(n_particles: int, beam_pairs, intact) -> tuple[int, np.ndarray]:
    """(count, labels (N,)): the connected components of the graph of intact beams
    (``scipy.sparse.csgraph.connected_components``); a particle without an intact beam is a fragment of its own.
    Labels are renumbered by decreasing fragment size (0 = the largest; ties by smallest particle index)."""
    from scipy.sparse import coo_matrix  # noqa: PLC0415
    from scipy.sparse.csgraph import connected_components  # noqa: PLC0415

    pairs = np.asarray(beam_pairs, np.int64).reshape(-1, 2)[np.asarray(intact, bool)]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_particles, n_particles))
    count, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels, minlength=count)
    first = np.full(count, n_particles)
    np.minimum.at(first, labels, np.arange(n_particles))
    order = np.lexsort((first, -sizes))  # new label k = order[k]
    rank = np.empty(count, np.int64)
    rank[order] = np.arange(count)
    return int(count), rank[labels]


FRAGMENT_COLUMNS = ["time_ms", "fragment", "particles", "mass_kg", "equivalent_diameter_mm", "centroid_x_m",
                    "centroid_y_m", "centroid_z_m", "velocity_x_m_per_s", "velocity_y_m_per_s", "velocity_z_m_per_s",
                    "speed_m_per_s", "layer", "layer_name", "flyrock_particles"]


def fragment_table(setup: BlastSetup, state) -> tuple[dict, np.ndarray]:
    """({column: array} of FRAGMENT_COLUMNS but time_ms, one row per fragment, largest first; labels (N,)).

    Mass kg; equivalent diameter (6 V / pi)^(1/3) of the fragment's sphere volume, mm; centroid m and
    velocity m/s mass-weighted; layer: the [[layers]] index holding most of its mass."""
    topo = setup.model.topology
    n = setup.model.spec.n_particles
    pairs = np.stack([np.asarray(topo.beam_i), np.asarray(topo.beam_j)], axis=1)
    count, labels = fragment_labels(n, pairs, np.asarray(state.damage) < 0.5)
    x = np.asarray(state.position, np.float64)
    v = np.asarray(state.velocity, np.float64)
    m = setup.mass
    r = np.asarray(topo.radius, np.float64)
    vol = 4.0 / 3.0 * np.pi * r**3
    mass = np.bincount(labels, m, count)
    volume = np.bincount(labels, vol, count)
    centroid = np.stack([np.bincount(labels, m * x[:, k], count) for k in range(3)], 1) / mass[:, None]
    velocity = np.stack([np.bincount(labels, m * v[:, k], count) for k in range(3)], 1) / mass[:, None]
    n_layers = len(setup.config.layers)
    layer_mass = np.zeros((count, n_layers))
    np.add.at(layer_mass, (labels, setup.layer_index), m)
    layer = np.argmax(layer_mass, axis=1)
    frozen = np.asarray(state.blast.frozen, bool) if state.blast is not None else np.zeros(n, bool)
    table = {
        "fragment": np.arange(count), "particles": np.bincount(labels, minlength=count), "mass_kg": mass,
        "equivalent_diameter_mm": (6.0 * volume / np.pi) ** (1.0 / 3.0) * 1e3,
        "centroid_x_m": centroid[:, 0], "centroid_y_m": centroid[:, 1], "centroid_z_m": centroid[:, 2],
        "velocity_x_m_per_s": velocity[:, 0], "velocity_y_m_per_s": velocity[:, 1], "velocity_z_m_per_s": velocity[:, 2],
        "speed_m_per_s": np.linalg.norm(velocity, axis=1), "layer": layer,
        "layer_name": np.asarray([setup.config.layers[k]["name"] for k in layer], object),
        "flyrock_particles": np.bincount(labels, frozen.astype(float), count).astype(np.int64),
    }
    return table, labels


def passing_curve(diameter_mm, mass_kg) -> tuple[np.ndarray, np.ndarray]:
    """(sizes mm increasing, cumulative mass fraction passing at each size) of a set of fragments."""
    d = np.asarray(diameter_mm, float)
    m = np.asarray(mass_kg, float)
    order = np.argsort(d)
    return d[order], np.cumsum(m[order]) / m.sum()


def x50(diameter_mm, mass_kg) -> float:
    """The size (mm) at 50 % mass passing, interpolated on the passing curve."""
    d, p = passing_curve(diameter_mm, mass_kg)
    return float(np.interp(0.5, p, d)) if len(d) else float("nan")


def rosin_rammler(diameter_mm, mass_kg) -> dict:
    """Rosin-Rammler fit P(x) = 1 - exp(-ln 2 (x / x50)^n) of the passing curve (least squares of
    ln(-ln(1 - P)) on ln x over the points with 0 < P < 1): {"x50_mm", "uniformity"}; NaN with fewer than
    two such points."""
    d, p = passing_curve(diameter_mm, mass_kg)
    ok = (p > 0) & (p < 1) & (d > 0)
    if np.count_nonzero(ok) < 2 or np.ptp(np.log(d[ok])) == 0:
        return {"x50_mm": float("nan"), "uniformity": float("nan")}
    slope, intercept = np.polyfit(np.log(d[ok]), np.log(-np.log(1.0 - p[ok])), 1)
    # ln(-ln(1-P)) = n ln x - n ln x_c; x50 = x_c (ln 2)^(1/n)
    xc = math.exp(-intercept / slope)
    return {"x50_mm": float(xc * math.log(2.0) ** (1.0 / slope)), "uniformity": float(slope)}


# ---------------------------------------------------------------- the crater
#: gap (in mean radii) below which two spheres are neighbours for the crater's connectivity
CRATER_GAP_RADII = 0.5


def top_surface_particles(positions, radii, top, center, hole_radius, patch=None) -> np.ndarray:
    """(N,) bool: the spheres seen from above, the first met by vertical rays down from above the top
    ``top`` (m) on a grid of patches (default half the smallest radius) over the spheres' horizontal extent,
    leaving out the rays into the borehole's mouth (within ``hole_radius`` m of the axis at ``center``)."""
    x, r = np.asarray(positions, float), np.asarray(radii, float)
    patch = 0.5 * float(r.min()) if patch is None else float(patch)
    rmax = float(r.max())
    lo = x[:, :2].min(axis=0) - r.max()
    hi = x[:, :2].max(axis=0) + r.max()
    n_u, n_v = (max(2, int(math.ceil((hi[k] - lo[k]) / patch))) for k in (0, 1))
    gu = lo[0] + (np.arange(n_u) + 0.5) * (hi[0] - lo[0]) / n_u
    gv = lo[1] + (np.arange(n_v) + 0.5) * (hi[1] - lo[1]) / n_v
    uu, vv = (a.ravel() for a in np.meshgrid(gu, gv, indexing="ij"))
    keep = np.hypot(uu - center[0], vv - center[1]) >= hole_radius
    origins = np.stack([uu[keep], vv[keep], np.full(int(keep.sum()), top + 2.0 * rmax)], axis=1)
    near = np.nonzero(x[:, 2] + r > top - 4.0 * rmax)[0]
    out = np.zeros(len(x), bool)
    if len(near) and len(origins):
        hit = first_hits_along_axis(origins, 2, -1, x[near], r[near])
        # a ray that meets no sphere (it passes between them) marks none: first_hits gives it the nearest
        met = np.sum((x[near][hit, :2] - origins[:, :2]) ** 2, axis=1) < r[near][hit] ** 2
        out[near[hit[met]]] = True
    return out


def crater(positions0, radii, lost, top, center, hole_radius, hole_bottom_z) -> dict:
    """The crater of a blast at one time (m), from where the spheres were at t = 0.

    ``lost`` (N,) bool: the spheres that no longer belong in place (:func:`lost_particles`).  The crater is
    the set of lost spheres connected, through lost neighbours (spheres whose gap at t = 0 is below
    ``CRATER_GAP_RADII`` mean radii), both to the top surface (a lost sphere seen from above,
    :func:`top_surface_particles`) and to the borehole's wall (a lost sphere within that gap of the hole,
    radius ``hole_radius`` m about ``center`` (x, y), above ``hole_bottom_z``): the broken ground that
    opens around the hole's collar, not a camouflet below an intact surface, nor spall apart from the hole.

    Returns {"depth_m": the deepest point of a crater sphere below the top ``top`` (top - (z - r)),
    "radius_m": the largest horizontal distance from the axis of a crater sphere at the top surface
    (rho + r), "particles", "indices" (the crater's spheres)}; depth and radius are 0 when there is no crater."""
    from scipy.sparse import coo_matrix  # noqa: PLC0415
    from scipy.sparse.csgraph import connected_components  # noqa: PLC0415
    from scipy.spatial import cKDTree  # noqa: PLC0415

    x, r = np.asarray(positions0, float), np.asarray(radii, float)
    lost = np.asarray(lost, bool)
    gap = CRATER_GAP_RADII * float(r.mean())
    idx = np.nonzero(lost)[0]
    empty = {"depth_m": 0.0, "radius_m": 0.0, "particles": 0, "indices": np.zeros(0, np.int64)}
    if not len(idx):
        return empty
    pairs = cKDTree(x[idx]).query_pairs(2.0 * float(r.max()) + gap, output_type="ndarray")
    d = np.linalg.norm(x[idx[pairs[:, 0]]] - x[idx[pairs[:, 1]]], axis=1)
    pairs = pairs[d < r[idx[pairs[:, 0]]] + r[idx[pairs[:, 1]]] + gap]
    m = len(idx)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
    count, comp = connected_components(graph, directed=False)
    surface = top_surface_particles(x, r, top, center, hole_radius)[idx]
    rho = np.hypot(x[idx, 0] - center[0], x[idx, 1] - center[1])
    wall = (rho - r[idx] < hole_radius + gap) & (x[idx, 2] + r[idx] > hole_bottom_z)
    open_ = np.zeros(count, bool)
    open_[np.unique(comp[surface])] = True
    by_wall = np.zeros(count, bool)
    by_wall[np.unique(comp[wall])] = True
    inside = (open_ & by_wall)[comp]
    if not np.any(inside):
        return empty
    sel = idx[inside]
    depth = float(np.max(top - (x[sel, 2] - r[sel])))
    at_top = inside & surface
    radius = float(np.max(rho[at_top] + r[idx][at_top])) if np.any(at_top) else 0.0
    return {"depth_m": depth, "radius_m": radius, "particles": int(len(sel)), "indices": sel}


def lost_particles(setup: BlastSetup, state, labels) -> np.ndarray:
    """(N,) bool: spheres no longer in place at ``state``: not in the block's remainder (fragment 0, the
    largest), or moved more than one mean radius from where they were at t = 0 (frozen flyrock included)."""
    x0 = np.asarray(setup.state.position, np.float64)
    moved = np.linalg.norm(np.asarray(state.position, np.float64) - x0, axis=1)
    r = np.asarray(setup.model.topology.radius, np.float64)
    return (np.asarray(labels) != 0) | (moved > r.mean())


def crater_of(setup: BlastSetup, state, labels) -> dict:
    """:func:`crater` of the blast at ``state`` (fragment ``labels`` of that state)."""
    cfg = setup.config
    bh = cfg["borehole"]
    return crater(np.asarray(setup.state.position, np.float64), np.asarray(setup.model.topology.radius, np.float64),
                  lost_particles(setup, state, labels), cfg["specimen"]["size"][2], bh["center"], bh["radius"],
                  hole_bottom(cfg))


# ---------------------------------------------------------------- fly speeds
def percentiles(values, qs=(10, 50, 90)) -> dict:
    """{"p10": ..., "p50": ..., "p90": ...} of ``values`` (linear interpolation), None each when empty."""
    v = np.asarray(values, np.float64)
    return {f"p{q:g}": (float(np.percentile(v, q)) if len(v) else None) for q in qs}


def detached_speeds(table) -> np.ndarray:
    """m/s: the mass-weighted speeds of the detached fragments of a fragment table: every fragment but the
    block's remainder (the largest), less those holding frozen flyrock (frozen: at rest, their speed is the
    launch speed)."""
    keep = (np.asarray(table["fragment"]) != 0) & (np.asarray(table["flyrock_particles"]) == 0)
    return np.asarray(table["speed_m_per_s"], np.float64)[keep]


# ---------------------------------------------------------------- the run
@dataclasses.dataclass
class BlastResult:
    summary: dict
    setup: BlastSetup
    frames: list  # [(time s, state)] at t = 0 and each output time
    fragments: list  # [(time s, table, labels)] at each output time
    broken: dict  # {"time_s": (k,), "<layer name>": (k,) broken beams}
    final_state: Any
    steps: int
    wall_seconds: float
    craters: list | None = None  # [crater dict (:func:`crater`)] at each output time


def broken_per_layer(setup: BlastSetup, damage) -> np.ndarray:
    """(L,) broken beams (damage >= 0.5) per [[layers]] index (a beam belongs to its material's layer)."""
    return np.bincount(setup.beam_layer, np.asarray(damage) >= 0.5, len(setup.config.layers))


def energy_balance(setup: BlastSetup, state, contact_energy: float) -> dict:
    """The energy balance (J) at ``state``, everything from t = 0.

    In: the pressure's work, and the work of gravity and the support forces (``other_work``).  Out: kinetic,
    beam strain, contact (stored), absorbed by the dashpots, carried off by the frozen flyrock, other dissipation
    (damping), dissipated in the contacts (viscous and Coulomb slip), the strain energy the beams held when
    they broke, and what the tangential contact springs lost without work (``contact_unworked_j``: their energy
    1/2 S_t |xi|^2 follows the overlap through S_t, is projected when the contact plane turns and is cut when
    a contact opens; negative where they gained, the contact law's own non-conservation).  Every term is
    measured on its own (``bpmjax.core.engine``), so closing_error = in - out is a check: what is left is the
    time integration's error, O(dt^2) (docs/blast.md, tests/test_blast_energy.py).  The works are sums of
    dt F . v over the steps; half of the last step's is taken back (the state's kinetic energy holds only the
    first half kick of its loads)."""
    e = {k: float(v) for k, v in engine.energies(setup.model, setup.params, state).items()}
    bs = state.blast
    pressure = float(bs.pressure_work)
    absorbed = float(bs.absorbed)
    other = float(state.external_work) - pressure
    frozen = float(bs.frozen_kinetic)
    other_diss = float(state.dissipated) - absorbed
    contact_diss = float(bs.contact_dissipated)
    broken = float(bs.beam_broken)
    unworked = float(bs.contact_unworked)
    out = (e["kinetic"] + e["beam"] + contact_energy + absorbed + frozen + other_diss + contact_diss + broken
           + unworked)
    # the works are booked as dt F_k . v_k; the kinetic energy at this state holds only the first half kick
    # of the last step's loads: half of what they booked is not in it yet (engine.step, BlastState)
    closing = pressure + other - out - 0.5 * float(bs.last_step_work)
    return {"pressure_work_j": pressure, "other_work_j": other, "kinetic_j": e["kinetic"], "beam_strain_j": e["beam"],
            "contact_j": contact_energy, "absorbed_boundaries_j": absorbed, "flyrock_frozen_kinetic_j": frozen,
            "other_dissipated_j": other_diss, "contact_dissipated_j": contact_diss, "beam_broken_j": broken,
            "contact_unworked_j": unworked, "closing_error_j": closing,
            "closing_error_fraction": closing / pressure if pressure > 0 else float("nan")}


def run_blast(setup: BlastSetup, out_dir: str | None = None, progress: bool = False, write_h5: bool = True,
              interrupt=None) -> BlastResult:
    """Run to the last output time; write the outputs when ``out_dir`` is given.

    The run is one ``bpmjax.host.runner.run`` per interval between output times (chunks of
    ``[simulation] chunk_steps``, the runner's checks after each), a frame and the fragments at each time."""
    cfg = setup.config
    sim = cfg["simulation"]
    dt = setup.dt
    times = cfg["output"]["times"]
    # every jitted call runs CALL_STEPS steps (one compiled program for the whole run): the output times are
    # rounded to whole calls (CALL_STEPS x dt, about 10 us; the frames carry their exact time)
    marks = []
    for t in times:
        marks.append(max(marks[-1] + CALL_STEPS if marks else CALL_STEPS, CALL_STEPS * int(round(t / (dt * CALL_STEPS)))))
    chunk = CALL_STEPS * max(1, int(round(sim["chunk_steps"] / CALL_STEPS)))
    writer = None
    if out_dir is not None and write_h5:
        writer = RunWriter(out_dir, setup.model, cfg.text or "")
    names = [layer["name"] for layer in cfg.layers]
    broken = {"time_s": [0.0], **{nm: [0.0] for nm in names}}
    state = setup.state
    model = setup.model
    frames = [(0.0, state)]
    fragments = []
    craters = []
    measures = []
    contact_energy = [0.0]
    domain = setup.flight_box + np.array([[-1.0], [1.0]]) * 0.1 * float(np.ptp(setup.flight_box, axis=0).max())

    def append_frame(s):
        if writer is not None:
            e = {k: float(v) for k, v in engine.energies(setup.model, setup.params, s).items()}
            e["contact"] = contact_energy[0]
            writer.append(s, e)

    def on_chunk(s, meas):
        contact_energy[0] = float(np.asarray(meas.contact_energy)[-1])
        per = broken_per_layer(setup, s.damage)
        broken["time_s"].append(float(s.time))
        for nm, b in zip(names, per):
            broken[nm].append(float(b))
        return f"t={float(s.time) * 1e3:.3f} ms broken={int(per.sum())} flyrock={int(np.sum(s.blast.frozen))}"

    append_frame(state)
    t0 = time.perf_counter()
    done = 0
    try:
        for t_out, mark in zip(times, marks):
            res = runner.run(model, setup.params, state, mark - done, chunk, on_chunk=on_chunk, progress=progress,
                             keep_frames=False, description=f"blast to {t_out * 1e3:g} ms",
                             energy_tolerance=sim["energy_tolerance"] or None, domain=domain,
                             critical_time_step=setup.critical_time_step["critical"], interrupt=interrupt,
                             max_call_steps=CALL_STEPS)
            state, model = res.state, res.model
            measures.append(res.measures)
            done = mark
            if res.interrupted:
                if writer is not None:
                    append_frame(state)
                    writer.close(_concat_measures(measures), status=f"failed: interrupted at step {int(state.step)} "
                                 f"(t = {float(state.time):.6g} s); a blast run cannot be resumed: run it again")
                    writer = None
                raise runner.Interrupted(f"interrupted at step {int(state.step)}",
                                         None if out_dir is None else os.path.join(out_dir, "run.h5"),
                                         int(state.step), marks[-1], len(frames) + 1)
            frames.append((float(state.time), state))
            append_frame(state)
            table, labels = fragment_table(setup, state)
            fragments.append((float(state.time), table, labels))
            craters.append(crater_of(setup, state, labels))
    except runner.SimulationError as err:
        if writer is not None:
            writer.close(_concat_measures(measures), status=f"failed: {err}")
        raise
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    wall = time.perf_counter() - t0
    broken = {k: np.asarray(v) for k, v in broken.items()}
    summary = summarize(setup, state, fragments, broken, done, wall, contact_energy[0], craters=craters)
    result = BlastResult(summary, setup, frames, fragments, broken, state, done, wall, craters)
    if out_dir is not None:
        if writer is not None:
            writer.close(_concat_measures(measures), status="complete", extra_attrs={"dt": setup.dt})
        write_outputs(result, out_dir)
    return result


def _concat_measures(measures: list) -> dict:
    measures = [m for m in measures if m]
    if not measures:
        return {}
    return {k: np.concatenate([np.asarray(m[k]) for m in measures], axis=0) for k in measures[0]}


def summarize(setup: BlastSetup, state, fragments, broken, steps: int, wall_seconds: float,
              contact_energy: float, craters: list | None = None) -> dict:
    """summary.json content (units in the key names and in "units").  ``craters``: :func:`crater` at each
    output time (default: computed here from each time's fragment labels, the last time's with ``state``)."""
    cfg = setup.config
    names = [layer["name"] for layer in cfg.layers]
    n_beams_layer = np.bincount(setup.beam_layer, minlength=len(names))
    last = broken_per_layer(setup, state.damage)
    frozen = np.asarray(state.blast.frozen, bool)
    launch = np.asarray(state.blast.launch_speed, np.float64)[frozen]
    speed = np.linalg.norm(np.asarray(state.velocity, np.float64), axis=1)
    if craters is None:
        craters = [crater_of(setup, state, labels) if k == len(fragments) - 1 else None
                   for k, (_, _, labels) in enumerate(fragments)]
    per_time = []
    for (t, table, _), cr in zip(fragments, craters):
        multi = table["particles"] >= 2
        rr = rosin_rammler(table["equivalent_diameter_mm"], table["mass_kg"])
        detached = detached_speeds(table)
        pct = percentiles(detached, (50, 90))
        per_time.append({
            "time_ms": t * 1e3, "fragments": int(len(table["fragment"])), "fragments_of_2_or_more_particles": int(multi.sum()),
            "largest_fragment_mass_fraction": float(table["mass_kg"][0] / table["mass_kg"].sum()),
            "x50_mm": x50(table["equivalent_diameter_mm"], table["mass_kg"]),
            "rosin_rammler_x50_mm": rr["x50_mm"], "rosin_rammler_uniformity": rr["uniformity"],
            "detached_fragments": int(len(detached)),
            "detached_speed_p50_m_per_s": pct["p50"], "detached_speed_p90_m_per_s": pct["p90"],
            "crater_depth_m": cr["depth_m"] if cr is not None else None,
            "crater_radius_m": cr["radius_m"] if cr is not None else None,
        })
    last_crater = craters[-1] if craters else None
    launch_pct = percentiles(launch)
    pu = cfg["pulse"]
    return {
        "particles": setup.model.spec.n_particles,
        "beams": setup.model.spec.n_beams,
        "layers": names,
        "steps": steps,
        "dt_s": setup.dt,
        "critical_time_step_s": setup.critical_time_step,
        "simulated_time_s": float(state.time),
        "wall_seconds": wall_seconds,
        "precision": setup.model.spec.precision,
        "solid_fraction": setup.solid_fraction,
        "wave_speeds_m_per_s": {names[cfg.tag_of_layer(t)]: {"p": cp, "s": cs} for t, (cp, cs) in enumerate(setup.wave_speeds)},
        "charged_wall_area_m2": setup.charged_area,
        "exposed_particles": int(np.count_nonzero(setup.wall_area > 0)),
        "pulse": {"kind": "table" if pu["table"] is not None else "exponential", "p_max_pa": pu["p_max"], "b_per_s": pu["b"],
                  "peak_time_s": blastload.pulse_peak_time(pu["b"]) if pu["table"] is None and pu["b"] > 0 else None},
        "broken_fraction": float(last.sum() / max(setup.model.spec.n_beams, 1)),
        "broken_fraction_per_layer": {nm: float(b / max(nb, 1)) for nm, b, nb in zip(names, last, n_beams_layer)},
        "fragments_at": per_time,
        "fragment_count": per_time[-1]["fragments"] if per_time else None,
        "x50_mm": per_time[-1]["x50_mm"] if per_time else None,
        "flyrock_particles": int(frozen.sum()),
        "largest_launch_speed_m_per_s": float(launch.max()) if len(launch) else 0.0,
        "median_launch_speed_m_per_s": float(np.median(launch)) if len(launch) else None,
        "launch_speed_p10_m_per_s": launch_pct["p10"],
        "launch_speed_p50_m_per_s": launch_pct["p50"],
        "launch_speed_p90_m_per_s": launch_pct["p90"],
        "crater_depth_m": last_crater["depth_m"] if last_crater is not None else None,
        "crater_radius_m": last_crater["radius_m"] if last_crater is not None else None,
        "crater_particles": last_crater["particles"] if last_crater is not None else None,
        "largest_speed_at_end_m_per_s": float(speed.max()),
        "energy": energy_balance(setup, state, contact_energy),
        "parameters": {**{sec: dict(vals) for sec, vals in cfg.sections.items()}, "layers": cfg.layers},
        "units": ("SI unless the key says otherwise: *_s s, *_ms ms, *_mm mm, *_m2 m^2, *_j J, *_pa Pa, *_per_s 1/s, "
                  "*_m_per_s m/s; fractions dimensionless; broken_fraction: broken beams / beams; x50 the size at 50 % "
                  "mass passing (equivalent-sphere diameters of the fragments); crater_depth_m and crater_radius_m: the crater of "
                  "broken ground open at the hole's collar, measured on the spheres' places at t = 0 (docs/blast.md, "
                  "Crater); launch_speed_pXX: percentiles over the frozen flyrock particles, detached_speed_pXX: over "
                  "the fragments other than the remainder and the frozen flyrock (mass-weighted fragment speeds)"),
    }


# ---------------------------------------------------------------- outputs
def write_fragments(result: BlastResult, path: str) -> None:
    """fragments.csv: one row per fragment per output time (FRAGMENT_COLUMNS; ms, kg, mm, m, m/s)."""
    import csv  # noqa: PLC0415

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(FRAGMENT_COLUMNS)
        for t, table, _ in result.fragments:
            for k in range(len(table["fragment"])):
                row = [f"{t * 1e3:.6g}"]
                for col in FRAGMENT_COLUMNS[1:]:
                    v = table[col][k]
                    row.append(v if isinstance(v, str) else (int(v) if np.issubdtype(type(v), np.integer) else f"{float(v):.6g}"))
                w.writerow(row)


def write_outputs(result: BlastResult, out_dir: str) -> None:
    """summary.json, fragments.csv, broken.csv, section.png, broken.png, flyrock.png, sizes.png."""
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "summary.json"), result.summary)
    write_fragments(result, os.path.join(out_dir, "fragments.csv"))
    names = [layer["name"] for layer in result.setup.config.layers]
    with open(os.path.join(out_dir, "broken.csv"), "w") as fh:
        fh.write(",".join(["time_ms"] + [f"broken_beams_{nm}" for nm in names]) + "\n")
        for k, t in enumerate(result.broken["time_s"]):
            fh.write(",".join([f"{t * 1e3:.6g}"] + [f"{int(result.broken[nm][k])}" for nm in names]) + "\n")
    try:
        plot_sections(result, os.path.join(out_dir, "section.png"))
        plot_broken(result, os.path.join(out_dir, "broken.png"))
        plot_flyrock_result(result, os.path.join(out_dir, "flyrock.png"))
        plot_sizes(result, os.path.join(out_dir, "sizes.png"))
    except ImportError:  # matplotlib is an optional extra
        pass


def section_mask(setup: BlastSetup, position) -> np.ndarray:
    """(N,) bool: the particles of the slab |y - y_axis| < 1.5 x the largest radius through the borehole axis."""
    r = np.asarray(setup.model.topology.radius)
    return np.abs(np.asarray(position)[:, 1] - setup.config["borehole"]["center"][1]) < 1.5 * float(r.max())


def plot_sections(result: BlastResult, path: str) -> None:
    """section.png: the x-z section through the borehole at each output time, coloured by fragment (top row:
    the 19 largest fragments in colours, the rest grey, flyrock black) and by speed (bottom row, m/s)."""
    from matplotlib import colormaps  # noqa: PLC0415

    setup = result.setup
    k = len(result.fragments)
    fig, ax = subplots(2, k, figsize=(4.6 * k, 8.4), squeeze=False)
    cmap = colormaps["tab20"]
    r = np.asarray(setup.model.topology.radius)
    frames = {t: s for t, s in result.frames}
    bh = setup.config["borehole"]
    lz = setup.config["specimen"]["size"][2]
    speed_max = max(float(np.linalg.norm(np.asarray(s.velocity), axis=1).max()) for _, s in result.frames) or 1.0
    for c, (t, table, labels) in enumerate(result.fragments):
        s = frames[t]
        x = np.asarray(s.position, np.float64)
        sel = section_mask(setup, setup.state.position)
        frozen = np.asarray(s.blast.frozen, bool)
        size_pt = (r[sel] / r.max() * 3.0) ** 2
        colours = np.where(labels[sel, None] < 19, cmap(np.minimum(labels[sel], 19) / 20.0), (0.78, 0.78, 0.78, 1.0))
        colours[frozen[sel]] = (0.0, 0.0, 0.0, 1.0)
        a = ax[0, c]
        a.scatter(x[sel, 0], x[sel, 2], s=size_pt, c=colours, linewidths=0)
        cr = result.craters[c] if result.craters else None
        a.set_title(f"t = {t * 1e3:g} ms: {len(table['fragment'])} fragments "
                    f"({int(np.sum(table['particles'] >= 2))} of 2+ particles)"
                    + (f"\ncrater depth {cr['depth_m']:.3f} m, radius {cr['radius_m']:.3f} m" if cr else ""), fontsize=9)
        sp = ax[1, c].scatter(x[sel, 0], x[sel, 2], s=size_pt, c=np.linalg.norm(np.asarray(s.velocity)[sel], axis=1),
                              cmap="viridis", vmin=0.0, vmax=speed_max, linewidths=0)
        ax[1, c].set_title(f"t = {t * 1e3:g} ms: speed", fontsize=9)
        for a in ax[:, c]:
            z0 = lz - bh["stemming"] - bh["charge_length"]
            for sign in (-1, 1):
                a.plot([bh["center"][0] + sign * bh["radius"]] * 2, [z0, lz], color="C3", lw=0.6)
            a.plot([bh["center"][0] - bh["radius"], bh["center"][0] + bh["radius"]], [z0 + bh["charge_length"]] * 2,
                   color="C3", lw=0.6, ls=":")
            a.set_aspect("equal")
            a.set_xlabel("x (m)")
            a.set_ylabel("z (m)")
        fig.colorbar(sp, ax=ax[1, c], label="speed (m/s)", shrink=0.7)
    fig.suptitle(f"blast: section y = {bh['center'][1]:g} m through the borehole (red: hole, dotted: charge top); "
                 f"colours: the 19 largest fragments, grey: the rest, black: frozen flyrock", fontsize=10)
    save_figure(fig, path)


def plot_broken(result: BlastResult, path: str) -> None:
    """broken.png: broken beams against time per layer, with the pulse."""
    setup = result.setup
    cfg = setup.config
    fig, a = subplots(figsize=(7.5, 4.6))
    t = result.broken["time_s"] * 1e3
    n_beams = np.bincount(setup.beam_layer, minlength=len(cfg.layers))
    for k, layer in enumerate(cfg.layers):
        a.plot(t, result.broken[layer["name"]] / max(n_beams[k], 1), label=f"{layer['name']} ({n_beams[k]} beams)")
    a.set_xlabel("time (ms)")
    a.set_ylabel("broken fraction of the layer's beams")
    a.set_xscale("symlog", linthresh=0.1)
    b = a.twinx()
    import jax.numpy as jnp  # noqa: PLC0415

    tt = np.linspace(0.0, float(result.broken["time_s"][-1]), 400)
    p = np.asarray(blastload.pressure(setup.model.spec.blast, setup.params.blast, jnp.asarray(tt)))
    b.plot(tt * 1e3, p / 1e6, color="0.5", lw=0.8, ls="--", label="borehole pressure")
    b.set_ylabel("borehole pressure (MPa)")
    a.legend(fontsize=8, loc="upper left")
    a.set_title(f"broken beams per layer; {result.summary['particles']} particles, {result.summary['beams']} beams",
                fontsize=9)
    save_figure(fig, path)


def plot_sizes(result: BlastResult, path: str) -> None:
    """sizes.png: the cumulative mass passing against fragment size (equivalent-sphere diameter, mm, log axis) at
    each output time, with its Rosin-Rammler fit P(x) = 1 - exp(-ln 2 (x / x50)^n) (:func:`rosin_rammler`) and x50
    read on the curve (:func:`x50`)."""
    fig, a = subplots(figsize=(7.5, 4.6))
    for k, (t, table, _) in enumerate(result.fragments):
        d, p = passing_curve(table["equivalent_diameter_mm"], table["mass_kg"])
        color = f"C{k % 10}"
        a.step(d, p, where="post", color=color,
               label=f"t = {t * 1e3:.3g} ms: x50 {x50(table['equivalent_diameter_mm'], table['mass_kg']):.0f} mm")
        rr = rosin_rammler(table["equivalent_diameter_mm"], table["mass_kg"])
        if np.isfinite(rr["x50_mm"]):
            xs = np.geomspace(max(float(d.min()), 1e-3), float(d.max()), 200)
            a.plot(xs, 1.0 - np.exp(-math.log(2.0) * (xs / rr["x50_mm"]) ** rr["uniformity"]), color=color, ls=":",
                   label=f"  Rosin-Rammler x50 {rr['x50_mm']:.0f} mm, n {rr['uniformity']:.2f}")
    a.axhline(0.5, color="0.6", lw=0.6)
    a.set_xscale("log")
    a.set_xlabel("fragment size: equivalent-sphere diameter (mm)")
    a.set_ylabel("cumulative mass fraction passing")
    a.set_ylim(0.0, 1.02)
    a.legend(fontsize=7, loc="upper left")
    a.set_title(f"fragment sizes; {result.summary['particles']} particles (the largest fragment is the block's "
                "remainder)", fontsize=9)
    save_figure(fig, path)


def _cdf(a, speeds, **kw):
    """A step plot of the empirical CDF (fraction of the values at or below each speed)."""
    v = np.sort(np.asarray(speeds, np.float64))
    a.step(np.concatenate([[0.0], v]), np.arange(len(v) + 1) / len(v), where="post", **kw)


def plot_flyrock(path: str, launch, detached: list, title: str = "") -> None:
    """flyrock.png: left, the launch speeds (m/s) of the frozen flyrock (histogram, counts, and its CDF);
    right, the CDF of the speeds (m/s) of the detached fragments (:func:`detached_speeds`) at each output
    time, ``detached`` = [(time s, speeds)].  Says so in the panel where there are none."""
    launch = np.asarray(launch, np.float64)
    fig, (a, b) = subplots(1, 2, figsize=(11.0, 4.4))
    if len(launch):
        a.hist(launch, bins=max(5, min(40, int(np.ceil(np.sqrt(len(launch)))))), color="C0", alpha=0.6,
               label="particles per bin")
        a.set_ylabel("flyrock particles per bin")
        c = a.twinx()
        _cdf(c, launch, color="C3", lw=1.2, label="cumulative fraction")
        c.set_ylim(0.0, 1.02)
        c.set_ylabel("cumulative fraction of the flyrock")
        p = percentiles(launch, (50, 90))
        for q, ls in (("p50", "--"), ("p90", ":")):
            c.axvline(p[q], color="0.3", ls=ls, lw=0.8, label=f"{q} {p[q]:.1f} m/s")
        c.legend(fontsize=8, loc="center right")
        a.set_title(f"launch speeds of the {len(launch)} frozen flyrock particles", fontsize=9)
    else:
        a.text(0.5, 0.5, "no flyrock: no particle left the flight domain", ha="center", va="center",
               transform=a.transAxes, fontsize=10)
        a.set_title("launch speeds of the frozen flyrock", fontsize=9)
        a.set_ylabel("flyrock particles per bin")
    a.set_xlabel("launch speed (m/s)")
    shown = 0
    for k, (t, speeds) in enumerate(detached):
        if len(speeds):
            _cdf(b, speeds, color=f"C{k % 10}", lw=1.2, label=f"t = {t * 1e3:.3g} ms ({len(speeds)} fragments)")
            shown += 1
        else:
            b.plot([], [], color=f"C{k % 10}", label=f"t = {t * 1e3:.3g} ms (no detached fragment)")
    if not shown:
        b.text(0.5, 0.5, "no detached fragment at any output time", ha="center", va="center", transform=b.transAxes,
               fontsize=10)
    b.set_ylim(0.0, 1.02)
    b.set_xlabel("fragment speed (m/s, mass-weighted)")
    b.set_ylabel("cumulative fraction of the detached fragments")
    b.set_title("detached fragments (all but the remainder and the frozen flyrock)", fontsize=9)
    if detached:
        b.legend(fontsize=8, loc="lower right")
    if title:
        fig.suptitle(title, fontsize=10)
    save_figure(fig, path)


def plot_flyrock_result(result: BlastResult, path: str) -> None:
    """flyrock.png of a run (:func:`plot_flyrock`)."""
    s = result.final_state
    frozen = np.asarray(s.blast.frozen, bool)
    launch = np.asarray(s.blast.launch_speed, np.float64)[frozen]
    detached = [(t, detached_speeds(table)) for t, table, _ in result.fragments]
    plot_flyrock(path, launch, detached, title=f"blast fly speeds: {result.summary['particles']} particles, flight "
                 f"domain the block + {result.setup.config['boundaries']['flight_margin']:g} m")


# ---------------------------------------------------------------- the command
def run_command(args) -> int:
    """``bpmjax blast``: 0 done.  Bad input raises ``InputError`` (one line, exit code 2)."""
    prepare_out_dir(args.out, overwrite=args.overwrite, outputs=OUTPUTS)
    if args.paper:
        cfg = load_config(args.config, overrides=PAPER_PRESET, layers=PAPER_LAYERS)
    else:
        cfg = load_config(args.config)
    quiet = bool(getattr(args, "quiet", False))
    t0 = time.perf_counter()
    setup = build_blast(cfg, specimen_path=args.specimen, progress=not quiet)
    s = setup.model.spec
    print(f"blast: {s.n_particles} particles, {s.n_beams} beams, {len(cfg.layers)} layers, block "
          f"{' x '.join(f'{v:g}' for v in cfg['specimen']['size'])} m, borehole radius {cfg['borehole']['radius'] * 1e3:g} mm, "
          f"charge {cfg['borehole']['charge_length']:g} m, {setup.wall_area.astype(bool).sum()} exposed particles, "
          f"dt = {setup.dt:.3g} s, {s.precision}, built in {time.perf_counter() - t0:.1f} s")
    with runner.interrupt_context("signals") as stop:
        res = run_blast(setup, out_dir=args.out, progress=not quiet, interrupt=stop)
    sm = res.summary
    e = sm["energy"]
    print(f"{sm['steps']} steps ({sm['simulated_time_s'] * 1e3:g} ms) in {sm['wall_seconds']:.1f} s; broken beams "
          f"{sm['broken_fraction'] * 100:.2f} %, {sm['fragment_count']} fragments, x50 {sm['x50_mm']:.1f} mm, "
          f"{sm['flyrock_particles']} flyrock particles (largest launch speed {sm['largest_launch_speed_m_per_s']:.1f} m/s"
          + (f", p50 {sm['launch_speed_p50_m_per_s']:.1f} m/s, p90 {sm['launch_speed_p90_m_per_s']:.1f} m/s"
             if sm['launch_speed_p50_m_per_s'] is not None else "")
          + f"); crater depth {sm['crater_depth_m']:.3f} m, radius {sm['crater_radius_m']:.3f} m; "
          f"pressure work {e['pressure_work_j']:.4g} J, closing error {e['closing_error_j']:.3g} J")
    print(f"wrote {args.out}/{', '.join(OUTPUTS)}", file=sys.stdout)
    return 0
