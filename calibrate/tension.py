"""The Brazilian (tensile) check of a UCS calibration: the mean BTS over disorder seeds at a candidate.

On the calibration's UCS specimen, UCS and peak strain depend on the angle threshold only (measured at
the main job's fitted point, 412 spheres, 8 seeds: d log UCS / d log theta_th = 0.84, d log UCS / d log
eps_th = 0.006), so the strain threshold is not identifiable from the UCS test.  The Brazilian test
(``bpmjax.scenes.brazilian``) loads a disc across a diameter; its tensile strength BTS = 2 P_max / (pi D t)
is the target that should determine it.

:func:`brazilian_config` is the Brazilian test that belongs to a UCS calibration config: the same
spheres, bonding, beams, contacts, damping and precision, a disc of the UCS specimen's diameter and half
its diameter thick (ISRM's ratio).  A float32 disc whose slow (quasi-static) platen moves less per step than
float32 resolves its coordinates is run in float64 (:meth:`TensionCheck.base`, :func:`precision_note`): that is
the calibration's disc at the check's speed.  :class:`TensionCheck` runs it at a candidate's physical values, with
the UCS candidate's similarity rules (``bpmjax.scenes.ucs.candidate_params``: every stiffness x lambda =
E_b / E_b,config, dt / sqrt(lambda), platen speed and viscous damping x sqrt(lambda); the run takes the
same steps and BTS is lambda x larger), for each disorder seed (``calibrate.ensemble.seed_model``: seed s
has the Weibull draws of ``[beams] seed = s``), each member the scene's own run
(``bpmjax.scenes.brazilian.run_brazilian``), in a pool of threads (one per core: on CPU separate runs in
threads beat a ``vmap``, ``calibrate.ensemble``).  Each member stops when its own test has failed, as
``bpmjax brazilian`` does, within a step budget derived from the candidate's strain threshold
(:func:`step_budget`); a member that reaches it before its peak has no BTS (``peak_reached`` false, status
"no peak"), as the scene reports a run cut off by its limits.  The metrics are the means over the seeds of each
seed's metric.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Sequence

import numpy as np

import jax

from bpmjax.core import engine
from bpmjax.io.config import record_step_limit
from bpmjax.scenes import brazilian as bz
from bpmjax.scenes import direct_tension as dtn
from bpmjax.scenes.ucs import (N_PLATENS, UCS_SCHEMA, UCSConfig, candidate_params, judge_quasi_static, load_specimen,
                               replace_config, similar_critical_steps)

from .ensemble import add_seed_figures, default_threads, distinct_seeds, run_members, seed_model

#: the UCS config's [specimen] keys the disc is packed with (its file, a UCS cylinder, is not the disc)
SPECIMEN_KEYS = ("r_min", "r_max", "seed", "refill", "gap_tolerance")
#: the [simulation] keys taken from the UCS config (the time step is the disc's own: dt_safety x its critical step)
SIMULATION_KEYS = ("precision", "curve_every", "dt_safety")
#: ISRM (1978): a Brazilian disc is half as thick as its diameter
THICKNESS_RATIO = 0.5
#: the platen speed (m/s) at a beam modulus of REFERENCE_MODULUS (the schema's default E_b); at the config's
#: modulus E_b it is SPEED x sqrt(E_b / REFERENCE_MODULUS), the speed similarity gives, so the test of a physical
#: point does not depend on the modulus the config is written at.  Measured on the calibration's disc (default
#: UCS config: 12 mm x 6 mm, 96 spheres, float32) at the main job's fitted point (E_b 1.08e14 Pa, eps_th
#: 4.46e-3, theta_th 0.0223, Weibull 6), the worst of 8 seeds' quasi-static errors, with the speed there
#: (x sqrt(1.08e14 / 7.3e12) = 3.84): 0.1 (0.384 m/s) 31 % (2 seeds); 0.025 (0.096 m/s) 7.2 % (2 seeds);
#: 0.0125 4.6 %; 0.00625 2.5 % (roughly proportional to the speed).  0.01 gives about 3.7 %, a margin for
#: candidates with lower thresholds (earlier peaks); the 8-seed BTS moved by 0.3 % from 0.0125 to 0.00625.
SPEED = 0.01
REFERENCE_MODULUS = float(UCS_SCHEMA["beams"]["youngs_modulus"][1])  # 7.3e12 Pa
#: the candidate values a check applies (``bpmjax.scenes.ucs.candidate_params``); diameter_ratio is built in
VALUES = ("youngs_modulus", "strain_threshold", "angle_threshold", "weibull_modulus", "diameter_ratio")
#: the members' metrics whose spread over the seeds is reported
SPREAD_METRICS = ("bts_mpa", "peak_force_kn", "peak_displacement_mm")
#: the step budget of a member (:func:`step_budget`): the platen may travel D x max(PEAK_TRAVEL_FACTOR x eps_th,
#: ANGLE_TRAVEL_FACTOR x theta_th), an estimate of the travel at the peak (BTS / E as a strain, times D) for each
#: way a beam breaks (Kun-Herrmann: (eps / eps_th)^2 + theta / theta_th >= 1), with a margin of about 2.
#: Tension: a beam breaks in tension alone at its strain threshold, so the centre's tensile strain at the first
#: break is at most the mean threshold eps_th (disorder: the first break is the weakest beam's); the travel is
#: that strain x D times the disc's ratio of diametral shortening to the centre's strain (the load concentrates
#: under the platens): 4.  Bending: on the calibration's disc the peak is set by the angle threshold (the beams
#: under a platen break on theta / theta_th, in compression).  Measured at the main job's fitted point (96
#: spheres, float64, the check's speed, seed 0; ``benchmarks/bench_calibrate.py --bts-only``): the peak at 0.1020
#: mm of travel (step 335,660) = 0.365 theta_th D = 1.83 eps_th D; with eps_th x 0.5 at 0.1033 mm (step 339,780:
#: the same peak, 3.7 eps_th D, so eps_th alone would not bound it); with theta_th x 0.5 at 0.0563 mm (step
#: 185,060) = 0.403 theta_th D.  So ANGLE_TRAVEL_FACTOR 0.8, twice the larger.  Overestimating costs nothing (a
#: member stops at its peak); a member that still reaches its budget reports no peak, never a BTS.
PEAK_TRAVEL_FACTOR = 4.0
ANGLE_TRAVEL_FACTOR = 0.8


def _first(v) -> float:
    return float(v[0] if isinstance(v, list) else v)


def brazilian_config(ucs_cfg: UCSConfig, overrides: dict | None = None) -> bz.BrazilianConfig:
    """The Brazilian test belonging to UCS calibration config ``ucs_cfg`` (``bpmjax.scenes.ucs.UCSConfig``).

    [specimen]: the UCS specimen's sphere sizes, packing seed, refill and gap tolerance, a disc of diameter
    D = the UCS specimen's diameter and thickness D / 2 (always packed: a UCS specimen file is a cylinder of
    another shape).  [beams], [contacts], [damping]: the UCS config's.  [simulation]: its precision,
    curve_every and dt_safety (the time step is chosen for the disc; a float32 precision may be raised to float64
    by :meth:`TensionCheck.base`).  [platens]: the UCS platens' modulus
    and Poisson ratio, friction the Brazilian scene's default (0.5: a disc on frictionless platens rolls),
    speed ``SPEED`` x sqrt(E_b / ``REFERENCE_MODULUS``) (quasi-static, see ``SPEED``).  [loading]: the UCS
    config's stop_fraction and max_steps, the Brazilian travel limit (a member replaces max_steps by its step
    budget, :func:`step_budget`).  ``overrides`` {section: {key: value}}
    are applied last (a key set to None stays None)."""
    sp, pl = ucs_cfg["specimen"], ucs_cfg["platens"]
    d = float(sp["diameter"])
    sections = {
        "specimen": {**{k: sp[k] for k in SPECIMEN_KEYS}, "diameter": d, "thickness": THICKNESS_RATIO * d},
        "beams": dict(ucs_cfg["beams"]),
        "contacts": dict(ucs_cfg["contacts"]),
        "damping": dict(ucs_cfg["damping"]),
        "simulation": {k: ucs_cfg["simulation"][k] for k in SIMULATION_KEYS},
        "platens": {"youngs_modulus": pl["youngs_modulus"], "poisson": pl["poisson"],
                    "speed": SPEED * math.sqrt(_first(ucs_cfg["beams"]["youngs_modulus"]) / REFERENCE_MODULUS)},
        "loading": {k: ucs_cfg["loading"][k] for k in ("stop_fraction", "max_steps")},
    }
    for s, vals in (overrides or {}).items():
        sections.setdefault(s, {}).update(vals)
    # output_every must be a multiple of curve_every: one frame per 100 points (no frames are written here)
    sections["simulation"].setdefault("output_every", 100 * int(sections["simulation"]["curve_every"]))
    cfg = bz.load_config(overrides={s: {k: v for k, v in d.items() if v is not None} for s, d in sections.items()})
    for s, vals in sections.items():  # None: no disorder ([beams] weibull_modulus), the beam modulus for contacts
        cfg.sections[s].update({k: None for k, v in vals.items() if v is None})
    return dataclasses.replace(cfg, path=f"{ucs_cfg.path} (its Brazilian test)")


def with_params(setup: bz.BrazilianSetup, params) -> bz.BrazilianSetup:
    """The same Brazilian test with a candidate's parameters (``bpmjax.scenes.ucs.candidate_params`` of ``setup``):
    the state at rest re-evaluated for them, the speed theirs, and the critical time steps theirs: similarity
    multiplies every stiffness by lambda = E_b / E_b,setup with the masses unchanged, so every critical step (each
    mechanism's, with its damping reduction: the viscous damping x sqrt(lambda) keeps the damping ratio) is
    divided by sqrt(lambda), as the candidate's dt is; the runner's messages quote dt against it."""
    speed = float(-np.asarray(params.walls.velocity)[1, 2])  # the top platen (wall 1), moving down
    critical = similar_critical_steps(setup.critical_time_step, setup.params, params)
    return dataclasses.replace(setup, params=params, state=engine.init(setup.model, params, setup.state.position),
                               speed=speed, critical_time_step=critical)


def step_budget(setup: bz.BrazilianSetup) -> tuple[int, float]:
    """(steps, travel m): the member's step budget, the steps for the top platen to travel
    D x max(PEAK_TRAVEL_FACTOR x eps_th, ANGLE_TRAVEL_FACTOR x theta_th) (the candidate's strain and angle
    thresholds, the largest of the materials'; D the disc's diameter), at most what one run records
    (``record_step_limit``).  The travel per step does not depend on the candidate's modulus (similarity)."""
    eps = float(np.max(np.asarray(setup.params.strain_threshold)))
    theta = float(np.max(np.asarray(setup.params.angle_threshold)))
    travel = max(PEAK_TRAVEL_FACTOR * eps, ANGLE_TRAVEL_FACTOR * theta) * setup.diameter
    every = setup.curve_every
    return min(setup.steps_to(travel), record_step_limit(0, N_PLATENS) // every * every), travel


def precision_note(setup: bz.BrazilianSetup) -> str | None:
    """Why a float32 check runs its disc in float64 (None: float32 resolves the platen's travel, or float64).

    The check's platen is slow by design (SPEED: quasi-static), and its travel per step, speed x dt, does not
    depend on the candidate (similarity: the speed x sqrt(lambda), dt / sqrt(lambda)); on the calibration's disc
    (12 mm, 96 spheres) it is 3.04e-10 m, 0.65 x the float32 spacing of the coordinates, below the
    ``bpmjax.scenes.brazilian.ROUNDOFF_TRAVEL`` spacings per step that float32 resolves (``roundoff_note``:
    the rounding of the positions heats the disc, and the run stops with "energy growth" within a few steps)."""
    note = bz.roundoff_note(setup)
    return None if note is None else f"float64, since in float32 {note}"


def add_peak_verdict(out: dict, per: list, seeds) -> dict:
    """Into a check's summary ``out``: ``seed_peak_reached`` (each member's summary in ``per`` ended at its stop
    criterion), ``peak_reached`` (every one did) and, where one did not, ``status`` "no peak (seeds [...]): ..." with
    the first such seed's own status.  Returns ``out``."""
    out["seed_peak_reached"] = [bool(p["peak_reached"]) for p in per]
    out["peak_reached"] = all(out["seed_peak_reached"])
    if not out["peak_reached"]:
        late = [s for s, ok in zip(seeds, out["seed_peak_reached"]) if not ok]
        out["status"] = f"no peak (seeds {late}): seed {late[0]}'s {per[out['seed_peak_reached'].index(False)]['status']}"
    return out


def require_x64(why: str):
    """A float64 model needs 64-bit JAX; without it (``jax_enable_x64`` off) the arrays would be float32.  The
    commands (``bpmjax``, ``bpmjax-calibrate``) turn it on; a script must (``jax.config.update("jax_enable_x64",
    True)``).  Raises RuntimeError saying so."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(f"the Brazilian check runs its disc in float64 ({why}), which needs 64-bit JAX: call "
                           f"jax.config.update('jax_enable_x64', True) before the check (bpmjax-calibrate does)")


class TensionCheck:
    """The Brazilian check of UCS calibration config ``ucs_cfg``: the mean BTS over disorder seeds at a candidate.

    ``disc``: the disc specimen (a ``Specimen``, cylinder with its axis along z, as ``bpmjax pack`` writes it),
    or None: packed from :func:`brazilian_config`.  ``threads``: members run at once (default one per core,
    ``calibrate.ensemble.default_threads``); the results do not depend on it."""

    def __init__(self, ucs_cfg: UCSConfig, disc=None, threads: int | None = None):
        self.config = brazilian_config(ucs_cfg)
        self.disc = disc if disc is not None else bz.load_specimen(self.config)
        self.threads = max(1, int(threads or default_threads()))
        self._bases = {}  # (diameter ratio, precision) -> base BrazilianSetup
        if self.config["simulation"]["precision"] == "float64":
            require_x64("the UCS config's precision")
        self.precision_note = None  # why the disc runs in float64 when the config is float32 (precision_note)

    def _build(self, ratio: float, precision: str) -> bz.BrazilianSetup:
        key = (ratio, precision)
        if key not in self._bases:
            cfg = self.config
            sections = {**cfg.sections, "simulation": {**cfg["simulation"], "precision": precision}}
            if ratio != _first(cfg["beams"]["diameter_ratio"]):
                sections["beams"] = {**cfg["beams"], "diameter_ratio": ratio}
            self._bases[key] = bz.build_brazilian(dataclasses.replace(cfg, sections=sections), specimen=self.disc)
        return self._bases[key]

    def base(self, diameter_ratio: float | None = None, speed_factor: float = 1.0) -> bz.BrazilianSetup:
        """The test at the config's parameters, at ``diameter_ratio`` (default the config's) built into the plan
        (it changes the stiffness, so the time step is chosen for it, as ``bpmjax.scenes.ucs.build_ucs`` does);
        built once per diameter ratio and precision.

        Precision: the config's, but a float32 disc whose platen, at ``speed_factor`` x the config's speed, moves
        less than ``bpmjax.scenes.brazilian.ROUNDOFF_TRAVEL`` float32 spacings of its coordinates per step
        (:func:`precision_note`) is run in float64 instead (``self.precision_note`` says why; 64-bit JAX
        required, :func:`require_x64`).  The rule, not "always float64": a float32 disc that resolves its
        platen keeps the cheaper float32.  At the check's own speed (SPEED) the calibration's disc moves 0.65
        spacings per step, and that ratio does not change with a candidate's modulus or thresholds (similarity)
        nor much with the sphere sizes (dt ~ r_min, the spacing ~ D), so the check of a float32 calibration
        runs in float64.  Its cost, measured on that disc (96 spheres; 2-core machine, shared, load 1.5-3.5): the
        step alone (``runner.run``, no callbacks, the fitted point) 3.95 and 3.94 s per 100,000 steps in float32
        against 5.85 and 5.80 s in float64 (x 1.48); a member (the scene's run, a curve point every
        ``curve_every`` = 20 steps: its host work is the same in both), at the fitted thresholds and the config's
        diameter ratio, to its peak at 84,240 steps: 7.80 and 7.13 s in float32 against 9.59 and 11.14 s in
        float64 (x 1.23 and x 1.56, alternating runs); an earlier measurement, 200,000 steps, 64.2 s against
        70.8 s (x 1.10).  Float32 runs there with the energy check off only: with it, it stops at step 4-5.  At
        the fitted point a float64 member ran to its peak, 335,660 steps, in 46.0 s (load 1.3-1.7)."""
        own = _first(self.config["beams"]["diameter_ratio"])
        ratio = own if diameter_ratio is None else float(diameter_ratio)
        precision = self.config["simulation"]["precision"]
        setup = self._build(ratio, precision)
        if precision == "float32":
            note = precision_note(dataclasses.replace(setup, speed=setup.speed * float(speed_factor)))
            if note is not None:
                require_x64(note)
                self.precision_note = note
                setup = self._build(ratio, "float64")
        return setup

    def setup(self, values: dict, speed_factor: float = 1.0) -> bz.BrazilianSetup:
        """The test at the candidate's physical ``values`` {youngs_modulus, strain_threshold, angle_threshold,
        weibull_modulus (with disorder), diameter_ratio (optional)}: the base's parameters by the UCS
        candidate's similarity rules (``bpmjax.scenes.ucs.candidate_params``), the platens at ``speed_factor``
        x the config's speed (at the config's modulus; similarity scales it).  The config's disorder seed."""
        unknown = set(values) - set(VALUES)
        if unknown:
            raise ValueError(f"unknown candidate values {sorted(unknown)}; known: {', '.join(VALUES)}")
        base = self.base(values.get("diameter_ratio"), speed_factor)
        cand = {k: float(values[k]) for k in ("youngs_modulus", "strain_threshold", "angle_threshold") if k in values}
        if base.model.spec.disorder and "weibull_modulus" in values:
            cand["weibull_modulus"] = float(values["weibull_modulus"])
        if speed_factor != 1.0:
            cand["platen_speed"] = base.speed * float(speed_factor)
        return with_params(base, candidate_params(base, cand))

    def member(self, setup: bz.BrazilianSetup, seed: int, max_steps: int | None = None) -> bz.BrazilianResult:
        """One seed's test: ``setup`` with the Weibull draws of disorder seed ``seed``, the scene's own run, to its
        stop criterion or ``max_steps`` (default the derived budget, :func:`step_budget`, with the travel limit
        raised to it where it is shorter, so the budget is what ends a member that has not failed).  A member
        that ends at a limit has no peak: its summary's ``peak_reached`` is false, ``bts_mpa`` NaN and ``status``
        "no peak: ..." (as ``bpmjax brazilian`` reports it)."""
        s = dataclasses.replace(setup, model=seed_model(setup.model, seed)) if setup.model.spec.disorder else setup
        steps, travel = step_budget(s)
        ld = dict(s.config["loading"])
        if max_steps is None:
            ld["max_steps"] = steps
            ld["strain_limit"] = max(float(ld["strain_limit"]), travel / s.diameter)
        else:
            ld["max_steps"] = int(max_steps)
        s = dataclasses.replace(s, config=dataclasses.replace(s.config, sections={**s.config.sections, "loading": ld}))
        return bz.run_brazilian(s, quasi_static="ignore", write_h5=False)

    def run(self, values: dict, seeds: Sequence[int], speed_factor: float = 1.0, max_steps: int | None = None) -> dict:
        """The check at ``values`` (see :meth:`setup`) over disorder ``seeds``: a summary dict.

        ``bts_mpa`` (and every SPREAD_METRICS key): the mean over the seeds of each seed's figure;
        ``seed_metrics`` {metric: [one per seed]}; ``seed_spread`` {metric: standard deviation over the seeds,
        ddof 1; 0 for one seed}; ``quasi_static`` (every seed quasi-static by the scene's check),
        ``quasi_static_error`` (the worst seed's), ``status``; ``steps`` (the longest member's; ``seed_steps``
        each one's), ``wall_seconds`` (the whole check); the first seed's disc figures (``n_particles``,
        ``n_beams``, ``diameter_m``, ``thickness_m``, ``dt_s``) and the platen ``speed_m_s``; ``precision``
        (the disc's) and ``precision_note`` (why float64, or None); ``step_budget`` and ``budget_travel_mm``
        (:func:`step_budget`; ``max_steps`` replaces the budget).

        ``peak_reached``: every member ended at its stop criterion (``seed_peak_reached`` each one's).  A member
        that ended at its step or travel limit has no BTS: then ``bts_mpa``, ``peak_force_kn`` and
        ``peak_displacement_mm`` are NaN (a mean over the seeds with one missing is not the check's figure) and
        ``status`` is "no peak: ..." naming the seeds and the first one's limit."""
        seeds = distinct_seeds(seeds)
        setup = self.setup(values, speed_factor)
        if not setup.model.spec.disorder and len(seeds) > 1:
            raise ValueError("several seeds need disorder: set [beams] weibull_modulus in the UCS config")
        t0 = time.perf_counter()
        members = run_members(lambda k: self.member(setup, seeds[k], max_steps), len(seeds), self.threads)
        wall = time.perf_counter() - t0
        per = [m.summary for m in members]
        first = per[0]
        out = {k: first[k] for k in ("n_particles", "n_beams", "diameter_m", "thickness_m", "dt_s")}
        out["speed_m_s"] = setup.speed
        out["values"] = {k: float(v) for k, v in values.items()}
        out["speed_factor"] = float(speed_factor)
        out["seeds"] = seeds
        add_seed_figures(out, per, SPREAD_METRICS)
        judge_quasi_static(out, "Brazilian check (the worst seed): top and bottom platen forces", setup.speed, "ignore")
        out["seed_steps"] = [int(p["steps"]) for p in per]
        out["steps"] = max(out["seed_steps"])
        out["step_budget"], travel = step_budget(setup)
        out["budget_travel_mm"] = travel * 1e3
        out["precision"] = str(np.dtype(setup.model.spec.dtype))
        out["precision_note"] = self.precision_note if out["precision"] != self.config["simulation"]["precision"] else None
        add_peak_verdict(out, per, seeds)
        out["wall_seconds"] = wall
        out["units"] = ("bts_mpa MPa (2 P_max / (pi D t)), forces kN, displacements mm, lengths m, dt_s and "
                        "wall_seconds s, speed_m_s m/s; metrics: means over the seeds of each seed's metric; "
                        "seed_spread: their standard deviation over the seeds (ddof 1), in each metric's unit")
        return out


