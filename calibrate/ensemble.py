"""Disorder-seed ensembles of the UCS test: the mean curve of K realisations is the model a fit judges.

A bonded-particle specimen's strength is random: every beam's thresholds carry a Weibull factor drawn
from the disorder seed (``[beams] seed``), and on the calibration's few hundred spheres UCS and peak
strain move by about 9 % from seed to seed, more than a 3 % tolerance.  Fitting one seed's curve fits
its noise; the model is the mean over realisations.  :class:`SeedEnsemble` runs the UCS test of one
set-up for seeds s0, s0 + 1, ..., s0 + K - 1 (member k has exactly the Weibull draws that
``bpmjax ucs`` with ``[beams] seed = s0 + k`` has: ``bpmjax.core.build.weibull_draws``), every member
with the same packing, parameters, time step and platen speed, so every member's curve has the same
strain points.  Each member is the UCS scene's own run of its seed (``bpmjax.scenes.ucs.run_ucs``, the
same compiled programs as the command: the same result in float32 too) to its own stop point.  The
targets are judged on the mean over the seeds of each seed's metric; the mean curve (for the plots and
``mean_curve``) is the mean of the members' columns over the points every member has.

Why threads, not ``vmap``, on CPU (measured on the calibration's 412-sphere specimen, float32, 2 cores,
load 1-1.5): one run 225 us/step pinned to one core, 286 us/step on both (XLA's own threads do not
pay at this size); two members in two Python threads 243 us/step for both (2.4x the throughput of
one run); eight members as one ``vmap`` 3,210 us/step (1.5x the cost of eight single runs: the batched
beam scatter-adds cost 10.5x one member's).  So the members run as separate single runs, one thread
per core (``threads``; jitted calls release the GIL), sharing the compiled programs (the topology is an
argument, the static spec the same); a member whose state goes bad raises the scene's SimulationError.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import os
import time
from typing import Sequence

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from bpmjax.core.build import weibull_draws
from bpmjax.scenes.ucs import CURVE_COLUMNS, QuasiStaticError, judge_peak, judge_quasi_static, run_ucs, summarize

#: the metrics of a member's summary whose spread over the seeds is reported
SPREAD_METRICS = ("young_gpa", "young_secant_gpa", "poisson", "ucs_mpa", "peak_strain", "crack_initiation_mpa",
                  "peak_lateral_strain", "post_peak_modulus_gpa")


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


def distinct_seeds(seeds) -> list:
    """``seeds`` as a list of ints, refused unless there is at least one and none repeats."""
    out = [int(s) for s in seeds]
    if len(out) < 1 or len(set(out)) != len(out):
        raise ValueError(f"seeds must be distinct, at least one; got {out}")
    return out


def run_members(member, n: int, threads: int, progress: bool = False, what: str = "seeds") -> list:
    """``[member(k) for k in range(n)]``, ``threads`` at a time (one per core by default: on CPU separate runs in
    threads beat a ``vmap``, see the module docstring); the order kept, so the results do not depend on ``threads``."""
    bar = tqdm(total=n, desc=what, unit="seed", disable=not progress, leave=False)
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(threads, n))) as pool:
        futures = [pool.submit(member, k) for k in range(n)]
        out = []
        for f in futures:
            out.append(f.result())
            bar.update(1)
    bar.close()
    return out


def add_seed_figures(out: dict, per: list, metrics) -> dict:
    """Into ``out``: ``seed_metrics`` {metric: [one per seed]} of the members' summaries ``per``, each metric as its
    mean over the seeds (a lab figure is the mean over specimens of each one's), ``seed_spread`` (standard deviation
    over the seeds, ddof 1; 0 for one seed), ``seed_quasi_static_error`` and ``quasi_static_error``, the worst seed's
    (every member must pass the scene's check; NaN, nothing to judge, is not a failure).  Returns ``out``."""
    out["seed_metrics"] = {k: [float(p[k]) for p in per] for k in metrics}
    for k, v in out["seed_metrics"].items():
        out[k] = float(np.mean(v))
    out["seed_spread"] = {k: (float(np.std(v, ddof=1)) if len(v) > 1 else 0.0) for k, v in out["seed_metrics"].items()}
    out["seed_quasi_static_error"] = [float(p["quasi_static_error"]) for p in per]
    errors = [e for e in out["seed_quasi_static_error"] if not math.isnan(e)]
    out["quasi_static_error"] = float(max(errors)) if errors else float("nan")
    return out


@dataclasses.dataclass
class EnsembleResult:
    """The ensemble's mean curve (``curve``: CURVE_COLUMNS plus ``axial_stress_sd_MPa`` and ``lateral_strain_sd``,
    the standard deviation over the seeds at each point), its ``summary`` (the UCS scene's, of the mean curve, with
    ``seeds``, ``seed_metrics`` {metric: [one per seed]}, the metrics as their means over the seeds, ``seed_spread``
    {metric: standard deviation over the seeds} and ``mean_curve`` {metric: of the mean curve, over the points every
    seed has}), ``members`` (each seed's curve, to its own stop), ``setup`` (the first member's), ``steps`` (the
    longest member's) and ``wall_seconds``."""

    curve: dict
    summary: dict
    members: list
    setup: object
    steps: int
    wall_seconds: float


class SeedEnsemble:
    """The UCS test of ``setup`` (``bpmjax.scenes.ucs.UCSSetup``, hard breakage) over disorder ``seeds``."""

    def __init__(self, setup, seeds: Sequence[int], threads: int | None = None):
        if not setup.model.spec.disorder:
            raise ValueError("a seed ensemble needs disorder: set [beams] weibull_modulus in the UCS config")
        self.setup = setup
        self.seeds = distinct_seeds(seeds)
        self.threads = max(1, min(threads or default_threads(), len(self.seeds)))
        self.models = [seed_model(setup.model, s) for s in self.seeds]

    def member(self, k: int):
        """Member ``k``: the UCS scene's own run (``bpmjax.scenes.ucs.run_ucs``) of its seed's model, to its own
        stop point; the same compiled programs as ``bpmjax ucs`` of that seed, so the same result in any precision."""
        return run_ucs(dataclasses.replace(self.setup, model=self.models[k]), write_h5=False, quasi_static="ignore")

    def run(self, progress: bool = False, quasi_static: str = "ignore") -> EnsembleResult:
        """Every member to its own stop point (each exactly its single run); the mean curve over the points
        every member has (up to the first member's stop).  ``quasi_static``: the verdict on the worst seed, as
        ``run_ucs``'s ("ignore", "warn", or "raise": ``QuasiStaticError`` holding the ensemble's result)."""
        t0 = time.perf_counter()
        runs = run_members(self.member, len(self.seeds), self.threads, progress, f"ucs x {len(self.seeds)} seeds")
        return self._result(runs, time.perf_counter() - t0, quasi_static)

    def _result(self, runs: list, wall: float, quasi_static: str) -> EnsembleResult:
        setup = self.setup
        members = [r.curve for r in runs]
        n = min(len(m["axial_strain"]) for m in members)
        strain = members[0]["axial_strain"][:n]
        for m in members[1:]:  # one time step, one platen speed: the same strain points
            np.testing.assert_allclose(m["axial_strain"][:n], strain, rtol=1e-6, atol=0.0)
        curve = {k: np.mean([m[k][:n] for m in members], axis=0) for k in CURVE_COLUMNS}
        curve["axial_strain"] = strain
        sd = (lambda k: np.std([m[k][:n] for m in members], axis=0, ddof=1)) if len(members) > 1 else (
            lambda k: np.zeros_like(strain))
        curve["axial_stress_sd_MPa"] = sd("axial_stress_MPa")
        curve["lateral_strain_sd"] = sd("lateral_strain")
        per = [r.summary for r in runs]
        steps = max(r.steps for r in runs)
        of_mean = summarize(setup, curve, steps, wall)
        summary = dict(of_mean)
        summary["seeds"] = list(self.seeds)
        # the metrics: means over the seeds (the peak of the mean curve is lower, the members peaking at other
        # strains; it is kept as mean_curve)
        add_seed_figures(summary, per, SPREAD_METRICS)
        summary["mean_curve"] = {k: float(of_mean[k]) for k in SPREAD_METRICS}
        summary["peak_reached"] = all(p.get("peak_reached", True) for p in per)  # every member softened past its peak
        message = judge_quasi_static(summary, "UCS (the worst seed): top and bottom platen stresses", setup.speed,
                                     quasi_static)
        judge_peak(summary, setup)
        summary["units"] += ("; metrics: means over the seeds of each seed's metric; seed_spread: their standard "
                             "deviation over the seeds, in each metric's unit; mean_curve: the metrics of the mean curve")
        result = EnsembleResult(curve, summary, members, setup, steps, wall)
        if message is not None and quasi_static == "raise":  # as run_ucs: the result travels with the error
            raise QuasiStaticError(message, result)
        return result

