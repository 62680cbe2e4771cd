"""The uniaxial compression (UCS) scene: a bonded cylinder between two rigid platens.

A scene is a plan and one measurement.  The plan (:func:`ucs_plan`): the specimen (packed,
or read from a specimen file) between two walls touching its ends, the bottom platen fixed,
the top one moving down at ``[platens] speed``; :func:`build_ucs` hands it to the one
builder (``bpmjax.scenes.plan.build``), and :func:`candidate_params` turns a calibration
candidate or a sweep member into parameters.  The measurement (:func:`curve_point`): for
every chunk of ``curve_every`` steps one curve point, the means over the chunk of

* axial stress = platen force / initial area A0 = pi D^2 / 4 (top and bottom separately;
  ``axial_stress_MPa`` is their mean), compression positive;
* axial strain = platen travel / initial height H0 (``axial_strain``: the loading's control);
* gauge axial strain = the shortening of the specimen's central half / its initial length
  (``gauge_axial_strain``), as the strain gauges of a lab test measure it: the mean height of
  the particles in the band |z - 3 H0/4| < 0.1 H0 minus that of |z - H0/4| < 0.1 H0;
* lateral strain = minus the least-squares radial strain of the particles in the
  mid-height band |z - H0/2| < 0.1 H0 outside half the radius (``radial_strain``),
  negative when the specimen bulges;
* broken beams.

Which axial strain the metrics use (``[loading] strain_measure``): ``"gauge"`` (default) or
``"platen"``.  Young's modulus, Poisson's ratio and the peak strain are taken on it.  The gauge
is the default because the platen travel also holds the end layers, where the cut packing is
looser and has fewer beams: on the calibration specimen (412 spheres, 7 across) the central half
shortens 0.45 times as much as the platens travel, so the platen's E and nu are about half the
material's (docs/ucs.md has the figures); strain gauges in the lab (ISRM suggested method) sit
on the specimen's central part for the same reason.

The command's run (:func:`run_ucs`, host loop, NumPy) and the traced record of the
differentiable problem and the sweep (:func:`record`, ``jax.numpy``) call the same
function.  Metrics (:func:`summarize`) come from that full-resolution record, on its first
loading branch (``bpmjax.scenes.metrics``: the same code runs on lab curves).

Quasi-statics: ``quasi_static_error`` is the largest |sigma_top - sigma_bottom| /
mean over the pre-peak points between 10 % and 90 % of the peak and before crack
initiation (broken beams below 2 % of their count at the peak); above ``QS_WARN``
the run warns that the loading is too fast.

Damping: the default is mass-proportional viscous damping (``[damping] viscous``
= 8e4 1/s, about 10 % of critical for the specimen's lowest axial mode), not
Cundall local damping: with the bottom platen fixed the whole specimen translates
down at up to the platen speed, and local damping acts as a drag against that
absolute motion, so the two platens read different forces (docs/ucs.md has the
measurement); viscous drag is c M v / 2.  Local damping stays available
(``[damping] local``); it absorbs the energy released at failure, so the post-peak
branch is gentler than the undamped one.

Contacts: ``[contacts] youngs_modulus`` absent means "the beam modulus", so every
stiffness of the test scales with E_b and the macroscopic E scales exactly with it
(the calibration uses this).  Platens are rigid (E = inf) by default.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bpmjax.core import engine
from bpmjax.core.engine import energies
from bpmjax.core.errors import InputError
from bpmjax.core.model import BREAKAGE_MODES
from bpmjax.host import runner
from bpmjax.io.config import SceneError, read_toml, record_step_limit, validate_section
from bpmjax.io.jsonfile import write_json
from bpmjax.io.output import RunWriter, differing_inputs, digest, read_checkpoint
from bpmjax.io.scene import SCHEMA
from bpmjax.io.plots import save_figure, subplots
from bpmjax.packing.specimen import pack, read_specimen
from bpmjax.scenes.metrics import CI_FRACTION, labelled, ucs_metrics
from bpmjax.scenes.plan import Plan, build

QS_WARN = 0.05
#: the gauge's bands: centred at these fractions of H0, half-width GAUGE_BAND x H0 (the central half)
GAUGE = (0.25, 0.75)
GAUGE_BAND = 0.1
#: ``[loading] strain_measure`` -> the curve column the metrics are taken on
STRAIN_COLUMN = {"gauge": "gauge_axial_strain", "platen": "axial_strain"}
STRAIN_MEASURES = tuple(STRAIN_COLUMN)
STRAIN_MEASURE_TEXT = {
    "gauge": "E, Poisson's ratio and peak strain on the gauge axial strain (gauge_axial_strain: the central half's "
             "shortening, as strain gauges)",
    "platen": "E, Poisson's ratio and peak strain on the platen travel / H0 (axial_strain)",
}
DEFAULT_SPECIMEN = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data", "ucs_default.h5")

UCS_SCHEMA = {
    "specimen": {
        "file": ("str", None),
        "diameter": ("positive", 0.02),
        "height": ("positive", 0.04),
        "r_min": ("positive", 1.0e-3),
        "r_max": ("positive", 1.4e-3),
        "seed": ("natural", 0),
        "refill": ("bool", False),
        "gap_tolerance": ("fraction", 0.2),
    },
    "beams": {
        **SCHEMA["beams"],
        "youngs_modulus": ("material:positive", 7.3e12),
        "strain_threshold": ("material:positive", 6.8e-3),
        "angle_threshold": ("material:positive", 3.4e-2),
        "weibull_modulus": ("material:positive", 6.0),
    },
    # contact modulus: absent = the beam modulus (so that every stiffness scales with E_b
    # and the macroscopic E scales exactly with it); platens rigid by default
    "contacts": {**SCHEMA["contacts"], "youngs_modulus": ("positive", None), "friction": ("nonnegative", 0.5),
                 "max_speed": ("positive", 0.5), "steps_per_contact": ("positive", 8.0)},
    "platens": {
        "speed": ("positive", 0.1),
        "youngs_modulus": ("modulus", float("inf")),
        "poisson": ("poisson", 0.3),
        "friction": ("nonnegative", 0.0),
    },
    "loading": {
        "strain_limit": ("open_fraction", 0.02),
        "stop_fraction": ("open_fraction", 0.5),
        "max_steps": ("count", 200000),
        "strain_measure": ("str", "gauge"),
    },
    "simulation": {
        "dt": ("dt", "auto"),
        "dt_safety": ("positive", 0.5),
        "precision": ("str", "float32"),
        "curve_every": ("count", 20),
        "output_every": ("count", 1000),
    },
    "damping": {"local": ("local_damping", 0.0), "viscous": ("nonnegative", 8.0e4)},
    # the particle size a calibrated parameter set was fitted at (bpmjax-calibrate fit writes it into
    # calibrated.toml): a specimen of another size gets a warning (resolution_warning)
    "calibration": {"mean_radius_m": ("positive", None), "n_spheres": ("count", None),
                    "diameter_m": ("positive", None), "height_m": ("positive", None)},
}
# bonded-particle parameters belong to the particle size they were fitted at; a specimen whose mean radius
# differs from it by more than this fraction is warned about
RESOLUTION_TOLERANCE = 0.1
#: the two platens are walls of the UCS test (the per-step record of each is kept: caps max_steps)
N_PLATENS = 2

PAPER_PRESET = {
    "specimen": {"diameter": 0.05, "height": 0.1, "r_min": 1.14e-3, "r_max": 1.58e-3, "refill": True},
    "simulation": {"dt": "auto"},
}


@dataclasses.dataclass
class UCSConfig:
    path: str
    text: str
    sections: dict  # section -> validated dict

    def __getitem__(self, k):
        return self.sections[k]


def load_config(path: str | None = None, text: str | None = None, overrides: dict | None = None) -> UCSConfig:
    """Validate a UCS config file (all keys optional; defaults above). ``overrides``: {section: {key: value}}.

    Every value is checked against its kind (NaN, infinite, negative or zero where a positive
    number is needed are refused, naming the key); errors are ``SceneError`` lines naming the file."""
    data: dict = {}
    if path is not None or text is not None:
        text, data = read_toml(path or "<config>", text)
    path = path or "<defaults>"
    for section in data:
        if section not in UCS_SCHEMA:
            raise SceneError(f"{path}: unknown section [{section}]; known sections: {', '.join(UCS_SCHEMA)}")
    for section, vals in (overrides or {}).items():
        if not isinstance(data.setdefault(section, {}), dict):
            raise SceneError(f"{path}: [{section}] must be a table")
        data[section].update(vals)
    sections = {s: validate_section(path, s, data.get(s, {}), keys) for s, keys in UCS_SCHEMA.items()}
    sim = sections["simulation"]
    if sim["precision"] not in ("float32", "float64"):
        raise SceneError(f'{path}: [simulation] precision: expected "float32" or "float64", got {sim["precision"]!r}')
    if sim["output_every"] % sim["curve_every"]:
        raise SceneError(f"{path}: [simulation] output_every must be a positive multiple of curve_every ({sim['curve_every']})")
    limit = record_step_limit(0, N_PLATENS)
    if sections["loading"]["max_steps"] > limit:
        raise SceneError(f"{path}: [loading] max_steps: {sections['loading']['max_steps']} steps is more than one run "
                         f"records (every step's energies and platen forces are kept in memory, at most {limit} steps); "
                         f"give fewer steps")
    if sections["loading"]["strain_measure"] not in STRAIN_MEASURES:
        raise SceneError(f'{path}: [loading] strain_measure: expected "gauge" (the central half, as strain gauges) or '
                         f'"platen" (the platen travel), got {sections["loading"]["strain_measure"]!r}')
    bm = sections["beams"]
    if bm["breakage"] not in BREAKAGE_MODES:
        raise SceneError(f"{path}: [beams] breakage: expected one of {', '.join(BREAKAGE_MODES)}, got {bm['breakage']!r}")
    sp = sections["specimen"]
    if sp["r_min"] > sp["r_max"]:
        raise SceneError(f"{path}: [specimen] r_min: {sp['r_min']:g} m is above r_max = {sp['r_max']:g} m; "
                         f"give r_min <= r_max")
    if sp["file"] is not None and not os.path.isabs(sp["file"]) and path not in ("<defaults>", "<config>"):
        sp["file"] = os.path.join(os.path.dirname(os.path.abspath(path)), sp["file"])
    return UCSConfig(path, text or "", sections)


def config_toml(cfg: UCSConfig, replace: dict | None = None) -> str:
    """A UCS config file reproducing ``cfg`` (with ``replace`` {section: {key: value}} applied)."""
    lines = []
    for section, vals in cfg.sections.items():
        vals = {**vals, **(replace or {}).get(section, {})}
        lines.append(f"[{section}]")
        for k, v in vals.items():
            if v is None:
                continue
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(v) -> str:
    if isinstance(v, float) and not np.isfinite(v):
        return "inf" if v > 0 else "-inf"
    return json.dumps(v)


def default_specimen_settings() -> dict:
    return {k: v for k, (kind, v) in UCS_SCHEMA["specimen"].items()}


def load_specimen(cfg: UCSConfig, specimen_path: str | None = None, progress: bool = False):
    """The Specimen to test: ``specimen_path``, [specimen] file, or packed from [specimen].

    A packing the [specimen] values cannot make is reported against the config file."""
    path = specimen_path or cfg["specimen"]["file"]
    sp = cfg["specimen"]
    if path is None and sp == default_specimen_settings() and os.path.exists(DEFAULT_SPECIMEN):
        path = DEFAULT_SPECIMEN  # shipped, packed with exactly these settings (a test checks it)
    if path is not None:
        return read_specimen(path)
    try:
        return pack("cylinder", diameter=sp["diameter"], height=sp["height"], r_min=sp["r_min"], r_max=sp["r_max"],
                    seed=sp["seed"], refill=sp["refill"], gap_tolerance=sp["gap_tolerance"], progress=progress)
    except InputError as e:
        raise SceneError(f"{cfg.path}: [specimen]: {e}") from None


@dataclasses.dataclass
class UCSSetup:
    """A ready UCS test: model, parameters, initial state and the geometry the measurement needs (SI)."""

    model: Any
    params: Any
    state: Any
    height: float  # H0, m
    diameter: float  # D, m
    area: float  # A0, m^2
    speed: float  # m/s, top platen
    lateral_index: np.ndarray  # particles of the mid-height surface band
    lateral_r0: np.ndarray  # their initial radial distances, m
    center: np.ndarray  # (2,) axis position (x, y), m
    gauge_low: np.ndarray  # particles of the gauge's lower band (around H0/4)
    gauge_high: np.ndarray  # particles of the gauge's upper band (around 3 H0/4)
    gauge_length: float  # initial distance of the two bands' mean heights, m
    critical_time_step: dict
    config: UCSConfig
    n_beams: int

    @property
    def strain_per_step(self) -> float:
        """Axial strain the top platen adds per step (platen speed x dt / H0)."""
        return self.speed * float(self.params.dt) / self.height

    @property
    def curve_every(self) -> int:
        """Steps per curve point ([simulation] curve_every): the resolution of the record."""
        return int(self.config["simulation"]["curve_every"])

    def steps_to(self, strain: float) -> int:
        """Steps to reach ``strain``, rounded up to whole curve points."""
        n = int(np.ceil(strain / self.strain_per_step - 1e-9))
        return int(np.ceil(n / self.curve_every) * self.curve_every)

    def with_params(self, params) -> "UCSSetup":
        """The same test with other parameters (a candidate): the state at rest re-evaluated for them, and the
        critical time steps theirs (:func:`similar_critical_steps`; the runner's messages quote dt against them)."""

        speed = float(-np.asarray(params.walls.velocity)[1, 2])
        return dataclasses.replace(self, params=params, state=engine.init(self.model, params, self.state.position),
                                   speed=speed,
                                   critical_time_step=similar_critical_steps(self.critical_time_step, self.params, params))


def similar_critical_steps(critical: dict, base_params, params) -> dict:
    """The critical time steps (s) of a candidate ``params`` made from ``base_params`` by similarity
    (:func:`candidate_params`): every stiffness x lambda = E_b / E_b,base with the masses unchanged, and the
    viscous damping x sqrt(lambda), so each mechanism's step (its damping reduction included) / sqrt(lambda),
    as the candidate's dt is.  A candidate's diameter ratio changes the beams' bending stiffness apart from
    lambda; the set-ups that change it rebuild their base at that ratio first (``calibrate.tension``)."""
    lam = float(np.asarray(params.beam_youngs_modulus)[0]) / float(np.asarray(base_params.beam_youngs_modulus)[0])
    return {k: float(v) / math.sqrt(lam) for k, v in critical.items()}


def contact_modulus(cfg: UCSConfig) -> float:
    """[contacts] youngs_modulus, or the (first material's) beam modulus when absent (Pa)."""
    e = cfg["contacts"]["youngs_modulus"]
    if e is None:
        eb = cfg["beams"]["youngs_modulus"]
        e = eb[0] if isinstance(eb, list) else eb
    return float(e)


def ucs_plan(cfg: UCSConfig, specimen):
    """The UCS test's plan (bpmjax.scenes.plan) and its geometry: platens on the specimen's ends."""

    x = np.asarray(specimen.positions, np.float64)
    r = np.asarray(specimen.radii, np.float64)
    pl = cfg["platens"]
    z_bot = float(np.min(x[:, 2] - r))
    z_top = float(np.max(x[:, 2] + r))
    height = z_top - z_bot
    center = 0.5 * (x[:, :2].min(0) + x[:, :2].max(0))
    rho = np.linalg.norm(x[:, :2] - center, axis=1)
    diameter = 2.0 * float(np.max(rho + r))
    band = np.abs(x[:, 2] - (z_bot + 0.5 * height)) < 0.1 * height
    lateral_index = np.nonzero(band & (rho > 0.25 * diameter))[0]
    if len(lateral_index) == 0:
        raise SceneError(f"{cfg.path}: the specimen has no particle on its mid-height surface to measure lateral strain")
    gauge = [np.nonzero(np.abs(x[:, 2] - (z_bot + f * height)) < GAUGE_BAND * height)[0] for f in GAUGE]
    if min(len(g) for g in gauge) == 0:
        raise SceneError(f"{cfg.path}: the specimen has no particle at a quarter of its height to measure the gauge "
                         f"axial strain")
    gauge_length = float(np.mean(x[gauge[1], 2]) - np.mean(x[gauge[0], 2]))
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
    geometry = dict(height=height, diameter=diameter, area=np.pi * diameter**2 / 4.0, speed=pl["speed"],
                    lateral_index=lateral_index, lateral_r0=rho[lateral_index], center=center,
                    gauge_low=gauge[0], gauge_high=gauge[1], gauge_length=gauge_length)
    return plan, geometry


def build_ucs(cfg: UCSConfig, specimen=None, specimen_path: str | None = None, progress: bool = False,
              values: dict | None = None) -> UCSSetup:
    """The one road from a UCS config (and optionally candidate ``values``) to a ready test (SI units).

    ``values`` ({name: value}, see :data:`CANDIDATE`) are applied by :func:`candidate_params`, the
    same function the differentiable problem and the sweep use; a ``diameter_ratio`` among them is
    built into the plan instead (it changes the stiffness, so the time step is chosen for it).
    """

    if values and "diameter_ratio" in values:
        cfg = replace_config(cfg, {"beams": {"diameter_ratio": float(values["diameter_ratio"])}})
        values = {k: v for k, v in values.items() if k != "diameter_ratio"}
    spec_ = specimen if specimen is not None else load_specimen(cfg, specimen_path, progress)
    message = resolution_warning(cfg, spec_)
    if message is not None:
        warnings.warn(message, stacklevel=2)
    plan, geo = ucs_plan(cfg, spec_)
    b = build(plan)
    setup = UCSSetup(b.model, b.params, b.state, critical_time_step=b.critical_time_step, config=cfg,
                     n_beams=len(np.asarray(spec_.beam_pairs)), **geo)
    if values:
        setup = setup.with_params(candidate_params(setup, values))
    return setup


def specimen_size(specimen) -> tuple[float, float]:
    """(diameter, height) of a cylindrical specimen in m, as the UCS plan measures them (axis along z)."""
    x = np.asarray(specimen.positions, np.float64)
    r = np.asarray(specimen.radii, np.float64)
    center = 0.5 * (x[:, :2].min(0) + x[:, :2].max(0))
    rho = np.linalg.norm(x[:, :2] - center, axis=1)
    return 2.0 * float(np.max(rho + r)), float(np.max(x[:, 2] + r) - np.min(x[:, 2] - r))


def resolution_warning(cfg: UCSConfig, specimen) -> str | None:
    """Why ``cfg``'s calibrated parameters may not hold on ``specimen`` (its mean sphere radius is not the one
    they were fitted at, ``[calibration] mean_radius_m``, or its diameter or height not the fitted specimen's,
    ``diameter_m`` / ``height_m``, within RESOLUTION_TOLERANCE), or None."""
    cal = cfg.sections.get("calibration") or {}
    where = cfg.path or "the config"
    fitted = cal.get("mean_radius_m")
    if fitted is not None:
        radius = float(np.mean(np.asarray(specimen.radii, np.float64)))
        if abs(radius / fitted - 1.0) > RESOLUTION_TOLERANCE:
            n = cal.get("n_spheres")
            return (f"{where}: these beam parameters were calibrated on spheres of mean radius "
                    f"{fitted * 1e3:.3g} mm{f' ({n} spheres)' if n else ''}; this specimen's is {radius * 1e3:.3g} mm "
                    f"({len(specimen.radii)} spheres). Bonded-particle parameters do not carry across particle sizes "
                    f"(UCS and E move with it), so this test need not match the lab: calibrate at this particle size")
    d_fit, h_fit = cal.get("diameter_m"), cal.get("height_m")
    if d_fit is not None and h_fit is not None:
        d, h = specimen_size(specimen)
        if abs(d / d_fit - 1.0) > RESOLUTION_TOLERANCE or abs(h / h_fit - 1.0) > RESOLUTION_TOLERANCE:
            return (f"{where}: these beam parameters were calibrated on a {d_fit * 1e3:.3g} mm x {h_fit * 1e3:.3g} mm "
                    f"specimen; this one is {d * 1e3:.3g} mm x {h * 1e3:.3g} mm. At a few spheres across, UCS depends "
                    f"on the specimen's size (measured: +70 % on a 1.5x larger specimen with the same spheres, "
                    f"docs/benchmarks.md), so this test need not match the lab: calibrate on this specimen")
    return None


def replace_config(cfg: UCSConfig, replace: dict) -> UCSConfig:
    """``cfg`` with {section: {key: value}} replaced (validated again, no file round trip)."""
    merged = {s: {**v, **replace.get(s, {})} for s, v in cfg.sections.items()}
    new = load_config(overrides={s: {k: v for k, v in d.items() if v is not None} for s, d in merged.items()})
    for s, d in merged.items():  # a key set to None (no disorder, contact modulus = beam modulus) stays None
        new.sections[s].update({k: None for k, v in d.items() if v is None})
    return dataclasses.replace(new, path=cfg.path)


# ---------------------------------------------------------------- candidate parameters
#: what a calibration candidate or a sweep member may set (SI): see :func:`candidate_params`
CANDIDATE = ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio", "weibull_modulus",
             "soft_temperature", "platen_speed", "time_step_factor")


