"""GrainLearning's iterative Bayesian calibration driving ``bpmjax ucs`` as an external command.

Run by ``bench_calibrate.py`` with GrainLearning's own interpreter (``benchmarks/.venv-grainlearning``:
GrainLearning 2.0.5 needs numpy < 2, jax numpy >= 2, so the two never share an environment), as

    benchmarks/.venv-grainlearning/bin/python benchmarks/_grainlearning_driver.py JOB.json

JOB.json (written by ``bench_calibrate.py``) names the base UCS config, the specimen file, the bpmjax interpreter,
the targets and tolerances, the start point, the search box, the samples per iteration and the budget.  The
parameters GrainLearning samples are the ones the other methods search: x0 = log(E_b / E_b,start),
x1 = log k (both thresholds x e^x1), x2 = the diameter ratio; the box is centred on the start point in x0, x1.

How GrainLearning drives a DEM code (``IODynamicSystem``): per iteration it writes a table of parameter samples
and calls the callback, which runs the code once per sample and leaves, per sample, ``<name>_Iter<i>_Sample<j>_sim.txt``
(the observables) and ``..._param.txt`` (the parameters) in the working folder; GrainLearning moves them into
``sim_data/iter<i>``, reads them, weighs the samples by their likelihood (sequential Monte Carlo, the covariance
tuned to the target effective sample size) and draws the next iteration's samples from a Gaussian mixture fitted to
the weighted ensemble.  The observation is one "step": E (GPa), Poisson's ratio and UCS (MPa) of the lab.

Stopping: the callback raises as soon as a run meets every tolerance (the other methods' rule), or when the budget
of runs is spent; GrainLearning's own criteria (normalised sigma below its tolerance) can end it earlier.

Writes the JOB's ``result`` JSON: every run (parameters, E, nu, UCS, quasi-static, seconds of the whole process
and of the run inside it), whether a run met the tolerances, how it stopped, the wall time.
"""
from __future__ import annotations

import json
import math
from importlib import metadata
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _ucs_command as uc  # noqa: E402

OBS = ("young_gpa", "poisson", "ucs_mpa")
PARAMS = ("log_young_factor", "log_threshold_factor", "diameter_ratio")


