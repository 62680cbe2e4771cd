"""Does a refit on held-out disorder seeds land inside the fit's 2 sigma? (issue #14, item 5)

    python benchmarks/bench_heldout.py                    # the main job on seeds 0-7, then on 8-15 (about 6 minutes)
    python benchmarks/bench_heldout.py --reference DIR    # reuse a finished main job in DIR (its params.json, seeds 0-7)
    python benchmarks/bench_heldout.py --tiny --out DIR   # smoke run: 2 seeds per fit (0-1, then 2-3)

Both fits are the command users run (``bpmjax-calibrate fit``, default rock and specimen, in a subprocess); the
second one's config is the default with ``[beams] seed`` moved past the first fit's seeds, so the two share no
disorder realisation.  For every fitted parameter the first fit reports as identifiable, the figure is
z = log(value_heldout / value_first) / sigma_relative_first (sigma_relative: the sd of the log parameter from the
Laplace covariance) and whether |z| <= 2; the combined z (both fits' sigmas in quadrature) is reported beside it.
A parameter that is not identifiable is listed with its two values and not judged (its sigma is the prior's).
Printed, and written as ``heldout.json`` into ``--out`` (default benchmarks/results), with both fits' achieved
metrics and wall times and the machine's load before each.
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
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)
from _machine import machine_info, save_results  # noqa: E402

PARAMETERS = ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio", "weibull_modulus")


def fit(out_dir: str, seeds: int, first_seed: int, work: str) -> dict:
    """``bpmjax-calibrate fit`` (the default job) on seeds first_seed .. first_seed + seeds - 1, into ``out_dir``."""
    from calibrate.defaults import DEFAULT_CONFIG

    with open(DEFAULT_CONFIG) as fh:
        text = fh.read()
    cfg = os.path.join(work, f"default_seed{first_seed}.toml")
    with open(cfg, "w") as fh:
        fh.write(text + f"\n[beams]\nseed = {first_seed}\n")
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "calibrate", "fit", "--config", cfg, "--seeds", str(seeds),
                           "--out", out_dir, "--overwrite", "--quiet"], cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1):
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
        raise SystemExit(f"the fit on seeds from {first_seed} failed with exit code {proc.returncode}")
    return {"exit_code": proc.returncode, "wall_seconds": wall, "load_avg_1min_before": load,
            **read(out_dir)}


def read(out_dir: str) -> dict:
    with open(os.path.join(out_dir, "params.json")) as fh:
        params = json.load(fh)
    with open(os.path.join(out_dir, "summary.json")) as fh:
        summary = json.load(fh)
    return {"params": {k: params[k] for k in PARAMETERS if k in params},
            "achieved": {k: v.get("achieved") for k, v in summary["metrics"].items()},
            "seeds": summary.get("seeds"), "status": summary.get("status")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reference", default=None, help="a finished main job's folder (seeds 0-7) instead of fitting again")
    ap.add_argument("--seeds", type=int, default=8, help="disorder seeds per fit (default 8, as the main job)")
    ap.add_argument("--tiny", action="store_true", help="smoke run: 2 seeds per fit")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory for heldout.json")
    args = ap.parse_args(argv)
    k = 2 if args.tiny else args.seeds
    with tempfile.TemporaryDirectory() as work:
        if args.reference:
            first = {"exit_code": None, "wall_seconds": None, "load_avg_1min_before": None, **read(args.reference)}
        else:
            first = fit(os.path.join(work, "first"), k, 0, work)
        heldout = fit(os.path.join(work, "heldout"), k, k, work)
    rows = {}
    for name, p in first["params"].items():
        q = heldout["params"].get(name)
        if q is None or not p.get("fitted", True) or "value" not in p:
            continue
        row = {"first": p["value"], "heldout": q["value"], "log_ratio": math.log(q["value"] / p["value"]),
               "identifiable": p.get("identifiable"), "sigma_relative_first": p.get("sigma_relative"),
               "sigma_relative_heldout": q.get("sigma_relative")}
        if p.get("identifiable") and p.get("sigma_relative"):
            row["z"] = row["log_ratio"] / p["sigma_relative"]
            row["inside_2_sigma"] = bool(abs(row["z"]) <= 2.0)
            if q.get("sigma_relative"):
                row["z_combined"] = row["log_ratio"] / math.hypot(p["sigma_relative"], q["sigma_relative"])
        rows[name] = row
        judged = (f"z = {row['z']:+.2f} ({'inside' if row['inside_2_sigma'] else 'OUTSIDE'} 2 sigma)"
                  if "z" in row else "not identifiable: not judged")
        print(f"{name}: first {row['first']:.6g}, held-out {row['heldout']:.6g} (log ratio {row['log_ratio']:+.3f}); "
              f"{judged}", flush=True)
    for f, what in ((first, "first"), (heldout, "held-out")):
        ach = ", ".join(f"{m} {v:.4g}" for m, v in f["achieved"].items() if isinstance(v, (int, float)))
        wall = f"{f['wall_seconds']:.0f} s" if f["wall_seconds"] else "reused"
        print(f"{what} fit (seeds {f['seeds']}): exit {f['exit_code']}, {wall}; achieved {ach}; {f['status']}")
    payload = {"benchmark": "heldout", "tiny": args.tiny, "machine": machine_info(), "seeds_per_fit": k,
               "first": first, "heldout": heldout, "parameters": rows,
               "units": "values SI (Pa, 1, rad); z: log ratio / the first fit's sigma of the log parameter",
               "notes": "wall_seconds: the whole command (compile included) on a shared machine, an upper bound"}
    save_results("heldout_tiny" if args.tiny else "heldout", payload, args.out)
    inside = [r["inside_2_sigma"] for r in rows.values() if "inside_2_sigma" in r]
    return 0 if (args.tiny or all(inside)) else 1  # the smoke run reports only


if __name__ == "__main__":
    sys.exit(main())
