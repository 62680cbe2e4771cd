"""The Brazilian (splitting) tensile test: a bonded disc loaded across a diameter between two rigid platens.

A scene is a plan and one measurement.  The plan (:func:`brazilian_plan`): the specimen, a
cylinder of diameter D and thickness t packed (or read from a specimen file) with its axis
along z as ``bpmjax pack`` writes it, turned a quarter turn about x so that its axis lies
along y and its face in the x-z plane; two walls touch it at the top and the bottom of the
face, the bottom one fixed, the top one moving down at ``[platens] speed``, so the load P
acts across the vertical diameter.  The specimen is bonded as the UCS specimen is (the same
``[beams]``, ``[contacts]``, ``[damping]`` sections) and built by the one builder
(``bpmjax.scenes.plan.build``).

The measurement (:func:`curve_point`): for every chunk of ``curve_every`` steps, the means
over the chunk of the two platen forces (compression positive, N) and the top platen's
travel, and the broken beams at the chunk's end.  P is the mean of the two platens' forces
(as the UCS scene averages its platens' stresses) and the splitting stress is

    sigma_t = 2 P / (pi D t)

the horizontal tension at the disc's centre of the elastic solution for a disc under two
opposite line loads (Hertz 1883; Timoshenko & Goodier, Theory of Elasticity, sec. 41), which
is uniform along the loaded diameter; the Brazilian tensile strength (BTS) is its value at
the largest load of the run, P_max (ISRM 1978 and ASTM D3967 take the same formula and the
maximum load).  The centre's horizontal stress is measured too (:func:`centre_tension`) and
compared with 2 P / (pi D t) before cracking (``centre_stress_ratio``).

Quasi-statics: as in the UCS scene (``bpmjax.scenes.ucs``), ``quasi_static_error`` is the
largest |P_top - P_bottom| / P over the pre-peak points between 10 % and 90 % of the peak
and before crack initiation (broken beams at most ``CI_FRACTION`` of their count at the
peak); above ``QS_WARN`` the run is not quasi-static (``bpmjax brazilian`` exits with code 4
unless ``--allow-dynamic``).  The run stops as the UCS run does (``bpmjax.scenes.ucs.softened``):
after the peak, once beams have broken and the load has fallen below ``[loading]
stop_fraction`` x the peak, or when the platen has travelled ``[loading] strain_limit`` x D.

Outputs (``write_outputs``): curve.csv, summary.json (strict JSON), curve.png, cracks.png,
and run.h5 / run.xdmf through ``bpmjax.io.output.RunWriter`` (docs/brazilian.md).
"""
from __future__ import annotations

import dataclasses
import os
import sys
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bpmjax.core import beams
from bpmjax.core.engine import energies
from bpmjax.core.errors import InputError
from bpmjax.core.model import BREAKAGE_MODES
from bpmjax.host import runner
from bpmjax.io.config import SceneError, read_toml, record_step_limit, validate_section
from bpmjax.io.jsonfile import write_json
from bpmjax.io.output import RunWriter, prepare_out_dir
from bpmjax.io.plots import save_figure, subplots
from bpmjax.packing.specimen import Specimen, pack, read_specimen
from bpmjax.scenes.metrics import CI_FRACTION
from bpmjax.scenes.plan import Plan, build
from bpmjax.scenes.ucs import (N_PLATENS, UCS_SCHEMA, PeakWatch, QuasiStaticError, UCSConfig, config_toml,
                               contact_modulus, judge_quasi_static, write_curve)

#: the command's exit code of a test that did not reach its goal (as ``bpmjax ucs``): not quasi-static, or no peak
EXIT_NOT_QUASI_STATIC = 4
#: a float32 disc whose top platen moves less than this many float32 spacings of the disc's coordinates per step
#: is heated by the rounding of its positions (see :func:`roundoff_note`): measured on 96- and 104-sphere float32
#: discs at rest and loaded, 0.65 and 1.0 spacings per step stopped at steps 4-5 with "energy growth", 3.1 and 6.5
#: ran their 400-500 steps clean (float64: clean at 0.65)
ROUNDOFF_TRAVEL = 4.0
#: the band of the disc face the split runs through: |x| < CENTRAL_BAND x D (see :func:`crack_band_ratio`);
#: the centre's stress is measured over |z| < CENTRAL_BAND x D of the loaded diameter (:func:`centre_tension`)
CENTRAL_BAND = 0.25

BRAZILIAN_SCHEMA = {
    "specimen": {
        "file": ("str", None),
        "diameter": ("positive", 0.02),
        "thickness": ("positive", 0.01),
        # the sphere sizes, seed and bonding of the UCS default specimen
        **{k: UCS_SCHEMA["specimen"][k] for k in ("r_min", "r_max", "seed", "refill", "gap_tolerance")},
    },
    "beams": UCS_SCHEMA["beams"],
    "contacts": UCS_SCHEMA["contacts"],
    # friction: frictionless platens let the disc roll (the top and bottom spheres lie off the vertical
    # through the centre): measured on the default disc, it turned 8.8 degrees and the load fell with 2 beams broken
    "platens": {**UCS_SCHEMA["platens"], "friction": ("nonnegative", 0.5)},
    "loading": {
        "strain_limit": ("open_fraction", 0.02),  # platen travel / D
        "stop_fraction": UCS_SCHEMA["loading"]["stop_fraction"],
        "max_steps": UCS_SCHEMA["loading"]["max_steps"],
    },
    "simulation": UCS_SCHEMA["simulation"],
    "damping": UCS_SCHEMA["damping"],
}

