"""Calibration targets: what a simulated uniaxial compression test must match.

Two kinds of input, both checked at the boundary with messages that name the file, the line or key,
what is wrong and how to fix it (``TargetError``):

* a **lab curve** (``read_lab_curve``): a CSV with a header and the columns ``axial_strain``
  (fraction, compression positive) or ``axial_strain_percent``, ``axial_stress_MPa`` (compression
  positive) and optionally ``lateral_strain`` / ``lateral_strain_percent`` (extension negative: a
  bulging specimen has negative lateral strain).  Lines starting with ``#`` are comments; other
  columns are ignored, so a simulated ``curve.csv`` reads as well.
* **summary targets** (``read_targets``, ``rock_targets``, ``targets_from_curve``): E (GPa),
  Poisson's ratio, UCS (MPa), peak strain (fraction), the Brazilian tensile strength ``bts_mpa``
  (MPa, the ``bts_mpa`` of a ``bpmjax brazilian`` summary) and the crack initiation ratio
  ``crack_initiation_ratio`` (sigma_ci / UCS, dimensionless, in (0, 1]: the UCS scene's
  ``crack_initiation_mpa`` over its ``ucs_mpa``), each optional, with a relative tolerance and a weight
  per metric.  ``targets_from_string`` reads them from one line (``--targets "ucs_mpa=200,
  crack_initiation_ratio=0.45"``).

Metrics of a curve are always computed by ``bpmjax.metrics.ucs_metrics``, the same code that runs on
simulated curves, so E, nu and UCS mean the same on both sides.  NumPy only.
"""
from __future__ import annotations

import csv
import dataclasses
import difflib
import importlib.resources
import json
import math
import os
import re
import tomllib
import types
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from bpmjax.core.errors import InputError
from bpmjax.scenes.metrics import LABELS, labelled, ucs_metrics

__all__ = [
    "TargetError",
    "LabCurve",
    "read_lab_curve",
    "SummaryTargets",
    "read_targets",
    "targets_from_string",
    "Rock",
    "ROCKS",
    "rock_targets",
    "list_rocks",
    "targets_from_curve",
    "summary_from_metrics",
    "crack_initiation_ratio_of",
    "seed_crack_initiation_ratios",
    "common_strain_grid",
    "joint_curves",
    "resample",
    "METRICS",
    "UNITS",
    "DEFAULT_TOLERANCE",
    "DEFAULT_WEIGHT",
    "MIN_POINTS",
]

DEFAULT_TOLERANCE = 0.03  # relative
DEFAULT_WEIGHT = 1.0
MIN_POINTS = 10  # data rows a lab curve needs
MAX_STRAIN = 0.2  # a larger strain (as a fraction) is taken as a unit mistake (percent)
MAX_STRESS_MPA = 1e4  # a larger stress is taken as a unit mistake (Pa)
LATERAL_RATIO = 5.0  # lateral strain this many times the largest axial strain is taken as percent

METRICS = ("young_gpa", "poisson", "ucs_mpa", "peak_strain", "bts_mpa", "crack_initiation_ratio", "peak_lateral_strain",
           "post_peak_modulus_gpa", "direct_tension_mpa")
UNITS = {"young_gpa": "GPa", "poisson": "-", "ucs_mpa": "MPa", "peak_strain": "fraction", "bts_mpa": "MPa",
         "crack_initiation_ratio": "-", "peak_lateral_strain": "fraction, extension negative",
         "post_peak_modulus_gpa": "GPa", "direct_tension_mpa": "MPa"}
#: the tensile targets, each the strength of its own test: the Brazilian disc (``bpmjax brazilian``) and the direct
#: tension test of the UCS specimen (``bpmjax direct-tension``); a fit runs one of them (``calibrate.tension``)
TENSILE = ("bts_mpa", "direct_tension_mpa")
YOUNG_KINDS = ("tangent", "secant")

# CSV column names
STRAIN = "axial_strain"
STRAIN_PCT = "axial_strain_percent"
STRESS = "axial_stress_MPa"
LATERAL = "lateral_strain"
LATERAL_PCT = "lateral_strain_percent"
COLUMNS = (STRAIN, STRAIN_PCT, STRESS, LATERAL, LATERAL_PCT)


class TargetError(InputError):
    """Bad calibration-target input; the message names the file (and line or key) and the fix."""


def _suggest(name: str, choices, cutoff: float = 0.6) -> str:
    """' (did you mean 'x'?)' for the closest choice, or ''."""
    lower = {c.lower(): c for c in choices}
    hit = difflib.get_close_matches(name.lower(), list(lower), n=1, cutoff=cutoff)
    return f" (did you mean '{lower[hit[0]]}'?)" if hit else ""


# --------------------------------------------------------------------------------------------------
# lab curves


@dataclass(eq=False)
class LabCurve:
    """A measured (or simulated) stress–strain curve.

    axial_strain: fraction, compression positive, strictly increasing.
    axial_stress_mpa: MPa, compression positive.
    lateral_strain: fraction, extension negative, or None.
    source: where it came from (the CSV path).
    warnings: things that are allowed but worth saying (e.g. the curve stops before its peak).
    stress_sd_mpa: the lab scatter of the stress at each strain, MPa (the mean curve of several specimens,
        ``joint_curves``: their standard deviation), or None.
    """

    axial_strain: np.ndarray
    axial_stress_mpa: np.ndarray
    lateral_strain: np.ndarray | None = None
    source: str = ""
    warnings: tuple[str, ...] = ()
    stress_sd_mpa: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.axial_strain)

    @property
    def peak_index(self) -> int:
        return int(np.argmax(self.axial_stress_mpa))

    @property
    def reached_peak(self) -> bool:
        """False when the stress is still rising at the last point."""
        return self.peak_index < len(self) - 1

    def metrics(self) -> dict:
        """``bpmjax.metrics.ucs_metrics`` of this curve (stress unit MPa, moduli MPa)."""
        return ucs_metrics(self.axial_strain, self.axial_stress_mpa, self.lateral_strain)


