"""The direct (uniaxial) tension test: the UCS specimen pulled apart by its gripped ends.

The test that determines the beams' strain threshold.  On the calibration's particle size the UCS test and
the Brazilian disc both fail on the bending term of the breakage measure (the disc crushes under a platen;
docs/brazilian.md), so neither sees eps_th; here every beam is stretched, and the strength follows eps_th.
Measured at the recovery's truth on the calibration's 412-sphere cylinder (float32, 8 seeds; docs/tension.md):
d log T / d log eps_th = 0.975 and d log T / d log theta_th = 0.125, against 0.015 and 0.96 for BTS.

A scene is a plan and one measurement.  The plan (:func:`tension_plan`): the UCS config's specimen (a
cylinder with its axis along z, the same file ``bpmjax ucs`` tests) and bonding; the particles whose centre
lies within ``GRIP_DEPTH`` largest radii of an end face are its grips, as a specimen glued into steel caps:
the bottom grip held fixed (no translation, no rotation), the top one moved up along the axis at ``[platens]
speed`` without rotating.  No contact law is compiled: in tension nothing touches that is not bonded until the
specimen has failed, and the run stops then (``[contacts]`` is not used).

The measurement (:func:`curve_point`): for every chunk of ``curve_every`` steps, the means over the chunk of
the axial loads the beams put on each grip (tension positive, N), the grips' separation and the broken beams
at the chunk's end.  The axial stress is the mean of the two grips' loads over the specimen's cross-section
A0 = pi D^2 / 4, and the axial strain the separation's growth over the specimen's height H0 (as the UCS scene's
platen strain).  The direct tensile strength ``direct_tension_mpa`` is the largest stress of the run.

Quasi-statics and the stop are the Brazilian scene's (``bpmjax.scenes.brazilian.loading_window``,
``quasi_static_error``; ``bpmjax.scenes.ucs.softened``): the top and bottom loads compared over the pre-peak
points between 10 % and 90 % of the peak, before crack initiation; the run ends once beams have broken and the
stress has fallen below ``[loading] stop_fraction`` x the peak, or at ``[loading] strain_limit`` x H0 of travel or
``max_steps``, and a run that ends at a limit has no peak (``peak_reached`` false, no strength).

Outputs (:func:`write_outputs`): curve.csv, summary.json (strict JSON) and curve.png (docs/tension.md).
"""
from __future__ import annotations

import dataclasses
import os
import sys
import warnings
from typing import Any, NamedTuple

import numpy as np

from bpmjax.core.build import Group
from bpmjax.host import runner
from bpmjax.io.config import SceneError
from bpmjax.io.jsonfile import write_json
from bpmjax.io.output import prepare_out_dir
from bpmjax.io.plots import save_figure, subplots
from bpmjax.scenes.brazilian import RUN_ENDS, loading_window, quasi_static_error
from bpmjax.scenes.plan import Plan, build
from bpmjax.scenes.ucs import (PeakWatch, QuasiStaticError, UCSConfig, judge_quasi_static, load_config, load_specimen,
                               resolution_warning, specimen_size, write_curve)

#: the command's exit code of a test that did not reach its goal (as ``bpmjax ucs``): not quasi-static, or no peak
EXIT_NOT_QUASI_STATIC = 4
#: a grip holds the particles whose centre lies within this many largest radii of its end face: the end layer
#: (a sphere of the largest size touching the face has its centre at 1; 2 takes the spheres that lean on it, so
#: that no free sphere of the end layer is pulled out alone by one beam)
GRIP_DEPTH = 2.0
OUTPUTS = ("curve.csv", "summary.json", "curve.png")
CURVE_COLUMNS = ["axial_strain", "axial_stress_MPa", "stress_top_MPa", "stress_bottom_MPa", "broken_beams"]


@dataclasses.dataclass
class TensionSetup:
    """A ready direct tension test: model, parameters, initial state and the specimen's geometry (SI)."""

    model: Any
    params: Any
    state: Any
    height: float  # H0, m
    diameter: float  # D, m
    area: float  # A0 = pi D^2 / 4, m^2
    speed: float  # m/s, the top grip, upwards
    grips: tuple  # (bottom, top) particle indices
    separation: float  # m, the grips' centroids' distance along z at rest
    critical_time_step: dict
    config: UCSConfig
    n_beams: int

    @property
    def curve_every(self) -> int:
        """Steps per curve point ([simulation] curve_every)."""
        return int(self.config["simulation"]["curve_every"])

    def steps_to(self, travel: float) -> int:
        """Steps for the top grip to travel ``travel`` m, rounded up to whole curve points."""
        n = int(np.ceil(travel / (self.speed * float(self.params.dt)) - 1e-9))
        return int(np.ceil(n / self.curve_every) * self.curve_every)


