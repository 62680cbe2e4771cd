"""Property-based fuzz of every input reader: bad input ends in one ``InputError`` line, never a traceback.

Every kind of input file that exists is generated, valid or broken (wrong types, NaN, inf, negative,
zero, empty, missing keys, unknown keys, huge sizes, non-UTF-8 bytes, truncated files), and read:

* scene TOML (``bpmjax.io.scene.parse_scene``, then ``scene_plan``: particles, beam pairs, groups);
* UCS config (``bpmjax.scenes.ucs.load_config``, then ``load_specimen`` up to where packing would start);
* sweep file (``calibrate.sweep.read_sweep_file``, then its design table);
* targets TOML and lab CSV (``calibrate.targets.read_targets``, ``read_lab_curve``, ``targets_from_curve``);
* specimen HDF5 (``bpmjax.packing.specimen.read_specimen``).

Each case either reads or raises ``InputError`` whose message is one line naming the file; any other
exception fails the test.  No case compiles JAX: the fuzz stops where parsing and validation end.  A
handful of end-to-end cases run the two command lines in-process (exit code 2, one line on stderr, no
traceback, no output file left behind).

A Brazilian (indirect tensile) test config does not exist yet: when one is added, its reader belongs here.

Cases are counted per reader (``CASES``; ``READ`` of them were read without an error) and the last test
prints the counts (``BPMJAX_FUZZ_MESSAGES=1`` also prints the commonest messages).  Measured on the shared
2-core development machine: 6,012 cases (500 per generated property, 12 command lines), 28 s wall (14 s
CPU) for the whole file.  Hypothesis runs derandomized (the same cases every run, no example database).
"""
from __future__ import annotations

import atexit
import collections
import json
import math
import os
import re
import shutil
import tempfile
import tomllib
from unittest import mock

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bpmjax.core.errors import InputError
from bpmjax.io.scene import SCHEMA, WALL_KEYS, parse_scene, scene_plan
from bpmjax.packing import specimen as specimen_module
from bpmjax.packing.specimen import Specimen, read_specimen, write_specimen
from bpmjax.scenes.plan import Plan, _check_materials
from bpmjax.scenes.ucs import UCS_SCHEMA, load_config, load_specimen
from calibrate.sweep import PARAMETERS, RANGE_SCHEMA, SWEEP_SCHEMA, read_sweep_file
from calibrate.targets import read_lab_curve, read_targets, targets_from_curve

CASES: collections.Counter = collections.Counter()  # cases run per reader
READ: collections.Counter = collections.Counter()  # of them, read without an error
MESSAGES = collections.defaultdict(collections.Counter)
FUZZ = settings(max_examples=500, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
WORK = tempfile.mkdtemp(prefix="bpmjax-fuzz-")  # the generated files, one per reader (rewritten per case)
atexit.register(shutil.rmtree, WORK, True)


# ---------------------------------------------------------------- values and TOML text
NASTY = [math.nan, math.inf, -math.inf, -1.0, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e-300, 1e9, 1e12,
         2**63 - 1, -(2**63), 10**12, 10**40, 0, -1, 1, 3, True, False, "", "auto", "all", "off", "nan", [], {}]
numbers = st.one_of(st.sampled_from(NASTY), st.floats(), st.integers(), st.floats(-10.0, 10.0))
texts = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=8)
leaves = st.one_of(numbers, st.booleans(), texts,
                   st.sampled_from(["auto", "all", "off", "hard", "soft", "float32", "float64", "grid", "lhs",
                                    "sobol", "log", "linear", "tangent"]))
values = st.recursive(leaves, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                      st.dictionaries(st.sampled_from(["value", "a", "low"]), inner,
                                                                      max_size=2)),
                      max_leaves=6)


def toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_text(doc: dict) -> str:
    """TOML for a document: plain keys first, then [tables] (dotted for nested ones), then [[arrays]]."""
    lines = [f"{toml_key(k)} = {toml_value(v)}" for k, v in doc.items()
             if not isinstance(v, dict) and not (isinstance(v, list) and v and all(isinstance(e, dict) for e in v))]

    def table(name, body):
        lines.append(f"[{name}]")
        subs = {}
        for k, v in body.items():
            if isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()):
                subs[k] = v
            else:
                lines.append(f"{toml_key(k)} = {toml_value(v)}")
        for k, v in subs.items():
            table(f"{name}.{toml_key(k)}", v)

    for k, v in doc.items():
        if isinstance(v, dict):
            table(toml_key(k), v)
    for k, v in doc.items():
        if isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            for entry in v:
                lines.append(f"[[{toml_key(k)}]]")
                lines += [f"{toml_key(a)} = {toml_value(b)}" for a, b in entry.items()]
    return "\n".join(lines) + "\n"