def candidate_params(setup: UCSSetup, values: dict):
    """The parameters of ``setup`` with candidate ``values`` {name: scalar (may be traced)}: the only
    place where a candidate becomes parameters.

    Similarity (exact, tested): with every stiffness (beams, contacts; rigid platens) multiplied by
    lambda = E_b / E_b,ref, the time step divided by sqrt(lambda) and the platen speed and viscous
    damping multiplied by sqrt(lambda), the equations of motion are the same in the time
    t sqrt(lambda): the run takes the same number of steps and every stress is lambda times larger.
    So a candidate modulus is as quasi-static as the reference run and covers the same strain.

    ``strain_threshold``, ``angle_threshold``, ``weibull_modulus`` replace the values of every
    material; ``soft_temperature`` the soft step's width.  ``diameter_ratio`` replaces the beam
    diameter ratio and, when it is larger than the reference, shortens the step by
    (ratio_ref / ratio)^2 (beam stiffness grows as ratio^2 axially and ratio^4 in bending; the
    square keeps the step below the critical one for the axially dominated modes of a packing,
    and is conservative otherwise up to a factor ratio/ratio_ref).  ``platen_speed`` (m/s, top
    platen) and ``time_step_factor`` (x the step) are loading settings of a sweep.
    """

    unknown = set(values) - set(CANDIDATE)
    if unknown:
        raise ValueError(f"unknown candidate parameters {sorted(unknown)}; known: {', '.join(CANDIDATE)}")
    p = setup.params
    dtype = p.dt.dtype
    ref_e = float(np.asarray(p.beam_youngs_modulus)[0])
    ref_speed = float(-np.asarray(p.walls.velocity)[1, 2])
    lam = values.get("youngs_modulus", ref_e) / ref_e
    root = jnp.sqrt(lam)
    factor = values.get("time_step_factor", 1.0)
    rep = {
        "beam_youngs_modulus": p.beam_youngs_modulus * lam,
        "contact": p.contact._replace(youngs_modulus=p.contact.youngs_modulus * lam),
        "damping_viscous": p.damping_viscous * root,
        "walls": p.walls._replace(velocity=p.walls.velocity * (root * values.get("platen_speed", ref_speed) / ref_speed)),
    }
    if "diameter_ratio" in values:
        ref_beta = p.diameter_ratio
        rep["diameter_ratio"] = ref_beta * 0 + values["diameter_ratio"]
        factor = factor * jnp.minimum(1.0, jnp.min(ref_beta / rep["diameter_ratio"]) ** 2)
    rep["dt"] = p.dt / root * factor
    for name in ("strain_threshold", "angle_threshold", "weibull_modulus"):
        if name in values:
            rep[name] = getattr(p, name) * 0 + values[name]
    if "soft_temperature" in values:
        rep["soft_temperature"] = p.soft_temperature * 0 + values["soft_temperature"]
    cast = lambda v: v if hasattr(v, "_fields") else jnp.asarray(v, dtype)  # noqa: E731
    return p._replace(**{k: cast(v) for k, v in rep.items()})


