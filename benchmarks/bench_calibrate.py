"""Calibration benchmark: bpmjax-calibrate's fit against the tools a user would pick, same simulator, same targets.

    python benchmarks/bench_calibrate.py            # Lac du Bonnet E, nu, UCS on the calibration's specimen (412 spheres)
    python benchmarks/bench_calibrate.py --small    # a 242-sphere specimen (nu = 0.26 is out of its reach: 0.31-0.56)
    python benchmarks/bench_calibrate.py --tiny     # smoke run: 83 spheres, budgets of 2 runs
    python benchmarks/bench_calibrate.py --methods cma,grainlearning   # some methods (the other rows are kept)
    python benchmarks/bench_calibrate.py --setup-grainlearning         # make GrainLearning's venv, then exit

Every method starts from the same parameters (the config's beam modulus, thresholds and diameter ratio), varies the
same three (x0 = log E_b factor, x1 = log k with both thresholds x e^x1, x2 = the diameter ratio within the fit's
``DIAMETER_RATIO_RANGE``), is judged by the same single-seed hard UCS run and stops as soon as a run meets every
target (E, nu, UCS of Lac du Bonnet within the fit's tolerances, 3 % each, and the UCS scene's quasi-static test:
``Fitter.score`` <= 1), or when its budget of runs (``--budget``) is spent:

* ``bpmjax``: ``calibrate.fit.Fitter`` (the Poisson stage over the diameter ratio by elastic runs, the scaling stage
  by Broyden in log E_b, log k, gradient iterations if needed), one seed, no uncertainty stage;
* ``nelder_mead``: ``scipy.optimize.minimize(method="Nelder-Mead")`` on (x0, x1, x2), the diameter ratio clipped
  into the range;
* ``cma``: CMA-ES (the ``cma`` package, a benchmark-only dependency: ``pip install -e ".[bench]"``), bounded by the box
  below, sigma0 0.5 (0.1 in the diameter ratio), seed 1;
* ``grainlearning``: GrainLearning 2.0.5's iterative Bayesian calibration (``IODynamicSystem``: ``bpmjax ucs`` run as
  an external command per sample, configs written by ``_ucs_command.py``, figures read from ``summary.json``) in its
  own venv (``benchmarks/.venv-grainlearning``: it needs numpy < 2, jax numpy >= 2), ``_grainlearning_driver.py``;
  samples drawn in the box below (uniform Halton first, then a Gaussian mixture of the weighted ensemble).

Nelder-Mead and CMA-ES call ``Fitter.hard_run`` in this process (the compiled step reused: the cheapest way to drive
bpmjax); GrainLearning pays a fresh process per run (interpreter, JAX start, build, compilation, the run's output
files), as a tool driving a DEM code by its command line does: its process seconds are reported apart from the
runs' own.  The objective of Nelder-Mead and CMA-ES is the sum of the squared errors in units of the tolerance.

Box (CMA-ES bounds, GrainLearning's sampling range): x0, x1 in [-2, 2] (factors e^-2..e^2 about the start),
x2 in the fit's diameter-ratio range.  A BTS check (``calibrate.tension.TensionCheck``, the fit's Brazilian disc of
the specimen's diameter) at bpmjax's point says whether the Brazilian test can serve as a fourth target here.

Counted per method: runs, wall seconds, the errors of the best run (lowest score).
Results: ``benchmarks/results/calibrate.json`` (``--tiny``: ``calibrate_tiny.json``), with ``uptime`` at start and end.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _machine import machine_info, write_json  # noqa: E402

# every method on one disorder seed and no uncertainty stage: this benchmark compares the searches on the same
# single-seed simulator (the fit's seed ensemble multiplies every run's cost by the seeds / cores for all alike)
ONE_SEED = {"seeds": 1, "uncertainty": False}
METHODS = ("bpmjax", "nelder_mead", "cma", "grainlearning")
LABELS = {"bpmjax": "bpmjax fit", "nelder_mead": "Nelder-Mead", "cma": "CMA-ES", "grainlearning": "GrainLearning"}
FIT = ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio")
OBS = ("young_gpa", "poisson", "ucs_mpa")
LOG_HALF_WIDTH = 2.0  # the box in x0, x1
GL_VENV = os.path.join(HERE, ".venv-grainlearning")
GL_PYTHON = os.path.join(GL_VENV, "bin", "python")
GL_VERSION = "2.0.5"
GL_SETUP = f"python benchmarks/bench_calibrate.py --setup-grainlearning  (a venv with grainlearning=={GL_VERSION})"
NICE = 15  # the external runs' niceness (a shared machine)


class Budget(Exception):
    def __init__(self, reason="budget"):
        super().__init__(reason)
        self.reason = reason


class Met(Exception):
    pass


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return f"load average {os.getloadavg()}"


def setup_grainlearning() -> int:
    """GrainLearning's own venv (numpy < 2), beside bpmjax's."""
    py = "python3.11" if subprocess.run(["which", "python3.11"], capture_output=True).returncode == 0 else "python3"
    subprocess.run([py, "-m", "venv", GL_VENV], check=True)
    subprocess.run([GL_PYTHON, "-m", "pip", "install", f"grainlearning=={GL_VERSION}"], check=True)
    return 0


class Search:
    """The runs of one gradient-free method: ``objective(x)`` is a hard run at x (x0 log E_b factor, x1 log k, x2 the
    diameter ratio), counted, scored by the fit's own ``score``; raises ``Met`` at the first run meeting every target,
    ``Budget`` when the budget is spent."""

    def __init__(self, fitter, budget, lo_beta, hi_beta, wall_limit=None):
        from calibrate.simulator import BOUNDS

        self.f, self.budget, self.runs, self.bounds, self.wall_limit = fitter, budget, [], BOUNDS, wall_limit
        self.start = dict(fitter.values)
        self.beta = (lo_beta, hi_beta)
        self.t0 = time.perf_counter()

    def values_at(self, x):
        v = dict(self.start)
        v["youngs_modulus"] = self.start["youngs_modulus"] * math.exp(x[0])
        for k in ("strain_threshold", "angle_threshold"):
            lo, hi = self.bounds[k]
            v[k] = min(max(self.start[k] * math.exp(x[1]), lo), hi)
        v["diameter_ratio"] = min(max(float(x[2]), self.beta[0]), self.beta[1])
        return v

    def objective(self, x):
        if len(self.runs) >= self.budget:
            raise Budget
        t = time.perf_counter()
        if self.wall_limit is not None and t - self.t0 > self.wall_limit:
            raise Budget("time limit")
        v = self.values_at(x)
        from bpmjax.core.errors import SimulationError

        try:
            s = self.f.hard_run(v).summary
        except SimulationError as e:  # the engine's own stop (energy growth, ...): a run without figures, counted
            s = {"quasi_static": False, "quasi_static_error": math.inf, "error": str(e)[:300]}
        err = {k: self.f.achieved(s, k) / getattr(self.f.targets, k) - 1.0 for k in OBS}
        score = self.f.score(s, {}) if "error" not in s else math.inf
        self.runs.append({"x": [float(a) for a in x], "values": v, "errors": err, "score": score,
                          "quasi_static": bool(s["quasi_static"]), "seconds": time.perf_counter() - t,
                          "elapsed_seconds": time.perf_counter() - self.t0, **({"error": s["error"]} if "error" in s else {})})
        print(f"  run {len(self.runs)}: " + ", ".join(f"{k} {100 * err[k]:+.1f} %" for k in OBS) + f" (score {score:.2f})",
              flush=True)
        if score <= 1.0:
            raise Met
        tol = {k: float(self.f.targets.tolerance.get(k, 0.03)) for k in OBS}
        value = sum((err[k] / tol[k]) ** 2 for k in OBS)
        return value if math.isfinite(value) else 1e6

    def row(self, stopped):
        best = min(self.runs, key=lambda r: r["score"]) if self.runs else None
        return {"runs": len(self.runs), "wall_seconds": time.perf_counter() - self.t0, "converged": stopped == "met",
                "stopped": stopped, **_errors(best and best["errors"]), "best_values": best and best["values"],
                "trace": self.runs}


def _errors(err):
    return {f"{k.split('_')[0]}_error": (None if err is None else err[k]) for k in OBS}


def run_nelder_mead(fitter, budget, beta_range, wall_limit=None):
    import numpy as np
    from scipy.optimize import minimize

    s = Search(fitter, budget, *beta_range, wall_limit=wall_limit)
    b0 = s.start["diameter_ratio"]
    stopped = "optimizer"
    try:
        minimize(s.objective, np.array([0.0, 0.0, b0]), method="Nelder-Mead",
                 options={"initial_simplex": [[0, 0, b0], [0.5, 0, b0], [0, 0.5, b0], [0, 0, b0 + 0.1]]})
    except Met:
        stopped = "met"
    except Budget as e:
        stopped = e.reason
    return s.row(stopped)


def run_cma(fitter, budget, beta_range, wall_limit=None):
    import cma

    s = Search(fitter, budget, *beta_range, wall_limit=wall_limit)
    b0 = s.start["diameter_ratio"]
    lo, hi = [-LOG_HALF_WIDTH, -LOG_HALF_WIDTH, beta_range[0]], [LOG_HALF_WIDTH, LOG_HALF_WIDTH, beta_range[1]]
    es = cma.CMAEvolutionStrategy([0.0, 0.0, b0], 0.5, {"bounds": [lo, hi], "CMA_stds": [1.0, 1.0, 0.2], "seed": 1,
                                                        "verbose": -9})
    stopped = "optimizer"
    try:
        while not es.stop():
            xs = es.ask()
            es.tell(xs, [s.objective(x) for x in xs])
    except Met:
        stopped = "met"
    except Budget as e:
        stopped = e.reason
    row = s.row(stopped)
    row.update({"popsize": es.popsize, "cma": cma.__version__})
    return row


def run_grainlearning(fitter, budget, beta_range, samples, specimen_path, base_path, work, targets, wall_limit=None):
    job = {"base_config": base_path, "specimen": specimen_path, "bpmjax_python": sys.executable,
           "targets": {k: getattr(targets, k) for k in OBS},
           "tolerance": {k: float(targets.tolerance.get(k, 0.03)) for k in OBS},
           "start": {k: fitter.values[k] for k in ("youngs_modulus", "strain_threshold", "angle_threshold")},
           "box": {"min": [-LOG_HALF_WIDTH, -LOG_HALF_WIDTH, beta_range[0]],
                   "max": [LOG_HALF_WIDTH, LOG_HALF_WIDTH, beta_range[1]]},
           "num_samples": samples, "budget": budget, "workdir": os.path.join(work, "gl"),
           "result": os.path.join(work, "gl_result.json"), "nice": NICE, "wall_limit": wall_limit}
    path = os.path.join(work, "gl_job.json")
    with open(path, "w") as fh:
        json.dump(job, fh, indent=1)
    t0 = time.perf_counter()
    p = subprocess.run([GL_PYTHON, os.path.join(HERE, "_grainlearning_driver.py"), path], text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0 or not os.path.exists(job["result"]):
        return {"skipped": f"the GrainLearning driver exited {p.returncode}", "wall_seconds": wall}
    with open(job["result"]) as fh:
        res = json.load(fh)
    runs = res["runs"]
    tol = job["tolerance"]

    def score(r):
        if any(r["errors"][k] is None for k in OBS):
            return math.inf
        return max(abs(r["errors"][k]) / tol[k] for k in OBS) + (0.0 if r["quasi_static"] else 1.0)

    best = min(runs, key=score) if runs else None
    process = sum(r["process_seconds"] for r in runs)
    inside = sum(r["run_seconds"] or 0.0 for r in runs)
    return {"runs": len(runs), "wall_seconds": wall, "converged": res["converged"], "stopped": res["stopped"],
            **_errors(best and best["errors"]), "best_params": best and best["params"],
            "iterations": res["iterations"], "samples_per_iteration": samples,
            "process_seconds": process, "run_seconds": inside, "overhead_seconds": process - inside,
            "overhead_per_run_seconds": (process - inside) / len(runs) if runs else None,
            "grainlearning": res["grainlearning"], "grainlearning_numpy": res["numpy"],
            "note": "run_seconds: the runs' own wall_seconds (summary.json, compilation inside); overhead: the rest of "
                    "each process (interpreter and JAX start, specimen read, build, outputs: run.h5, plots)",
            "trace": runs}


def external_check(fitter, specimen_path, base_path, work):
    """One ``bpmjax ucs`` run through ``_ucs_command`` at the start point against ``Fitter.hard_run`` there."""
    import _ucs_command as uc

    v = {k: fitter.values[k] for k in FIT}
    inside = fitter.hard_run(dict(fitter.values)).summary
    r = uc.run_ucs_command(sys.executable, uc.read_base(base_path), v, specimen_path, os.path.join(work, "check"),
                           nice=NICE)
    s = r["summary"] or {}
    return {"in_process": {k: inside[k] for k in (*OBS, "dt_s", "steps")},
            "external": {k: s.get(k) for k in (*OBS, "dt_s", "steps")},
            "relative_difference": {k: (s[k] / inside[k] - 1.0) if k in s else None for k in OBS},
            "process_seconds": r["process_seconds"], "run_seconds": r["run_seconds"]}


def bts_check(cfg, values, seed_cfg):
    """BTS of the fit's Brazilian disc at ``values`` and at each threshold x 0.5 (one seed): can it be a target?
    When the check stops with a simulation error at the config's time step, it is tried again at half the
    ``dt_safety`` (both reported).

    The check runs the disc in float64 (its slow platen is below what float32 resolves: ``calibrate.tension``), which
    needs 64-bit JAX: on for the check, as ``bpmjax-calibrate`` has it, and put back after (the fits of this script
    run as they did)."""
    import jax

    was = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", True)
    try:
        return _bts_check_retried(cfg, values, seed_cfg)
    finally:
        jax.config.update("jax_enable_x64", was)


def _bts_check_retried(cfg, values, seed_cfg):
    from bpmjax.scenes.ucs import replace_config

    out = _bts_check(cfg, values, seed_cfg)
    if "error" in out:
        safety = 0.5 * float(cfg["simulation"]["dt_safety"])
        retry = _bts_check(replace_config(cfg, {"simulation": {"dt_safety": safety}}), values, seed_cfg)
        retry["dt_safety"] = safety
        out = {**retry, "at_config_dt_safety": out}
        if "error" not in retry:
            out["why"] += (f"; at the config's dt_safety {cfg['simulation']['dt_safety']} the check stops with a "
                           f"simulation error (at_config_dt_safety), these figures are at dt_safety {safety}")
    return out


def _bts_check(cfg, values, seed_cfg):
    from bpmjax.scenes.ucs import replace_config
    from calibrate.fit import MIN_TENSION_SLOPE
    from calibrate.targets import rock_targets
    from calibrate.tension import TensionCheck

    from bpmjax.core.errors import SimulationError

    tc = TensionCheck(replace_config(cfg, seed_cfg))
    seeds = [int(cfg["beams"]["seed"])]
    t0 = time.perf_counter()
    try:
        base = tc.run(values, seeds)
    except SimulationError as e:
        return {"values": values, "seeds": seeds, "usable": False, "error": str(e), "seconds": time.perf_counter() - t0,
                "why": "the Brazilian check at this point stops with a simulation error (see error)"}
    out = {"values": values, "seeds": seeds, "bts_mpa": base["bts_mpa"], "quasi_static": bool(base["quasi_static"]),
           "quasi_static_error": base["quasi_static_error"], "n_particles": base["n_particles"],
           "n_beams": base["n_beams"], "diameter_m": base["diameter_m"], "thickness_m": base["thickness_m"],
           "lab_bts_mpa": rock_targets("lac_du_bonnet", bts=True).bts_mpa,
           **{k: base[k] for k in ("peak_reached", "status", "peak_force_kn", "peak_displacement_mm", "steps",
                                   "step_budget", "budget_travel_mm", "dt_s", "speed_m_s", "precision",
                                   "precision_note", "wall_seconds")}}
    for k in ("strain_threshold", "angle_threshold"):
        r = tc.run(dict(values, **{k: values[k] * 0.5}), seeds)
        out[f"bts_mpa_{k}_x0.5"] = r["bts_mpa"]
        out[f"peak_reached_{k}_x0.5"] = r["peak_reached"]
        out[f"steps_{k}_x0.5"] = r["steps"]
        out[f"d_log_bts_d_log_{k}"] = math.log(r["bts_mpa"] / base["bts_mpa"]) / math.log(0.5)  # NaN: no peak
    out["seconds"] = time.perf_counter() - t0
    slope = out["d_log_bts_d_log_strain_threshold"]
    out["usable"] = bool(abs(slope) >= MIN_TENSION_SLOPE and out["quasi_static"] and out["peak_reached"])
    out["why"] = (f"d log BTS / d log strain_threshold = {slope:.3f} (the fit's tension stage needs |.| >= "
                  f"{MIN_TENSION_SLOPE}); d log BTS / d log angle_threshold = {out['d_log_bts_d_log_angle_threshold']:.3f}; "
                  f"quasi-static: {out['quasi_static']}; peak reached: {out['peak_reached']}")
    return out


def bts_only(args) -> int:
    from bpmjax.scenes.ucs import load_config
    from calibrate.defaults import DEFAULT_CONFIG

    with open(os.path.join(args.out or os.path.join(HERE, "results"), "calibrate.json")) as fh:
        values = json.load(fh)["methods"]["bpmjax"]["best_values"]
    up = uptime()
    out = bts_check(load_config(DEFAULT_CONFIG), values, {"specimen": {"diameter": 0.010, "height": 0.020}} if args.small else {})
    path = write_json("calibrate_bts", {**out, "uptime_start": up, "uptime_end": uptime(), "machine": machine_info()}, args.out)
    print({k: out.get(k) for k in ("bts_mpa", "lab_bts_mpa", "peak_reached", "peak_displacement_mm", "steps",
                                   "quasi_static_error", "precision", "wall_seconds", "seconds", "usable", "why")})
    print("wrote", path)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="a 242-sphere specimen (10 x 20 mm) instead of the calibration's 412")
    ap.add_argument("--gl-budget", type=int, default=None, help="GrainLearning's budget of runs (default --budget)")
    ap.add_argument("--wall-limit", type=float, default=None,
                    help="seconds at most per method (a search past it stops before its next run: 'time limit')")
    ap.add_argument("--budget", type=int, default=60, help="hard runs at most for Nelder-Mead, CMA-ES, GrainLearning (60)")
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)}")
    ap.add_argument("--gl-samples", type=int, default=12, help="GrainLearning samples per iteration (12)")
    ap.add_argument("--no-bts", action="store_true", help="skip the BTS check")
    ap.add_argument("--bts-only", action="store_true",
                    help="only the BTS check, at the bpmjax row's point of the results' calibrate.json")
    ap.add_argument("--tiny", action="store_true", help="smoke run: 83-sphere specimen, 1 iteration, budgets 2")
    ap.add_argument("--setup-grainlearning", action="store_true", help=f"make {GL_VENV} (grainlearning=={GL_VERSION}), exit")
    ap.add_argument("--out", default=None, help="output directory (default benchmarks/results)")
    args = ap.parse_args(argv)
    if args.setup_grainlearning:
        return setup_grainlearning()
    if args.bts_only:
        return bts_only(args)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = set(methods) - set(METHODS)
    if unknown:
        ap.error(f"unknown methods {sorted(unknown)}; known: {', '.join(METHODS)}")
    if args.tiny:
        args.budget, args.gl_samples, args.gl_budget = min(args.budget, 2), 2, 1
    up_start, date = uptime(), time.strftime("%Y-%m-%d %H:%M:%S %Z")
    print("uptime at start:", up_start)

    from bpmjax.packing.specimen import pack, write_specimen
    from bpmjax.scenes.ucs import config_toml, load_config, load_specimen
    from calibrate.defaults import DEFAULT_CONFIG
    from calibrate.fit import DIAMETER_RATIO_RANGE, FitOptions, Fitter
    from calibrate.targets import rock_targets

    targets = rock_targets("lac_du_bonnet")  # E, nu, UCS; tolerance 3 % each (relative, the fit's default)
    cfg = load_config(DEFAULT_CONFIG)  # the calibration's default problem; only the specimen differs
    size = {}
    if args.tiny:
        specimen = pack("cylinder", diameter=0.008, height=0.016, r_min=0.9e-3, r_max=1.2e-3, seed=0,
                        gap_tolerance=0.2, refill=False)
    elif args.small:
        specimen = pack("cylinder", diameter=0.010, height=0.020, r_min=0.8e-3, r_max=1.1e-3, seed=3,
                        gap_tolerance=0.2, refill=False)
        size = {"specimen": {"diameter": 0.010, "height": 0.020}}
    else:  # the calibration's own (calibrate/data/default.toml [specimen]: 12 x 24 mm)
        specimen = load_specimen(cfg, None)

    skipped = {}
    if "cma" in methods:
        try:
            import cma  # noqa: F401
        except ImportError:
            skipped["cma"] = 'the cma package is not installed (pip install -e ".[bench]")'
    if "grainlearning" in methods and not os.path.exists(GL_PYTHON):
        skipped["grainlearning"] = f"no GrainLearning venv at {GL_VENV} (make it with: {GL_SETUP})"
    for m, why in skipped.items():
        print(f"{LABELS[m]}: skipped: {why}")
    rows = {m: {"skipped": why} for m, why in skipped.items()}
    todo = [m for m in methods if m not in skipped]

    def fitter(options=None, log=lambda *a: None):
        return Fitter(targets, config=cfg, specimen=specimen, options=options or FitOptions(fit=FIT, **ONE_SEED), log=log)

    extra = {}
    with tempfile.TemporaryDirectory() as work:
        spec_path, base_path = os.path.join(work, "specimen.h5"), os.path.join(work, "base.toml")
        write_specimen(spec_path, specimen)
        with open(base_path, "w") as fh:
            fh.write(config_toml(cfg))
        for m in todo:
            t_up = uptime()
            print(f"--- {LABELS[m]} ({t_up})", flush=True)
            if m == "bpmjax":
                opts = FitOptions(fit=FIT, iterations=0 if args.tiny else 8, **ONE_SEED)
                if args.tiny:  # the script's path, not the fit (tested by its own tests): the fewest runs it makes
                    opts.beta_iterations, opts.scale_runs = 0, 1
                f = fitter(opts, log=print)
                t0 = time.perf_counter()
                from bpmjax.core.errors import SimulationError

                try:
                    summary, _, _ = f.run(os.path.join(work, "fit"), progress=False)
                except SimulationError as e:  # the engine stopped one of the fit's runs: reported, not hidden
                    rows[m] = {"runs": f.state.simulations, "wall_seconds": time.perf_counter() - t0, "converged": False,
                               "stopped": f"SimulationError: {str(e)[:400]}", "young_error": None, "poisson_error": None,
                               "ucs_error": None, "forward_equivalents": f.state.forward_equivalents}
                    print(f"{LABELS[m]}: {rows[m]['stopped']}")
                    summary = None
                if summary is not None:
                    met = summary["metrics"]
                    rows[m] = {"runs": summary["simulations"], "forward_equivalents": summary["forward_equivalents"],
                               "wall_seconds": time.perf_counter() - t0, "converged": summary["converged"],
                               "stopped": summary["status"], "iterations": summary["iterations"],
                               **{f"{k.split('_')[0]}_error": met[k]["relative_error"]
                                  for k in OBS},
                               "best_values": dict(f.state.values), "poisson_reachable": f.state.reachable.get("poisson"),
                               "platen_speed_factor": summary["platen_speed_factor"],
                               "note": "runs: every simulation (the Poisson stage's elastic runs, to half the target peak "
                                       "strain, count as runs; forward_equivalents counts each as its share of a run)"}
                if not args.tiny and not args.no_bts:
                    print("--- BTS check at the fit's point", flush=True)
                    extra["bts_check"] = bts_check(cfg, {**f.state.values}, size)
                    # also on its own (calibrate_bts.json): partial invocations running side by side rewrite calibrate.json
                    write_json("calibrate_bts", {**extra["bts_check"], "uptime": uptime(), "machine": machine_info()}, args.out)
                    print("BTS check:", {k: extra["bts_check"].get(k) for k in ("bts_mpa", "lab_bts_mpa", "usable", "why")})
            elif m == "nelder_mead":
                rows[m] = run_nelder_mead(fitter(), args.budget, DIAMETER_RATIO_RANGE, args.wall_limit)
            elif m == "cma":
                rows[m] = run_cma(fitter(), args.budget, DIAMETER_RATIO_RANGE, args.wall_limit)
            elif m == "grainlearning":
                f = fitter()
                if not args.tiny:
                    extra["external_check"] = external_check(f, spec_path, base_path, work)
                    print("external vs in-process run at the start point:", extra["external_check"]["relative_difference"])
                rows[m] = run_grainlearning(f, args.gl_budget or args.budget, DIAMETER_RATIO_RANGE, args.gl_samples,
                                            spec_path, base_path, work, targets, args.wall_limit)
            rows[m].update({"uptime_start": t_up, "uptime_end": uptime()})
            r = rows[m]
            print(f"{LABELS[m]}: " + ", ".join(f"{k} {r[k]}" for k in ("runs", "wall_seconds", "converged", "stopped")
                                              if k in r), flush=True)

    name = "calibrate_tiny" if args.tiny else "calibrate"
    out_dir = args.out or os.path.join(HERE, "results")
    previous, kept = {}, {}
    path = os.path.join(out_dir, f"{name}.json")
    if os.path.exists(path) and set(methods) != set(METHODS):  # a partial run keeps the other methods' rows
        try:
            with open(path) as fh:
                old = json.load(fh)
            previous = old.get("methods", {})
            kept = {k: old[k] for k in ("bts_check", "external_check") if k in old and k not in extra}
        except (OSError, ValueError, AttributeError):
            previous = {}
    extra.update(kept)
    merged = {m: rows.get(m, previous.get(m)) for m in METHODS if m in rows or m in previous}
    payload = {
        "what": "runs and wall time to bring E, Poisson's ratio and UCS of a single-seed hard UCS run within the fit's "
                "tolerances of Lac du Bonnet, by the bpmjax fit, Nelder-Mead, CMA-ES and GrainLearning, from one start",
        "specimen_spheres": specimen.n_spheres, "targets": {k: getattr(targets, k) for k in OBS},
        "tolerance": {k: float(targets.tolerance.get(k, 0.03)) for k in OBS},
        "tolerance_kind": "relative (achieved / target - 1), as the fit's; plus the UCS scene's quasi-static test",
        "start": {k: float(v) for k, v in fitter().values.items() if k in FIT},
        "box": {"log_young_factor": [-LOG_HALF_WIDTH, LOG_HALF_WIDTH],
                "log_threshold_factor": [-LOG_HALF_WIDTH, LOG_HALF_WIDTH], "diameter_ratio": list(DIAMETER_RATIO_RANGE)},
        "budget": args.budget, "grainlearning_budget": args.gl_budget or args.budget, "wall_limit_s": args.wall_limit,
        "methods": merged, "this_invocation": methods, **extra,
        "date": date, "uptime_start": up_start, "uptime_end": uptime(),
        "load_note": "run counts do not depend on the machine's load; wall seconds do (a shared 2-core machine)",
        "machine": machine_info(),
    }
    path = write_json(name, payload, args.out)
    print(f"{'method':<14} {'runs':>5} {'wall s':>8} {'E err %':>8} {'nu err %':>9} {'UCS err %':>9} converged")
    for m, r in merged.items():
        if "skipped" in r:
            print(f"{LABELS[m]:<14} skipped: {r['skipped']}")
            continue
        e = [("" if r[k] is None else f"{100 * r[k]:.2f}") for k in ("young_error", "poisson_error", "ucs_error")]
        print(f"{LABELS[m]:<14} {r['runs']:>5} {r['wall_seconds']:>8.0f} {e[0]:>8} {e[1]:>9} {e[2]:>9} {r['converged']}")
    print("uptime at end:", payload["uptime_end"])
    print("wrote", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
