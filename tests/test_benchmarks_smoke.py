"""Smoke test of every benchmark script: ``python benchmarks/<script>.py --tiny --out DIR`` exits 0 and writes JSON.

Scripts are discovered by glob: every ``benchmarks/bench_*.py`` and every other ``benchmarks/*.py``
(not starting with ``_``) that declares a ``--tiny`` option, so a new benchmark is covered without
editing this file.  Each runs in its own subprocess with a timeout, output into ``tmp_path`` (never
``benchmarks/results``).  No timing is asserted.

The selected scripts are run two at a time (the work is mostly single-threaded XLA compilation),
once per session, by a module fixture; each test then checks its script.  Scripts whose tiny run
compiles many models or gradients are marked ``slow`` (listed in ``SLOW`` with the reason), so that
the default suite's share stays near 90 s on the 2-core machine.
"""
from __future__ import annotations

import concurrent.futures
import glob
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
TIMEOUT_S = 600  # per script; a hang, not a slow machine, should trip it

# tiny runs that cannot be made short: each compiles several models, a gradient or runs an external code
SLOW = {
    "bench_calibrate": "a calibration and the other methods' runs (several hard UCS runs; 430 s tiny at load ~14)",
    "bench_contact_stage": "compiles 6 engine steps (3 cases x 2 precisions)",
    "bench_gradient": "compiles reverse-mode gradients through rollouts (tens of seconds each)",
    "bench_lammps": "runs LAMMPS as well, in subprocesses",
    "bench_scaling": "a fresh process per size, each compiling the full and beams-only steps",
    "bench_speed_error": "three UCS runs in two precisions",
    "bench_sweep": "batched UCS sweep (measured 166 s tiny, run two at a time, load ~5)",
    "stability": "long hard cases, several UCS runs (measured 157 s tiny, run two at a time, load ~5)",
    "bench_terms": "compiles each optional term three ways (94 s tiny)",
    "bench_ucs": "UCS runs at several speeds and time steps (71 s tiny)",
    "bench_contacts": "compiles contact steps for several pair counts (87 s tiny beside another test file)",
    "bench_poisson_reach": "builds and runs an elastic UCS set-up (the UCS path is covered by test_ucs)",
    "bench_heldout": "two calibrations (bpmjax-calibrate fit subprocesses, 2 seeds each)",
    "bench_recovery": "a calibration with its Gauss-Newton checks (2 seeds, 2 steps: about 15 hard checks)",
    "bench_stages": "two processes, each compiling the walls step and tracing it with the profiler (60 s tiny, load ~2)",
    "bench_gpu": "runs bench_scaling's and bench_sweep's tiny runs (both slow) and a 15 s UCS run (187 s tiny, load ~4)",
}
# measured tiny wall times, two at a time, load average ~5 on the 2-core machine: calibrate 472 s,
# contact_stage 326 s, gradient 115 s, lammps 54 s, scaling 58 s, speed_error 118 s (slow);
# contacts 15 s, engine 26 s, pack 9 s, terms 94 s, ucs 71 s (default suite, ~110 s in all at that load)


def discover():
    out = []
    for path in sorted(glob.glob(str(BENCH / "*.py"))):
        name = Path(path).stem
        if name.startswith("_"):
            continue
        if name.startswith("bench_") or "--tiny" in Path(path).read_text():
            out.append(name)
    return out


SCRIPTS = discover()


def _run(name: str, out_dir: Path) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, MPLBACKEND="Agg", JAX_PLATFORMS="cpu")
    cmd = [sys.executable, str(BENCH / f"{name}.py"), "--tiny", "--out", str(out_dir)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
        rc, log = p.returncode, (p.stdout[-3000:] + "\n--- stderr ---\n" + p.stderr[-3000:])
    except subprocess.TimeoutExpired:
        rc, log = None, f"timed out after {TIMEOUT_S} s"
    jsons = sorted(str(p) for p in out_dir.rglob("*.json"))
    return {"rc": rc, "log": log, "json": jsons, "seconds": time.perf_counter() - t0}


@pytest.fixture(scope="module")
def smoke_runs(request, tmp_path_factory):
    """Run every script selected in this session (after -k / -m), two at a time."""
    names = []
    for item in request.session.items:
        if item.module is sys.modules[__name__] and hasattr(item, "callspec"):
            names.append(item.callspec.params["script"])
    base = tmp_path_factory.mktemp("bench_smoke")
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        futures = {n: pool.submit(_run, n, base / n) for n in dict.fromkeys(names)}
        return {n: f.result() for n, f in futures.items()}


@pytest.mark.parametrize(
    "script", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in SCRIPTS]
)
def test_benchmark_tiny_run(script, smoke_runs):
    res = smoke_runs[script]
    print(f"{script} --tiny: {res['seconds']:.1f} s wall (run two at a time)")
    assert res["rc"] is not None, f"{script}: {res['log']}"
    assert res["rc"] == 0, f"{script} --tiny exited {res['rc']}:\n{res['log']}"
    assert res["json"], f"{script} --tiny wrote no JSON into its --out directory:\n{res['log']}"


def test_discovery_finds_the_benchmarks():
    assert {"bench_engine", "bench_scaling", "bench_gradient", "bench_terms", "bench_speed_error"} <= set(SCRIPTS)
    assert "bench_beam_loads" in SCRIPTS and "bench_beam_loads" not in SLOW  # tiny: 25 s alone at load ~4
    assert "lammps_export" not in SCRIPTS or "--tiny" in (BENCH / "lammps_export.py").read_text()