def config_of(setup: UCSSetup) -> UCSConfig:
    """A UCS config that rebuilds ``setup`` exactly: its parameters, platen speed and time step (s) written out."""
    p = setup.params
    beams = {k: float(np.asarray(getattr(p, k))[0]) for k in ("strain_threshold", "angle_threshold", "diameter_ratio")}
    beams["youngs_modulus"] = float(np.asarray(p.beam_youngs_modulus)[0])
    if setup.model.spec.disorder:
        beams["weibull_modulus"] = float(np.asarray(p.weibull_modulus)[0])
    replace = {
        "beams": beams,
        "contacts": {"youngs_modulus": float(np.asarray(p.contact.youngs_modulus))},
        "platens": {"speed": setup.speed},
        "damping": {"viscous": float(p.damping_viscous), "local": float(p.damping_local)},
        "simulation": {"dt": float(p.dt)},
    }
    return replace_config(setup.config, replace)


# ---------------------------------------------------------------- the measurement
def platen_stresses(setup: UCSSetup, wall_force):
    """(sigma_top, sigma_bottom) in Pa from wall reactions (..., 2, 3): compression positive."""
    return wall_force[..., 1, 2] / setup.area, -wall_force[..., 0, 2] / setup.area


def radial_strain(xy, center, r0, xp=np):
    """Least-squares radial strain of a band: sum((rho - rho0) rho0) / sum(rho0^2).

    The affine fit rho = (1 + e) rho0 over every particle of the band, so outer particles
    weigh most and the non-affine jiggle of single particles averages out.  ``xp``: numpy
    or jax.numpy (the calibration differentiates it).
    """
    rho = xp.sqrt(xp.sum((xy - center) ** 2, axis=1))
    return xp.sum((rho - r0) * r0) / xp.sum(r0 * r0)


