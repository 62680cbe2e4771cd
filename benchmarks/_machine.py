"""Machine description recorded with every benchmark figure."""
from __future__ import annotations

import os
import platform


def machine_info() -> dict:
    import jax
    import numpy as np

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "device": str(jax.devices()[0]),
        "python": platform.python_version(),
        "load_avg_1min": os.getloadavg()[0],
    }


def write_json(name: str, payload: dict, out_dir: str | None = None) -> str:
    """``payload`` as ``<out_dir>/<name>.json`` (default ``benchmarks/results``); returns the path."""
    import json

    here = out_dir or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
    os.makedirs(here, exist_ok=True)
    path = os.path.join(here, f"{name}.json")
    with open(path, "w") as fh:
        json.dump(payload, fh, indent=2)
    return path


def rss_mib() -> float:
    """Resident memory of this process now (MiB, /proc/self/status VmRSS); NaN where unavailable."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def save_results(name: str, payload: dict, out_dir: str | None, plot=None) -> str:
    """Write ``<out_dir>/<name>.json`` and, with ``plot(png_path)``, ``<name>.png``; print both paths."""
    path = write_json(name, payload, out_dir)
    print("written:", path)
    if plot is not None:
        png = path[: -len(".json")] + ".png"
        try:
            plot(png)
            print("written:", png)
        except ImportError:
            print("(matplotlib missing: no plot)")
    return path
