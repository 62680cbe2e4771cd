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
        "load_avg_1_5_15min": list(os.getloadavg()),
    }


def step_costs(seconds, steps: int, n_particles: int, n_beams: int) -> dict:
    """Cost per step of a list of timed calls of ``steps`` steps each, in the two units the benchmarks report side
    by side (issue #16 item 5): microseconds per particle-step and nanoseconds per beam-step (median, min, max
    over the calls).  Beam densities differ between scenes (5-17 beams per particle), so neither unit alone
    compares two benchmarks; ``ns_per_beam_step`` is None when there are no beams."""
    import numpy as np

    t = np.asarray(seconds, float) / steps
    out = {}
    for name, n, scale in (("us_per_particle_step", n_particles, 1e6), ("ns_per_beam_step", n_beams, 1e9)):
        if n:
            per = t / n * scale
            out.update({f"{name}_median": float(np.median(per)), f"{name}_min": float(per.min()),
                        f"{name}_max": float(per.max())})
        else:
            out.update({f"{name}_median": None, f"{name}_min": None, f"{name}_max": None})
    return out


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
