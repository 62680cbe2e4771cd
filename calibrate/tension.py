"""The Brazilian (tensile) check of a UCS calibration: the mean BTS over disorder seeds at a candidate.

On the calibration's UCS specimen, UCS and peak strain depend on the angle threshold only (measured at
the main job's fitted point, 412 spheres, 8 seeds: d log UCS / d log theta_th = 0.84, d log UCS / d log
eps_th = 0.006), so the strain threshold is not identifiable from the UCS test.  The Brazilian test
(``bpmjax.scenes.brazilian``) loads a disc across a diameter; its tensile strength BTS = 2 P_max / (pi D t)
is the target that should determine it.

:func:`brazilian_config` is the Brazilian test that belongs to a UCS calibration config: the same
spheres, bonding, beams, contacts, damping and precision, a disc of the UCS specimen's diameter and half
its diameter thick (ISRM's ratio).  :class:`TensionCheck` runs it at a candidate's physical values, with
the UCS candidate's similarity rules (``bpmjax.scenes.ucs.candidate_params``: every stiffness x lambda =
E_b / E_b,config, dt / sqrt(lambda), platen speed and viscous damping x sqrt(lambda); the run takes the
same steps and BTS is lambda x larger), for each disorder seed (``calibrate.ensemble.seed_model``: seed s
has the Weibull draws of ``[beams] seed = s``), each member the scene's own run
(``bpmjax.scenes.brazilian.run_brazilian``), in a pool of threads (one per core: on CPU separate runs in
threads beat a ``vmap``, ``calibrate.ensemble``).  Each member stops when its own test has failed, as
``bpmjax brazilian`` does; the metrics are the means over the seeds of each seed's metric.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Sequence

import numpy as np

from bpmjax.core import engine
from bpmjax.scenes import brazilian as bz
from bpmjax.scenes.ucs import UCS_SCHEMA, UCSConfig, candidate_params, judge_quasi_static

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


def _first(v) -> float:
    return float(v[0] if isinstance(v, list) else v)


def brazilian_config(ucs_cfg: UCSConfig, overrides: dict | None = None) -> bz.BrazilianConfig:
    """The Brazilian test belonging to UCS calibration config ``ucs_cfg`` (``bpmjax.scenes.ucs.UCSConfig``).

    [specimen]: the UCS specimen's sphere sizes, packing seed, refill and gap tolerance, a disc of diameter
    D = the UCS specimen's diameter and thickness D / 2 (always packed: a UCS specimen file is a cylinder of
    another shape).  [beams], [contacts], [damping]: the UCS config's.  [simulation]: its precision,
    curve_every and dt_safety (the time step is chosen for the disc).  [platens]: the UCS platens' modulus
    and Poisson ratio, friction the Brazilian scene's default (0.5: a disc on frictionless platens rolls),
    speed ``SPEED`` x sqrt(E_b / ``REFERENCE_MODULUS``) (quasi-static, see ``SPEED``).  [loading]: the UCS
    config's stop_fraction and max_steps, the Brazilian travel limit.  ``overrides`` {section: {key: value}}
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
    """The same Brazilian test with other parameters: the state at rest re-evaluated for them, the speed theirs."""
    speed = float(-np.asarray(params.walls.velocity)[1, 2])  # the top platen (wall 1), moving down
    return dataclasses.replace(setup, params=params, state=engine.init(setup.model, params, setup.state.position),
                               speed=speed)


