"""Disorder-seed ensembles of the UCS test: the mean curve of K realisations is the model a fit judges.

A bonded-particle specimen's strength is random: every beam's thresholds carry a Weibull factor drawn
from the disorder seed (``[beams] seed``), and on the calibration's few hundred spheres UCS and peak
strain move by about 9 % from seed to seed, more than a 3 % tolerance.  Fitting one seed's curve fits
its noise; the model is the mean over realisations.  :class:`SeedEnsemble` runs the UCS test of one
set-up for seeds s0, s0 + 1, ..., s0 + K - 1 (member k has exactly the Weibull draws that
``bpmjax ucs`` with ``[beams] seed = s0 + k`` has: ``bpmjax.core.build.weibull_draws``), every member
with the same packing, parameters, time step and platen speed, so every member's curve has the same
strain points and the mean curve is the mean of the members' columns point by point.  The run stops
as a single ``bpmjax ucs`` run does (``bpmjax.scenes.ucs.softened``), judged on the mean curve: beams
broken and the mean stress below ``[loading] stop_fraction`` of its peak.  The mean curve is summarised
by the UCS scene's own ``summarize`` (its quasi-static error is that of the mean platen stresses); each
member is summarised too, and the spread of every metric over the seeds is reported with it.

Why threads, not ``vmap``, on CPU (measured on the calibration's 412-sphere specimen, float32, 2 cores,
load 1-1.5): one run 225 us/step pinned to one core, 286 us/step on both (XLA's own threads do not
pay at this size); two members in two Python threads 243 us/step for both (2.4x the throughput of
one run); eight members as one ``vmap`` 3,210 us/step (1.5x the cost of eight single runs: the batched
beam scatter-adds cost 10.5x one member's).  So the members run as separate single runs, one thread
per core (``threads``; jitted calls release the GIL), sharing one compiled program (the topology is an
argument, the static spec the same).  Each member grows its own contact list when it overflows, as the
single-run host loop does, and a member whose state goes bad stops the ensemble with its seed named.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from bpmjax.core import engine
from bpmjax.core.build import weibull_draws
from bpmjax.core.errors import MAX_REALLOCATIONS, Error, SimulationError, describe
from bpmjax.host import runner
from bpmjax.scenes.ucs import CURVE_COLUMNS, CurvePoint, curve_columns, curve_point, judge_quasi_static, softened, stop_index, summarize

#: the metrics of a member's summary whose spread over the seeds is reported
SPREAD_METRICS = ("young_gpa", "young_secant_gpa", "poisson", "ucs_mpa", "peak_strain", "crack_initiation_mpa")


def default_threads() -> int:
    """One thread per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def seed_model(model, seed: int):
    """``model`` with the Weibull draws of disorder seed ``seed`` (as a build with ``[beams] seed = seed`` has)."""
    topo = model.topology
    u = weibull_draws(len(np.asarray(topo.beam_u_strain)), seed)
    dtype = np.asarray(topo.beam_u_strain).dtype
    return dataclasses.replace(model, topology=topo._replace(beam_u_strain=jnp.asarray(u[0].astype(dtype)),
                                                              beam_u_angle=jnp.asarray(u[1].astype(dtype))))


@dataclasses.dataclass
class EnsembleResult:
    """The ensemble's mean curve (``curve``: CURVE_COLUMNS plus ``axial_stress_sd_MPa`` and ``lateral_strain_sd``,
    the standard deviation over the seeds at each point), its ``summary`` (the UCS scene's, of the mean curve, with
    ``seeds``, ``seed_metrics`` {metric: [one per seed]}, the metrics as their means over the seeds, ``seed_spread``
    {metric: standard deviation over the seeds} and ``mean_curve`` {metric: of the mean curve}), ``members`` (each
    seed's curve), ``setup`` (the first member's), ``steps`` and ``wall_seconds``."""

    curve: dict
    summary: dict
    members: list
    setup: object
    steps: int
    wall_seconds: float


def _first_softened(stress, broken, stop_fraction) -> int | None:
    """Index of the first point where ``bpmjax.scenes.ucs.softened`` holds (the point a single run stops at), or None."""
    hit = np.nonzero(softened(stress, broken, np.maximum.accumulate(stress), stop_fraction))[0]
    return int(hit[0]) if len(hit) else None