#: the direct tension check's grip speed (m/s) at REFERENCE_MODULUS; at a candidate's modulus E_b it is
#: DIRECT_SPEED x sqrt(E_b / REFERENCE_MODULUS) (similarity, as SPEED).  Measured on the calibration's specimen (412
#: spheres) at the recovery's truth (eps_th 2.04e-3, theta_th 0.034, diameter ratio 1/6, float64, seed 0): 0.05 m/s
#: gives a quasi-static error of 0.57 % and the strength 109.50 MPa, against 109.40 MPa in float32
DIRECT_SPEED = 0.05
#: the members' metrics of the direct tension check whose spread over the seeds is reported
DIRECT_METRICS = ("direct_tension_mpa", "peak_strain", "young_secant_gpa")


class DirectTensionCheck:
    """The direct tension check of UCS calibration config ``ucs_cfg``: the mean direct tensile strength over disorder
    seeds at a candidate (``bpmjax.scenes.direct_tension``: the UCS specimen itself, ``specimen`` or the config's,
    pulled by its gripped ends), with the same interface as :class:`TensionCheck` (``run(values, seeds)``).

    Where the Brazilian disc of the calibration's particle size crushes under its platens on the bending term (it
    sees the angle threshold only), this test stretches every beam: at the recovery's truth (8 seeds) d log T / d log
    eps_th = 0.975 and d log T / d log theta_th = 0.125 (docs/tension.md).  Each candidate is the scene's own build at the
    candidate's values (the config's [beams] replaced: its time step is chosen for it), the grips at DIRECT_SPEED x
    sqrt(E_b / REFERENCE_MODULUS), the config's precision; each seed has the Weibull draws of ``[beams] seed = s``
    (``calibrate.ensemble.seed_model``), in a pool of threads (``threads``, default one per core)."""

    def __init__(self, ucs_cfg: UCSConfig, specimen=None, threads: int | None = None):
        self.config = ucs_cfg
        self.specimen = specimen if specimen is not None else load_specimen(ucs_cfg)
        self.threads = max(1, int(threads or default_threads()))
        self.precision_note = None  # the interface of TensionCheck: this check runs in the config's precision

    def setup(self, values: dict, speed_factor: float = 1.0) -> dtn.TensionSetup:
        """The test at the candidate's physical ``values`` (see :meth:`TensionCheck.setup`), the grips at
        ``speed_factor`` x DIRECT_SPEED x sqrt(E_b / REFERENCE_MODULUS)."""
        unknown = set(values) - set(VALUES)
        if unknown:
            raise ValueError(f"unknown candidate values {sorted(unknown)}; known: {', '.join(VALUES)}")
        beams = {k: float(values[k]) for k in VALUES if k in values}
        if self.config["beams"]["weibull_modulus"] is None:
            beams.pop("weibull_modulus", None)
        modulus = beams.get("youngs_modulus", _first(self.config["beams"]["youngs_modulus"]))
        speed = DIRECT_SPEED * math.sqrt(modulus / REFERENCE_MODULUS) * float(speed_factor)
        cfg = replace_config(self.config, {"beams": beams, "platens": {"speed": speed}})
        return dtn.build_tension(cfg, specimen=self.specimen)

    def member(self, setup: dtn.TensionSetup, seed: int) -> dtn.TensionResult:
        """One seed's test: ``setup`` with the Weibull draws of disorder seed ``seed``, the scene's own run."""
        s = dataclasses.replace(setup, model=seed_model(setup.model, seed)) if setup.model.spec.disorder else setup
        return dtn.run_tension(s, quasi_static="ignore")

    def run(self, values: dict, seeds: Sequence[int], speed_factor: float = 1.0) -> dict:
        """The check at ``values`` over disorder ``seeds``: a summary dict with ``direct_tension_mpa`` (and every
        DIRECT_METRICS key) the mean over the seeds of each seed's figure, ``seed_metrics``, ``seed_spread``,
        ``quasi_static`` and ``quasi_static_error`` (the worst seed's), ``peak_reached`` (every member ended at its stop
        criterion; else the means are NaN and ``status`` says "no peak"), ``steps``, ``wall_seconds``, ``speed_m_s``,
        ``precision``, ``units``."""
        seeds = distinct_seeds(seeds)
        setup = self.setup(values, speed_factor)
        if not setup.model.spec.disorder and len(seeds) > 1:
            raise ValueError("several seeds need disorder: set [beams] weibull_modulus in the UCS config")
        t0 = time.perf_counter()
        members = run_members(lambda k: self.member(setup, seeds[k]), len(seeds), self.threads)
        per = [m.summary for m in members]
        out = {k: per[0][k] for k in ("n_particles", "n_beams", "diameter_m", "height_m", "dt_s")}
        out.update(speed_m_s=setup.speed, values={k: float(v) for k, v in values.items()}, speed_factor=float(speed_factor),
                   seeds=seeds)
        add_seed_figures(out, per, DIRECT_METRICS)
        judge_quasi_static(out, "direct tension check (the worst seed): top and bottom grip loads", setup.speed, "ignore")
        out["seed_steps"] = [int(p["steps"]) for p in per]
        out["steps"] = max(out["seed_steps"])
        out["precision"] = str(np.dtype(setup.model.spec.dtype))
        out["precision_note"] = None
        add_peak_verdict(out, per, seeds)
        out["wall_seconds"] = time.perf_counter() - t0
        out["units"] = ("direct_tension_mpa MPa, peak_strain the grips' separation growth / H0, young_secant_gpa GPa, "
                        "lengths m, dt_s and wall_seconds s, speed_m_s m/s; metrics: means over the seeds of each "
                        "seed's metric; seed_spread: their standard deviation over the seeds (ddof 1)")
        return out