class CurvePoint(NamedTuple):
    """One point of the UCS record (SI): the means over a chunk of ``curve_every`` steps."""

    strain: Any  # axial strain (fraction, compression positive): top platen travel / H0 at the chunk's mean time
    stress_top: Any  # Pa, reaction on the moving platen / A0, compression positive
    stress_bottom: Any  # Pa, reaction on the fixed platen / A0
    lateral: Any  # lateral strain at the chunk's end (negative when the specimen bulges)
    broken: Any  # broken beams at the chunk's end
    gauge: Any  # gauge axial strain at the chunk's end (the central half's shortening / its length)


def curve_point(setup: UCSSetup, params, meas, state, xp=np) -> CurvePoint:
    """The UCS measurement of one chunk: ``meas`` is the chunk's stacked ``Measure``, ``state`` its end.

    The one definition used by the command's run (``xp=numpy``, float64 on the host) and by the
    traced record of the differentiable problem and the sweep (``xp=jax.numpy``).
    """
    if xp is np:
        f = lambda a: np.asarray(a, np.float64)  # noqa: E731
    else:
        f = lambda a: a  # noqa: E731
    dtype = None if xp is np else params.dt.dtype
    speed = -f(params.walls.velocity)[1, 2]
    wall_force = f(meas.wall_force)
    top = xp.mean(wall_force[:, 1, 2]) / setup.area
    bottom = -xp.mean(wall_force[:, 0, 2]) / setup.area
    strain = xp.mean(f(meas.time)) * speed / setup.height
    band = f(state.position)[setup.lateral_index]
    center = xp.asarray(setup.center, dtype)
    r0 = xp.asarray(setup.lateral_r0, dtype)
    lateral = -radial_strain(band[:, :2], center, r0, xp)
    return CurvePoint(strain, top, bottom, lateral, f(meas.broken)[-1], gauge_strain(setup, f(state.position), xp))