def _read_text(path: str, what: str) -> str:
    if not os.path.exists(path):
        raise TargetError(f"{path}: no such file; check the path (a relative path is taken from {os.getcwd()})")
    if os.path.isdir(path):
        raise TargetError(f"{path}: is a directory; give the path of the {what} file itself")
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as e:
        raise TargetError(f"{path}: cannot read the file ({e.strerror})") from None
    if raw.startswith(b"PK\x03\x04") or b"\x00" in raw:
        raise TargetError(f"{path}: is a binary file (an Excel workbook?), not a {what}; export it as plain text")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def _delimiter(header: str) -> str:
    if "," in header:
        return ","
    for d in (";", "\t"):
        if d in header:
            return d
    return ","


def _parse_row(line: str, delim: str, where: str = "") -> list[str]:
    try:
        return next(csv.reader([line], delimiter=delim), [])
    except csv.Error as e:  # e.g. a cell longer than the csv module's field limit
        raise TargetError(f"{where}: not a CSV row ({e}); each row holds plain numbers separated by '{delim}'") from None


def _resolve_columns(path: str, lineno: int, header: list[str]) -> dict[str, int]:
    """Index of each column used; errors for missing, ambiguous, duplicated or misspelt names."""
    where = f"{path}: line {lineno} (header)"
    seen = {}
    for i, name in enumerate(header):
        if name in seen and name in COLUMNS:
            raise TargetError(f"{where}: column '{name}' appears twice (columns {seen[name] + 1} and {i + 1}); keep one")
        seen.setdefault(name, i)
    for a, b in ((STRAIN, STRAIN_PCT), (LATERAL, LATERAL_PCT)):
        if a in seen and b in seen:
            raise TargetError(f"{where}: both '{a}' and '{b}' are given; keep one (the fraction or the percent column)")

    def missing(expected: str, alternative: str | None = None) -> TargetError:
        unknown = [h for h in header if h not in COLUMNS]
        hint = ""
        hit = difflib.get_close_matches(expected.lower(), [u.lower() for u in unknown], n=1, cutoff=0.5)
        if hit:
            found = next(u for u in unknown if u.lower() == hit[0])
            hint = f"; rename column '{found}' to '{expected}'"
        alt = f" (or '{alternative}')" if alternative else ""
        return TargetError(
            f"{where}: no column '{expected}'{alt}; the header has {', '.join(repr(h) for h in header)}{hint}. "
            f"Expected columns: {STRAIN} (or {STRAIN_PCT}), {STRESS}, optional {LATERAL} (or {LATERAL_PCT})"
        )

    if STRAIN not in seen and STRAIN_PCT not in seen:
        raise missing(STRAIN, STRAIN_PCT)
    if STRESS not in seen:
        raise missing(STRESS)
    # an unknown column that is nearly an expected name is a typo, not an extra column
    for h in header:
        if h in COLUMNS or not h:
            continue
        absent = [c for c in COLUMNS if c not in seen]
        hit = difflib.get_close_matches(h.lower(), [c.lower() for c in absent], n=1, cutoff=0.85)
        if hit:
            name = next(c for c in absent if c.lower() == hit[0])
            raise TargetError(f"{where}: column '{h}' is not a known name; did you mean '{name}'? rename it "
                              f"(or rename it to something else if it is an extra column to ignore)")
    return {c: seen[c] for c in COLUMNS if c in seen}


def _number(path: str, lineno: int, column: str, cell: str) -> float:
    cell = cell.strip()
    where = f"{path}: line {lineno}, column '{column}'"
    if not cell:
        raise TargetError(f"{where}: the cell is empty; every row needs a number in each used column: "
                          f"fill it in or remove the row")
    try:
        v = float(cell)
    except ValueError:
        hint = "cells must be plain numbers such as 0.0012 or 1.2e-3"
        if re.fullmatch(r"[-+]?\d+,\d+", cell):
            hint = f"use a decimal point ({cell.replace(',', '.')}), not a decimal comma"
        elif cell.endswith("%"):
            hint = "drop the % sign (name the column ..._percent instead)"
        raise TargetError(f"{where}: '{cell}' is not a number; {hint}") from None
    if not math.isfinite(v):
        raise TargetError(f"{where}: the value is {cell} (not a finite number); remove the row or fill in the value")
    return v