class TensionCheck:
    """The Brazilian check of UCS calibration config ``ucs_cfg``: the mean BTS over disorder seeds at a candidate.

    ``disc``: the disc specimen (a ``Specimen``, cylinder with its axis along z, as ``bpmjax pack`` writes it),
    or None: packed from :func:`brazilian_config`.  ``threads``: members run at once (default one per core,
    ``calibrate.ensemble.default_threads``); the results do not depend on it."""

    def __init__(self, ucs_cfg: UCSConfig, disc=None, threads: int | None = None):
        self.config = brazilian_config(ucs_cfg)
        self.disc = disc if disc is not None else bz.load_specimen(self.config)
        self.threads = max(1, int(threads or default_threads()))
        self._bases = {}  # diameter ratio -> base BrazilianSetup

    def base(self, diameter_ratio: float | None = None) -> bz.BrazilianSetup:
        """The test at the config's parameters, at ``diameter_ratio`` (default the config's) built into the plan
        (it changes the stiffness, so the time step is chosen for it, as ``bpmjax.scenes.ucs.build_ucs`` does);
        built once per diameter ratio."""
        own = _first(self.config["beams"]["diameter_ratio"])
        key = own if diameter_ratio is None else float(diameter_ratio)
        if key not in self._bases:
            cfg = self.config
            if key != own:
                cfg = dataclasses.replace(cfg, sections={**cfg.sections, "beams": {**cfg["beams"], "diameter_ratio": key}})
            self._bases[key] = bz.build_brazilian(cfg, specimen=self.disc)
        return self._bases[key]

    def setup(self, values: dict, speed_factor: float = 1.0) -> bz.BrazilianSetup:
        """The test at the candidate's physical ``values`` {youngs_modulus, strain_threshold, angle_threshold,
        weibull_modulus (with disorder), diameter_ratio (optional)}: the base's parameters by the UCS
        candidate's similarity rules (``bpmjax.scenes.ucs.candidate_params``), the platens at ``speed_factor``
        x the config's speed (at the config's modulus; similarity scales it).  The config's disorder seed."""
        unknown = set(values) - set(VALUES)
        if unknown:
            raise ValueError(f"unknown candidate values {sorted(unknown)}; known: {', '.join(VALUES)}")
        base = self.base(values.get("diameter_ratio"))
        cand = {k: float(values[k]) for k in ("youngs_modulus", "strain_threshold", "angle_threshold") if k in values}
        if base.model.spec.disorder and "weibull_modulus" in values:
            cand["weibull_modulus"] = float(values["weibull_modulus"])
        if speed_factor != 1.0:
            cand["platen_speed"] = base.speed * float(speed_factor)
        return with_params(base, candidate_params(base, cand))

    def member(self, setup: bz.BrazilianSetup, seed: int) -> bz.BrazilianResult:
        """One seed's test: ``setup`` with the Weibull draws of disorder seed ``seed``, the scene's own run."""
        s = dataclasses.replace(setup, model=seed_model(setup.model, seed)) if setup.model.spec.disorder else setup
        return bz.run_brazilian(s, quasi_static="ignore", write_h5=False)

    def run(self, values: dict, seeds: Sequence[int], speed_factor: float = 1.0) -> dict:
        """The check at ``values`` (see :meth:`setup`) over disorder ``seeds``: a summary dict.

        ``bts_mpa`` (and every SPREAD_METRICS key): the mean over the seeds of each seed's figure;
        ``seed_metrics`` {metric: [one per seed]}; ``seed_spread`` {metric: standard deviation over the seeds,
        ddof 1; 0 for one seed}; ``quasi_static`` (every seed quasi-static by the scene's check),
        ``quasi_static_error`` (the worst seed's), ``status``; ``steps`` (the longest member's; ``seed_steps``
        each one's), ``wall_seconds`` (the whole check); the first seed's disc figures (``n_particles``,
        ``n_beams``, ``diameter_m``, ``thickness_m``, ``dt_s``) and the platen ``speed_m_s``."""
        seeds = distinct_seeds(seeds)
        setup = self.setup(values, speed_factor)
        if not setup.model.spec.disorder and len(seeds) > 1:
            raise ValueError("several seeds need disorder: set [beams] weibull_modulus in the UCS config")
        t0 = time.perf_counter()
        members = run_members(lambda k: self.member(setup, seeds[k]), len(seeds), self.threads)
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
        out["wall_seconds"] = wall
        out["units"] = ("bts_mpa MPa (2 P_max / (pi D t)), forces kN, displacements mm, lengths m, dt_s and "
                        "wall_seconds s, speed_m_s m/s; metrics: means over the seeds of each seed's metric; "
                        "seed_spread: their standard deviation over the seeds (ddof 1), in each metric's unit")
        return out