CURVE_COLUMNS = ["axial_strain", "axial_stress_MPa", "lateral_strain", "stress_top_MPa", "stress_bottom_MPa", "broken_beams",
                 "gauge_axial_strain"]


def curve_columns(points: CurvePoint) -> dict:
    """The curve's columns (CURVE_COLUMNS: stresses in MPa) from curve points (numpy or jax arrays)."""
    top, bottom = points.stress_top / 1e6, points.stress_bottom / 1e6
    return {"axial_strain": points.strain, "axial_stress_MPa": 0.5 * (top + bottom), "lateral_strain": points.lateral,
            "stress_top_MPa": top, "stress_bottom_MPa": bottom, "broken_beams": points.broken,
            "gauge_axial_strain": points.gauge}


def metric_strain(config: UCSConfig, curve: dict):
    """The axial strain column the metrics are taken on (``[loading] strain_measure``) of ``curve``."""
    return curve[STRAIN_COLUMN[config["loading"]["strain_measure"]]]


def record(setup: UCSSetup, params, n_points: int, curve_every: int | None = None):
    """The traced UCS run: ``n_points`` curve points of ``curve_every`` steps (default the config's).

    Returns (CurvePoint of arrays (n_points,), final state).  Each chunk is checkpointed: the
    backward pass keeps n_points states and recomputes one chunk at a time.  The run starts from
    the rest state of ``params`` (``engine.init``), as ``build_ucs`` does for a single run.
    """


    every = int(curve_every or setup.curve_every)
    model = setup.model
    state0 = engine.init(model, params, setup.state.position)

    @jax.checkpoint
    def chunk(state, _):
        state, meas = engine.rollout(model, params, state, every)
        return state, curve_point(setup, params, meas, state, xp=jax.numpy)

    final, points = jax.lax.scan(chunk, state0, None, length=n_points)
    return points, final


def gauge_strain(setup: UCSSetup, position, xp=np):
    """Gauge axial strain (compression positive): 1 - the distance of the gauge bands' mean heights / its initial."""
    z = position[:, 2]
    return 1.0 - (xp.mean(z[setup.gauge_high]) - xp.mean(z[setup.gauge_low])) / setup.gauge_length


def lateral_strain(setup: UCSSetup, position) -> float:
    """Lateral strain at mid-height: minus the radial strain of the band (negative when bulging)."""
    p = np.asarray(position, np.float64)[setup.lateral_index]
    return -float(radial_strain(p[:, :2], setup.center, setup.lateral_r0))


@dataclasses.dataclass
class UCSResult:
    curve: dict  # column -> array (CURVE_COLUMNS)
    summary: dict
    setup: UCSSetup
    final_state: Any
    steps: int
    wall_seconds: float


def summarize(setup: UCSSetup, curve: dict, steps: int, wall_seconds: float) -> dict:
    """summary.json content from a full-resolution curve (metrics in MPa / GPa, labelled).

    The metrics are those of the first loading branch (``bpmjax.scenes.metrics.first_branch_end``):
    a failed specimen that stiffens again on its debris does not move the UCS.
    """

    m = ucs_metrics(curve["axial_strain"], curve["axial_stress_MPa"], curve["lateral_strain"], curve["broken_beams"],
                    gauge_strain=metric_strain(setup.config, curve))
    k = m["peak_index"]
    top, bot = curve["stress_top_MPa"][: k + 1], curve["stress_bottom_MPa"][: k + 1]
    mean = 0.5 * (top + bot)
    # the loading range from 10 % of the peak to 90 % of it or crack initiation, whichever comes
    # first: below it the platens are still seating, beyond it beam failures send stress waves
    # that no loading speed avoids (they are physics, not a too-fast loading)
    broken = curve["broken_beams"][: k + 1]
    quiet = broken <= CI_FRACTION * broken[-1]
    sel = (mean > 0.1 * m["ucs"]) & (mean < 0.9 * m["ucs"]) & quiet
    qs = float(np.max(np.abs(top - bot)[sel] / mean[sel])) if np.any(sel) else float("nan")
    cfg = setup.config
    measure = cfg["loading"]["strain_measure"]
    other_measure = next(k for k in STRAIN_COLUMN if k != measure)
    other = ucs_metrics(curve["axial_strain"], curve["axial_stress_MPa"], curve["lateral_strain"], curve["broken_beams"],
                        gauge_strain=curve[STRAIN_COLUMN[other_measure]])
    return {
        **labelled(m),
        "n_particles": setup.model.spec.n_particles,
        "n_beams": setup.n_beams,
        "broken_fraction": float(curve["broken_beams"][-1]) / max(setup.n_beams, 1),
        "steps": steps,
        "dt_s": float(setup.params.dt),
        "wall_seconds": wall_seconds,
        "quasi_static_error": qs,
        "specimen": {"height_m": setup.height, "diameter_m": setup.diameter, "area_m2": setup.area},
        "strain_measure": STRAIN_MEASURE_TEXT[measure],
        # the other measure's figures, to see the end layers' share of the platen travel
        f"{other_measure}_strain_metrics": {
            k: v for k, v in labelled(other).items() if k in ("young_gpa", "young_secant_gpa", "poisson", "peak_strain")},
        "parameters": {s: {k: v for k, v in vals.items()} for s, vals in cfg.sections.items()},
        "units": "stress MPa, moduli GPa, strains as fractions (compression positive, lateral negative when bulging)",
    }