#: ``--paper``: a 50 mm x 25 mm disc (ISRM's thickness = D / 2) with the UCS paper preset's spheres (5,445
#: with refilling); more steps allowed, since its failure may lie beyond the default 200,000 (not run here)
PAPER_PRESET = {
    "specimen": {"diameter": 0.05, "thickness": 0.025, "r_min": 1.14e-3, "r_max": 1.58e-3, "refill": True},
    "loading": {"max_steps": 1_000_000},
}

#: why a run ended (``summary["end"]``): its stop criterion (after the peak: a test), or a limit before it (no BTS)
RUN_ENDS = ("stop criterion", "step limit", "travel limit")

OUTPUTS = ("curve.csv", "summary.json", "curve.png", "cracks.png", "run.h5", "run.xdmf")


class BrazilianConfig(UCSConfig):
    """A validated Brazilian config: ``path``, ``text``, ``sections`` ({section: validated dict}); ``cfg[section]``."""


def load_config(path: str | None = None, text: str | None = None, overrides: dict | None = None) -> BrazilianConfig:
    """Validate a Brazilian config file (every key optional; defaults in ``BRAZILIAN_SCHEMA``).

    ``overrides``: {section: {key: value}} applied over the file.  Errors are ``SceneError``
    lines naming the file, the section and the key (the UCS config's schema machinery)."""
    data: dict = {}
    if path is not None or text is not None:
        text, data = read_toml(path or "<config>", text)
    path = path or "<defaults>"
    for section in data:
        if section not in BRAZILIAN_SCHEMA:
            raise SceneError(f"{path}: unknown section [{section}]; known sections: {', '.join(BRAZILIAN_SCHEMA)}")
    for section, vals in (overrides or {}).items():
        if not isinstance(data.setdefault(section, {}), dict):
            raise SceneError(f"{path}: [{section}] must be a table")
        data[section].update(vals)
    sections = {s: validate_section(path, s, data.get(s, {}), keys) for s, keys in BRAZILIAN_SCHEMA.items()}
    sim, sp = sections["simulation"], sections["specimen"]
    if sim["precision"] not in ("float32", "float64"):
        raise SceneError(f'{path}: [simulation] precision: expected "float32" or "float64", got {sim["precision"]!r}')
    if sim["output_every"] % sim["curve_every"]:
        raise SceneError(f"{path}: [simulation] output_every must be a positive multiple of curve_every "
                         f"({sim['curve_every']})")
    limit = record_step_limit(0, N_PLATENS)
    if sections["loading"]["max_steps"] > limit:
        raise SceneError(f"{path}: [loading] max_steps: {sections['loading']['max_steps']} steps is more than one run "
                         f"records (every step's energies and platen forces are kept in memory, at most {limit} "
                         f"steps); give fewer steps")
    if sections["beams"]["breakage"] not in BREAKAGE_MODES:
        raise SceneError(f"{path}: [beams] breakage: expected one of {', '.join(BREAKAGE_MODES)}, got "
                         f"{sections['beams']['breakage']!r}")
    if sp["r_min"] > sp["r_max"]:
        raise SceneError(f"{path}: [specimen] r_min: {sp['r_min']:g} m is above r_max = {sp['r_max']:g} m; "
                         f"give r_min <= r_max")
    if sp["file"] is not None and not os.path.isabs(sp["file"]) and path not in ("<defaults>", "<config>"):
        sp["file"] = os.path.join(os.path.dirname(os.path.abspath(path)), sp["file"])
    return BrazilianConfig(path, text or "", sections)


def load_specimen(cfg: BrazilianConfig, specimen_path: str | None = None, progress: bool = False) -> Specimen:
    """The cylinder to test, axis along z: ``specimen_path``, [specimen] file, or packed from [specimen]
    (a cylinder of ``diameter`` and height ``thickness``).  A packing the values cannot make is
    reported against the config file."""
    path = specimen_path or cfg["specimen"]["file"]
    if path is not None:
        return read_specimen(path)
    sp = cfg["specimen"]
    try:
        return pack("cylinder", diameter=sp["diameter"], height=sp["thickness"], r_min=sp["r_min"], r_max=sp["r_max"],
                    seed=sp["seed"], refill=sp["refill"], gap_tolerance=sp["gap_tolerance"], progress=progress)
    except InputError as e:
        raise SceneError(f"{cfg.path}: [specimen]: {e}") from None


def disc_positions(positions, radii) -> np.ndarray:
    """(N,3) m: a cylinder with its axis along z turned a quarter turn about x, (x, y, z) -> (x, -z, y), and
    centred on the origin (the middle of its spheres' extent): the disc's axis along y, its face in x-z."""
    x = np.asarray(positions, np.float64)
    r = np.asarray(radii, np.float64)[:, None]
    x = x - 0.5 * ((x - r).min(0) + (x + r).max(0))
    return np.stack([x[:, 0], -x[:, 2], x[:, 1]], axis=1)


