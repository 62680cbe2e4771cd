"""The long correctness checks: every test marked ``slow``, run and timed (pass/fail and seconds per test).

The default suite (``pytest -m "not slow"``) keeps within its time budget on 2 cores by leaving the
long cases out; they are not dropped: this script runs them (``pytest -m slow``) and records each
one's outcome and wall time in ``benchmarks/results/validation.json``, with the machine and its load.
Exit code: pytest's (0 when every slow test passed).

    python benchmarks/validation.py [--tiny] [--out DIR] [-k EXPR]

``--tiny``: only the quickest slow test that needs no external program (the smoke test's check that
this script works); ``-k``: pytest's selection, to run a subset.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET

from _machine import machine_info, save_results

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = "test_metrics_stop_where or test_shipped_sweep"  # fast tests, so --tiny checks the plumbing only


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="a smoke run (two fast tests, not the slow set)")
    ap.add_argument("--out", help="output folder (default benchmarks/results)")
    ap.add_argument("-k", dest="select", help="pytest -k expression")
    args = ap.parse_args(argv)
    junit = os.path.join(tempfile.mkdtemp(prefix="bpmjax-validation-"), "junit.xml")
    marker = "not slow" if args.tiny else "slow"
    select = TINY if args.tiny else args.select
    cmd = [sys.executable, "-m", "pytest", "-m", marker, "-q", "-p", "no:cacheprovider", f"--junitxml={junit}"]
    if select:
        cmd += ["-k", select]
    if args.tiny:
        cmd += ["tests/test_sweep.py"]
    t0 = time.perf_counter()
    code = subprocess.call(cmd, cwd=ROOT)
    wall = time.perf_counter() - t0
    tests = []
    if os.path.exists(junit):
        for case in ET.parse(junit).getroot().iter("testcase"):
            outcome = "passed"
            for tag in ("failure", "error", "skipped"):
                if case.find(tag) is not None:
                    outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
            tests.append({"test": f"{case.get('classname')}::{case.get('name')}", "outcome": outcome,
                          "seconds": float(case.get("time", 0.0))})
    print(f"{'test':<90} {'outcome':>8} {'s':>8}")
    for t in tests:
        print(f"{t['test']:<90} {t['outcome']:>8} {t['seconds']:>8.1f}")
    print(f"{len(tests)} tests, {sum(t['outcome'] == 'passed' for t in tests)} passed, {wall:.0f} s, pytest exit {code}")
    save_results("validation" + ("_tiny" if args.tiny else ""), {
        "machine": machine_info(), "command": " ".join(cmd[1:]), "wall_seconds": wall, "exit_code": code,
        "tests": tests,
    }, args.out)
    return code


if __name__ == "__main__":
    sys.exit(main())