def grips(positions, radii, depth: float = GRIP_DEPTH) -> tuple:
    """(bottom, top): the indices of the particles whose centre lies within ``depth`` largest radii of the
    specimen's lowest and highest surface (its axis along z)."""
    x = np.asarray(positions, np.float64)
    r = np.asarray(radii, np.float64)
    reach = depth * float(np.max(r))
    low, high = float(np.min(x[:, 2] - r)), float(np.max(x[:, 2] + r))
    return np.nonzero(x[:, 2] - low < reach)[0], np.nonzero(high - x[:, 2] < reach)[0]


def tension_plan(cfg: UCSConfig, specimen):
    """The test's plan and its geometry: the UCS config's specimen and bonding (``[beams]``, ``[damping]``,
    ``[simulation]``), centred on the origin, with the two grips (``grips``) as particle groups; no walls, no
    contact law."""
    x = np.asarray(specimen.positions, np.float64)
    r = np.asarray(specimen.radii, np.float64)
    diameter, height = specimen_size(specimen)
    bottom, top = grips(x, r)
    if len(bottom) == 0 or len(top) == 0 or np.intersect1d(bottom, top).size:
        raise SceneError(f"{cfg.path}: the specimen is too short for two grips of {GRIP_DEPTH:g} largest radii each "
                         f"(height {height * 1e3:.3g} mm); pack a longer cylinder")
    speed = float(cfg["platens"]["speed"])
    groups = [Group("bottom grip", bottom, fixed=True),
              Group("top grip", top, velocity=[0.0, 0.0, speed], angular_velocity=[0.0, 0.0, 0.0])]
    # centred on the origin: the coordinates' rounding is then the finest the precision gives (a float32 grip at
    # z = 24 mm moving 2.8e-9 m per step, 1.5 spacings of its coordinate, moved 1.32 x too far: measured)
    x = x - 0.5 * ((x - r[:, None]).min(0) + (x + r[:, None]).max(0))
    layer = np.asarray(specimen.layer)
    plan = Plan(positions=x, radii=r, material=layer, beam_pairs=np.asarray(specimen.beam_pairs), beams=cfg["beams"],
                damping=cfg["damping"], simulation=cfg["simulation"], density=2650.0, groups=groups,
                n_materials=1 + int(np.max(layer)) if len(r) else 1, source=cfg.path)
    return plan, dict(height=height, diameter=diameter, area=np.pi * diameter**2 / 4.0, speed=speed,
                      grips=(bottom, top))


def build_tension(cfg: UCSConfig, specimen=None, specimen_path: str | None = None,
                  progress: bool = False) -> TensionSetup:
    """The one road from a UCS config (the same file ``bpmjax ucs`` reads) to a ready direct tension test."""
    spec_ = specimen if specimen is not None else load_specimen(cfg, specimen_path, progress)
    message = resolution_warning(cfg, spec_)
    if message is not None:
        warnings.warn(message, stacklevel=2)
    plan, geo = tension_plan(cfg, spec_)
    b = build(plan)
    z = np.asarray(plan.positions, np.float64)[:, 2]
    separation = float(np.mean(z[geo["grips"][1]]) - np.mean(z[geo["grips"][0]]))
    return TensionSetup(b.model, b.params, b.state, critical_time_step=b.critical_time_step, config=cfg,
                        n_beams=len(np.asarray(spec_.beam_pairs)), separation=separation, **geo)


class CurvePoint(NamedTuple):
    """One point of the record (SI): the means over a chunk of ``curve_every`` steps."""

    travel: float  # m, the chunk's mean of the grips' separation (their centroids' distance along z) less its start
    force_top: float  # N, the beams' axial pull on the top grip, tension positive
    force_bottom: float  # N, on the bottom grip
    broken: float  # broken beams at the chunk's end