@dataclasses.dataclass
class BrazilianSetup:
    """A ready Brazilian test: model, parameters, initial state and the disc's geometry (SI)."""

    model: Any
    params: Any
    state: Any
    diameter: float  # D, m: twice the largest distance of a sphere's surface from the axis
    thickness: float  # t, m: the extent along the axis (y)
    speed: float  # m/s, top platen
    critical_time_step: dict
    config: BrazilianConfig
    n_beams: int
    centre_beams: np.ndarray  # (B,) bool: beams across x = 0 with their midpoint at |z| < CENTRAL_BAND x D
    right: np.ndarray  # (N,) bool: particles whose initial centre lies at x > 0

    @property
    def curve_every(self) -> int:
        """Steps per curve point ([simulation] curve_every)."""
        return int(self.config["simulation"]["curve_every"])

    def steps_to(self, travel: float) -> int:
        """Steps for the top platen to travel ``travel`` m, rounded up to whole curve points."""
        n = int(np.ceil(travel / (self.speed * float(self.params.dt)) - 1e-9))
        return int(np.ceil(n / self.curve_every) * self.curve_every)

    def splitting_stress(self, force):
        """2 P / (pi D t), Pa, of platen forces ``force`` (N): the elastic solution's tension at the centre."""
        return 2.0 * np.asarray(force, np.float64) / (np.pi * self.diameter * self.thickness)


def position_resolution(setup: BrazilianSetup) -> tuple[float, float]:
    """(spacing, travel) in m: the spacing of the model's floating-point numbers at the disc's largest
    coordinate (``np.spacing``; the disc is centred on the origin, so no particle's position is resolved more
    coarsely) and the top platen's travel per step, ``speed`` x dt."""
    x = np.asarray(setup.state.position)
    spacing = float(np.spacing(np.max(np.abs(x)).astype(x.dtype))) if x.size else 0.0
    return spacing, setup.speed * float(setup.params.dt)


def roundoff_note(setup: BrazilianSetup) -> str | None:
    """Why an "energy growth" stop of a slowly loaded float32 disc is the rounding of its positions, with
    what to change; None when the platen moves ``ROUNDOFF_TRAVEL`` spacings or more per step (or in float64).

    A float32 coordinate of a disc of radius R is resolved to about R x 6e-8 (4.7e-10 m at 6 mm); a
    quasi-static platen can move less than that in a step.  Each step's position update is then rounded by a
    good part of the motion itself, so the beams' loads, the stiffest in the model, do work the kinetic energy
    does not match: the disc heats up to speeds of about one spacing per step (measured on the calibration's
    96-sphere disc at 0.65 spacings per step: 3.6e-8 J of kinetic energy after 500 steps, 2.6e-8 J with the
    platens at rest, against 5.7e-9 J after 200 steps in float64, the disc pushed along), while the platen puts in
    about 2e-12 J per step at the start, so the energy check stops the run in its first steps.  The noise is far
    below the test's loads (the largest load of a 200,000-step run of that disc: 3.060 kN in float32 with the
    check off, 3.052 kN in float64); a smaller time step or a slower platen makes it worse, not better."""
    if np.dtype(setup.model.spec.dtype) != np.float32:
        return None
    spacing, travel = position_resolution(setup)
    if not travel < ROUNDOFF_TRAVEL * spacing:
        return None
    return (f"the top platen moves {travel:.3g} m per step, {travel / spacing:.2g} x the float32 spacing "
            f"{spacing:.3g} m of the disc's coordinates (below {ROUNDOFF_TRAVEL:g} x): the rounding of the positions "
            f"heats the disc faster than the platen works on it, whatever the time step (a smaller dt_safety or a "
            f"slower platen makes it worse); run it in float64 ([simulation] precision = \"float64\") or move the "
            f"platen at least {ROUNDOFF_TRAVEL:g} spacings per step")


def brazilian_plan(cfg: BrazilianConfig, specimen):
    """The test's plan (``bpmjax.scenes.plan``) and its geometry: the disc between two platens touching it.

    (The beams' rest state is built from the positions rounded to the model's precision by
    ``bpmjax.core.build.build_model``, as for every scene: a float32 turned disc built from unrounded positions
    started with beams strained by the rounding, 7.7e-9 J on a 973-sphere disc, and stopped at step 3.)"""
    r = np.asarray(specimen.radii, np.float64)
    x = disc_positions(specimen.positions, r)
    pl = cfg["platens"]
    z_bot = float(np.min(x[:, 2] - r))
    z_top = float(np.max(x[:, 2] + r))
    diameter = 2.0 * float(np.max(np.hypot(x[:, 0], x[:, 2]) + r))
    thickness = float(np.max(x[:, 1] + r) - np.min(x[:, 1] - r))
    platen = dict(youngs_modulus=pl["youngs_modulus"], poisson=pl["poisson"], friction=pl["friction"])
    walls = [
        dict(point=[0.0, 0.0, z_bot], normal=[0.0, 0.0, 1.0], velocity=[0.0, 0.0, 0.0], **platen),
        dict(point=[0.0, 0.0, z_top], normal=[0.0, 0.0, -1.0], velocity=[0.0, 0.0, -pl["speed"]], **platen),
    ]
    layer = np.asarray(specimen.layer)
    plan = Plan(
        positions=x, radii=r, material=layer, beam_pairs=np.asarray(specimen.beam_pairs), beams=cfg["beams"],
        damping=cfg["damping"], simulation=cfg["simulation"], density=2650.0,
        contacts={**cfg["contacts"], "youngs_modulus": contact_modulus(cfg)}, walls=walls,
        n_materials=1 + int(np.max(layer)) if len(r) else 1, source=cfg.path,
    )
    return plan, dict(diameter=diameter, thickness=thickness, speed=pl["speed"])


