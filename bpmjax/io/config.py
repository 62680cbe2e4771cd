"""Config files (TOML): reading, and checking a table against its schema.

Shared by every input file (scene files, UCS configs, sweep files): an unknown key, a wrong
type or a missing required key raises ``SceneError`` naming the file, the section, the key
and what is expected.  A schema maps key -> (kind, default); kinds: "number", "int", "bool",
"str", "vector", "material", "dt", "box", "domain", "indices", "any" (unchecked); the default
``_REQUIRED`` marks a required key.
"""
from __future__ import annotations

import tomllib

import numpy as np

from bpmjax.core.errors import InputError


class SceneError(InputError):
    """A malformed scene: the message names the key and what is expected."""


# section -> key -> (kind, default); kind: "number", "int", "bool", "str", "vector", "numbers", "any"
_REQUIRED = object()  # marks a required key in a schema


def _where(path, section, key):
    return f"{path}: [{section}] {key}"


def _check(path, section, key, kind, value):
    w = _where(path, section, key)
    num = (int, float)
    if kind == "number":
        if isinstance(value, bool) or not isinstance(value, num):
            raise SceneError(f"{w}: expected a number, got {value!r}")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(f"{w}: expected an integer, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise SceneError(f"{w}: expected true or false, got {value!r}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise SceneError(f"{w}: expected a string, got {value!r}")
        return value
    if kind == "vector":
        if not (isinstance(value, list) and len(value) == 3 and all(isinstance(v, num) and not isinstance(v, bool) for v in value)):
            raise SceneError(f"{w}: expected a vector of three numbers like [0.0, 0.0, -9.81], got {value!r}")
        return [float(v) for v in value]
    if kind == "material":
        if isinstance(value, num) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, list) and value and all(isinstance(v, num) and not isinstance(v, bool) for v in value):
            return [float(v) for v in value]
        raise SceneError(f"{w}: expected a number or a list of numbers (one per material tag), got {value!r}")
    if kind == "dt":
        if value == "auto":
            return value
        if isinstance(value, num) and not isinstance(value, bool) and value > 0:
            return float(value)
        raise SceneError(f'{w}: expected a positive number of seconds or "auto", got {value!r}')
    if kind == "box":
        ok = isinstance(value, list) and len(value) == 2 and all(
            isinstance(c, list) and len(c) == 3 and all(isinstance(v, num) and not isinstance(v, bool) for v in c) for c in value
        )
        if not ok:
            raise SceneError(f"{w}: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] (m), got {value!r}")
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
        raise SceneError(f'{w}: expected a list of particle indices or "all", got {value!r}')
    return value


def read_toml(path: str, text: str | None = None) -> tuple[str, dict]:
    """(text, parsed dict) of a TOML file, or SceneError naming the file (and line, for syntax)."""
    if text is None:
        try:
            with open(path, "rb") as fh:
                raw = fh.read()
        except OSError as e:
            raise SceneError(f"{path}: cannot read the file ({e.strerror})") from None
        text = raw.decode("utf-8", errors="replace")
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None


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