def read_lab_curve(path) -> LabCurve:
    """Read a lab stress–strain curve from CSV (see the module docstring for the columns).

    Strain comes back as a fraction (``*_percent`` columns are divided by 100), stress in MPa.
    Raises ``TargetError`` for bad input; a curve whose stress still rises at its last point is
    accepted with a note in ``LabCurve.warnings``.
    """
    path = os.fspath(path)
    text = _read_text(path, "CSV")
    content = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if not ln.lstrip().startswith("#")]
    while content and not content[0][1].strip():
        content.pop(0)
    while content and not content[-1][1].strip():
        content.pop()
    if not content:
        kind = "holds only comments" if text.strip() else "is empty"
        raise TargetError(f"{path}: the file {kind}; it needs a header line ({STRAIN},{STRESS}[,{LATERAL}]) "
                          f"and at least {MIN_POINTS} data rows")

    header_line, header_text = content[0]
    delim = _delimiter(header_text)
    header = [h.strip() for h in _parse_row(header_text, delim, f"{path}: line {header_line}")]
    try:
        [float(h) for h in header]
        numeric_header = True
    except ValueError:
        numeric_header = False
    if numeric_header:
        raise TargetError(f"{path}: line {header_line}: no header row (the line holds only numbers); the first "
                          f"line that is not a comment must name the columns, e.g. {STRAIN},{STRESS},{LATERAL}")
    cols = _resolve_columns(path, header_line, header)
    strain_col = STRAIN if STRAIN in cols else STRAIN_PCT
    lateral_col = LATERAL if LATERAL in cols else (LATERAL_PCT if LATERAL_PCT in cols else None)
    used = [strain_col, STRESS] + ([lateral_col] if lateral_col else [])

    lines, values = [], []
    for lineno, line in content[1:]:
        row = _parse_row(line, delim, f"{path}: line {lineno}") if line.strip() else []
        if not any(c.strip() for c in row):
            raise TargetError(f"{path}: line {lineno}: empty row; remove it (an empty row inside the data "
                              f"often means two files were joined)")
        values.append([_number(path, lineno, c, row[cols[c]] if cols[c] < len(row) else "") for c in used])
        lines.append(lineno)
    n = len(values)
    if n < MIN_POINTS:
        raise TargetError(f"{path}: {n} data row{'s' if n != 1 else ''} below the header; at least {MIN_POINTS} "
                          f"are needed (E is fitted over 40–60 % of the peak stress and needs points there): "
                          f"give more points of the curve")
    data = np.asarray(values, float)
    lines = np.asarray(lines)
    eps, sig = data[:, 0], data[:, 1]
    lat = data[:, 2] if lateral_col else None

    # units
    def at(a, k):
        return f"{a[k]:g} (line {lines[k]})"

    k = int(np.argmax(np.abs(eps)))
    if strain_col == STRAIN_PCT:
        eps = eps / 100.0
        if abs(eps[k]) > MAX_STRAIN:
            raise TargetError(f"{path}: column '{STRAIN_PCT}' reaches {abs(data[k, 0]):g} % (line {lines[k]}); rock "
                              f"fails well below {100 * MAX_STRAIN:g} % strain: check the unit of the column")
    elif abs(eps[k]) > MAX_STRAIN:
        raise TargetError(f"{path}: column '{STRAIN}' reaches {at(eps, k)}, which looks like percent: rename the "
                          f"column {STRAIN_PCT} or divide by 100")
    k = int(np.argmax(np.abs(sig)))
    if abs(sig[k]) > MAX_STRESS_MPA:
        raise TargetError(f"{path}: column '{STRESS}' reaches {at(sig, k)}, which looks like Pa: divide by 1e6 "
                          f"(by 1e3 if it is kPa) so that the column is in MPa")
    if lat is not None:
        k = int(np.argmax(np.abs(lat)))
        if lateral_col == LATERAL_PCT:
            lat = lat / 100.0
            if abs(lat[k]) > MAX_STRAIN:
                raise TargetError(f"{path}: column '{LATERAL_PCT}' reaches {abs(data[k, 2]):g} % (line {lines[k]}); "
                                  f"check the unit of the column")
        elif abs(lat[k]) > MAX_STRAIN or abs(lat[k]) > LATERAL_RATIO * np.max(np.abs(eps)):
            raise TargetError(f"{path}: column '{LATERAL}' reaches {at(lat, k)}, {abs(lat[k]) / np.max(np.abs(eps)):.3g} "
                              f"times the largest axial strain, which looks like percent: rename the column "
                              f"{LATERAL_PCT} or divide by 100")

    # sign convention and order
    negated = "; if your data take compression as negative, negate the strain and stress columns"
    if not np.max(sig) > 0:
        raise TargetError(f"{path}: column '{STRESS}' is never positive; compression must be positive" + negated)
    bad = np.nonzero(np.diff(eps) <= 0)[0]
    if len(bad):
        j = int(bad[0]) + 1
        hint = negated if eps[-1] < eps[0] else ""
        raise TargetError(
            f"{path}: line {lines[j]}: axial strain {eps[j]:g} does not increase from {eps[j - 1]:g} on line "
            f"{lines[j - 1]}; strain must increase from row to row (sort the rows, remove repeated points, or cut "
            f"a post-peak snap-back){hint}"
        )
    k = int(np.argmax(sig))
    if lat is not None and lat[k] > 0:
        raise TargetError(
            f"{path}: column '{lateral_col}' is positive at the peak ({at(lat, k)}); lateral strain is taken as "
            f"extension negative (a bulging specimen has negative lateral strain): negate the column"
        )
    warnings = []
    if k == n - 1:
        warnings.append(f"{path}: the stress is still rising at the last point (line {lines[k]}): the curve may stop "
                        f"before its peak, so UCS and peak strain from it are lower bounds")
    return LabCurve(eps, sig, lat, path, tuple(warnings))