def build_brazilian(cfg: BrazilianConfig, specimen=None, specimen_path: str | None = None,
                    progress: bool = False) -> BrazilianSetup:
    """The one road from a Brazilian config to a ready test (SI units)."""
    spec_ = specimen if specimen is not None else load_specimen(cfg, specimen_path, progress)
    plan, geo = brazilian_plan(cfg, spec_)
    b = build(plan)
    x = np.asarray(plan.positions)
    i, j = np.asarray(b.model.topology.beam_i), np.asarray(b.model.topology.beam_j)
    right = x[:, 0] > 0.0
    centre = (right[i] != right[j]) & (np.abs(0.5 * (x[i, 2] + x[j, 2])) < CENTRAL_BAND * geo["diameter"])
    return BrazilianSetup(b.model, b.params, b.state, critical_time_step=b.critical_time_step, config=cfg,
                          n_beams=len(np.asarray(spec_.beam_pairs)), centre_beams=centre, right=right, **geo)


# ---------------------------------------------------------------- the measurement
@jax.jit
def _tension_across(model, params, position, quaternion, damage, beam_weight, right):
    topo = model.topology
    sec = beams.section(params, topo)
    weight = beam_weight * (1.0 - beams.effective_damage(model.spec, damage))

    def energy(x):
        return jnp.sum(weight * beams.energies(sec, topo, beams.kinematics(topo, x, quaternion)))

    force = -jax.grad(energy)(position)  # (N,3): the loads of the chosen beams only
    return -jnp.sum(jnp.where(right, force[:, 0], 0.0))


def centre_tension(setup: BrazilianSetup, state) -> float:
    """The horizontal force (N, tension positive) that the intact beams crossing the central part of the
    loaded diameter carry across it: the beams joining the halves x < 0 and x > 0 with their midpoint
    at |z| < CENTRAL_BAND x D (initial positions), minus the x-force they put on the half x > 0.

    In Hertz's solution for a disc under two opposite line loads P the horizontal stress along the loaded
    diameter is uniform, 2 P / (pi D t); ``centre_stress_MPa`` = this force / (2 CENTRAL_BAND D t) is
    checked against it.  (Across the whole diameter the net force is zero: at each load point the radial
    stress field of the point load carries P / pi in compression, balancing the uniform tension.)"""
    dtype = np.asarray(setup.model.topology.radius).dtype
    return float(_tension_across(setup.model, setup.params, state.position, state.quaternion, state.damage,
                                 jnp.asarray(setup.centre_beams, dtype), jnp.asarray(setup.right)))


class CurvePoint(NamedTuple):
    """One point of the record (SI): the means over a chunk of ``curve_every`` steps."""

    displacement: float  # m, top platen travel at the chunk's mean time
    force_top: float  # N, reaction on the moving platen, compression positive
    force_bottom: float  # N, reaction on the fixed platen, compression positive
    centre: float  # N, tension across the centre of the loaded diameter at the chunk's end (centre_tension)
    broken: float  # broken beams at the chunk's end


def curve_point(setup: BrazilianSetup, meas, state) -> CurvePoint:
    """The measurement of one chunk (``meas``: its stacked ``Measure``; ``state``: its end), float64 on the host."""
    wall_force = np.asarray(meas.wall_force, np.float64)
    speed = -float(np.asarray(setup.params.walls.velocity, np.float64)[1, 2])
    return CurvePoint(float(np.mean(np.asarray(meas.time, np.float64))) * speed, float(np.mean(wall_force[:, 1, 2])),
                      float(-np.mean(wall_force[:, 0, 2])), centre_tension(setup, state),
                      float(np.asarray(meas.broken)[-1]))


CURVE_COLUMNS = ["displacement_mm", "force_kN", "force_top_kN", "force_bottom_kN", "bts_stress_MPa",
                 "centre_stress_MPa", "broken_beams"]


def curve_columns(setup: BrazilianSetup, points: list) -> dict:
    """The curve's columns (CURVE_COLUMNS; mm, kN, MPa) from curve points."""
    p = np.asarray(points, np.float64).reshape(-1, len(CurvePoint._fields))
    force = 0.5 * (p[:, 1] + p[:, 2])
    return {"displacement_mm": p[:, 0] * 1e3, "force_kN": force / 1e3, "force_top_kN": p[:, 1] / 1e3,
            "force_bottom_kN": p[:, 2] / 1e3, "bts_stress_MPa": setup.splitting_stress(force) / 1e6,
            "centre_stress_MPa": p[:, 3] / (2.0 * CENTRAL_BAND * setup.diameter * setup.thickness) / 1e6,
            "broken_beams": p[:, 4]}