def curve_point(setup: TensionSetup, meas, state=None) -> CurvePoint:
    """The measurement of one chunk (``meas``: its stacked ``Measure``), float64 on the host.  The beams pull the
    top grip down (its load's z component negative in tension) and the bottom grip up.  The travel is the grips'
    measured separation, not speed x time: the positions' rounding can move a grip by another amount than
    speed x dt per step (in float32, whole spacings of its coordinate)."""
    force = np.asarray(meas.group_force, np.float64)  # (steps, 2 groups, 3)
    z = np.asarray(meas.group_position, np.float64)[:, :, 2]
    return CurvePoint(float(np.mean(z[:, 1] - z[:, 0])) - setup.separation, float(-np.mean(force[:, 1, 2])),
                      float(np.mean(force[:, 0, 2])), float(np.asarray(meas.broken)[-1]))


def curve_columns(setup: TensionSetup, points: list) -> dict:
    """The curve's columns (CURVE_COLUMNS: strain, MPa) from curve points."""
    p = np.asarray(points, np.float64).reshape(-1, len(CurvePoint._fields))
    top, bottom = p[:, 1] / setup.area / 1e6, p[:, 2] / setup.area / 1e6
    return {"axial_strain": p[:, 0] / setup.height, "axial_stress_MPa": 0.5 * (top + bottom), "stress_top_MPa": top,
            "stress_bottom_MPa": bottom, "broken_beams": p[:, 3]}


@dataclasses.dataclass
class TensionResult:
    curve: dict  # column -> array (CURVE_COLUMNS)
    summary: dict
    setup: TensionSetup
    final_state: Any
    steps: int
    wall_seconds: float


def secant_modulus(strain, stress, peak_index: int) -> float:
    """GPa: the secant from the origin to the first point at or above half the peak stress (``stress`` in MPa, the
    curve up to ``peak_index``), NaN without such a point."""
    s = np.asarray(stress, float)[: peak_index + 1]
    e = np.asarray(strain, float)[: peak_index + 1]
    k = np.nonzero(s >= 0.5 * s[-1])[0] if len(s) else []
    if not len(k) or e[k[0]] <= 0:
        return float("nan")
    return float(s[k[0]] / e[k[0]] / 1e3)


def summarize(setup: TensionSetup, curve: dict, steps: int, wall_seconds: float, end: str = "stop criterion") -> dict:
    """summary.json content: the strength in MPa, strains as fractions, the modulus in GPa, lengths in m.  A run that
    ended at a limit ("step limit", "travel limit") has no peak: ``direct_tension_mpa``, ``peak_strain`` and
    ``young_secant_gpa`` are NaN (null in the file); ``largest_stress_mpa`` is the curve's largest stress either way."""
    if end not in RUN_ENDS:
        raise ValueError(f"end must be one of {', '.join(RUN_ENDS)}, got {end!r}")
    stress = np.asarray(curve["axial_stress_MPa"], float)
    strain = np.asarray(curve["axial_strain"], float)
    broken = np.asarray(curve["broken_beams"], float)
    nan = float("nan")
    n = len(stress)
    k = int(np.nanargmax(stress)) if n else 0
    reached = end == RUN_ENDS[0] and n > 0
    window = loading_window(stress, broken, k)
    return {
        "direct_tension_mpa": float(stress[k]) if reached else nan,
        "peak_strain": float(strain[k]) if reached else nan,
        "young_secant_gpa": secant_modulus(strain, stress, k) if reached else nan,
        "peak_reached": reached,
        "end": end,
        "largest_stress_mpa": float(stress[k]) if n else nan,
        "largest_strain": float(strain[k]) if n else nan,
        "broken_at_peak": float(broken[k]) if n else nan,
        "broken_fraction": float(broken[-1]) / max(setup.n_beams, 1) if n else nan,
        "diameter_m": setup.diameter,
        "height_m": setup.height,
        "grip_particles": [int(len(g)) for g in setup.grips],
        "n_particles": setup.model.spec.n_particles,
        "n_beams": setup.n_beams,
        "steps": steps,
        "dt_s": float(setup.params.dt),
        "speed_m_s": setup.speed,
        "wall_seconds": wall_seconds,
        "quasi_static_error": quasi_static_error(curve["stress_top_MPa"], curve["stress_bottom_MPa"], window),
        "parameters": {sec: dict(vals) for sec, vals in setup.config.sections.items()},
        "units": ("direct_tension_mpa and largest_stress_mpa MPa (the mean of the two grips' axial loads over pi D^2 / 4 "
                  "at the largest; null when the run ended at a limit before the peak: peak_reached false, see end), "
                  "peak_strain and largest_strain the grips' separation growth / H0, young_secant_gpa GPa (secant to half the "
                  "peak), diameter_m and height_m m, dt_s and wall_seconds s, speed_m_s m/s; quasi_static_error and "
                  "broken_fraction fractions"),
    }