class QuasiStaticError(RuntimeError):
    """A UCS run whose platen stresses disagree (loading too fast); ``result`` holds the run (outputs written)."""

    def __init__(self, message: str, result: "UCSResult"):
        super().__init__(message)
        self.result = result


class PeakWatch:
    """The stop criterion of a loading test, followed chunk by chunk (the UCS, Brazilian and direct tension runs):
    ``see(value, at)`` keeps the largest load so far (``value``) and where it was (``at``: strain or travel);
    ``failed(value, at, broken)`` is True once the load has passed its peak and ``softened`` (``fired`` remembers it,
    to tell a run that failed from one cut off at a limit)."""

    def __init__(self, stop_fraction: float):
        self.stop_fraction = float(stop_fraction)
        self.value, self.at, self.fired = 0.0, 0.0, False

    def see(self, value: float, at: float) -> float:
        if value > self.value:
            self.value, self.at = value, at
        return value

    def failed(self, value: float, at: float, broken: float) -> bool:
        self.fired = at > self.at and bool(softened(value, broken, self.value, self.stop_fraction))
        return self.fired


def softened(stress, broken, peak, stop_fraction):
    """The stop criterion (scalars or arrays): beams have broken and the stress is below
    ``stop_fraction`` x the peak so far.  Broken beams are required: without them a start-up
    transient (the first points of a slow run, stress ~0.01 MPa) passed for a peak."""
    return (broken > 0) & (peak > 0) & (stress < stop_fraction * peak)


def stop_index(curve: dict, stop_fraction: float) -> int:
    """Last curve index a single run (:func:`run_ucs`) records: the first point with broken beams and
    stress below ``stop_fraction`` x the peak so far, or the end (at least index 2)."""
    sig = np.asarray(curve["axial_stress_MPa"], float)
    stop = np.nonzero(softened(sig, np.asarray(curve["broken_beams"]), np.maximum.accumulate(sig), stop_fraction))[0]
    return max(int(stop[0]), 2) if len(stop) else len(sig) - 1


def config_inputs(cfg: UCSConfig) -> dict:
    """The part of :func:`resume_inputs` a config gives before anything is built: the config (without its
    precision and specimen file, named apart) and the precision."""
    return {"config": config_toml(cfg, {"simulation": {"precision": None}, "specimen": {"file": None}}),
            "precision": cfg["simulation"]["precision"]}


def resume_inputs(setup: UCSSetup) -> dict:
    """What a resumed run must share with the interrupted one ({name: text}): the config (its precision and
    specimen file named apart), the specimen (a hash of its spheres and beams), the precision, the time step."""
    topo = setup.model.topology
    return {
        **config_inputs(setup.config),
        "specimen": digest(np.asarray(setup.state.position, np.float32), np.asarray(topo.radius, np.float32),
                           topo.beam_i, topo.beam_j),
        "time step": repr(float(setup.params.dt)),
    }