def loading_window(force, broken, peak_index: int) -> np.ndarray:
    """(n,) bool: the points of a curve the quasi-static check judges, as the UCS summary's: up to the peak
    (``peak_index``), the load between 10 % and 90 % of the peak, and broken beams at most ``CI_FRACTION``
    of their count at the peak (before crack initiation: the stress waves of breaking beams are physics,
    not a too-fast loading).  ``force`` in any unit."""
    force = np.asarray(force, float)
    broken = np.asarray(broken, float)
    k = int(peak_index)
    out = np.zeros(len(force), bool)
    if not len(force):
        return out
    f, b = force[: k + 1], broken[: k + 1]
    out[: k + 1] = (f > 0.1 * force[k]) & (f < 0.9 * force[k]) & (b <= CI_FRACTION * broken[k])
    return out


def quasi_static_error(top, bottom, window) -> float:
    """The largest |top - bottom| / mean of the two platen records (any one unit) over the points of
    ``window`` (:func:`loading_window`); NaN when it holds none (nothing to judge)."""
    top, bottom, window = np.asarray(top, float), np.asarray(bottom, float), np.asarray(window, bool)
    if not np.any(window):
        return float("nan")
    mean = 0.5 * (top + bottom)
    return float(np.max(np.abs(top - bottom)[window] / mean[window]))


def broken_midpoints(setup: BrazilianSetup, position, damage) -> np.ndarray:
    """(k,3) m: the midpoints of the broken beams (damage >= 0.5) at ``position``."""
    topo = setup.model.topology
    x = np.asarray(position, np.float64)
    d = np.asarray(damage) >= 0.5
    return 0.5 * (x[np.asarray(topo.beam_i)[d]] + x[np.asarray(topo.beam_j)[d]])


def crack_band_ratio(setup: BrazilianSetup, position, damage, band: float = CENTRAL_BAND) -> float:
    """Broken beams per unit face area inside the band |x| < ``band`` x D, over their mean over the face.

    Midpoints (x, z) of the broken beams in the disc's face; the band's area is its share of the face
    pi D^2 / 4 (0.609 of it for ``band`` = 1/4, so the ratio is at most 1.64).  Above 1: more breaks per
    unit area inside the band than outside, gathered along the loaded diameter (a split, or the crushed
    zones under the platens, which lie on it too: :func:`central_fraction` tells them apart).  NaN with no
    broken beam."""
    mid = broken_midpoints(setup, position, damage)
    if not len(mid):
        return float("nan")
    radius = 0.5 * setup.diameter
    a = band * setup.diameter
    share = 2.0 * (a * np.sqrt(radius**2 - a**2) + radius**2 * np.arcsin(a / radius)) / (np.pi * radius**2)
    return float(np.mean(np.abs(mid[:, 0]) < a) / share)


def central_fraction(setup: BrazilianSetup, position, damage, band: float = CENTRAL_BAND) -> float:
    """The fraction of the broken beams whose midpoint lies in the centre of the face, |x| and |z| below
    ``band`` x D: where a split starts; the breaks of a disc crushed under the platens lie outside it.
    NaN with no broken beam."""
    mid = broken_midpoints(setup, position, damage)
    if not len(mid):
        return float("nan")
    a = band * setup.diameter
    return float(np.mean((np.abs(mid[:, 0]) < a) & (np.abs(mid[:, 2]) < a)))


@dataclasses.dataclass
class BrazilianResult:
    curve: dict  # column -> array (CURVE_COLUMNS)
    summary: dict
    setup: BrazilianSetup
    final_state: Any
    steps: int
    wall_seconds: float


def summarize(setup: BrazilianSetup, curve: dict, steps: int, wall_seconds: float, final_state=None,
              end: str = "stop criterion") -> dict:
    """summary.json content from a full-resolution curve (BTS in MPa, forces in kN, lengths in m and mm).

    The peak load P_max is the largest of the curve (ISRM, ASTM D3967: the maximum load; the run ends at
    the stop criterion, so the curve holds the test and no debris); ``centre_stress_ratio`` is the median
    over the quasi-static check's points (:func:`loading_window`) of the measured centre stress over
    2 P / (pi D t), Hertz's elastic value (1 in the continuum).

    ``end``: why the run ended, "stop criterion" (the load fell after its peak: ``softened``), "step limit"
    ([loading] max_steps) or "travel limit" ([loading] strain_limit x D).  A run that ended at a limit has
    no peak (``peak_reached`` false): the largest load is where the run was cut off, not a strength, so
    ``bts_mpa``, ``peak_force_kn`` and ``peak_displacement_mm`` are NaN (null in summary.json);
    ``largest_force_kn`` and ``largest_displacement_mm`` are the curve's largest load and its travel either way."""
    if end not in RUN_ENDS:
        raise ValueError(f"end must be one of {', '.join(RUN_ENDS)}, got {end!r}")
    force = np.asarray(curve["force_kN"], float)
    broken = np.asarray(curve["broken_beams"], float)
    nan = float("nan")
    n = len(force)
    k = int(np.nanargmax(force)) if n else 0
    window = loading_window(force, broken, k)
    ci = int(np.argmax(broken >= CI_FRACTION * broken[k])) if n and broken[k] > 0 else None
    ratio = curve["centre_stress_MPa"][window] / curve["bts_stress_MPa"][window]
    largest = float(force[k]) if n else nan
    largest_at = float(curve["displacement_mm"][k]) if n else nan
    reached = end == RUN_ENDS[0]
    peak = largest if reached else nan
    state = final_state
    return {
        "bts_mpa": float(setup.splitting_stress(peak * 1e3) / 1e6),
        "peak_force_kn": peak,
        "peak_displacement_mm": largest_at if reached else nan,
        "peak_reached": reached,
        "end": end,
        "largest_force_kn": largest,
        "largest_displacement_mm": largest_at,
        "crack_initiation_force_kn": float(force[ci]) if ci is not None else nan,
        "centre_stress_ratio": float(np.median(ratio)) if len(ratio) else nan,
        "diameter_m": setup.diameter,
        "thickness_m": setup.thickness,
        "n_particles": setup.model.spec.n_particles,
        "n_beams": setup.n_beams,
        "broken_at_peak": float(broken[k]) if n else nan,
        "broken_fraction": float(broken[-1]) / max(setup.n_beams, 1) if n else nan,
        "central_band_ratio": crack_band_ratio(setup, state.position, state.damage) if state is not None else nan,
        "broken_central_fraction": central_fraction(setup, state.position, state.damage) if state is not None else nan,
        "steps": steps,
        "dt_s": float(setup.params.dt),
        "wall_seconds": wall_seconds,
        "quasi_static_error": quasi_static_error(curve["force_top_kN"], curve["force_bottom_kN"], window),
        "parameters": {sec: dict(vals) for sec, vals in setup.config.sections.items()},
        "units": ("bts_mpa MPa (2 P_max / (pi D t), P the mean of the two platens' forces; null when the run ended "
                  "at a limit before the peak: peak_reached false, see end), forces kN, "
                  "displacements mm, diameter_m and thickness_m m, dt_s and wall_seconds s; quasi_static_error, "
                  "broken_fraction and broken_central_fraction fractions; central_band_ratio broken beams per unit "
                  "face area inside |x| < D/4 over their mean over the face; centre_stress_ratio the measured horizontal stress at "
                  "the centre over 2 P / (pi D t)"),
    }