@st.composite
def mutated(draw, base: dict, schema: dict):
    """``base`` (a document) with one to three edits: a key set to a nasty value, deleted or unknown,
    a section deleted or replaced by a non-table, an unknown section."""
    doc = json.loads(json.dumps(base))
    sections = sorted(set(schema) | set(doc))
    for _ in range(draw(st.sampled_from([1, 1, 1, 2, 3]))):
        op = draw(st.sampled_from(["set"] * 8 + ["delete", "delete", "unknown_key", "drop_section", "not_a_table",
                                                "unknown_section"]))
        sec = draw(st.sampled_from(sections))
        if op == "unknown_section":
            doc[draw(st.sampled_from(["sim", "beam", "extra"]))] = {"x": 1}
            continue
        if op in ("drop_section", "not_a_table"):
            if op == "drop_section":
                doc.pop(sec, None)
            else:
                doc[sec] = draw(leaves)
            continue
        table = doc.setdefault(sec, {}) if isinstance(doc.get(sec, {}), dict) else None
        if table is None:
            continue
        keys = sorted(schema.get(sec) or {"x": None})
        key = draw(st.sampled_from(keys))
        if op == "set":  # a nasty value, or a plausible one (so that reading goes on to the next checks)
            table[key] = draw(st.one_of(values, st.floats(1e-6, 1e6), st.integers(0, 100)))
        elif op == "delete":
            table.pop(key, None)
        else:
            table[draw(st.sampled_from(["stepz", "youngs", "Density"]))] = draw(values)
    return doc


def raw_bytes(valid: str):
    """Truncations of a valid file, non-UTF-8 bytes spliced into it, and plain random bytes."""
    data = valid.encode()
    return st.one_of(
        st.integers(0, len(data)).map(lambda i: data[:i]),
        st.tuples(st.integers(0, len(data)), st.sampled_from([b"\xff", b"\xc3\x28", b"\x00", b"\x80\x80",
                                                              b"\xed\xa0\x80", b"\x1b[0m"]))
        .map(lambda t: data[:t[0]] + t[1] + data[t[0]:]),
        st.binary(max_size=120),
    )


def write(name: str, content) -> str:
    path = os.path.join(WORK, name)
    with open(path, "wb") as fh:
        fh.write(content if isinstance(content, bytes) else content.encode("utf-8", "surrogatepass"))
    return path


def outcome(kind: str, path: str, read, *args):
    """Run a reader: the value it returns, or None after an InputError of one line naming ``path``."""
    CASES[kind] += 1
    try:
        value = read(*args)
        READ[kind] += 1
        return value
    except InputError as e:
        msg = str(e)
        MESSAGES[kind][msg.split(":")[1][:30] if ":" in msg else msg[:30]] += 1
        assert msg and "\n" not in msg and "\r" not in msg, f"not one line: {msg!r}"
        assert path in msg or os.path.basename(path) in msg, f"the message does not name {path}: {msg}"
        assert "Traceback" not in msg
        return None


# ---------------------------------------------------------------- scene files
SCENE = {
    "simulation": {"dt": "auto", "steps": 40, "output_every": 10, "precision": "float64",
                   "gravity": [0.0, 0.0, -9.81]},
    "particles": {"positions": [[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0], [2e-3, 0.0, 0.0], [3e-3, 0.0, 0.0]],
                  "radii": [5e-4, 5e-4, 5e-4, 5e-4], "density": 2650.0, "material": [0, 0, 1, 1]},
    "beams": {"pairs": "auto", "youngs_modulus": [1e10, 2e10], "strain_threshold": 2e-3, "angle_threshold": 2e-2},
    "damping": {"local": 0.1},
    "contacts": {"youngs_modulus": 1e9},
    "walls": [{"name": "floor", "point": [0.0, 0.0, -5e-4], "normal": [0.0, 0.0, 1.0], "youngs_modulus": 1e9}],
    "groups": [{"name": "left", "indices": [0], "fixed": True},
               {"name": "right", "box": [[2.5e-3, -1.0, -1.0], [1.0, 1.0, 1.0]], "velocity": [0.1, 0.0, 0.0]}],
}
SCENE_SCHEMA = {**SCHEMA, "walls": WALL_KEYS, "groups": {k: None for k in ("name", "indices", "box", "fixed",
                                                                          "velocity", "force")}}