def no_peak_status(setup: TensionSetup, summary: dict) -> str:
    """The status of a run that ended at a limit (``summary["end"]``) before its stress fell from a peak."""
    ld = setup.config["loading"]
    key = "max_steps" if summary["end"] == "step limit" else "strain_limit"
    limit = f"{ld['max_steps']} steps" if key == "max_steps" else f"{ld['strain_limit']:g} x H0"
    return (f"no peak: the run ended at its {summary['end']} ([loading] {key} = {limit}: {summary['steps']} steps) "
            f"before the stress fell from a peak; the largest stress, {summary['largest_stress_mpa']:.4g} MPa at "
            f"strain {summary['largest_strain']:.4g}, is where the run was cut off, not a strength; raise [loading] {key}")


def run_tension(setup: TensionSetup, out_dir: str | None = None, progress: bool = False,
                quasi_static: str = "warn") -> TensionResult:
    """Pull the specimen to the stop criterion; write the outputs when ``out_dir`` is given.  ``quasi_static``:
    "warn", "raise" (``QuasiStaticError`` after the outputs are written, as the command does) or "ignore"."""
    if quasi_static not in ("warn", "raise", "ignore"):
        raise ValueError(f'quasi_static must be "warn", "raise" or "ignore", got {quasi_static!r}')
    ld = setup.config["loading"]
    every = setup.curve_every
    travel_steps = setup.steps_to(ld["strain_limit"] * setup.height)
    max_steps = min(travel_steps, int(np.ceil(ld["max_steps"] / every) * every))
    points: list[CurvePoint] = []
    peak = PeakWatch(ld["stop_fraction"])  # force (N), travel (m)

    def on_chunk(s, meas):
        p = curve_point(setup, meas)
        points.append(p)
        force = peak.see(0.5 * (p.force_top + p.force_bottom), p.travel)
        return (f"strain={p.travel / setup.height:.3e} stress={force / setup.area / 1e6:.2f} MPa "
                f"peak={peak.value / setup.area / 1e6:.2f} MPa broken={int(p.broken)}")

    def until(s, meas):
        p = points[-1]
        return peak.failed(0.5 * (p.force_top + p.force_bottom), p.travel, p.broken)

    res = runner.run(setup.model, setup.params, setup.state, max_steps, every, on_chunk=on_chunk, until=until,
                     progress=progress, keep_frames=False, description="direct tension",
                     critical_time_step=setup.critical_time_step["critical"])
    curve = curve_columns(setup, points)
    end = RUN_ENDS[0] if peak.fired else ("travel limit" if res.steps >= travel_steps else "step limit")
    summary = summarize(setup, curve, res.steps, res.wall_seconds, end=end)
    message = judge_quasi_static(summary, "direct tension: top and bottom grip loads", setup.speed, quasi_static)
    if not summary["peak_reached"]:
        summary["status"] = no_peak_status(setup, summary)
    result = TensionResult(curve, summary, setup, res.state, res.steps, res.wall_seconds)
    if out_dir is not None:
        write_outputs(result, out_dir)
    if message is not None and quasi_static == "raise":
        raise QuasiStaticError(message, result)
    return result


def write_outputs(result: TensionResult, out_dir: str):
    """curve.csv, summary.json (strict JSON: a figure not defined is null) and curve.png."""
    write_curve(result.curve, out_dir, CURVE_COLUMNS)
    write_json(os.path.join(out_dir, "summary.json"), result.summary)
    try:
        plot_curve(result, os.path.join(out_dir, "curve.png"))
    except ImportError:  # matplotlib is an optional extra
        pass