class Stop(Exception):
    """Ends the calibration from inside the callback (``reason``: "met" or "budget")."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def main(job_path: str) -> int:
    with open(job_path) as fh:
        job = json.load(fh)
    import numpy as np
    from grainlearning import BayesianCalibration, IODynamicSystem

    base = uc.read_base(job["base_config"])
    start, targets, tol = job["start"], job["targets"], job["tolerance"]
    work = os.path.abspath(job["workdir"])
    os.makedirs(work, exist_ok=True)
    os.chdir(work)  # GrainLearning keeps its sample tables and the callback's files in the working folder
    with open("obs.txt", "w") as fh:
        fh.write("# step " + " ".join(OBS) + "\n0 " + " ".join(repr(float(targets[k])) for k in OBS) + "\n")
    runs: list = []
    t0 = time.perf_counter()

    def save(runs, stopped, iterations=None):
        """The result so far (rewritten after every run: a driver stopped from outside leaves its runs)."""
        result = {"runs": runs, "stopped": stopped, "converged": any(r["met"] for r in runs),
                  "wall_seconds": time.perf_counter() - t0, "iterations": iterations,
                  "grainlearning": metadata.version("grainlearning"), "numpy": np.__version__}
        with open(job["result"] + ".tmp", "w") as fh:
            json.dump(result, fh, indent=1)
        os.replace(job["result"] + ".tmp", job["result"])

    def values_of(p):
        return {"youngs_modulus": start["youngs_modulus"] * math.exp(p[0]),
                "strain_threshold": start["strain_threshold"] * math.exp(p[1]),
                "angle_threshold": start["angle_threshold"] * math.exp(p[1]),
                "diameter_ratio": float(p[2])}

    def callback(calib):
        system = calib.system
        it, n = system.curr_iter, system.num_samples
        mag = math.floor(math.log(n, 10)) + 1
        for j in range(n):
            if len(runs) >= job["budget"]:
                raise Stop("budget")
            if job.get("wall_limit") is not None and time.perf_counter() - t0 > job["wall_limit"]:
                raise Stop("time limit")
            p = [float(v) for v in system.param_data[j]]
            name = f"{system.sim_name}_Iter{it}_Sample{str(j).zfill(mag)}"
            r = uc.run_ucs_command(job["bpmjax_python"], base, values_of(p), job["specimen"],
                                   os.path.join(work, "runs", name), nice=job.get("nice", 0))
            s = r["summary"] or {}
            got = {k: s.get(k) for k in OBS}
            ok = all(isinstance(got[k], (int, float)) and math.isfinite(got[k]) for k in OBS)
            err = {k: (got[k] / targets[k] - 1.0) if ok else None for k in OBS}
            met = ok and bool(s.get("quasi_static")) and all(abs(err[k]) <= tol[k] for k in OBS)
            runs.append({"iteration": it, "sample": j, "params": dict(zip(PARAMS, p)), "achieved": got, "errors": err,
                         "quasi_static": s.get("quasi_static"), "met": met, "returncode": r["returncode"],
                         "process_seconds": r["process_seconds"], "run_seconds": r["run_seconds"],
                         "elapsed_seconds": time.perf_counter() - t0})
            print(f"GrainLearning run {len(runs)} (iteration {it}, sample {j}): "
                  + (", ".join(f"{k} {got[k]:.4g} ({100 * err[k]:+.1f} %)" for k in OBS) if ok else
                     f"no figures (exit {r['returncode']}): {r['stderr_tail'][-300:]}")
                  + f", {r['process_seconds']:.0f} s", flush=True)
            # a run without figures is put far from the observation (GrainLearning needs a number for each)
            sim = {k: (got[k] if ok else 0.0) for k in OBS}
            uc_write(f"{name}_sim.txt", sim)
            uc_write(f"{name}_param.txt", dict(zip(PARAMS, p)))
            save(runs, "running")
            if met:
                raise Stop("met")
            if len(runs) >= job["budget"]:  # the run that spends the budget ends the calibration
                raise Stop("budget")

    lo, hi = job["box"]["min"], job["box"]["max"]
    # the observation weights: each observable's relative tolerance squared (GrainLearning scales the covariance by
    # the observation squared, scale_cov_with_max False: relative errors)
    w = [float(tol[k]) ** 2 for k in OBS]
    calib = BayesianCalibration.from_dict({
        "num_iter": int(math.ceil(job["budget"] / job["num_samples"])),
        "callback": callback,
        "system": {
            "system_type": IODynamicSystem,
            "param_names": list(PARAMS), "param_min": lo, "param_max": hi,
            "num_samples": job["num_samples"],
            "obs_data_file": os.path.join(work, "obs.txt"), "obs_names": list(OBS), "ctrl_name": "step",
            "sim_name": "ucs", "sim_data_dir": os.path.join(work, "sim_data"), "sim_data_file_ext": ".txt",
            "inv_obs_weight": w,
        },
        "inference": {"Bayes_filter": {"ess_target": 0.3, "scale_cov_with_max": False},
                      "sampling": {"max_num_components": 2, "random_state": 0}},
        "save_fig": -1,
        "threads": 1,
    })
    stopped = "grainlearning"  # its own criterion, or its iterations all run
    try:
        calib.run()
    except Stop as e:
        stopped = e.reason
    except Exception as e:  # noqa: BLE001 (GrainLearning's own failure is a result: kept with the runs so far)
        stopped = f"GrainLearning raised {type(e).__name__}: {str(e).splitlines()[0][:200]}"
        print(stopped, flush=True)
    save(runs, stopped, calib.curr_iter + 1)
    return 0


def uc_write(path: str, data: dict):
    """One row of named columns, GrainLearning's text format (``grainlearning.tools.get_keys_and_data``)."""
    with open(path, "w") as fh:
        fh.write("# " + " ".join(data) + "\n" + " ".join(repr(float(v)) for v in data.values()) + "\n")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