def read_scene(path, text):
    scene = parse_scene(path, text=text)
    plan = scene_plan(scene)  # host data (NumPy): particles, beam pairs, groups; nothing is compiled
    assert isinstance(plan, Plan)
    _check_materials(plan)
    return plan


@st.composite
def scene_docs(draw):
    doc = draw(mutated(SCENE, SCENE_SCHEMA))
    if draw(st.booleans()):  # edit one element of the particle arrays or the pairs
        parts = doc.get("particles")
        if isinstance(parts, dict):
            key = draw(st.sampled_from(["positions", "radii", "material"]))
            arr = parts.get(key)
            if isinstance(arr, list) and arr:
                arr[draw(st.integers(0, len(arr) - 1))] = draw(values)
        beams = doc.get("beams")
        if isinstance(beams, dict) and draw(st.booleans()):
            beams["pairs"] = draw(st.lists(st.lists(st.one_of(st.integers(-2, 6), leaves), max_size=3), max_size=3))
    # walls and groups as arrays of tables (the serializer writes [[walls]] for a list of tables)
    for name in ("walls", "groups"):
        if isinstance(doc.get(name), dict):
            doc[name] = [doc[name]]
    return doc


@FUZZ
@given(scene_docs())
def test_scene_files(doc):
    text = toml_text(doc)
    outcome("scene TOML", "fuzz_scene.toml", read_scene, "fuzz_scene.toml", text)


@FUZZ
@given(raw_bytes(toml_text(SCENE)))
def test_scene_bytes(data):
    path = write("scene_bytes.toml", data)
    outcome("scene bytes", path, lambda: read_scene(path, None))


def test_scene_base_is_valid():
    plan = read_scene("base.toml", toml_text(SCENE))
    assert len(plan.beam_pairs) == 3 and len(plan.groups) == 2


# ---------------------------------------------------------------- UCS configs
with open(os.path.join(os.path.dirname(__file__), "..", "calibrate", "data", "default.toml"), "rb") as _fh:
    UCS = tomllib.loads(_fh.read().decode())


class _PackingStarts(Exception):
    """Raised in place of packing: the specimen's checks have passed (packing itself is not fuzzed)."""


def _no_packing(*args, **kwargs):
    raise _PackingStarts


def read_ucs(path, text):
    cfg = load_config(path, text=text)
    if cfg["specimen"]["file"] is None:  # what `bpmjax ucs` would pack: checked (its size too) before packing starts
        with mock.patch.object(specimen_module, "sem_pack", _no_packing):
            try:
                load_specimen(cfg)
            except _PackingStarts:
                pass
    return cfg


@FUZZ
@given(mutated(UCS, UCS_SCHEMA))
def test_ucs_configs(doc):
    outcome("UCS config", "fuzz_ucs.toml", read_ucs, "fuzz_ucs.toml", toml_text(doc))


@FUZZ
@given(raw_bytes(toml_text(UCS)))
def test_ucs_bytes(data):
    path = write("ucs_bytes.toml", data)
    outcome("UCS bytes", path, lambda: read_ucs(path, None))


def test_ucs_huge_specimen_is_refused():
    doc = json.loads(json.dumps(UCS))
    doc["specimen"].update(diameter=1e3, height=1e3)  # about 10^17 spheres
    with pytest.raises(InputError, match="spheres"):
        read_ucs("big.toml", toml_text(doc))


# ---------------------------------------------------------------- sweep files
SWEEP = {"sweep": {"design": "lhs", "members": 8, "seed": 0, "batch_size": "auto", "strain_end": 0.012, "n_points": 40},
         "parameters": {"strain_threshold": {"low": 4e-3, "high": 1e-2, "scale": "log"},
                        "youngs_modulus": {"low": 1e12, "high": 2e12, "levels": 2}}}
SWEEP_SCHEMA_ALL = {"sweep": SWEEP_SCHEMA, "parameters": {name: None for name in PARAMETERS}}