# --------------------------------------------------------------------------------------------------
# summary targets


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_value(metric: str, v, where: str) -> float:
    if not _is_number(v):
        raise TargetError(f"{where}: must be a number ({UNITS[metric]}), got {type(v).__name__} {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise TargetError(f"{where}: must be a finite number, got {v}")
    if metric == "crack_initiation_ratio" and not 0 < v <= 1:
        hint = f"; did you give percent? write {v / 100:g}" if 10 <= v <= 100 else ""
        raise TargetError(f"{where}: {v:g} is outside (0, 1]: crack_initiation_ratio is the crack initiation stress "
                          f"over UCS (sigma_ci / UCS), a plain ratio such as 0.45{hint}")
    if metric == "peak_lateral_strain":
        if not v < 0:
            raise TargetError(f"{where}: {v:g}: the lateral strain at the peak is extension negative (a bulging "
                              f"specimen has negative lateral strain, as the lab CSV's lateral_strain column): negate it")
        if -v > MAX_STRAIN:
            raise TargetError(f"{where}: {v:g} looks like percent: divide by 100 (peak_lateral_strain is a fraction)")
        return v
    if v <= 0:
        raise TargetError(f"{where}: must be positive, got {v:g}" +
                          ("; strains are compression positive" if metric == "peak_strain" else ""))
    if metric == "poisson" and not v < 0.5:
        raise TargetError(f"{where}: Poisson's ratio {v:g} is outside (0, 0.5); give nu as a plain ratio, e.g. 0.25")
    if metric == "young_gpa" and v > 1e3:
        raise TargetError(f"{where}: {v:g} GPa looks like MPa: divide by 1000 (young_gpa is in GPa)")
    if metric == "post_peak_modulus_gpa" and v > 1e4:
        raise TargetError(f"{where}: {v:g} GPa looks like MPa: divide by 1000 (post_peak_modulus_gpa is in GPa, the "
                          f"magnitude of the post-peak slope)")
    if metric in ("ucs_mpa", "bts_mpa", "direct_tension_mpa") and v > MAX_STRESS_MPA:
        raise TargetError(f"{where}: {v:g} MPa looks like Pa: divide by 1e6 ({metric} is in MPa)")
    if metric == "peak_strain" and v > MAX_STRAIN:
        raise TargetError(f"{where}: {v:g} looks like percent: divide by 100 (peak_strain is a fraction)")
    return v


def _check_tolerance(v, where: str) -> float:
    if not _is_number(v) or not math.isfinite(float(v)):
        raise TargetError(f"{where}: must be a number (relative: 0.03 means 3 %), got {type(v).__name__} {v!r}")
    v = float(v)
    if v <= 0:
        raise TargetError(f"{where}: must be positive (relative: 0.03 means 3 %), got {v:g}")
    if v > 1:
        raise TargetError(f"{where}: {v:g} is above 1; the tolerance is relative (0.03 means 3 %): "
                          f"did you mean {v / 100:g}?")
    return v


def _check_weight(v, where: str) -> float:
    if not _is_number(v) or not math.isfinite(float(v)):
        raise TargetError(f"{where}: must be a number, got {type(v).__name__} {v!r}")
    if v < 0:
        raise TargetError(f"{where}: must be zero or positive (0 reports the metric without fitting it), got {v:g}")
    return float(v)


def _check_spread(v, where: str) -> float:
    if not _is_number(v) or not math.isfinite(float(v)) or v < 0:
        raise TargetError(f"{where}: must be a number >= 0 (the lab +/- scatter, in the metric's unit), got {v!r}")
    return float(v)


@dataclass
class SummaryTargets:
    """Summary figures a simulated test must match; each metric optional.

    young_gpa: Young's modulus, GPa (``young_kind``: "tangent" at 50 % of peak, or "secant" 0–50 %).
    poisson: Poisson's ratio (0 < nu < 0.5).  ucs_mpa: peak stress, MPa.  peak_strain: fraction.
    bts_mpa: Brazilian tensile strength 2 P_max / (pi D t), MPa (``bpmjax brazilian``; the fit's tension stage,
    ``calibrate.tension``).  crack_initiation_ratio: sigma_ci / UCS, dimensionless in (0, 1] (the UCS scene's
    ``crack_initiation_mpa``, where the broken beams reach 2 % of their count at the peak, over its ``ucs_mpa``;
    the fit judges it on the mean over the seeds of each seed's ratio).  peak_lateral_strain: the lateral strain
    at the peak, a fraction, extension negative (the lab CSV's convention).  post_peak_modulus_gpa: the magnitude of
    the post-peak secant slope from the peak to 70 % of it on the axial (platen) strain, GPa
    (``bpmjax.scenes.metrics.ucs_metrics``).  direct_tension_mpa: the direct (uniaxial) tensile strength, MPa
    (``bpmjax direct-tension``: the UCS specimen pulled by its gripped ends); a fit takes one tensile target, this
    or bts_mpa.  These last four come after the older fields, so that positional arguments of older scripts keep
    their meaning.
    weight / tolerance: per metric (keys from ``METRICS``); filled with DEFAULT_WEIGHT / DEFAULT_TOLERANCE
    for each given metric.  tolerance is relative (0.03 = within 3 %).  spread: published +/- scatter of
    a metric, in its own unit, where known.  source: where the figures come from.
    """

    young_gpa: float | None = None
    poisson: float | None = None
    ucs_mpa: float | None = None
    peak_strain: float | None = None
    bts_mpa: float | None = None
    weight: dict[str, float] = field(default_factory=dict)
    tolerance: dict[str, float] = field(default_factory=dict)
    spread: dict[str, float] = field(default_factory=dict)
    source: str = ""
    young_kind: str = "tangent"
    warnings: tuple[str, ...] = field(default=(), compare=False)
    crack_initiation_ratio: float | None = None
    peak_lateral_strain: float | None = None
    post_peak_modulus_gpa: float | None = None
    direct_tension_mpa: float | None = None

    def __post_init__(self):
        where = self.source or "SummaryTargets"
        given = [m for m in METRICS if getattr(self, m) is not None]
        if not given:
            raise TargetError(f"{where}: no target given; set at least one of {', '.join(METRICS)}")
        if all(m in given for m in TENSILE):
            raise TargetError(f"{where}: bts_mpa and direct_tension_mpa are both given; a fit runs one tensile test "
                              f"(its tension stage sets the strain threshold on it): keep one of the two")
        for m in given:
            setattr(self, m, _check_value(m, getattr(self, m), f"{where}: {m}"))
        for name, check, default in (("weight", _check_weight, DEFAULT_WEIGHT),
                                     ("tolerance", _check_tolerance, DEFAULT_TOLERANCE),
                                     ("spread", _check_spread, None)):
            d = dict(getattr(self, name))
            for key in d:
                if key not in METRICS:
                    raise TargetError(f"{where}: {name}['{key}']: unknown metric{_suggest(key, METRICS)}; "
                                      f"metrics: {', '.join(METRICS)}")
                if key not in given:
                    raise TargetError(f"{where}: {name}['{key}'] is set but {key} has no value; give a value or "
                                      f"drop the {name}")
            out = {m: check(d[m], f"{where}: {m} {name}") for m in given if m in d}
            if default is not None:
                out = {m: out.get(m, default) for m in given}
            setattr(self, name, out)
        if not any(w > 0 for w in self.weight.values()):
            raise TargetError(f"{where}: every weight is zero; give at least one metric a positive weight")
        if self.young_kind not in YOUNG_KINDS:
            raise TargetError(f"{where}: young_kind '{self.young_kind}' is not one of {', '.join(YOUNG_KINDS)}")
        self.warnings = tuple(self.warnings)

    def values(self) -> dict[str, float]:
        """The given metrics, {name: value} in target units."""
        return {m: getattr(self, m) for m in METRICS if getattr(self, m) is not None}

    def relative_errors(self, simulated: Mapping[str, float]) -> dict[str, float]:
        """(simulated - target) / target for each given metric.

        ``simulated`` uses the same keys and units (e.g. the simulator's summary.json, or
        ``summary_from_metrics(ucs_metrics(...))``); a missing key or NaN gives NaN.  crack_initiation_ratio,
        when ``simulated`` has no such key, is ``crack_initiation_ratio_of(simulated)`` (a UCS summary.json has
        crack_initiation_mpa and ucs_mpa).
        """
        out = {}
        for m, t in self.values().items():
            s = simulated.get(m)
            if m == "crack_initiation_ratio" and s is None:
                s = crack_initiation_ratio_of(simulated)
            out[m] = (float(s) - t) / t if s is not None else float("nan")
        return out

    def matched(self, simulated: Mapping[str, float]) -> dict[str, bool]:
        """Whether each given metric lies within its tolerance."""
        return {m: bool(abs(e) <= self.tolerance[m]) for m, e in self.relative_errors(simulated).items()}

    def to_toml(self) -> str:
        """TOML text that ``read_targets`` reads back to an equal object (warnings are not kept)."""
        def num(x: float) -> str:
            return repr(float(x))

        lines = [f"source = {json.dumps(self.source, ensure_ascii=False)}", "", "[targets]"]
        for m, v in self.values().items():
            parts = [f"value = {num(v)}", f"tolerance = {num(self.tolerance[m])}", f"weight = {num(self.weight[m])}"]
            if m in self.spread:
                parts.append(f"spread = {num(self.spread[m])}")
            if m == "young_gpa":
                parts.append(f'kind = "{self.young_kind}"')
            lines.append(f"{m} = {{ {', '.join(parts)} }}")
        return "\n".join(lines) + "\n"


_ENTRY_KEYS = ("value", "tolerance", "weight", "spread", "kind")


def _parse_targets_table(table, where: str) -> dict:
    """SummaryTargets keyword arguments from a [targets] table; ``where`` prefixes messages."""
    if not isinstance(table, dict):
        raise TargetError(f"{where}: must be a table, e.g. [targets] with ucs_mpa = 200.0 under it")
    kw = {"weight": {}, "tolerance": {}, "spread": {}}
    for key, entry in table.items():
        at = f"{where} {key}"
        if key not in METRICS:
            raise TargetError(f"{at}: unknown metric{_suggest(key, METRICS)}; metrics: {', '.join(METRICS)} "
                              f"(units: {', '.join(f'{m} {u}' for m, u in UNITS.items())})")
        if isinstance(entry, dict):
            for k in entry:
                if k not in _ENTRY_KEYS or (k == "kind" and key != "young_gpa"):
                    allowed = [e for e in _ENTRY_KEYS if e != "kind" or key == "young_gpa"]
                    raise TargetError(f"{at}: unknown key '{k}'{_suggest(k, allowed)}; allowed: {', '.join(allowed)}")
            if "value" not in entry:
                raise TargetError(f"{at}: the table has no 'value'; write e.g. {key} = {{ value = ..., tolerance = 0.03 }}")
            value = entry["value"]
            if "tolerance" in entry:
                kw["tolerance"][key] = _check_tolerance(entry["tolerance"], f"{at}.tolerance")
            if "weight" in entry:
                kw["weight"][key] = _check_weight(entry["weight"], f"{at}.weight")
            if "spread" in entry:
                kw["spread"][key] = _check_spread(entry["spread"], f"{at}.spread")
            if "kind" in entry:
                if entry["kind"] not in YOUNG_KINDS:
                    raise TargetError(f"{at}.kind: must be one of {', '.join(repr(k) for k in YOUNG_KINDS)}, "
                                      f"got {entry['kind']!r}")
                kw["young_kind"] = entry["kind"]
        elif _is_number(entry):
            value = entry
        else:
            raise TargetError(f"{at}: must be a number ({UNITS[key]}) or a table "
                              f"{{ value = ..., tolerance = ..., weight = ... }}, got {type(entry).__name__} {entry!r}")
        kw[key] = _check_value(key, value, f"{at}" if _is_number(entry) else f"{at}.value")
    if not any(m in kw for m in METRICS):
        raise TargetError(f"{where}: no metric given; set at least one of {', '.join(METRICS)}")
    return kw


def targets_from_string(text: str, where: str = "--targets") -> SummaryTargets:
    """Summary targets from one line of ``KEY=VALUE`` pairs separated by commas, each value a number or a TOML
    inline table as in a ``[targets]`` table: ``"ucs_mpa=200, crack_initiation_ratio={ value = 0.45,
    tolerance = 0.1 }"``.  The same checks and messages as ``read_targets``, prefixed with ``where``."""
    if not isinstance(text, str) or "=" not in text:
        raise TargetError(f"{where}: {text!r} is not KEY=VALUE pairs; write e.g. {where} 'young_gpa=69, ucs_mpa=200, "
                          f"crack_initiation_ratio=0.45', or give a TOML file with a [targets] table")
    if "\n" in text or "\r" in text:
        raise TargetError(f"{where}: the targets must be on one line (KEY=VALUE pairs separated by commas)")
    try:
        data = tomllib.loads(f"targets = {{ {text} }}")
    except tomllib.TOMLDecodeError as e:
        e = re.sub(r"\s*\(at line \d+, column \d+\)", "", str(e))  # the columns of the wrapped text, not the user's
        raise TargetError(f"{where}: {text!r} is not KEY=VALUE pairs separated by commas ({e}); write e.g. "
                          f"{where} 'ucs_mpa=200, crack_initiation_ratio=0.45'") from None
    except RecursionError:
        raise TargetError(f"{where}: tables nested too deeply; flatten them") from None
    if list(data) != ["targets"]:
        raise TargetError(f"{where}: {text!r} is not KEY=VALUE pairs separated by commas; write e.g. "
                          f"{where} 'ucs_mpa=200, crack_initiation_ratio=0.45'")
    kw = _parse_targets_table(data["targets"], f"{where}:")
    return SummaryTargets(**kw, source=f"{where} {text}")


def _load_toml(path: str, what: str) -> dict:
    text = _read_text(path, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise TargetError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise TargetError(f"{path}: not valid TOML here: arrays or tables nested too deeply; flatten them") from None


def read_targets(path) -> SummaryTargets:
    """Summary targets from TOML: an optional top-level ``source = "..."`` and a ``[targets]`` table
    whose keys are metrics, each a plain number (tolerance 0.03, weight 1) or
    ``{ value, tolerance, weight, spread }`` (``kind = "tangent"|"secant"`` for young_gpa)."""
    path = os.fspath(path)
    data = _load_toml(path, "TOML")
    for key in data:
        if key not in ("targets", "source"):
            raise TargetError(f"{path}: {key}: unknown top-level key{_suggest(key, ('targets', 'source'))}; "
                              f"the file holds an optional source = \"...\" and a [targets] table")
    if "targets" not in data:
        raise TargetError(f"{path}: no [targets] table; add one, e.g. a line [targets] followed by ucs_mpa = 200.0 "
                          f"and young_gpa = {{ value = 69.0, tolerance = 0.03, weight = 1.0 }}")
    source = data.get("source", path)
    if not isinstance(source, str):
        raise TargetError(f"{path}: source: must be a string, got {type(source).__name__}")
    kw = _parse_targets_table(data["targets"], f"{path}: [targets]")
    return SummaryTargets(**kw, source=source)


# --------------------------------------------------------------------------------------------------
# shipped rocks


@dataclass(frozen=True)
class Rock:
    """One published rock (calibrate/data/rocks.toml).  Spreads are the +/- scatter, None if not published."""

    name: str
    title: str
    ucs_mpa: float
    ucs_spread_mpa: float | None
    young_gpa: float
    young_spread_gpa: float | None
    poisson: float
    poisson_spread: float | None
    specimens: int | None
    specimen: str
    strain_rate: str
    source: str
    young_kind: str = "tangent"
    notes: tuple[str, ...] = ()
    bts_mpa: float | None = None  # Brazilian tensile strength, MPa (None: not in the table)
    bts_source: str | None = None  # where bts_mpa (and direct_tension_mpa) come from (None: ``source``)
    direct_tension_mpa: float | None = None  # direct tensile strength, MPa (None: not in the table)

    def line(self) -> str:
        """One line of ``bpmjax-calibrate rocks``: name, UCS, E, Poisson's ratio, BTS where known, sources."""
        nu = "n/a" if self.poisson is None else f"{self.poisson:g}"
        text = f"{self.name:<24} UCS {self.ucs_mpa:g} MPa, E {self.young_gpa:g} GPa, Poisson {nu}"
        tensile = [f"{name} {v:g} MPa" for name, v in (("BTS", self.bts_mpa), ("direct tension", self.direct_tension_mpa))
                   if v is not None]
        if not tensile:
            return f"{text}  ({self.source})"
        return f"{text}, {', '.join(tensile)}  ({self.source}; tension: {self.bts_source or self.source})"


_ROCK_KEYS = ("title", "specimens", "specimen", "strain_rate", "source", "young_kind", "notes", "targets",
              "bts_source")


def _load_rocks() -> Mapping[str, Rock]:
    res = importlib.resources.files("calibrate").joinpath("data/rocks.toml")
    where = "calibrate/data/rocks.toml"
    try:
        data = tomllib.loads(res.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise TargetError(f"{where}: cannot load the shipped rock table ({e}); reinstall the package") from None
    rocks = {}
    for name, r in data.items():
        for k in r:
            if k not in _ROCK_KEYS:
                raise TargetError(f"{where}: [{name}] {k}: unknown key{_suggest(k, _ROCK_KEYS)}")
        kw = _parse_targets_table(r.get("targets"), f"{where}: [{name}.targets]")
        for m in ("ucs_mpa", "young_gpa", "poisson"):
            if m not in kw:
                raise TargetError(f"{where}: [{name}.targets] has no {m}")
        sp = kw["spread"]
        rocks[name] = Rock(
            name=name, title=r["title"], ucs_mpa=kw["ucs_mpa"], ucs_spread_mpa=sp.get("ucs_mpa"),
            young_gpa=kw["young_gpa"], young_spread_gpa=sp.get("young_gpa"), poisson=kw["poisson"],
            poisson_spread=sp.get("poisson"), specimens=r.get("specimens"), specimen=r["specimen"],
            strain_rate=r["strain_rate"], source=r["source"], young_kind=r.get("young_kind", "tangent"),
            notes=tuple(r.get("notes", ())), bts_mpa=kw.get("bts_mpa"), bts_source=r.get("bts_source"),
            direct_tension_mpa=kw.get("direct_tension_mpa"),
        )
    return types.MappingProxyType(rocks)


ROCKS: Mapping[str, Rock] = _load_rocks()


def list_rocks() -> list[str]:
    """Names of the shipped rocks, in table order."""
    return list(ROCKS)


def rock_targets(name: str, tolerance: float | str = DEFAULT_TOLERANCE, weight: float = DEFAULT_WEIGHT,
                 bts: bool = False, direct_tension: bool = False) -> SummaryTargets:
    """Summary targets (E, nu, UCS) of a shipped rock; with ``bts`` its Brazilian tensile strength too
    (where the table has one: a target of the Brazilian test, ``bpmjax brazilian``), with ``direct_tension`` its
    direct tensile strength (where the table has one; the CLI's ``--rock`` fit takes it).  A fit takes one tensile
    target: both set is the TargetError of ``SummaryTargets``.

    tolerance: one relative tolerance for every metric, or "spread" for each metric's published
    relative scatter (DEFAULT_TOLERANCE where none is published).
    """
    if name not in ROCKS:
        raise TargetError(f"unknown rock '{name}'{_suggest(name, ROCKS)}; available: {', '.join(ROCKS)} "
                          f"(`bpmjax-calibrate rocks` lists them with their figures)")
    r = ROCKS[name]
    spread = {m: s for m, s in (("ucs_mpa", r.ucs_spread_mpa), ("young_gpa", r.young_spread_gpa),
                                ("poisson", r.poisson_spread)) if s is not None}
    values = {"ucs_mpa": r.ucs_mpa, "young_gpa": r.young_gpa, "poisson": r.poisson}
    if bts and r.bts_mpa is not None:
        values["bts_mpa"] = r.bts_mpa
    if direct_tension and r.direct_tension_mpa is not None:
        values["direct_tension_mpa"] = r.direct_tension_mpa
    if tolerance == "spread":
        tol = {m: spread[m] / v if m in spread else DEFAULT_TOLERANCE for m, v in values.items()}
    elif isinstance(tolerance, str):
        raise TargetError(f"rock_targets: tolerance must be a number or 'spread', got {tolerance!r}")
    else:
        tol = dict.fromkeys(values, tolerance)
    source = f"{r.title}: {r.source}"
    if any(k in values for k in TENSILE) and r.bts_source:
        source += f"; tensile strength: {r.bts_source}"
    return SummaryTargets(**values, weight=dict.fromkeys(values, weight), tolerance=tol, spread=spread,
                          source=source, young_kind=r.young_kind, warnings=r.notes)


# --------------------------------------------------------------------------------------------------
# curves as targets


def seed_crack_initiation_ratios(summary: Mapping) -> np.ndarray | None:
    """Each seed's ``crack_initiation_mpa / ucs_mpa`` (NaN where its UCS is not positive) of a seed ensemble's
    ``summary`` (its ``seed_metrics``), or None for one run."""
    sm = summary.get("seed_metrics") or {}
    if "crack_initiation_mpa" not in sm or "ucs_mpa" not in sm:
        return None
    ci, ucs = np.asarray(sm["crack_initiation_mpa"], float), np.asarray(sm["ucs_mpa"], float)
    return np.where(ucs > 0, ci / np.where(ucs > 0, ucs, 1.0), np.nan)


def crack_initiation_ratio_of(summary: Mapping) -> float:
    """sigma_ci / UCS of a UCS summary (``bpmjax ucs`` summary.json, or a seed ensemble's): the mean over the seeds of
    each seed's ``crack_initiation_mpa / ucs_mpa`` where the summary has ``seed_metrics`` with both, else its own
    ``crack_initiation_mpa / ucs_mpa``; NaN where a figure is missing or a UCS is not positive."""
    per = seed_crack_initiation_ratios(summary)
    if per is not None:
        return float(np.mean(per))
    ci, ucs = summary.get("crack_initiation_mpa"), summary.get("ucs_mpa")
    if ci is None or ucs is None or not float(ucs) > 0:
        return math.nan
    return float(ci) / float(ucs)


def summary_from_metrics(m: Mapping[str, float], young_kind: str = "tangent") -> dict[str, float]:
    """Target-unit summary {young_gpa, poisson, ucs_mpa, peak_strain} of a ``ucs_metrics`` dict (MPa in)."""
    if young_kind not in YOUNG_KINDS:
        raise TargetError(f"young_kind must be one of {', '.join(YOUNG_KINDS)}, got {young_kind!r}")
    named = labelled({k: float(v) for k, v in m.items() if k in LABELS})
    return {"young_gpa": named["young_secant_gpa" if young_kind == "secant" else "young_gpa"],
            "poisson": named["poisson"], "ucs_mpa": named["ucs_mpa"], "peak_strain": named["peak_strain"]}


def targets_from_curve(curve: LabCurve, *, young_kind: str = "tangent", tolerance: float = DEFAULT_TOLERANCE,
                       weight: float = DEFAULT_WEIGHT, allow_no_peak: bool = False) -> SummaryTargets:
    """E (GPa, tangent at 50 % of peak by default), nu (if the curve has lateral strain), UCS (MPa) and
    peak strain of a curve, computed by ``bpmjax.metrics.ucs_metrics`` as for simulated curves.

    A curve whose stress still rises at its last point gives no UCS or peak strain: TargetError,
    unless ``allow_no_peak`` (then only E and nu, taken at 50 % of the largest stress, with a warning).
    """
    src = curve.source or "curve"
    if not curve.reached_peak and not allow_no_peak:
        raise TargetError(f"{src}: the stress still rises at the last point, so the curve gives no UCS or peak "
                          f"strain; extend the curve past its peak, give summary targets instead (read_targets), or "
                          f"pass allow_no_peak=True to take E and nu only")
    s = summary_from_metrics(curve.metrics(), young_kind)
    if not (math.isfinite(s["young_gpa"]) and s["young_gpa"] > 0):
        raise TargetError(f"{src}: no positive {young_kind} modulus at 50 % of the peak ({s['young_gpa']:g} GPa); "
                          f"the curve needs rising points between 40 and 60 % of its peak stress")
    values = {"young_gpa": s["young_gpa"]}
    warnings = list(curve.warnings)
    if curve.reached_peak:
        values["ucs_mpa"] = s["ucs_mpa"]
        values["peak_strain"] = s["peak_strain"]
    else:
        warnings.append(f"{src}: no peak in the curve; UCS and peak strain are not targets, E is taken at 50 % of "
                        f"the largest stress")
    if curve.lateral_strain is not None:
        nu = s["poisson"]
        if not (math.isfinite(nu) and 0 < nu < 0.5):
            raise TargetError(f"{src}: Poisson's ratio from the lateral strain is {nu:.3g}, outside (0, 0.5); check "
                              f"the lateral strain's sign (extension negative) and unit")
        values["poisson"] = nu
    return SummaryTargets(**values, weight=dict.fromkeys(values, weight), tolerance=dict.fromkeys(values, tolerance),
                          source=f"{src} (metrics by bpmjax.metrics.ucs_metrics, E {young_kind} at 50 % of peak)",
                          young_kind=young_kind, warnings=tuple(warnings))


def joint_curves(curves, *, young_kind: str = "tangent", tolerance: float = DEFAULT_TOLERANCE,
                 weight: float = DEFAULT_WEIGHT, n: int = 100) -> tuple[LabCurve, SummaryTargets]:
    """Several lab curves of one rock (one per specimen) fitted jointly: (their mean curve, targets).

    The targets are the means over the curves of each curve's metric (``targets_from_curve``: E, UCS, peak
    strain, and nu where every curve has lateral strain), with ``spread`` = their standard deviation over the
    curves (ddof 1): the lab scatter the fit's Laplace covariance adds to the seed covariance.  The mean curve is
    the mean stress (and lateral strain) of the curves resampled on ``n`` strains from 0 to the smallest last
    strain of them, for the fit's curve term and plot; its ``stress_sd_mpa`` is the curves' standard deviation
    (ddof 1) at each of those strains, the lab scatter of the curve's points in the same covariance."""
    curves = list(curves)
    if len(curves) < 2:
        raise TargetError(f"joint_curves: give at least two curves (got {len(curves)}); one curve is fitted as itself")
    each = [targets_from_curve(c, young_kind=young_kind, tolerance=tolerance, weight=weight) for c in curves]
    keys = [k for k in ("young_gpa", "poisson", "ucs_mpa", "peak_strain") if all(getattr(t, k) is not None for t in each)]
    values = {k: float(np.mean([getattr(t, k) for t in each])) for k in keys}
    spread = {k: float(np.std([getattr(t, k) for t in each], ddof=1)) for k in keys}
    start = max(max(0.0, float(c.axial_strain[0])) for c in curves)
    end = min(float(c.axial_strain[-1]) for c in curves)
    if not end > start:
        raise TargetError(f"joint_curves: the curves share no strain range ({start:g} to {end:g})")
    grid = np.linspace(start, end, int(n))
    res = [resample(c, grid) for c in curves]
    lateral = None
    if all(r.lateral_strain is not None for r in res):
        lateral = np.mean([r.lateral_strain for r in res], axis=0)
    names = ", ".join(c.source or f"curve {i + 1}" for i, c in enumerate(curves))
    stress = np.array([r.axial_stress_mpa for r in res])
    mean = LabCurve(axial_strain=grid, axial_stress_mpa=np.mean(stress, axis=0), lateral_strain=lateral,
                    source=f"mean of {len(curves)} curves ({names})", warnings=tuple(w for t in each for w in t.warnings),
                    stress_sd_mpa=np.std(stress, axis=0, ddof=1))
    targets = SummaryTargets(**values, weight=dict.fromkeys(values, weight), tolerance=dict.fromkeys(values, tolerance),
                             spread=spread, young_kind=young_kind, warnings=mean.warnings,
                             source=f"means over {len(curves)} curves ({names}); spread: their sd (ddof 1)")
    return mean, targets


def common_strain_grid(curve: LabCurve, n: int = 50, past_peak: float = 1.3) -> np.ndarray:
    """``n`` evenly spaced axial strains (fraction) from 0 to ``past_peak`` x the peak strain, clipped to the
    curve's last strain.  A curve that starts above zero strain starts the grid at its first strain."""
    if not (isinstance(n, (int, np.integer)) and n >= 2):
        raise TargetError(f"common_strain_grid: n must be an integer >= 2, got {n!r}")
    if not (_is_number(past_peak) and past_peak > 0):
        raise TargetError(f"common_strain_grid: past_peak must be a positive number (1.3 = 30 % past the peak), "
                          f"got {past_peak!r}")
    eps = np.asarray(curve.axial_strain, float)
    start = max(0.0, float(eps[0]))
    end = min(past_peak * float(eps[curve.peak_index]), float(eps[-1]))
    if not end > start:
        raise TargetError(f"{curve.source or 'curve'}: the strain grid would be empty (from {start:g} to {end:g}); "
                          f"the peak must lie above the first strain, or raise past_peak")
    return np.linspace(start, end, int(n))


def resample(curve: LabCurve, grid, outside: str = "error") -> LabCurve:
    """The curve linearly interpolated onto ``grid`` (axial strains, fraction, increasing).

    Grid points outside the curve's strain range raise TargetError (``outside="error"``) or get NaN
    stress and lateral strain (``outside="nan"``, for masking).
    """
    if outside not in ("error", "nan"):
        raise TargetError(f"resample: outside must be 'error' or 'nan', got {outside!r}")
    g = np.asarray(grid, float)
    src = curve.source or "curve"
    if g.ndim != 1 or len(g) < 2 or not np.all(np.isfinite(g)) or np.any(np.diff(g) <= 0):
        raise TargetError("resample: grid must be a 1-D array of at least 2 finite, increasing strains")
    eps = np.asarray(curve.axial_strain, float)
    out = (g < eps[0]) | (g > eps[-1])
    if outside == "error" and np.any(out):
        raise TargetError(f"{src}: the grid ({g[0]:g} to {g[-1]:g}) reaches beyond the curve's strains ({eps[0]:g} "
                          f"to {eps[-1]:g}); build the grid from this curve (common_strain_grid) or pass outside='nan'")

    def interp(y):
        v = np.interp(g, eps, np.asarray(y, float))
        v[out] = np.nan
        return v

    lat = None if curve.lateral_strain is None else interp(curve.lateral_strain)
    return dataclasses.replace(curve, axial_strain=g, axial_stress_mpa=interp(curve.axial_stress_mpa), lateral_strain=lat)