def plot_curve(result: TensionResult, path: str):
    """curve.png: the axial stress (and each grip's) against the strain; the broken beams."""
    c, s = result.curve, result.summary
    e = c["axial_strain"] * 1e3
    fig, ax = subplots(1, 2, figsize=(11, 4.4))
    a = ax[0]
    a.plot(e, c["axial_stress_MPa"], color="C0", label="mean of the two grips")
    a.plot(e, c["stress_top_MPa"], lw=0.5, alpha=0.6, color="C4", label="top / bottom grip")
    a.plot(e, c["stress_bottom_MPa"], lw=0.5, alpha=0.6, color="C4")
    if s["peak_reached"]:
        a.plot([s["peak_strain"] * 1e3], [s["direct_tension_mpa"]], "o", color="k", ms=4)
        a.annotate(f"T = {s['direct_tension_mpa']:.2f} MPa", (s["peak_strain"] * 1e3, s["direct_tension_mpa"]),
                   textcoords="offset points", xytext=(-6, 6), ha="right")
    a.set_xlabel("axial strain: the grips' separation growth / H0 (1e-3)")
    a.set_ylabel("axial tensile stress (MPa)")
    a.set_ylim(0.0, 1.15 * float(np.nanmax(c["axial_stress_MPa"], initial=0.0)) or 1.0)
    a.legend(fontsize=7, loc="lower right")
    a = ax[1]
    a.plot(e, c["broken_beams"], color="C1")
    a.set_xlabel("axial strain (1e-3)")
    a.set_ylabel(f"broken beams (of {s['n_beams']})")
    qs = s["quasi_static_error"]
    qs_text = "n/a" if qs is None or not np.isfinite(qs) else f"{qs * 100:.1f} %"
    fig.suptitle(f"direct tension: {s['diameter_m'] * 1e3:.1f} mm x {s['height_m'] * 1e3:.1f} mm, {s['n_particles']} "
                 f"particles, {s['n_beams']} beams, quasi-static error {qs_text}, status: "
                 f"{s.get('status', 'complete').split(':')[0]}", fontsize=10)
    save_figure(fig, path)


def run_command(args) -> int:
    """``bpmjax direct-tension``: 0 done, 4 goal not reached (outputs written): not quasi-static (``--allow-dynamic``
    accepts it), or no peak.  Bad input raises ``InputError`` (the caller prints one line and exits with code 2)."""
    prepare_out_dir(args.out, overwrite=args.overwrite, outputs=OUTPUTS)
    cfg = load_config(args.config)
    quiet = bool(getattr(args, "quiet", False))
    setup = build_tension(cfg, specimen_path=args.specimen, progress=not quiet)
    print(f"direct tension: {setup.model.spec.n_particles} particles, {setup.n_beams} beams, cylinder "
          f"{setup.diameter * 1e3:.1f} mm x {setup.height * 1e3:.1f} mm, grips of {len(setup.grips[0])} and "
          f"{len(setup.grips[1])} particles, grip speed {setup.speed:g} m/s, dt = {float(setup.params.dt):.3g} s, "
          f"{cfg['simulation']['precision']}")
    failed = None
    try:
        res = run_tension(setup, out_dir=args.out, progress=not quiet,
                          quasi_static="warn" if args.allow_dynamic else "raise")
    except QuasiStaticError as err:
        failed, res = err, err.result
    s = res.summary
    qs = s["quasi_static_error"]
    head = (f"direct tensile strength = {s['direct_tension_mpa']:.3f} MPa at strain {s['peak_strain']:.4g}, secant "
            f"modulus {s['young_secant_gpa']:.2f} GPa" if s["peak_reached"] else
            f"no strength (no peak: largest stress {s['largest_stress_mpa']:.4g} MPa at the {s['end']})")
    print(f"{head}, broken beams = {s['broken_fraction'] * 100:.1f} %, quasi-static error = "
          f"{'n/a' if not np.isfinite(qs) else f'{qs * 100:.1f} %'}, {s['steps']} steps in {s['wall_seconds']:.1f} s")
    print(f"wrote {args.out}/{', '.join(OUTPUTS)}")
    if failed is not None:
        print(f"bpmjax: error: {failed} (the outputs are written, status 'not quasi-static'; pass --allow-dynamic to "
              f"accept a dynamic test)", file=sys.stderr)
    if not s["peak_reached"]:
        print(f"bpmjax: error: {s['status']} (the outputs are written)", file=sys.stderr)
    return EXIT_NOT_QUASI_STATIC if failed is not None or not s["peak_reached"] else 0
