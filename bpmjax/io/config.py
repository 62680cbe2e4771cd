"""Config files (TOML): reading, and checking a table against its schema.

Shared by every input file (scene files, UCS configs, sweep files): an unknown key, a wrong
type, a value out of its range or a missing required key raises ``SceneError`` naming the
file, the section, the key and what is expected.  A schema maps key -> (kind, default); the
default ``_REQUIRED`` marks a required key (a default is never checked: ``None`` means "not
given").

Kinds:

* numbers (``NUMBER_KINDS``): "number" (any finite number), "positive", "nonnegative",
  "fraction" ([0, 1]), "open_fraction" ((0, 1)), "poisson" ((-1, 0.5)), "modulus" (positive,
  ``inf`` allowed: rigid), "restitution" ((0, 1]), "local_damping" ([0, 1)),
  "capacity_factor" ([1, ``MAX_CAPACITY_FACTOR``]).  NaN is never a value, and infinity only
  where a kind says so;
* integers: "int" (any), "count" (>= 1), "natural" (>= 0, e.g. seeds);
* "material" or "material:<number kind>": a number or a list of numbers, one per material tag;
* "bool", "str", "vector" (three finite numbers), "dt" (positive seconds or "auto"), "box",
  "domain", "indices", "any" (unchecked here; the reader checks it).
"""
from __future__ import annotations

import math
import tomllib

import numpy as np

from bpmjax.core.errors import InputError


class SceneError(InputError):
    """A malformed scene: the message names the key and what is expected."""


_REQUIRED = object()  # marks a required key in a schema

#: the most a neighbour list may be oversized ([contacts] capacity_factor): more only costs memory
MAX_CAPACITY_FACTOR = 64.0
#: the most memory the per-step records of one run may take (the runner keeps every step's
#: energies and group / wall forces until the end): caps [simulation] steps, [loading] max_steps
MAX_RECORD_BYTES = 4 * 2**30
#: the most material tags a model may have (each tag is a row of every per-material parameter)
MAX_MATERIALS = 1024

# kind -> (low, low included, high, high included, inf allowed, what is expected)
NUMBER_KINDS = {
    "number": (-math.inf, False, math.inf, False, False, "a finite number"),
    "positive": (0.0, False, math.inf, False, False, "a positive finite number"),
    "nonnegative": (0.0, True, math.inf, False, False, "a finite number >= 0"),
    "fraction": (0.0, True, 1.0, True, False, "a fraction from 0 to 1"),
    "open_fraction": (0.0, False, 1.0, False, False, "a fraction strictly between 0 and 1"),
    "poisson": (-1.0, False, 0.5, False, False, "a Poisson's ratio strictly between -1 and 0.5"),
    "modulus": (0.0, False, math.inf, True, True, "a positive modulus in Pa (inf: rigid)"),
    "restitution": (0.0, False, 1.0, True, False, "a restitution coefficient above 0 and at most 1"),
    "local_damping": (0.0, True, 1.0, False, False, "a local damping coefficient from 0 to below 1"),
    "capacity_factor": (1.0, True, MAX_CAPACITY_FACTOR, True, False,
                        f"a factor from 1 to {MAX_CAPACITY_FACTOR:g} (the neighbour list's headroom)"),
}
INT_KINDS = {"int": (None, "an integer"), "count": (1, "a positive integer"), "natural": (0, "an integer >= 0")}


def _where(path, section, key):
    return f"{path}: [{section}] {key}"


def _show(value, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (a message stays one readable line)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def in_range(kind: str, value: float) -> bool:
    """Whether a number lies in the range of a number kind (``NUMBER_KINDS``)."""
    lo, lo_in, hi, hi_in, inf_ok, _ = NUMBER_KINDS[kind]
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not inf_ok):
        return False
    return (v >= lo if lo_in else v > lo) and (v <= hi if hi_in else v < hi)


def check_number(where: str, kind: str, value) -> float:
    """``value`` as a float when it is a number of ``kind``, else SceneError at ``where``."""
    what = NUMBER_KINDS[kind][-1]
    if not _is_number(value):
        raise SceneError(f"{where}: expected {what}, got {_show(value)}")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond the float range
        raise SceneError(f"{where}: expected {what}, got an integer too large to be a number ({str(value)[:12]}...)") from None
    if not in_range(kind, v):
        hint = "; write a number in its place" if math.isnan(v) else ""
        raise SceneError(f"{where}: expected {what}, got {_show(value)}{hint}")
    return v