@st.composite
def sweep_docs(draw):
    doc = draw(mutated(SWEEP, SWEEP_SCHEMA_ALL))
    params = doc.get("parameters")
    if isinstance(params, dict) and draw(st.booleans()):
        name = draw(st.sampled_from(sorted(PARAMETERS) + ["stiffness"]))
        rng = params.setdefault(name, {"low": 1.0, "high": 2.0})
        if isinstance(rng, dict):
            rng[draw(st.sampled_from(sorted(RANGE_SCHEMA) + ["step"]))] = draw(values)
    return doc


def read_sweep(path, text):
    sf = read_sweep_file(path, text)
    table = sf.table()  # the design (scipy.stats.qmc): what `bpmjax-calibrate sweep` runs next
    assert all(len(v) == len(next(iter(table.values()))) for v in table.values())
    return sf


@FUZZ
@given(sweep_docs())
def test_sweep_files(doc):
    outcome("sweep file", "fuzz_sweep.toml", read_sweep, "fuzz_sweep.toml", toml_text(doc))


@FUZZ
@given(raw_bytes(toml_text(SWEEP)))
def test_sweep_bytes(data):
    path = write("sweep_bytes.toml", data)
    outcome("sweep bytes", path, lambda: read_sweep(path, None))


# ---------------------------------------------------------------- targets and lab curves
TARGETS = {"source": "lab", "targets": {"ucs_mpa": {"value": 200.0, "tolerance": 0.03, "weight": 1.0},
                                        "young_gpa": {"value": 69.0, "kind": "secant"}, "poisson": 0.25}}
TARGET_SCHEMA = {"targets": {m: None for m in ("ucs_mpa", "young_gpa", "poisson", "peak_strain")},
                 "source": {}}


@st.composite
def target_docs(draw):
    doc = draw(mutated(TARGETS, TARGET_SCHEMA))
    t = doc.get("targets")
    if isinstance(t, dict) and draw(st.booleans()):
        entry = t.setdefault(draw(st.sampled_from(sorted(TARGET_SCHEMA["targets"]))), {"value": 1.0})
        if isinstance(entry, dict):
            entry[draw(st.sampled_from(["value", "tolerance", "weight", "spread", "kind", "sigma"]))] = draw(values)
    return doc


@FUZZ
@given(target_docs())
def test_targets_files(doc):
    path = write("targets.toml", toml_text(doc))
    outcome("targets TOML", path, read_targets, path)


@FUZZ
@given(raw_bytes(toml_text(TARGETS)))
def test_targets_bytes(data):
    path = write("targets_bytes.toml", data)
    outcome("targets bytes", path, read_targets, path)


def _curve_rows(n=20):
    eps = np.linspace(0.0, 0.004, n)
    sig = 200.0 * np.sin(np.pi * eps / 0.005)
    return [[f"{e:.6g}", f"{s:.6g}", f"{-0.25 * e:.6g}"] for e, s in zip(eps, sig)]


CELLS = st.one_of(st.sampled_from(["nan", "inf", "-inf", "", " ", "1,5", "3%", "abc", "1e400", "-0", "0x10",
                                   "1e-400", "1.5.2", '"2"']),
                  st.floats().map(repr), st.integers(-10**6, 10**6).map(str), texts)


@st.composite
def lab_csvs(draw):
    good = ["axial_strain", "axial_stress_MPa", "lateral_strain"]
    header = draw(st.sampled_from([good] * 4 + [["axial_strain_percent", "axial_stress_MPa"], ["axial_strain", "stress"],
                                                ["axial_strain", "axial_stress_MPa", "lateral_strain_percent"],
                                                ["axial_strain", "axial_stress_MPa", "axial_strain"], ["0.1", "0.2"], []]))
    rows = _curve_rows(draw(st.sampled_from([0, 3, 9, 10, 20, 40])))
    for _ in range(draw(st.sampled_from([0, 0, 1, 1, 2, 3]))):
        if rows:
            i = draw(st.integers(0, len(rows) - 1))
            j = draw(st.integers(0, 2))
            rows[i][j] = draw(CELLS)
    if rows and draw(st.integers(0, 3)) == 0:
        del rows[draw(st.integers(0, len(rows) - 1))][draw(st.integers(0, 2))]
    if draw(st.integers(0, 4)) == 0:
        rows.insert(draw(st.integers(0, len(rows))), [])
    delim = draw(st.sampled_from([",", ";", "\t"]))
    lines = ["# lab curve"] + [delim.join(header)] + [delim.join(r) for r in rows]
    return "\n".join(lines) + draw(st.sampled_from(["", "\n", "\n\n# end\n"]))