def no_peak_status(setup: BrazilianSetup, summary: dict) -> str:
    """The status of a run that ended at a limit (``summary["end"]``) before its load fell from a peak."""
    ld = setup.config["loading"]
    key = "max_steps" if summary["end"] == "step limit" else "strain_limit"
    limit = f"{ld['max_steps']} steps" if key == "max_steps" else f"{ld['strain_limit']:g} x D"
    travel = summary["steps"] * setup.speed * float(setup.params.dt) * 1e3
    return (f"no peak: the run ended at its {summary['end']} ([loading] {key} = {limit}: {summary['steps']} steps, "
            f"platen travel {travel:.4g} mm) before the load fell from a peak; the largest load, "
            f"{summary['largest_force_kn']:.4g} kN at {summary['largest_displacement_mm']:.4g} mm, is where the run was "
            f"cut off, not a strength (no BTS); raise [loading] {key}")


# ---------------------------------------------------------------- the run
def run_brazilian(setup: BrazilianSetup, out_dir: str | None = None, progress: bool = False, write_h5: bool = True,
                  quasi_static: str = "warn") -> BrazilianResult:
    """Load the disc to the stop criterion; write the outputs when ``out_dir`` is given.

    ``quasi_static`` acts on the quasi-static check as in ``bpmjax.scenes.ucs.run_ucs``: "warn"
    (a ``UserWarning``), "raise" (``QuasiStaticError`` after the outputs are written, as the
    command does) or "ignore"."""
    if quasi_static not in ("warn", "raise", "ignore"):
        raise ValueError(f'quasi_static must be "warn", "raise" or "ignore", got {quasi_static!r}')
    cfg = setup.config
    ld = cfg["loading"]
    every = setup.curve_every
    dt = float(setup.params.dt)
    travel_steps = setup.steps_to(ld["strain_limit"] * setup.diameter)
    max_steps = min(travel_steps, int(np.ceil(ld["max_steps"] / every) * every))
    points: list[CurvePoint] = []
    peak = PeakWatch(ld["stop_fraction"])  # force (N), displacement (m)
    writer = None
    if out_dir is not None and write_h5:
        writer = RunWriter(out_dir, setup.model, cfg.text or config_toml(cfg), wall_names=["bottom", "top"])

    def on_frame(s, meas):
        e = {k: float(v) for k, v in energies(setup.model, setup.params, s).items()}
        e["contact"] = float(meas.contact_energy[-1]) if meas is not None else 0.0
        writer.append(s, e)

    def on_chunk(s, meas):
        p = curve_point(setup, meas, s)
        points.append(p)
        force = peak.see(0.5 * (p.force_top + p.force_bottom), p.displacement)
        return (f"travel={p.displacement * 1e3:.4f} mm force={force / 1e3:.3f} kN peak={peak.value / 1e3:.3f} kN "
                f"broken={int(p.broken)}")

    def until(s, meas):
        p = points[-1]
        return peak.failed(0.5 * (p.force_top + p.force_bottom), p.displacement, p.broken)

    try:
        res = runner.run(setup.model, setup.params, setup.state, max_steps, every,
                         on_frame=on_frame if writer is not None else None, on_chunk=on_chunk, until=until,
                         progress=progress, keep_frames=False, description="brazilian",
                         critical_time_step=setup.critical_time_step["critical"],
                         frame_every=cfg["simulation"]["output_every"])
    except runner.SimulationError as err:
        note = roundoff_note(setup) if err.quantity == "energy growth" else None
        if note is not None:
            why = runner.SimulationError(f"{err}; but here {note}", step=err.step, code=err.code,
                                         quantity=err.quantity, value=err.value)
            why.result = err.result
            err = why
        if writer is not None:
            writer.close(err.result.measures, status=f"failed: {err}")
        if note is not None:
            raise err from None
        raise
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    curve = curve_columns(setup, points)
    end = RUN_ENDS[0] if peak.fired else ("travel limit" if res.steps >= travel_steps else "step limit")
    summary = summarize(setup, curve, res.steps, res.wall_seconds, res.state, end=end)
    message = judge_quasi_static(summary, "Brazilian test: top and bottom platen forces", setup.speed, quasi_static)
    if not summary["peak_reached"]:
        summary["status"] = no_peak_status(setup, summary)
    result = BrazilianResult(curve, summary, setup, res.state, res.steps, res.wall_seconds)
    if out_dir is not None:
        if writer is not None:
            writer.close(res.measures, status=summary["status"], extra_attrs={"dt": dt})
        write_outputs(result, out_dir)
    if message is not None and quasi_static == "raise":
        raise QuasiStaticError(message, result)
    return result


