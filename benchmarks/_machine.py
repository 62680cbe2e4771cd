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