def read_curve(path):
    curve = read_lab_curve(path)
    targets_from_curve(curve, allow_no_peak=True)  # what `bpmjax-calibrate fit --curve` takes its targets from
    return curve


@FUZZ
@given(lab_csvs())
def test_lab_curves(text):
    path = write("lab.csv", text)
    outcome("lab CSV", path, read_curve, path)


@FUZZ
@given(raw_bytes("axial_strain,axial_stress_MPa\n" + "\n".join(",".join(r[:2]) for r in _curve_rows())))
def test_lab_curve_bytes(data):
    path = write("lab_bytes.csv", data)
    outcome("lab CSV bytes", path, read_curve, path)


# ---------------------------------------------------------------- specimen files
def _specimen():
    x = np.array([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0], [2e-3, 0.0, 0.0], [0.0, 1e-3, 0.0]])
    return Specimen(x, np.full(4, 5e-4), np.array([0, 0, 1, 1]), np.array([[0, 1], [1, 2], [0, 3]]),
                    {"generator": "test", "parameters": {"a": 1}, "seed": 0})


GOOD_SPECIMEN = str(write_specimen(os.path.join(WORK, "good.h5"), _specimen()))
with open(GOOD_SPECIMEN, "rb") as _fh:
    GOOD_BYTES = _fh.read()

ARRAYS = st.one_of(
    st.sampled_from([np.array([np.nan, 1e-3, 1e-3, 1e-3]), np.array([-1e-3, 1e-3, 1e-3, 1e-3]), np.zeros(4),
                     np.full((4, 3), np.inf), np.zeros((4, 2)), np.zeros((0,)), np.zeros((0, 2), np.int64),
                     np.array([[0, 4]]), np.array([[1, 1]]), np.array([[-1, 2]]), np.array([0, 0, 5000, 1]),
                     np.array([0, -1, 0, 0]), np.array([10**12, 0, 0, 0]), np.array(["a", "b", "c", "d"], "S1"),
                     np.array(3.0), np.zeros(4, np.complex128), np.zeros(4, bool), np.full((4, 3), 1e308)]),
    st.lists(st.floats(), min_size=1, max_size=8).map(np.array),
    st.lists(st.integers(-5, 10), min_size=1, max_size=8).map(np.array),
)


@st.composite
def specimen_edits(draw):
    edits = []
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["replace", "replace", "delete", "attr", "drop_attr", "huge"]))
        name = draw(st.sampled_from(["positions", "radii", "layer", "beam_pairs"]))
        if op == "replace":
            edits.append((op, name, draw(ARRAYS)))
        elif op == "attr":
            edits.append((op, draw(st.sampled_from(["parameters", "seed", "generator"])),
                          draw(st.sampled_from(["{", "[1, 2", "null", 3, -1.5, "x"]))))
        elif op == "drop_attr":
            edits.append((op, draw(st.sampled_from(["parameters", "seed", "generator", "bpmjax_version"])), None))
        else:
            edits.append((op, name, None))
    return edits


def _edit_specimen(path, edits):
    with h5py.File(path, "r+") as f:
        for op, name, value in edits:
            if op in ("replace", "delete", "huge") and name in f:
                del f[name]
            if op == "replace":
                f.create_dataset(name, data=value)
            elif op == "huge":  # a header claiming 10^12 rows: nothing written, refused before it is read
                f.create_dataset(name, shape=(10**12,) + ((3,) if name == "positions" else (2,) if name == "beam_pairs"
                                                          else ()), dtype="f8", chunks=True)
            elif op == "attr":
                f.attrs[name] = value
            elif op == "drop_attr" and name in f.attrs:
                del f.attrs[name]


@FUZZ
@given(specimen_edits())
def test_specimen_files(edits):
    path = write("specimen.h5", GOOD_BYTES)
    _edit_specimen(path, edits)
    outcome("specimen HDF5", path, read_specimen, path)


@FUZZ
@given(st.one_of(st.integers(0, len(GOOD_BYTES)).map(lambda i: GOOD_BYTES[:i]),
                 st.tuples(st.integers(0, len(GOOD_BYTES) - 1), st.binary(min_size=1, max_size=16))
                 .map(lambda t: GOOD_BYTES[:t[0]] + t[1] + GOOD_BYTES[t[0] + len(t[1]):])))