# ---------------------------------------------------------------- outputs
def write_outputs(result: BrazilianResult, out_dir: str):
    """curve.csv, summary.json (strict JSON: a figure not defined is null), curve.png and cracks.png."""
    write_curve(result.curve, out_dir, CURVE_COLUMNS)
    write_json(os.path.join(out_dir, "summary.json"), result.summary)
    try:
        plot_curve(result, os.path.join(out_dir, "curve.png"))
        plot_cracks(result, os.path.join(out_dir, "cracks.png"))
    except ImportError:  # matplotlib is an optional extra
        pass


def plot_curve(result: BrazilianResult, path: str):
    """curve.png: the platen force (and 2P/(pi D t)) against the platen travel; the stress measured at the
    centre against Hertz's 2P/(pi D t); the broken beams."""

    c, s = result.curve, result.summary
    u, force = c["displacement_mm"], c["force_kN"]
    fig, ax = subplots(1, 3, figsize=(16, 4.6))
    a = ax[0]
    a.plot(u, force, color="C0", label="P, mean of the platens")
    a.plot(u, c["force_top_kN"], lw=0.5, alpha=0.6, color="C4", label="top / bottom platen")
    a.plot(u, c["force_bottom_kN"], lw=0.5, alpha=0.6, color="C4")
    if np.isfinite(s["peak_force_kn"] or np.nan):
        a.plot([s["peak_displacement_mm"]], [s["peak_force_kn"]], "o", color="k", ms=4)
        a.annotate(f"P_max {s['peak_force_kn']:.3f} kN: BTS {s['bts_mpa']:.2f} MPa",
                   (s["peak_displacement_mm"], s["peak_force_kn"]), textcoords="offset points", xytext=(-6, 6),
                   ha="right")
    if np.isfinite(s.get("crack_initiation_force_kn") or np.nan):
        a.axhline(s["crack_initiation_force_kn"], color="0.5", lw=0.6, ls="--",
                  label=f"crack initiation {s['crack_initiation_force_kn']:.3f} kN")
    a.set_xlabel("platen travel (mm)")
    a.set_ylabel("platen force P (kN)")
    top = 1.15 * float(np.nanmax(force, initial=0.0)) or 1.0
    a.set_ylim(0.0, top)
    scale = float(result.setup.splitting_stress(1e3) / 1e6)  # MPa per kN
    b = a.twinx()
    b.set_ylim(0.0, top * scale)
    b.set_ylabel("splitting stress 2P / (pi D t) (MPa)")
    a.legend(fontsize=7, loc="lower right")
    a.set_title("load against platen travel", fontsize=9)
    a = ax[1]
    a.plot(u, c["bts_stress_MPa"], color="C0", label="2P / (pi D t): elastic disc (Hertz)")
    a.plot(u, c["centre_stress_MPa"], color="C3", lw=0.8,
           label="measured: beams across x = 0, |z| < D/4 (tension positive)")
    ratio = s.get("centre_stress_ratio")
    if ratio is not None and np.isfinite(ratio):
        a.plot([], [], " ", label=f"measured / elastic before cracking: {ratio:.2f}")
    a.axhline(0.0, color="0.6", lw=0.5)
    a.set_xlabel("platen travel (mm)")
    a.set_ylabel("horizontal stress at the centre (MPa)")
    a.legend(fontsize=7, loc="upper left")
    a.set_title("the centre's tension against the closed form", fontsize=9)
    a = ax[2]
    a.plot(u, c["broken_beams"], color="C1")
    if np.isfinite(s["peak_displacement_mm"] or np.nan):
        a.axvline(s["peak_displacement_mm"], color="k", lw=0.5, ls="--", label="peak load")
        a.legend(fontsize=7)
    a.set_xlabel("platen travel (mm)")
    a.set_ylabel(f"broken beams (of {s['n_beams']})")
    a.set_title("damage", fontsize=9)
    qs = s["quasi_static_error"]
    qs_text = "n/a" if qs is None or not np.isfinite(qs) else f"{qs * 100:.1f} %"
    fig.suptitle(f"Brazilian test: disc {s['diameter_m'] * 1e3:.1f} mm x {s['thickness_m'] * 1e3:.1f} mm, "
                 f"{s['n_particles']} particles, {s['n_beams']} beams, quasi-static error {qs_text}, status: "
                 f"{s.get('status', 'complete').split(':')[0]}", fontsize=10)
    save_figure(fig, path)


