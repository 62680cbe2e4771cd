"""``bpmjax ucs`` as an external command, the way a calibration tool outside bpmjax drives it.

Pure Python (``tomllib``, ``subprocess``, ``json``): imported by ``bench_calibrate.py`` (the project's venv) and by
``_grainlearning_driver.py`` (GrainLearning's own venv, numpy < 2, no jax), so both write a candidate's config the
same way.

A candidate is (E_b, strain threshold, angle threshold, diameter ratio).  Its config is the base config (the
calibration's UCS config, written out by ``bench_calibrate.py``) with those four ``[beams]`` values and, so that the
run is the one ``calibrate.fit.Fitter.hard_run`` makes at the same values, the similarity rule of
``bpmjax.scenes.ucs.candidate_params`` for the loading: platen speed and viscous damping x sqrt(E_b / E_b,base).
The time step stays ``"auto"`` (the critical step at the candidate's own stiffness, which is what the rule's
dt / sqrt(lambda) and the diameter-ratio rebuild give); the contact modulus follows the beam modulus when the base
leaves it unset.  ``bench_calibrate.py`` checks the equivalence on one point (external run against in-process run).
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import time
import tomllib

#: the [beams] keys a candidate sets
CANDIDATE_KEYS = ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "inf" if v > 0 else "-inf"
    return json.dumps(v)


def toml_text(sections: dict) -> str:
    """A TOML file of {section: {key: scalar or list}} (the UCS config's shape)."""
    lines = []
    for section, vals in sections.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in vals.items() if v is not None]
        lines.append("")
    return "\n".join(lines)


def read_base(path: str) -> dict:
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def candidate_sections(base: dict, values: dict) -> dict:
    """The config sections of candidate ``values`` ({CANDIDATE_KEYS: float}) on ``base`` (parsed TOML)."""
    out = {s: dict(v) for s, v in base.items()}
    e0 = base["beams"]["youngs_modulus"]
    e0 = float(e0[0] if isinstance(e0, list) else e0)
    root = math.sqrt(float(values["youngs_modulus"]) / e0)
    out["beams"].update({k: float(values[k]) for k in CANDIDATE_KEYS})
    out["platens"]["speed"] = float(base["platens"]["speed"]) * root
    out["damping"]["viscous"] = float(base["damping"]["viscous"]) * root
    if out["contacts"].get("youngs_modulus") is not None:
        out["contacts"]["youngs_modulus"] = float(base["contacts"]["youngs_modulus"]) * root ** 2
    return out


def run_ucs_command(python: str, base: dict, values: dict, specimen: str, out_dir: str, nice: int = 0) -> dict:
    """Write ``out_dir/config.toml`` for ``values`` and run ``bpmjax ucs`` on ``specimen`` into ``out_dir``.

    Returns {"summary": summary.json or None, "process_seconds": the whole command's wall time (interpreter and
    JAX start, build, compile, run, output files), "run_seconds": the run's own (summary ``wall_seconds``),
    "returncode", "stderr_tail"}.  ``--allow-dynamic``: a run that fails the quasi-static check is kept, as
    ``Fitter.hard_run`` keeps it (``quasi_static="ignore"``)."""
    os.makedirs(out_dir, exist_ok=True)
    cfg = os.path.join(out_dir, "config.toml")
    with open(cfg, "w") as fh:
        fh.write(toml_text(candidate_sections(base, values)))
    cmd = ([] if not nice else ["nice", "-n", str(nice)]) + [
        python, "-m", "bpmjax", "ucs", "--config", cfg, "--specimen", specimen, "--out", os.path.join(out_dir, "run"),
        "--quiet", "--allow-dynamic"]
    env = dict(os.environ, MPLBACKEND="Agg")
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    path = os.path.join(out_dir, "run", "summary.json")
    summary = None
    if os.path.exists(path):
        with open(path) as fh:
            summary = json.load(fh)
    return {"summary": summary, "process_seconds": seconds,
            "run_seconds": None if summary is None else summary.get("wall_seconds"),
            "returncode": p.returncode, "stderr_tail": p.stderr[-1500:]}
