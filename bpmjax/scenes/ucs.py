"""The uniaxial compression (UCS) scene: a bonded cylinder between two rigid platens.

Set-up: the specimen (packed, or read from a specimen file) sits between two
walls touching its ends; the bottom platen is fixed, the top one moves down at
``[platens] speed``.  Measured every step: the reaction on each platen.  Every
``curve_every`` steps one curve point is recorded (means over the chunk):

* axial stress = platen force / initial area A0 = pi D^2 / 4 (top and bottom separately;
  ``axial_stress_MPa`` is their mean), compression positive;
* axial strain = platen travel / initial height H0;
* lateral strain = minus the least-squares radial strain of the particles in the
  mid-height band |z - H0/2| < 0.1 H0 outside half the radius (``radial_strain``),
  negative when the specimen bulges;
* broken beams.

Derived metrics come from ``bpmjax.metrics`` (the same code runs on lab curves).

Quasi-statics: ``quasi_static_error`` is the largest |sigma_top - sigma_bottom| /
mean over the pre-peak points between 10 % and 90 % of the peak and before crack
initiation (broken beams below 2 % of their count at the peak); above ``QS_WARN``
the run warns that the loading is too fast.

Damping: the default is mass-proportional viscous damping (``[damping] viscous``
= 8e4 1/s, about 10 % of critical for the specimen's lowest axial mode), not
Cundall local damping.  Measured on the default specimen: local damping
(alpha = 0.7) acts as a drag against the absolute velocity of every particle of
the translating specimen (the bottom platen is fixed, so the whole specimen moves
down at up to the platen speed), which made the bottom platen read 45 % less than
the top one at the peak; viscous damping drags by c M v/2, 0.2 % of the peak load.
Local damping stays available (``[damping] local``); it does not change a truly
quasi-static elastic slope but it absorbs the energy released at failure, so the
post-peak branch is gentler than the undamped one.

Contacts: ``[contacts] youngs_modulus`` absent means "the beam modulus", so every
stiffness of the test scales with E_b and the macroscopic E scales exactly with it
(the calibration uses this).  Platens are rigid (E = inf) by default.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
import warnings
from typing import Any

import numpy as np

from bpmjax.io.scene import SCHEMA, SceneError, _REQUIRED, read_toml, validate_section

QS_WARN = 0.05
DEFAULT_SPECIMEN = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data", "ucs_default.h5")

UCS_SCHEMA = {
    "specimen": {
        "file": ("str", None),
        "diameter": ("number", 0.02),
        "height": ("number", 0.04),
        "r_min": ("number", 1.0e-3),
        "r_max": ("number", 1.4e-3),
        "seed": ("int", 0),
        "refill": ("bool", False),
        "gap_tolerance": ("number", 0.2),
    },
    "beams": {
        **SCHEMA["beams"],
        "youngs_modulus": ("material", 7.3e12),
        "strain_threshold": ("material", 6.8e-3),
        "angle_threshold": ("material", 3.4e-2),
        "weibull_modulus": ("material", 6.0),
    },
    # contact modulus: absent = the beam modulus (so that every stiffness scales with E_b
    # and the macroscopic E scales exactly with it); platens rigid by default
    "contacts": {**SCHEMA["contacts"], "youngs_modulus": ("number", None), "friction": ("number", 0.5),
                 "max_speed": ("number", 0.5), "steps_per_contact": ("number", 8.0)},
    "platens": {
        "speed": ("number", 0.1),
        "youngs_modulus": ("number", float("inf")),
        "poisson": ("number", 0.3),
        "friction": ("number", 0.0),
    },
    "loading": {
        "strain_limit": ("number", 0.02),
        "stop_fraction": ("number", 0.5),
        "max_steps": ("int", 200000),
    },
    "simulation": {
        "dt": ("dt", "auto"),
        "dt_safety": ("number", 0.5),
        "precision": ("str", "float32"),
        "curve_every": ("int", 20),
        "output_every": ("int", 1000),
    },
    "damping": {"local": ("number", 0.0), "viscous": ("number", 8.0e4)},
}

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
    """Validate a UCS config file (all keys optional; defaults above). ``overrides``: {section: {key: value}}."""
    data: dict = {}
    if path is not None or text is not None:
        text, data = read_toml(path or "<config>", text)
    path = path or "<defaults>"
    for section in data:
        if section not in UCS_SCHEMA:
            raise SceneError(f"{path}: unknown section [{section}]; known sections: {', '.join(UCS_SCHEMA)}")
    for section, vals in (overrides or {}).items():
        data.setdefault(section, {}).update(vals)
    sections = {s: validate_section(path, s, data.get(s, {}), keys) for s, keys in UCS_SCHEMA.items()}
    sim = sections["simulation"]
    if sim["precision"] not in ("float32", "float64"):
        raise SceneError(f'{path}: [simulation] precision: expected "float32" or "float64", got {sim["precision"]!r}')
    if sections["platens"]["speed"] <= 0:
        raise SceneError(f"{path}: [platens] speed: expected a positive speed (m/s)")
    if sim["curve_every"] <= 0 or sim["output_every"] % sim["curve_every"]:
        raise SceneError(f"{path}: [simulation] output_every must be a positive multiple of curve_every ({sim['curve_every']})")
    sp = sections["specimen"]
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
    """The Specimen to test: ``specimen_path``, [specimen] file, or packed from [specimen]."""
    from bpmjax.packing.specimen import pack, read_specimen

    path = specimen_path or cfg["specimen"]["file"]
    sp = cfg["specimen"]
    if path is None and sp == default_specimen_settings() and os.path.exists(DEFAULT_SPECIMEN):
        path = DEFAULT_SPECIMEN  # shipped, packed with exactly these settings (a test checks it)
    if path is not None:
        return read_specimen(path)
    return pack(
        "cylinder",
        diameter=sp["diameter"],
        height=sp["height"],
        r_min=sp["r_min"],
        r_max=sp["r_max"],
        seed=sp["seed"],
        refill=sp["refill"],
        gap_tolerance=sp["gap_tolerance"],
        progress=progress,
    )


@dataclasses.dataclass
class UCSSetup:
    """A ready UCS test: model, parameters, initial state and the geometry the measurements need."""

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
    critical_time_step: dict
    config: UCSConfig
    n_beams: int


def contact_modulus(cfg: UCSConfig) -> float:
    """[contacts] youngs_modulus, or the (first material's) beam modulus when absent (Pa)."""
    e = cfg["contacts"]["youngs_modulus"]
    if e is None:
        eb = cfg["beams"]["youngs_modulus"]
        e = eb[0] if isinstance(eb, list) else eb
    return float(e)


def build_ucs(cfg: UCSConfig, specimen=None, specimen_path: str | None = None, progress: bool = False) -> UCSSetup:
    """Place platens on a specimen and build everything the run needs (SI units)."""
    import jax.numpy as jnp

    from bpmjax.core import engine
    from bpmjax.core.build import build_model, make_params
    from bpmjax.contacts.stage import make_contact_params, make_wall_params
    from bpmjax.io.scene import contact_options
    from bpmjax.core.timestep import TimeStepError, choose_time_step

    spec_ = specimen if specimen is not None else load_specimen(cfg, specimen_path, progress)
    x = np.asarray(spec_.positions, np.float64)
    r = np.asarray(spec_.radii, np.float64)
    bm, ct, pl, sim, dmp = cfg["beams"], cfg["contacts"], cfg["platens"], cfg["simulation"], cfg["damping"]
    z_bot = float(np.min(x[:, 2] - r))
    z_top = float(np.max(x[:, 2] + r))
    height = z_top - z_bot
    center = 0.5 * (x[:, :2].min(0) + x[:, :2].max(0))
    rho = np.linalg.norm(x[:, :2] - center, axis=1)
    diameter = 2.0 * float(np.max(rho + r))
    area = np.pi * diameter**2 / 4.0
    band = np.abs(x[:, 2] - (z_bot + 0.5 * height)) < 0.1 * height
    lateral_index = np.nonzero(band & (rho > 0.25 * diameter))[0]
    if len(lateral_index) == 0:
        raise SceneError(f"{cfg.path}: the specimen has no particle on its mid-height surface to measure lateral strain")
    walls = [
        dict(point=[0.0, 0.0, z_bot], normal=[0.0, 0.0, 1.0], velocity=[0.0, 0.0, 0.0],
             youngs_modulus=pl["youngs_modulus"], poisson=pl["poisson"], friction=pl["friction"]),
        dict(point=[0.0, 0.0, z_top], normal=[0.0, 0.0, -1.0], velocity=[0.0, 0.0, -pl["speed"]],
             youngs_modulus=pl["youngs_modulus"], poisson=pl["poisson"], friction=pl["friction"]),
    ]
    model = build_model(
        x, r, np.asarray(spec_.beam_pairs),
        particle_material=np.asarray(spec_.layer), n_materials=1 + int(np.max(spec_.layer)) if len(r) else 1,
        seed=bm["seed"], breakage=bm["breakage"], twist_in_angle=bm["twist_in_angle"],
        disorder=bm["weibull_modulus"] is not None, local_damping=dmp["local"] > 0, viscous_damping=dmp["viscous"] > 0,
        precision=sim["precision"], n_walls=2, **contact_options(ct),
    )
    kw = dict(
        beam_youngs_modulus=bm["youngs_modulus"], beam_poisson=bm["poisson"], diameter_ratio=bm["diameter_ratio"],
        strain_threshold=bm["strain_threshold"], angle_threshold=bm["angle_threshold"],
        soft_temperature=bm["soft_temperature"], damping_local=dmp["local"], damping_viscous=dmp["viscous"],
        contact=make_contact_params(model.spec, contact_modulus(cfg), ct["poisson"], ct["restitution"], ct["friction"]),
        walls=make_wall_params(model.spec, walls),
    )
    if bm["weibull_modulus"] is not None:
        kw["weibull_modulus"] = bm["weibull_modulus"]
    try:
        params = make_params(model.spec, dt=1.0, **kw)
    except ValueError as e:
        raise SceneError(f"{cfg.path}: {e}") from None
    state = engine.init(model, params, x)
    try:
        dt, crit = choose_time_step(model, params, state, sim["dt"], sim["dt_safety"])
    except TimeStepError as e:
        raise SceneError(f"{cfg.path}: [simulation] dt: {e}") from None
    params = params._replace(dt=jnp.asarray(dt, model.spec.dtype))
    return UCSSetup(model, params, state, height, diameter, area, pl["speed"], lateral_index,
                    rho[lateral_index], center, crit, cfg, len(np.asarray(spec_.beam_pairs)))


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


def lateral_strain(setup: UCSSetup, position) -> float:
    """Lateral strain at mid-height: minus the radial strain of the band (negative when bulging)."""
    p = np.asarray(position, np.float64)[setup.lateral_index]
    return -float(radial_strain(p[:, :2], setup.center, setup.lateral_r0))


CURVE_COLUMNS = ["axial_strain", "axial_stress_MPa", "lateral_strain", "stress_top_MPa", "stress_bottom_MPa", "broken_beams"]


@dataclasses.dataclass
class UCSResult:
    curve: dict  # column -> array (CURVE_COLUMNS)
    summary: dict
    setup: UCSSetup
    final_state: Any
    steps: int
    wall_seconds: float


def summarize(setup: UCSSetup, curve: dict, steps: int, wall_seconds: float) -> dict:
    """summary.json content from a curve (metrics in MPa / GPa, labelled)."""
    from bpmjax.scenes.metrics import CI_FRACTION, ucs_metrics

    m = ucs_metrics(curve["axial_strain"], curve["axial_stress_MPa"], curve["lateral_strain"], curve["broken_beams"])
    k = int(np.argmax(curve["axial_stress_MPa"]))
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
    return {
        "ucs_mpa": m["ucs"],
        "young_gpa": m["young_tangent"] / 1e3,
        "young_secant_gpa": m["young_secant"] / 1e3,
        "poisson": m["poisson"],
        "peak_strain": m["peak_strain"],
        "crack_initiation_mpa": m["crack_initiation_stress"],
        "n_particles": setup.model.spec.n_particles,
        "n_beams": setup.n_beams,
        "broken_fraction": float(curve["broken_beams"][-1]) / max(setup.n_beams, 1),
        "steps": steps,
        "dt_s": float(setup.params.dt),
        "wall_seconds": wall_seconds,
        "quasi_static_error": qs,
        "specimen": {"height_m": setup.height, "diameter_m": setup.diameter, "area_m2": setup.area},
        "parameters": {s: {k: v for k, v in vals.items()} for s, vals in cfg.sections.items()},
        "units": "stress MPa, moduli GPa, strains as fractions (compression positive, lateral negative when bulging)",
    }


class QuasiStaticError(RuntimeError):
    """A UCS run whose platen stresses disagree (loading too fast); ``result`` holds the run (outputs written)."""

    def __init__(self, message: str, result: "UCSResult"):
        super().__init__(message)
        self.result = result


def softened(stress, broken, peak, stop_fraction):
    """The stop criterion (scalars or arrays): beams have broken and the stress is below
    ``stop_fraction`` x the peak so far.  Broken beams are required: without them a start-up
    transient (the first points of a slow run, stress ~0.01 MPa) passed for a peak."""
    return (broken > 0) & (peak > 0) & (stress < stop_fraction * peak)


def run_ucs(setup: UCSSetup, out_dir: str | None = None, progress: bool = False, write_h5: bool = True,
            quasi_static: str = "warn") -> UCSResult:
    """Load the specimen to the stop criterion; write outputs when ``out_dir`` is given.

    The quasi-static check (``summary["quasi_static"]``: error <= QS_WARN; ``summary["status"]``
    says why not) acts by ``quasi_static``: "warn" (default, a ``UserWarning``), "raise"
    (``QuasiStaticError`` after the outputs are written, as the ``bpmjax ucs`` command does)
    or "ignore" (deliberately fast runs, e.g. calibration).
    """
    if quasi_static not in ("warn", "raise", "ignore"):
        raise ValueError(f'quasi_static must be "warn", "raise" or "ignore", got {quasi_static!r}')
    from bpmjax.host import runner
    from bpmjax.core.engine import energies

    cfg = setup.config
    sim, ld = cfg["simulation"], cfg["loading"]
    every, out_every = sim["curve_every"], sim["output_every"]
    dt = float(setup.params.dt)
    strain_rate_steps = setup.speed * dt / setup.height  # axial strain per step
    max_steps = min(ld["max_steps"], int(np.ceil(ld["strain_limit"] / strain_rate_steps)))
    max_steps = int(np.ceil(max_steps / every) * every)
    rows = {k: [] for k in CURVE_COLUMNS}
    peak = [0.0, 0.0]  # stress, strain
    writer = None
    if out_dir is not None and write_h5:
        from bpmjax.io.output import RunWriter

        writer = RunWriter(out_dir, setup.model, cfg.text or config_toml(cfg), wall_names=["bottom", "top"])

    def on_frame(s, meas):
        if meas is not None:
            st, sb = platen_stresses(setup, np.asarray(meas.wall_force))
            t = np.asarray(meas.time)
            rows["axial_strain"].append(float(np.mean(t)) * setup.speed / setup.height)
            rows["stress_top_MPa"].append(float(np.mean(st)) / 1e6)
            rows["stress_bottom_MPa"].append(float(np.mean(sb)) / 1e6)
            rows["axial_stress_MPa"].append(0.5 * (rows["stress_top_MPa"][-1] + rows["stress_bottom_MPa"][-1]))
            rows["lateral_strain"].append(lateral_strain(setup, s.position))
            rows["broken_beams"].append(float(meas.broken[-1]))
        if writer is not None and int(s.step) % out_every == 0:
            e = {k: float(v) for k, v in energies(setup.model, setup.params, s).items()}
            e["contact"] = float(meas.contact_energy[-1]) if meas is not None else 0.0
            writer.append(s, e)

    def on_chunk(s, meas):
        sig, eps = rows["axial_stress_MPa"][-1], rows["axial_strain"][-1]
        if sig > peak[0]:
            peak[:] = [sig, eps]
        return f"strain={eps * 100:.3f}% stress={sig:.2f} MPa peak={peak[0]:.2f} MPa broken={int(rows['broken_beams'][-1])}"

    def stop(s, meas):
        sig = rows["axial_stress_MPa"][-1]
        # softening needs broken beams: without that condition a start-up transient (the first
        # points of a slow run, stress ~0.01 MPa) passed for a peak and stopped the run after 140 steps
        past = rows["axial_strain"][-1] > peak[1]
        return past and bool(softened(sig, rows["broken_beams"][-1], peak[0], ld["stop_fraction"]))

    t0 = time.perf_counter()
    try:
        res = runner.run(setup.model, setup.params, setup.state, max_steps, every, on_frame=on_frame,
                         on_chunk=on_chunk, until=stop, progress=progress, keep_frames=False, description="ucs",
                         critical_time_step=setup.critical_time_step["critical"])
    except runner.SimulationError as err:
        if writer is not None:
            writer.close(err.result.measures, status=f"failed: {err}")
        raise
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    wall = time.perf_counter() - t0
    curve = {k: np.asarray(v) for k, v in rows.items()}
    summary = summarize(setup, curve, res.steps, wall)
    qs = summary["quasi_static_error"]
    summary["quasi_static"] = not qs > QS_WARN  # NaN (no pre-peak point to judge) is not a failure
    message = None
    if not summary["quasi_static"]:
        message = (
            f"UCS: top and bottom platen stresses differ by {qs * 100:.1f} % before the peak "
            f"(limit {QS_WARN * 100:.0f} %): the loading speed {setup.speed:g} m/s is too fast for a quasi-static test; "
            f"lower [platens] speed"
        )
        summary["status"] = f"not quasi-static: {message}"
    else:
        summary["status"] = "complete"
    if message is not None and quasi_static == "warn":
        warnings.warn(message, stacklevel=2)
    result = UCSResult(curve, summary, setup, res.state, res.steps, wall)
    if out_dir is not None:
        if writer is not None:
            writer.close(res.measures, status=summary["status"], extra_attrs={"dt": dt})
        write_outputs(result, out_dir)
    if message is not None and quasi_static == "raise":
        raise QuasiStaticError(message, result)
    return result


def write_outputs(result: UCSResult, out_dir: str):
    """curve.csv, summary.json, curve.png and cracks.png."""
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "curve.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CURVE_COLUMNS)
        for row in zip(*(result.curve[k] for k in CURVE_COLUMNS)):
            w.writerow([f"{v:.9g}" for v in row])
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(result.summary, fh, indent=2, default=float)
    try:
        plot_curve(result, os.path.join(out_dir, "curve.png"))
        plot_cracks(result, os.path.join(out_dir, "cracks.png"))
    except ImportError:  # matplotlib is an optional extra
        pass


def plot_curve(result: UCSResult, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c, s = result.curve, result.summary
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    eps = c["axial_strain"] * 100
    ax[0].plot(eps, c["axial_stress_MPa"], label="axial (mean of platens)")
    ax[0].plot(eps, c["stress_top_MPa"], lw=0.6, alpha=0.6, label="top platen")
    ax[0].plot(eps, c["stress_bottom_MPa"], lw=0.6, alpha=0.6, label="bottom platen")
    ax[0].plot(-c["lateral_strain"] * 100, c["axial_stress_MPa"], "--", label="lateral strain (-)")
    ax[0].axhline(s["ucs_mpa"], color="k", lw=0.5)
    ax[0].annotate(f"UCS {s['ucs_mpa']:.1f} MPa", (s["peak_strain"] * 100, s["ucs_mpa"]), textcoords="offset points", xytext=(5, 5))
    if np.isfinite(s["young_gpa"]):
        e = np.linspace(0, s["peak_strain"], 20)
        ax[0].plot(e * 100, s["young_gpa"] * 1e3 * e, ":", color="gray", label=f"E = {s['young_gpa']:.2f} GPa (tangent at 50 %)")
    ax[0].set_xlabel("strain (%)")
    ax[0].set_ylabel("axial stress (MPa)")
    ax[0].legend(fontsize=8)
    ax[1].plot(eps, c["broken_beams"])
    ax[1].set_xlabel("axial strain (%)")
    ax[1].set_ylabel("broken beams")
    fig.suptitle(f"UCS test: {s['n_particles']} particles, {s['n_beams']} beams, quasi-static error {s['quasi_static_error'] * 100:.1f} %")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_cracks(result: UCSResult, path: str):
    """Broken-beam midpoints in two side views (x-z, y-z) over the intact specimen outline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    topo = result.setup.model.topology
    x = np.asarray(result.final_state.position)
    d = np.asarray(result.final_state.damage) >= 0.5
    i, j = np.asarray(topo.beam_i)[d], np.asarray(topo.beam_j)[d]
    mid = 0.5 * (x[i] + x[j]) * 1e3
    fig, ax = plt.subplots(1, 2, figsize=(7, 6))
    for k, (a, name) in enumerate([(0, "x"), (1, "y")]):
        ax[k].scatter(x[:, a] * 1e3, x[:, 2] * 1e3, s=1, c="0.85")
        ax[k].scatter(mid[:, a], mid[:, 2], s=3, c="crimson")
        ax[k].set_aspect("equal")
        ax[k].set_xlabel(f"{name} (mm)")
        ax[k].set_ylabel("z (mm)")
    fig.suptitle(f"broken beams ({int(d.sum())} of {len(d)}) at the end of the test")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