def plot_cracks(result: BrazilianResult, path: str):
    """cracks.png: broken-beam midpoints over the disc face (x-z, seen along the axis), mm."""

    setup = result.setup
    x = np.asarray(result.final_state.position, np.float64)
    d = np.asarray(result.final_state.damage) >= 0.5
    mid = broken_midpoints(setup, x, result.final_state.damage) * 1e3
    radius = 0.5 * setup.diameter * 1e3
    band = CENTRAL_BAND * setup.diameter * 1e3
    fig, a = subplots(figsize=(6.4, 6.8))
    a.scatter(x[:, 0] * 1e3, x[:, 2] * 1e3, s=2, c="0.75", label="particle centres (final)")
    a.scatter(mid[:, 0], mid[:, 2], s=8, c="crimson", label="broken beam (its midpoint)")
    phi = np.linspace(0.0, 2.0 * np.pi, 200)
    a.plot(radius * np.cos(phi), radius * np.sin(phi), color="0.4", lw=0.8, label="disc outline (initial)")
    for sign in (-1, 1):
        a.axvline(sign * band, color="C0", lw=0.6, ls=":", label="|x| = D/4" if sign > 0 else None)
    for z, name in ((-radius, "bottom platen (fixed)"), (radius, "top platen (moving down)")):
        a.axhline(z, color="k", lw=1.5, label=None)
        a.annotate(name, (0.0, z), textcoords="offset points", xytext=(0, 4 if z > 0 else -12), ha="center",
                   fontsize=8)
    a.set_aspect("equal")
    a.set_xlabel("x (mm), across the load")
    a.set_ylabel("z (mm), along the load")
    a.legend(loc="lower center", bbox_to_anchor=(0.5, -0.3), ncol=2, fontsize=8, markerscale=2)
    ratio = result.summary.get("central_band_ratio")
    ratio_text = ("" if ratio is None or not np.isfinite(ratio) else
                  f";\n{ratio:.2f} x their mean density inside |x| < D/4 (at most 1.64)")
    a.set_title(f"broken beams ({int(d.sum())} of {len(d)}) at the end of the test, seen along the disc axis"
                f"{ratio_text}", fontsize=9)
    save_figure(fig, path)


# ---------------------------------------------------------------- the command
def run_command(args) -> int:
    """``bpmjax brazilian``: 0 done, 4 goal not reached (outputs written): not quasi-static (``--allow-dynamic``
    accepts it), or no peak.

    A run that ends at [loading] max_steps or strain_limit before its peak exits 4 with its outputs (the curve so
    far) and a message naming the limit to raise: no BTS is printed or written (summary.json: ``peak_reached``
    false), since a command that did not measure what it is for must say so in its exit code.

    Bad input raises ``InputError`` (the caller prints one line and exits with code 2)."""
    prepare_out_dir(args.out, overwrite=args.overwrite, outputs=OUTPUTS)
    cfg = load_config(args.config, overrides=PAPER_PRESET if args.paper else None)
    quiet = bool(getattr(args, "quiet", False))
    setup = build_brazilian(cfg, specimen_path=args.specimen, progress=not quiet)
    print(f"Brazilian test: {setup.model.spec.n_particles} particles, {setup.n_beams} beams, disc "
          f"{setup.diameter * 1e3:.1f} mm x {setup.thickness * 1e3:.1f} mm, platen speed {setup.speed:g} m/s, "
          f"dt = {float(setup.params.dt):.3g} s, {cfg['simulation']['precision']}")
    failed = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = run_brazilian(setup, out_dir=args.out, progress=not quiet,
                                quasi_static="warn" if args.allow_dynamic else "raise")
        except QuasiStaticError as err:
            failed, res = err, err.result
    for w in caught:
        print(f"bpmjax: warning: {w.message}", file=sys.stderr)
    s = res.summary
    qs = s["quasi_static_error"]
    bts = (f"BTS = {s['bts_mpa']:.3f} MPa (P_max = {s['peak_force_kn']:.4f} kN)" if s["peak_reached"] else
           f"no BTS (no peak: largest load {s['largest_force_kn']:.4f} kN at the {s['end']})")
    print(f"{bts}, broken beams = {s['broken_fraction'] * 100:.1f} %, quasi-static error = "
          f"{'n/a' if not np.isfinite(qs) else f'{qs * 100:.1f} %'}, {s['steps']} steps in {s['wall_seconds']:.1f} s")
    print(f"wrote {args.out}/{', '.join(OUTPUTS)}")
    if failed is not None:
        print(f"bpmjax: error: {failed} (the outputs are written, status 'not quasi-static'; pass --allow-dynamic to "
              f"accept a dynamic test)", file=sys.stderr)
    if not s["peak_reached"]:  # the outputs hold the curve so far; the status (run_brazilian's) names the limit to raise
        print(f"bpmjax: error: {s['status']} (the outputs are written)", file=sys.stderr)
    return EXIT_NOT_QUASI_STATIC if failed is not None or not s["peak_reached"] else 0