def run_ucs(setup: UCSSetup, out_dir: str | None = None, progress: bool = False, write_h5: bool = True,
            quasi_static: str = "warn", *, resume: bool = False, interrupt=None, resume_command: str | None = None,
            max_call_steps: int | None = None) -> UCSResult:
    """Load the specimen to the stop criterion; write outputs when ``out_dir`` is given.

    The quasi-static check (``summary["quasi_static"]``: error <= QS_WARN; ``summary["status"]``
    says why not) acts by ``quasi_static``: "warn" (default, a ``UserWarning``), "raise"
    (``QuasiStaticError`` after the outputs are written, as the ``bpmjax ucs`` command does)
    or "ignore" (deliberately fast runs, e.g. calibration).

    ``interrupt``: ``"signals"`` (SIGINT / SIGTERM stop the run, as the command does) or
    ``interrupt(steps_done) -> bool``.  An interrupted run with an ``out_dir`` keeps its work:
    run.h5 with status "interrupted" and the checkpoint that continues it (the curve points so
    far included), curve.csv of the points so far; then ``runner.Interrupted`` is raised.
    ``resume=True`` continues the interrupted run in ``out_dir`` (its inputs, :func:`resume_inputs`,
    must match: ``InputError`` names those that differ) to the outputs of an uninterrupted run.
    ``max_call_steps``: the most steps per jitted call (default ``runner.call_steps``).
    """
    if quasi_static not in ("warn", "raise", "ignore"):
        raise ValueError(f'quasi_static must be "warn", "raise" or "ignore", got {quasi_static!r}')

    cfg = setup.config
    ld = cfg["loading"]
    every, out_every = setup.curve_every, cfg["simulation"]["output_every"]
    dt = float(setup.params.dt)
    max_steps = min(setup.steps_to(ld["strain_limit"]), int(np.ceil(ld["max_steps"] / every) * every))
    points = []
    peak = PeakWatch(ld["stop_fraction"])  # stress MPa, strain
    writer = None
    checkpoint = None
    keep = out_dir is not None and write_h5
    inputs = resume_inputs(setup) if keep else None
    if resume:
        if not keep:
            raise ValueError("resume=True needs out_dir (and write_h5): the checkpoint is DIR/run.h5")
        path = os.path.join(out_dir, "run.h5")
        try:
            saved = read_checkpoint(path)
        except (KeyError, OSError):
            raise InputError(f"{path}: nothing to resume: it holds no checkpoint of an interrupted run") from None
        differ = differing_inputs(saved["inputs"], inputs)
        if differ:
            raise InputError(f"{path}: cannot resume: the {', '.join(differ)} differ from the interrupted run's; rerun "
                             f"with the config and specimen it was started with, or pass --overwrite instead of "
                             f"--resume to start again")
        try:
            checkpoint = runner.Checkpoint.from_arrays(setup.state, saved["state"], saved["attrs"], saved["measures"])
            columns = [np.asarray(saved["extra"][f"curve/{f}"], np.float64) for f in CurvePoint._fields]
        except (ValueError, KeyError) as e:
            raise InputError(f"{path}: cannot resume: {e}; pass --overwrite instead of --resume to start again") from None
        points = [CurvePoint(*row) for row in zip(*columns)]
        writer = RunWriter.reopen(out_dir, setup.model, wall_names=["bottom", "top"])
    elif keep:
        writer = RunWriter(out_dir, setup.model, cfg.text or config_toml(cfg), wall_names=["bottom", "top"])

    def on_frame(s, meas):
        e = {k: float(v) for k, v in energies(setup.model, setup.params, s).items()}
        e["contact"] = float(meas.contact_energy[-1]) if meas is not None else 0.0
        writer.append(s, e)

    def stress(p):
        return 0.5 * (p.stress_top + p.stress_bottom) / 1e6

    def track_peak(p):
        return peak.see(stress(p), p.strain)

    for p in points:  # a resumed run: the peak so far, as the run tracked it
        track_peak(p)

    def on_chunk(s, meas):
        points.append(curve_point(setup, setup.params, meas, s, xp=np))
        sig, eps = track_peak(points[-1]), points[-1].strain
        return f"strain={eps * 100:.3f}% stress={sig:.2f} MPa peak={peak.value:.2f} MPa broken={int(points[-1].broken)}"

    def until(s, meas):
        p = points[-1]
        return peak.failed(stress(p), p.strain, p.broken)

    def curve_so_far():
        if not points:
            return {k: np.zeros(0) for k in CURVE_COLUMNS}
        return curve_columns(CurvePoint(*(np.asarray(v, np.float64) for v in zip(*points))))

    with runner.interrupt_context(interrupt) as stop:  # open until the outputs are written
        try:
            res = runner.run(setup.model, setup.params, setup.state, max_steps, every,
                             on_frame=on_frame if writer is not None else None, on_chunk=on_chunk, until=until,
                             progress=progress, keep_frames=False, description="ucs",
                             critical_time_step=setup.critical_time_step["critical"], frame_every=out_every,
                             interrupt=stop, resume=checkpoint, max_call_steps=max_call_steps)
        except runner.SimulationError as err:
            if writer is not None:
                writer.close(err.result.measures, status=f"failed: {err}")
            raise
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        if res.interrupted:
            if writer is not None:
                extra = {f"curve/{f}": np.asarray([getattr(p, f) for p in points], np.float64) for f in CurvePoint._fields}
                writer.close(res.measures, status="interrupted", extra_attrs={"dt": dt}, checkpoint=res.checkpoint(),
                             inputs=inputs, extra=extra, resume_command=resume_command)
            if out_dir is not None:
                write_curve(curve_so_far(), out_dir)
            raise runner.Interrupted(f"interrupted at step {res.steps} of {max_steps}",
                                     writer.path if writer is not None else None, res.steps, max_steps,
                                     writer.frames if writer is not None else 0)
        wall = res.wall_seconds
        curve = curve_so_far()
        summary = summarize(setup, curve, res.steps, wall)
        # ended by the stop criterion (softened after its peak), not at the strain or step limit
        summary["peak_reached"] = bool(points) and bool(until(None, None))
        message = judge_quasi_static(summary, "UCS: top and bottom platen stresses", setup.speed, quasi_static)
        judge_peak(summary, setup)
        result = UCSResult(curve, summary, setup, res.state, res.steps, wall)
        if out_dir is not None:
            if writer is not None:
                writer.close(res.measures, status=summary["status"], extra_attrs={"dt": dt})
            write_outputs(result, out_dir)
    if message is not None and quasi_static == "raise":
        raise QuasiStaticError(message, result)
    return result


def judge_quasi_static(summary: dict, what: str, speed: float, quasi_static: str) -> str | None:
    """The quasi-static verdict of a platen test (UCS, Brazilian) from ``summary["quasi_static_error"]``: sets
    ``summary["quasi_static"]`` and ``summary["status"]``, warns when ``quasi_static`` is "warn"; returns the
    message of a test that is not quasi-static (the caller raises it for "raise"), else None.  ``what``: the
    two quantities compared ("UCS: top and bottom platen stresses")."""
    qs = summary["quasi_static_error"]
    summary["quasi_static"] = not qs > QS_WARN  # NaN (no pre-peak point to judge) is not a failure
    if summary["quasi_static"]:
        summary["status"] = "complete"
        return None
    message = (f"{what} differ by {qs * 100:.1f} % before the peak (limit {QS_WARN * 100:.0f} %): the loading speed "
               f"{speed:g} m/s is too fast for a quasi-static test; lower [platens] speed")
    summary["status"] = f"not quasi-static: {message}"
    if quasi_static == "warn":
        warnings.warn(message, stacklevel=3)
    return message


def judge_peak(summary: dict, setup: UCSSetup) -> bool:
    """A run that stopped at its strain or step limit before softening (``summary["peak_reached"]`` false) has no
    peak: its UCS and peak strain are the largest stress so far and its strain, lower bounds.  The status says so and
    names the limit to raise (after the quasi-static verdict, kept in it); returns ``peak_reached``.  Without breakage
    (``[beams] breakage = "off"``: an elastic test) there is no peak to reach, and the status is left as it is."""
    if summary.get("peak_reached", True):
        return True
    if setup.config["beams"]["breakage"] == "off":
        return False
    ld = setup.config["loading"]
    text = (f"no peak: the run reached its limit ([loading] strain_limit = {ld['strain_limit']:g} or max_steps = "
            f"{ld['max_steps']}, {summary['steps']} steps) before the stress fell below stop_fraction = "
            f"{ld['stop_fraction']:g} x its peak; ucs_mpa and peak_strain are the largest stress so far and its strain "
            f"(lower bounds); raise [loading] strain_limit")
    summary["status"] = text if summary.get("status") == "complete" else f"{text}; {summary.get('status')}"
    return False


def write_curve(curve: dict, out_dir: str, columns=CURVE_COLUMNS):
    """curve.csv (``columns``, one row per curve point)."""
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "curve.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for row in zip(*(curve[k] for k in columns)):
            w.writerow([f"{v:.9g}" for v in row])


def write_outputs(result: UCSResult, out_dir: str):
    """curve.csv, summary.json, curve.png and cracks.png."""
    write_curve(result.curve, out_dir)
    write_json(os.path.join(out_dir, "summary.json"), result.summary)  # strict JSON: an undefined figure is null
    try:
        plot_curve(result, os.path.join(out_dir, "curve.png"))
        plot_cracks(result, os.path.join(out_dir, "cracks.png"))
    except ImportError:  # matplotlib is an optional extra
        pass