def _check(path, section, key, kind, value):
    w = _where(path, section, key)
    if kind in NUMBER_KINDS:
        return check_number(w, kind, value)
    if kind in INT_KINDS:
        low, what = INT_KINDS[kind]
        if isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low):
            raise SceneError(f"{w}: expected {what}, got {_show(value)}")
        return value
    if isinstance(kind, str) and kind.partition(":")[0] == "material":
        sub = kind.partition(":")[2] or "number"
        what = NUMBER_KINDS[sub][-1]
        if _is_number(value):
            return check_number(w, sub, value)
        if isinstance(value, list) and value and all(_is_number(v) for v in value):
            if len(value) > MAX_MATERIALS:
                raise SceneError(f"{w}: {len(value)} values; at most {MAX_MATERIALS} material tags are supported")
            return [check_number(f"{w} (material tag {k})", sub, v) for k, v in enumerate(value)]
        raise SceneError(f"{w}: expected {what} or a list of them (one per material tag), got {_show(value)}")
    if kind == "bool":
        if not isinstance(value, bool):
            raise SceneError(f"{w}: expected true or false, got {_show(value)}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise SceneError(f"{w}: expected a string, got {_show(value)}")
        return value
    if kind == "vector":
        if not (isinstance(value, list) and len(value) == 3 and all(_is_number(v) for v in value)):
            raise SceneError(f"{w}: expected a vector of three numbers like [0.0, 0.0, -9.81], got {_show(value)}")
        return [check_number(w, "number", v) for v in value]
    if kind == "dt":
        if value == "auto":
            return value
        if _is_number(value) and in_range("positive", value):
            return float(value)
        raise SceneError(f'{w}: expected a positive number of seconds or "auto", got {_show(value)}')
    if kind == "box":
        ok = isinstance(value, list) and len(value) == 2 and all(
            isinstance(c, list) and len(c) == 3 and all(_is_number(v) for v in c) for c in value
        )
        if not ok or not all(in_range("number", v) for c in value for v in c):
            raise SceneError(f"{w}: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] (finite, m), got {_show(value)}")
        return np.asarray(value, np.float64)
    if kind == "domain":
        if value in ("auto", "off"):
            return value
        return _check(path, section, key, "box", value).tolist()
    if kind == "indices":
        if value == "all":
            return value
        if isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return value
        raise SceneError(f'{w}: expected a list of particle indices or "all", got {_show(value)}')
    return value


def record_step_limit(n_groups: int, n_walls: int) -> int:
    """The most steps one run may record within ``MAX_RECORD_BYTES`` (float64 per-step measures:
    eight scalars and a force and a position per group and wall, held twice while gathered)."""
    per_step = 2 * (8 * 8 + 48 * (n_groups + n_walls))
    return MAX_RECORD_BYTES // per_step


def read_toml(path: str, text: str | None = None) -> tuple[str, dict]:
    """(text, parsed dict) of a TOML file, or SceneError naming the file (and line, for syntax)."""
    if text is None:
        try:
            with open(path, "rb") as fh:
                raw = fh.read()
        except OSError as e:
            raise SceneError(f"{path}: cannot read the file ({e.strerror})") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            line = raw[: e.start].count(b"\n") + 1
            raise SceneError(f"{path}: line {line}: byte {raw[e.start]:#04x} is not UTF-8 text; save the file as UTF-8 "
                             f"(TOML files are UTF-8)") from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise SceneError(f"{path}: not valid TOML here: arrays or tables nested too deeply; flatten them") from None


def validate_section(path: str, section: str, given, keys: dict) -> dict:
    """Check one table against its schema (unknown, missing, mistyped keys); defaults filled in."""
    if not isinstance(given, dict):
        raise SceneError(f"{path}: [{section}] must be a table")
    for key in given:
        if key not in keys:
            raise SceneError(f"{_where(path, section, key)}: unknown key; known keys: {', '.join(keys)}")
    vals = {}
    for key, (kind, default) in keys.items():
        if key in given:
            vals[key] = _check(path, section, key, kind, given[key])
        elif default is _REQUIRED:
            raise SceneError(f"{_where(path, section, key)}: required key is missing")
        else:
            vals[key] = default
    return vals