def test_specimen_bytes(data):
    path = write("specimen_bytes.h5", data)
    outcome("specimen bytes", path, read_specimen, path)


def test_specimen_base_is_valid():
    assert read_specimen(GOOD_SPECIMEN).n_spheres == 4


# ---------------------------------------------------------------- end to end, in process
def _one_error_line(err: str, prefix: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix) and "Traceback" not in err
    return lines[0]


def _scene_with(**edits):
    doc = json.loads(json.dumps(SCENE))
    for dotted, value in edits.items():
        section, key = dotted.split("__")
        doc[section][key] = value
    return toml_text(doc)


CLI_CASES = [
    ("density nan", "bpmjax", lambda d: ["run", write("c1.toml", _scene_with(particles__density=math.nan)), "--out", d],
     "[particles] density"),
    ("negative radius", "bpmjax",
     lambda d: ["run", write("c2.toml", _scene_with(particles__radii=[5e-4, 5e-4, -5e-4, 5e-4])), "--out", d],
     "particle 2"),
    ("capacity factor 1e9", "bpmjax",
     lambda d: ["run", write("c3.toml", _scene_with(contacts__capacity_factor=1e9)), "--out", d],
     "[contacts] capacity_factor"),
    ("not UTF-8", "bpmjax", lambda d: ["run", write("c4.toml", b"[simulation]\nsteps = 3 # \xff\xfe\n"), "--out", d],
     "UTF-8"),
    ("10^12 steps", "bpmjax", lambda d: ["run", write("c5.toml", _scene_with(simulation__steps=10**12)), "--out", d],
     "[simulation] steps"),
    ("huge UCS specimen", "bpmjax",
     lambda d: ["ucs", "--config", write("c6.toml", "[specimen]\ndiameter = 1.0e3\nheight = 2.0e3\n"), "--out", d],
     "spheres"),
    ("UCS speed inf", "bpmjax", lambda d: ["ucs", "--config", write("c7.toml", "[platens]\nspeed = inf\n"), "--out", d],
     "[platens] speed"),
    ("truncated specimen", "bpmjax",
     lambda d: ["ucs", "--specimen", write("c8.h5", GOOD_BYTES[: len(GOOD_BYTES) // 2]), "--out", d], "c8.h5"),
    ("targets nan", "bpmjax-calibrate",
     lambda d: ["fit", "--targets", write("c9.toml", "[targets]\nucs_mpa = nan\n"), "--out", d], "ucs_mpa"),
    ("lab curve text", "bpmjax-calibrate",
     lambda d: ["fit", "--curve", write("c10.csv", "axial_strain,axial_stress_MPa\n0.001,abc\n"), "--out", d],
     "line 2"),
    ("sweep of 10^9 members", "bpmjax-calibrate",
     lambda d: ["sweep", "--config", write("c11.toml", toml_text({**SWEEP, "sweep": {**SWEEP["sweep"], "members": 10**9}})),
                "--out", d], "[sweep] members"),
    ("sweep strain_end nan", "bpmjax-calibrate",
     lambda d: ["sweep", "--config", write("c12.toml", toml_text({**SWEEP, "sweep": {**SWEEP["sweep"], "strain_end": math.nan}})),
                "--out", d], "[sweep] strain_end"),
]


@pytest.mark.parametrize("prog, argv, words", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES])
def test_command_lines_refuse_bad_input_in_one_line(tmp_path, capsys, prog, argv, words):
    if prog == "bpmjax":
        from bpmjax.cli import main
    else:
        from calibrate.cli import main
    out = tmp_path / "out"
    CASES["command line"] += 1
    assert main(argv(str(out))) == 2
    line = _one_error_line(capsys.readouterr().err, f"{prog}: error: ")
    assert words in line, line
    left = sorted(os.listdir(out)) if out.exists() else []
    assert left == [], f"files left in the output directory: {left}"


def test_zz_case_count(capsys):
    """Print how many cases ran (the last test of the file; a filtered run prints what it ran)."""
    total = sum(CASES.values())
    with capsys.disabled():
        print(f"\nfuzz cases: {total} ({', '.join(f'{k} {v} ({READ[k]} read)' for k, v in sorted(CASES.items()))})")
        if os.environ.get("BPMJAX_FUZZ_MESSAGES"):
            for k, c in sorted(MESSAGES.items()):
                print(k, c.most_common(12))
    assert total > 0