def plot_curve(result: UCSResult, path: str):
    """curve.png: the stress against the axial, lateral and volumetric strains (lateral negative: the
    specimen bulges), the strains against each other (Poisson's ratio is the slope), the broken beams.
    Strains in %; curve.csv and summary.json give them as fractions."""

    c, s = result.curve, result.summary
    gauge = result.setup.config["loading"]["strain_measure"] == "gauge"
    eps, lat, sig = metric_strain(result.setup.config, c) * 100, c["lateral_strain"] * 100, c["axial_stress_MPa"]
    vol = eps + 2.0 * lat  # volumetric strain, compaction positive (small strains)
    k = int(np.argmax(sig)) if len(sig) else 0
    pre, post = slice(0, k + 1), slice(k, None)  # after the peak the specimen fragments: drawn thin
    fig, ax = subplots(1, 3, figsize=(15, 4.6))
    a = ax[0]
    a.plot(eps, sig, color="C0", label=("gauge axial strain (central half)" if gauge else "axial strain (platen travel)")
           + " (mean of the platens' stresses)")
    if gauge:
        a.plot(c["axial_strain"] * 100, sig, color="C0", lw=0.6, ls="--", alpha=0.7,
               label="platen travel / H0 (with the end layers)")
    a.plot(eps, c["stress_top_MPa"], lw=0.5, alpha=0.6, color="C4", label="top / bottom platen")
    a.plot(eps, c["stress_bottom_MPa"], lw=0.5, alpha=0.6, color="C4")
    a.plot(lat[pre], sig[pre], color="C3", label="lateral strain (negative: bulging)")
    a.plot(lat[post], sig[post], color="C3", lw=0.6, alpha=0.6)
    a.plot(vol[pre], sig[pre], color="C2", label="volumetric strain (compaction positive)")
    a.plot(vol[post], sig[post], color="C2", lw=0.6, alpha=0.6)
    a.axvline(0.0, color="0.6", lw=0.5)
    if np.isfinite(s["young_gpa"]):
        e = np.linspace(0, s["peak_strain"], 20)
        a.plot(e * 100, s["young_gpa"] * 1e3 * e, ":", color="gray", label=f"E = {s['young_gpa']:.2f} GPa (tangent at 50 % of UCS)")
    a.plot([s["peak_strain"] * 100], [s["ucs_mpa"]], "o", color="k", ms=4)
    a.annotate(f"UCS {s['ucs_mpa']:.1f} MPa", (s["peak_strain"] * 100, s["ucs_mpa"]), textcoords="offset points",
               xytext=(-6, 6), ha="right")
    if np.isfinite(s.get("crack_initiation_mpa", np.nan)):
        a.axhline(s["crack_initiation_mpa"], color="0.5", lw=0.6, ls="--",
                  label=f"crack initiation {s['crack_initiation_mpa']:.1f} MPa")
    a.set_ylim(0.0, 1.15 * max(s["ucs_mpa"], float(np.nanmax(sig, initial=0.0))))
    a.set_xlabel("strain (%)")
    a.set_ylabel("axial stress (MPa)")
    a.legend(fontsize=7, loc="lower right")
    a.set_title("stress against strains", fontsize=9)
    a = ax[1]
    a.plot(eps[pre], -lat[pre], color="C3", label="lateral strain (sign changed)")
    a.plot(eps[pre], vol[pre], color="C2", label="volumetric strain")
    a.plot(eps[post], -lat[post], color="C3", lw=0.6, alpha=0.6, label="after the peak")
    a.plot(eps[post], vol[post], color="C2", lw=0.6, alpha=0.6)
    if np.isfinite(s["poisson"]):
        e = np.linspace(0, s["peak_strain"], 20) * 100
        a.plot(e, s["poisson"] * e, ":", color="gray", label=f"Poisson's ratio {s['poisson']:.3f} (slope)")
    a.axvline(s["peak_strain"] * 100, color="k", lw=0.5, ls="--", label="peak stress")
    a.set_xlabel("gauge axial strain (%)" if gauge else "axial strain (%)")
    a.set_ylabel("strain (%)")
    a.legend(fontsize=7)
    a.set_title("lateral and volumetric strain", fontsize=9)
    a = ax[2]  # against the platen travel: it only grows, where the gauge unloads at every stress drop
    platen = c["axial_strain"] * 100
    a.plot(platen, c["broken_beams"], color="C1")
    if len(sig):
        a.axvline(platen[k], color="k", lw=0.5, ls="--", label="peak stress")
    a.set_xlabel("platen travel / H0 (%)")
    a.set_ylabel(f"broken beams (of {s['n_beams']})")
    a.legend(fontsize=7)
    a.set_title("damage", fontsize=9)
    fig.suptitle(f"UCS test: {s['n_particles']} particles, {s['n_beams']} beams, quasi-static error "
                 f"{s['quasi_static_error'] * 100:.1f} %, status: {s.get('status', 'complete').split(':')[0]}   "
                 f"(strains in %; curve.csv and summary.json give fractions)", fontsize=10)
    save_figure(fig, path)


def plot_cracks(result: UCSResult, path: str):
    """Broken-beam midpoints in two side views (x-z, y-z) over the intact specimen outline."""

    topo = result.setup.model.topology
    x = np.asarray(result.final_state.position)
    d = np.asarray(result.final_state.damage) >= 0.5
    i, j = np.asarray(topo.beam_i)[d], np.asarray(topo.beam_j)[d]
    mid = 0.5 * (x[i] + x[j]) * 1e3
    fig, ax = subplots(1, 2, figsize=(7.5, 6.4))
    for k, (a, name) in enumerate([(0, "x"), (1, "y")]):
        ax[k].scatter(x[:, a] * 1e3, x[:, 2] * 1e3, s=1, c="0.8", label="particle centres (final)")
        ax[k].scatter(mid[:, a], mid[:, 2], s=4, c="crimson", label="broken beam (its midpoint)")
        ax[k].set_aspect("equal")
        ax[k].set_xlabel(f"{name} (mm)")
        ax[k].set_ylabel("z (mm), along the axis")
        ax[k].set_title(f"side view: {name}-z", fontsize=9)
    handles, labels = ax[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8, markerscale=3)
    fig.suptitle(f"broken beams ({int(d.sum())} of {len(d)}) at the end of the test, seen through the specimen")
    save_figure(fig, path, rect=(0, 0.06, 1, 1))  # room for the legend below