class SeedEnsemble:
    """The UCS test of ``setup`` (``bpmjax.scenes.ucs.UCSSetup``, hard breakage) over disorder ``seeds``."""

    def __init__(self, setup, seeds: Sequence[int], threads: int | None = None):
        if not setup.model.spec.disorder:
            raise ValueError("a seed ensemble needs disorder: set [beams] weibull_modulus in the UCS config")
        self.setup = setup
        self.seeds = [int(s) for s in seeds]
        if len(self.seeds) < 1 or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct, at least one; got {self.seeds}")
        self.threads = max(1, min(threads or default_threads(), len(self.seeds)))
        self.models = [seed_model(setup.model, s) for s in self.seeds]
        every = setup.curve_every
        geometry = setup  # the measurement's geometry is the same for every member

        def advance(model, params, state, n_points):
            def chunk(s, _):
                s, meas = engine.rollout(model, params, s, every)
                return s, curve_point(geometry, params, meas, s, xp=jnp)

            return jax.lax.scan(chunk, state, None, length=n_points)

        self._advance = jax.jit(advance, static_argnums=3)

    def _member_chunk(self, k: int, state, n_points: int):
        """Member ``k`` advanced by ``n_points`` curve points: (state, CurvePoint of host arrays); a contact list
        that overflows is grown and the call rerun (as ``bpmjax.host.runner.run`` does)."""
        for _ in range(MAX_REALLOCATIONS + 1):
            new, points = self._advance(self.models[k], self.setup.params, state, n_points)
            code = int(new.error)
            if code == Error.NEIGHBOUR_OVERFLOW:
                self.models[k], state = runner.grow_contact_capacity(self.models[k], state, new.contact.neighbours)
                continue
            if code:
                raise SimulationError(f"seed {self.seeds[k]} of the ensemble: {describe(code)}", code=code)
            return new, CurvePoint(*(np.asarray(v, np.float64) for v in points))
        raise SimulationError(f"seed {self.seeds[k]} of the ensemble: the contact list still overflows after "
                              f"{MAX_REALLOCATIONS} reallocations; raise [contacts] capacity_factor",
                              code=int(Error.NEIGHBOUR_OVERFLOW))

    def run(self, progress: bool = False, quasi_static: str = "ignore") -> EnsembleResult:
        """Every member until it and the mean curve have failed (``softened``), or to ``[loading]`` strain_limit /
        max_steps: the members run the same steps, each as far as its single run at least."""
        setup = self.setup
        ld = setup.config["loading"]
        every = setup.curve_every
        max_points = min(setup.steps_to(ld["strain_limit"]), int(np.ceil(ld["max_steps"] / every) * every)) // every
        per_call = max(1, runner.call_steps(setup.model) // every)
        states = [setup.state] * len(self.seeds)
        columns = [[] for _ in self.seeds]  # per member: list of CurvePoint chunks
        done, stop = 0, None
        t0 = time.perf_counter()
        bar = tqdm(total=max_points * every, desc=f"ucs x {len(self.seeds)} seeds", unit="step", disable=not progress,
                   leave=False)
        with concurrent.futures.ThreadPoolExecutor(max_workers=self.threads) as pool:
            while done < max_points and stop is None:
                n = min(per_call, max_points - done)
                out = list(pool.map(lambda k: self._member_chunk(k, states[k], n), range(len(self.seeds))))
                for k, (state, pts) in enumerate(out):
                    states[k] = state
                    columns[k].append(pts)
                done += n
                bar.update(n * every)
                stress = np.stack([np.concatenate([0.5 * (c.stress_top + c.stress_bottom) for c in col])
                                   for col in columns]) / 1e6
                broken = np.stack([np.concatenate([c.broken for c in col]) for col in columns])
                # each member's first softened point (its single run stops there) and the mean's
                ends = [_first_softened(stress[k], broken[k], ld["stop_fraction"]) for k in range(len(columns))]
                ends.append(_first_softened(stress.mean(0), broken.mean(0), ld["stop_fraction"]))
                if all(e is not None for e in ends):
                    stop = max(ends) + 1  # points kept: until every member and the mean have failed
                bar.set_postfix_str(f"mean stress {stress.mean(0)[-1]:.1f} MPa, failed {sum(e is not None for e in ends[:-1])}"
                                    f" of {len(columns)}")
        bar.close()
        wall = time.perf_counter() - t0
        keep = stop if stop is not None else done
        members = []
        for col in columns:
            pts = CurvePoint(*(np.concatenate([getattr(c, f) for c in col])[:keep] for f in CurvePoint._fields))
            members.append(curve_columns(pts))
        steps = keep * every
        return self._result(members, steps, wall, quasi_static)

    def _result(self, members: list, steps: int, wall: float, quasi_static: str) -> EnsembleResult:
        setup = self.setup
        strain = members[0]["axial_strain"]
        for m in members[1:]:  # one time step, one platen speed: the same strain points
            np.testing.assert_allclose(m["axial_strain"], strain, rtol=1e-9, atol=0.0)
        curve = {k: np.mean([m[k] for m in members], axis=0) for k in CURVE_COLUMNS}
        curve["axial_strain"] = strain
        sd = (lambda k: np.std([m[k] for m in members], axis=0, ddof=1)) if len(members) > 1 else (
            lambda k: np.zeros_like(strain))
        curve["axial_stress_sd_MPa"] = sd("axial_stress_MPa")
        curve["lateral_strain_sd"] = sd("lateral_strain")
        # each member as its single run (bpmjax ucs with its seed) records it: up to its own stop point
        stop = setup.config["loading"]["stop_fraction"]
        per = [summarize(setup, {k: v[: stop_index(m, stop) + 1] for k, v in m.items()}, steps, wall) for m in members]
        of_mean = summarize(setup, curve, steps, wall)
        summary = dict(of_mean)
        summary["seeds"] = list(self.seeds)
        summary["seed_metrics"] = {k: [float(p[k]) for p in per] for k in SPREAD_METRICS}
        # a lab figure is the average over specimens of each one's metric: so is the ensemble's (the peak of the
        # mean curve is lower, the members peaking at other strains; it is kept as mean_curve)
        for k, v in summary["seed_metrics"].items():
            summary[k] = float(np.mean(v))
        summary["seed_spread"] = {k: (float(np.std(v, ddof=1)) if len(v) > 1 else 0.0)
                                  for k, v in summary["seed_metrics"].items()}
        summary["mean_curve"] = {k: float(of_mean[k]) for k in SPREAD_METRICS}
        # every member must be quasi-static by the scene's own check: the worst one's error is the ensemble's
        summary["seed_quasi_static_error"] = [float(p["quasi_static_error"]) for p in per]
        summary["quasi_static_error"] = float(np.max(summary["seed_quasi_static_error"]))
        judge_quasi_static(summary, "UCS (the worst seed): top and bottom platen stresses", setup.speed, quasi_static)
        summary["units"] += ("; metrics: means over the seeds of each seed's metric; seed_spread: their standard "
                             "deviation over the seeds, in each metric's unit; mean_curve: the metrics of the mean curve")
        return EnsembleResult(curve, summary, members, setup, steps, wall)

