"""JSON outputs that every JSON reader accepts: a number that is not finite is written as ``null``.

Python's ``json`` writes NaN and infinity as ``NaN`` / ``Infinity``, which are not JSON (``jq``,
JavaScript and most other readers refuse them).  In the outputs a ``null`` figure means *not defined
for this run* (a modulus of a curve with no loading branch, a quasi-static error with no pre-peak
point to judge, a score of a run that gave no figure); docs/commands.md says so.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np


def finite_or_none(obj):
    """``obj`` with NumPy scalars and arrays as Python values and every non-finite float as None."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_or_none(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def write_json(path: str, obj, indent: int = 2) -> None:
    """Write ``obj`` to ``path`` as strict JSON (``finite_or_none``), atomically (a temporary name, renamed)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(finite_or_none(obj), fh, indent=indent, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)
