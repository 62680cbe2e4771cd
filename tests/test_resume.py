"""Interrupt, resume, output-folder refusals, the last frame and the progress bar of ``bpmjax run``
and ``bpmjax ucs`` (issue #15).

Budget: 41 s for the file on this machine (2 cores shared with other work; pytest's report, 11 passed):
tiny scenes (a 27-sphere bonded block, a 44-sphere UCS specimen), each compiled once per module (every run
of a module shares the calls' lengths; the UCS runs also compile once more for their grown contact list).

The interrupts of the bit-for-bit comparisons are deterministic and in-process: ``engine.advance``
raises a real SIGINT in the process after a given call, and the command's handler stops the run
before the next call; calls are made short (``runner.call_steps`` patched) so that the stop falls
inside an output chunk, and inside a curve chunk of the UCS test.  One subprocess test sends a
real SIGINT to ``python -m bpmjax run`` and measures how long it takes to exit.
"""
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from bpmjax.cli import main
from bpmjax.core import engine
from bpmjax.core.errors import Error
from bpmjax.host import runner

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def block_scene(steps=288, every=48, speed=0.5, precision="float64"):
    """A bonded 3 x 3 x 3 block (27 spheres, 54 beams), bottom layer fixed, top layer pulled up."""
    g = np.arange(3) * 1e-3
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + np.random.default_rng(0).uniform(-0.02, 0.02, x.shape) * 1e-3
    pos = ", ".join(f"[{a:.6e}, {b:.6e}, {c:.6e}]" for a, b, c in x)
    return f"""# a tiny block for tests/test_resume.py
[simulation]
dt = "auto"
steps = {steps}
output_every = {every}
precision = "{precision}"

[particles]
positions = [{pos}]
radii = [{", ".join(["4.9e-4"] * len(x))}]
density = 2650.0

[beams]
pairs = "auto"
gap_tolerance = 0.2
youngs_modulus = 1.0e10
strain_threshold = 2.0e-3
angle_threshold = 2.0e-2
weibull_modulus = 6.0
seed = 1

[damping]
viscous = 1.0e3

[[groups]]
name = "bottom"
box = [[-1.0, -1.0, -1.0], [1.0, 1.0, 2.0e-4]]
fixed = true

[[groups]]
name = "top"
box = [[-1.0, -1.0, 1.8e-3], [1.0, 1.0, 1.0]]
velocity = [0.0, 0.0, {speed}]
"""


def signal_after(monkeypatch, call: int | None, overflow_at: int | None = None, grown: list | None = None):
    """engine.advance as the runner sees it, raising SIGINT in this process after its ``call``-th call;
    with ``overflow_at``, that call reports a full contact list and the runner doubles it (``grown``
    receives the capacities before and after) and runs the call again."""
    real = engine.advance
    calls = [0]

    def advance(model, params, state, n):
        new, meas = real(model, params, state, n)
        calls[0] += 1
        if calls[0] == overflow_at:
            new = new._replace(error=new.error * 0 + int(Error.NEIGHBOUR_OVERFLOW))
        if calls[0] == call:
            signal.raise_signal(signal.SIGINT)
        return new, meas

    def grow(model, state, overflowed):
        bigger, state = real_grow(model, state, None)  # both capacities doubled
        grown.append((model.spec.contacts.neighbours.capacity, bigger.spec.contacts.neighbours.capacity))
        return bigger, state

    real_grow = runner.grow_contact_capacity
    monkeypatch.setattr(runner.engine, "advance", advance)
    if overflow_at is not None:
        monkeypatch.setattr(runner, "grow_contact_capacity", grow)
    return calls


def contents(path) -> dict:
    """{dataset or attribute name: value} of an HDF5 file (checkpoint excluded)."""
    out = {}
    with h5py.File(path) as f:
        for k, v in f.attrs.items():
            out[f"@{k}"] = v
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and not name.startswith("checkpoint"):
                out[name] = obj[()]
            for k, v in obj.attrs.items():
                out[f"{name}@{k}"] = v
        f.visititems(visit)
    return out


def assert_bit_equal(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape, k
        if x.dtype.kind in "fc":
            assert x.tobytes() == y.tobytes(), k  # bit for bit (NaN-safe)
        else:
            assert np.array_equal(x, y), k


def summary_of(out):
    s = json.loads((out / "summary.json").read_text())
    s.pop("wall_seconds")
    return s


def one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ---------------------------------------------------------------- bpmjax run
CALL = 16  # steps per call in the in-process runs: a chunk of 48 steps runs as three calls


@pytest.fixture(scope="module")
def scene_runs(tmp_path_factory):
    """The block run three ways by the command: uninterrupted; SIGINT after call 7 (step 112, inside the
    chunk 96..144), kept as it was; the same folder resumed."""
    base = tmp_path_factory.mktemp("scene")
    scene = base / "block.toml"
    scene.write_text(block_scene())
    mp = pytest.MonkeyPatch()
    mp.setattr(runner, "call_steps", lambda model: CALL)
    out = {"scene": scene, "full": base / "full", "cut": base / "cut", "kept": base / "kept"}
    try:
        assert main(["run", str(scene), "--out", str(out["full"]), "--quiet"]) == 0
        calls = signal_after(mp, 7)
        with _capture() as err:
            out["code"] = main(["run", str(scene), "--out", str(out["cut"]), "--quiet"])
        out["err"] = err.getvalue()
        out["calls"] = calls[0]
        mp.undo()  # the real engine.advance again
        mp.setattr(runner, "call_steps", lambda model: CALL)
        shutil.copytree(out["cut"], out["kept"])
        assert main(["run", str(scene), "--out", str(out["cut"]), "--quiet", "--resume"]) == 0
    finally:
        mp.undo()
    return out


@contextlib.contextmanager
def _capture():
    import io

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        yield buf


def test_run_interrupt_keeps_the_work_and_says_how_to_resume(scene_runs):
    r = scene_runs
    assert r["code"] == 130 and r["calls"] == 7  # stopped before the 8th call
    notice, line = r["err"].strip().splitlines()  # the signal's notice, then the one line of the exit
    assert "SIGINT: stopping" in notice and "Traceback" not in r["err"]
    assert "interrupted at step 112 of 288" in line and "run.h5" in line, line
    assert line.endswith(f"resume with: bpmjax run {r['scene']} --out {r['cut']} --quiet --resume"), line
    with h5py.File(r["kept"] / "run.h5") as f:
        assert f.attrs["status"] == "interrupted"
        np.testing.assert_allclose(f["time"][()] / f.attrs["dt"], [0, 48, 96, 112], rtol=1e-9)  # the stop's state last
        assert f["steps/kinetic"].shape == (112,)
        ck = f["checkpoint"]
        assert ck.attrs["steps"] == 112 and ck.attrs["frames"] == 3 and ck.attrs["frame_step"] == 96
        assert "--resume" in ck.attrs["resume"]
        np.testing.assert_array_equal(ck["state/position"][()], f["positions"][-1])
        np.testing.assert_array_equal(ck["state/damage"][()] >= 0.5, f["beam_broken"][-1])
        assert ck["state/step"][()] == 112 and ck["state/position"].dtype == np.float64
    s = json.loads((r["kept"] / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["steps"] == 112
    assert not (r["kept"] / "run.h5.tmp").exists()


def test_run_resumed_equals_uninterrupted_bit_for_bit(scene_runs):
    full, cut = scene_runs["full"], scene_runs["cut"]
    a, b = contents(full / "run.h5"), contents(cut / "run.h5")
    assert a["@status"] == b["@status"] == "complete"
    assert_bit_equal(a, b)  # every frame, every per-step measure, the attributes
    assert (full / "run.xdmf").read_text() == (cut / "run.xdmf").read_text()
    assert summary_of(full) == summary_of(cut)


def test_run_last_frame_is_the_final_state(scene_runs):
    """288 steps in chunks of 48: the end is a frame; its broken beams are the summary's."""
    full = scene_runs["full"]
    s = json.loads((full / "summary.json").read_text())
    with h5py.File(full / "run.h5") as f:
        assert f["time"][-1] == pytest.approx(s["final_time_s"], rel=1e-12)
        assert int(f["beam_broken"][-1].sum()) == s["broken_beams"] > 0
        assert f["steps/broken"][-1] == s["broken_beams"]


def test_output_folder_refusals(scene_runs, tmp_path, capsys):
    scene, full, kept = str(scene_runs["scene"]), scene_runs["full"], scene_runs["kept"]
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    for argv, words in [
        (["run", scene, "--out", str(a_file)], ["is a file, not a folder"]),
        (["run", scene, "--out", str(full)], ["holds a finished run", "status 'complete'", "--overwrite"]),
        (["run", scene, "--out", str(kept)], ["holds an interrupted run", "--resume", "--overwrite"]),
        (["run", scene, "--out", str(full), "--resume"], ["nothing to resume", "status 'complete'"]),
        (["run", scene, "--out", str(tmp_path / "empty"), "--resume"], ["nothing to resume", "no run.h5"]),
        (["ucs", "--out", str(a_file)], ["is a file, not a folder"]),
        (["ucs", "--out", str(full)], ["holds a finished run", "--overwrite"]),
    ]:
        assert main(argv) == 2, argv
        line = one_line(capsys.readouterr().err)
        assert line.startswith("bpmjax: error: ")
        for w in words:
            assert w in line, (argv, line)
    assert not (tmp_path / "empty" / "run.h5").exists()


def test_resume_refuses_other_inputs(scene_runs, tmp_path, capsys):
    kept = tmp_path / "kept"
    shutil.copytree(scene_runs["kept"], kept)
    other = tmp_path / "other.toml"
    for old, new, words in [
        ("strain_threshold = 2.0e-3", "strain_threshold = 3.0e-3", ["the scene text differ"]),
        ('precision = "float64"', 'precision = "float32"', ["precision (float64 in the run, float32 now)"]),
    ]:
        other.write_text(block_scene().replace(old, new))
        assert main(["run", str(other), "--out", str(kept), "--quiet", "--resume"]) == 2
        line = one_line(capsys.readouterr().err)
        for w in ["cannot resume", *words]:
            assert w in line, line
    with h5py.File(kept / "run.h5") as f:  # a refused resume leaves the run as it was
        assert f.attrs["status"] == "interrupted" and "checkpoint" in f


def test_overwrite_replaces_a_finished_run(scene_runs, tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "call_steps", lambda model: CALL)
    out = tmp_path / "again"
    shutil.copytree(scene_runs["kept"], out)
    assert main(["run", str(scene_runs["scene"]), "--out", str(out), "--quiet", "--overwrite"]) == 0
    assert_bit_equal(contents(scene_runs["full"] / "run.h5"), contents(out / "run.h5"))


def test_progress_on_a_file_is_a_few_lines(scene_runs, tmp_path):
    """18 chunks with a progress note each: on a file the bar writes at its start and end only, and its
    first line comes after the first call (the compilation is not in its estimate)."""
    from bpmjax.io.scene import build_scene, parse_scene

    model, params, state, _ = build_scene(parse_scene("block.toml", text=block_scene()))
    path = tmp_path / "stderr.txt"
    with open(path, "w") as fh, contextlib.redirect_stderr(fh):
        runner.run(model, params, state, 288, 16, progress=True, keep_frames=False, max_call_steps=CALL,
                   on_chunk=lambda s, m: f"t={float(s.time):.3g} s")
    text = path.read_text()
    assert len(text.encode()) < 600 and text.count("\r") <= 3, text
    assert "16/288" in text and " 0/288" not in text, text


# ---------------------------------------------------------------- bpmjax ucs
UCS_CONFIG = """[platens]
speed = 4.0
[beams]
strain_threshold = 1.0e-3
angle_threshold = 5.0e-3
[simulation]
precision = "float64"
curve_every = 16
output_every = 96
[loading]
stop_fraction = 0.6
max_steps = 800
"""
UCS_CALL = 8  # steps per call: a curve point (16 steps) is two calls


@pytest.fixture(scope="module")
def ucs_runs(tmp_path_factory):
    """The UCS test of a 44-sphere specimen three ways by the command, as ``scene_runs``.  In the first two
    the 5th call overflows the contact list (the runner doubles it and runs the call again); the second is
    stopped by SIGINT after call 14 (step 104, inside curve point 96..112 and output chunk 96..192), so its
    resume must start from the grown list."""
    from bpmjax.packing.specimen import pack, write_specimen

    base = tmp_path_factory.mktemp("ucs")
    spec = base / "spec.h5"
    write_specimen(spec, pack("cylinder", diameter=0.006, height=0.012, r_min=0.8e-3, r_max=1.1e-3, seed=3,
                              gap_tolerance=0.2, refill=False))
    cfg = base / "ucs.toml"
    cfg.write_text(UCS_CONFIG)
    args = ["ucs", "--config", str(cfg), "--specimen", str(spec), "--quiet", "--allow-dynamic"]
    out = {"args": args, "full": base / "full", "cut": base / "cut", "kept": base / "kept"}
    mp = pytest.MonkeyPatch()
    out["grown"] = []
    try:
        mp.setattr(runner, "call_steps", lambda model: UCS_CALL)
        signal_after(mp, None, overflow_at=5, grown=out["grown"])
        assert main([*args, "--out", str(out["full"])]) == 0
        signal_after(mp, 14, overflow_at=5, grown=out["grown"])
        with _capture() as err:
            out["code"] = main([*args, "--out", str(out["cut"])])
        out["err"] = err.getvalue()
        mp.undo()  # the real engine.advance and contact growth again
        mp.setattr(runner, "call_steps", lambda model: UCS_CALL)
        shutil.copytree(out["cut"], out["kept"])
        assert main([*args, "--out", str(out["cut"]), "--resume"]) == 0
    finally:
        mp.undo()
    return out


def test_ucs_interrupt_and_resume_equal_the_uninterrupted_run(ucs_runs):
    r = ucs_runs
    assert r["code"] == 130
    assert "interrupted at step 104" in r["err"] and "--resume" in r["err"].strip().splitlines()[-1], r["err"]
    with h5py.File(r["kept"] / "run.h5") as f:
        assert f.attrs["status"] == "interrupted"
        assert f["steps/kinetic"].shape == (104,) and f["checkpoint"].attrs["steps"] == 104
        assert len(f["checkpoint/extra/curve/strain"]) == 6  # the curve points of steps 0..96
        # every leaf of the state, the contact list and the platens' tangential history included
        for leaf in ("position", "contact/neighbours/pairs", "contact/history", "contact/wall_history", "wall_travel"):
            assert f"checkpoint/state/{leaf}" in f, leaf
        (before, after), = set(r["grown"])  # the same growth in both runs
        assert f["checkpoint"].attrs["neighbours_capacity"] == after == 2 * before
        assert f["checkpoint/state/contact/history"].shape[0] == after
    assert (r["kept"] / "curve.csv").read_text().count("\n") == 7  # the header and the points so far
    full, cut = r["full"], r["cut"]
    assert (full / "curve.csv").read_text() == (cut / "curve.csv").read_text()
    assert json.dumps(summary_of(full)) == json.dumps(summary_of(cut))  # NaN-safe: the JSON texts
    assert_bit_equal(contents(full / "run.h5"), contents(cut / "run.h5"))


def test_ucs_last_frame_is_the_final_state(ucs_runs):
    """The stop criterion ends the run inside an output chunk: its state is still the last frame."""
    full = ucs_runs["full"]
    s = json.loads((full / "summary.json").read_text())
    with h5py.File(full / "run.h5") as f:
        dt = f.attrs["dt"]
        assert round(f["time"][-1] / dt) == s["steps"] and s["steps"] % 96  # not on the output schedule
        broken = int(f["beam_broken"][-1].sum())
    curve = np.loadtxt(full / "curve.csv", delimiter=",", skiprows=1)
    column = (full / "curve.csv").read_text().splitlines()[0].split(",").index("broken_beams")
    assert broken == curve[-1, column] == round(s["broken_fraction"] * s["n_beams"]) > 0


def test_resume_refuses_another_ucs_config(ucs_runs, tmp_path, capsys):
    kept = tmp_path / "kept"
    shutil.copytree(ucs_runs["kept"], kept)
    cfg = tmp_path / "other.toml"
    cfg.write_text(UCS_CONFIG.replace("speed = 4.0", "speed = 3.0"))
    args = [a if not a.endswith("ucs.toml") else str(cfg) for a in ucs_runs["args"]]
    assert main([*args, "--out", str(kept), "--resume"]) == 2
    line = one_line(capsys.readouterr().err)
    assert "cannot resume" in line and "config" in line and "precision" not in line, line


# ---------------------------------------------------------------- a real SIGINT
def test_sigint_to_the_command_exits_130_within_seconds_and_keeps_a_valid_run(tmp_path):
    """Chunks of 16 steps (the calls of the runs above: compiled once, read from the session's compilation
    cache); SIGINT once the progress bar shows the first call done."""
    scene = tmp_path / "long.toml"
    scene.write_text(block_scene(steps=200_000, every=16, speed=0.05))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "bpmjax", "run", str(scene), "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the progress bar appears after the first call: the run is stepping
        got = ""
        while "16/200000" not in got:
            ch = proc.stderr.read(1)
            assert ch, f"the command ended early: {got}"
            got += ch
        t0 = time.perf_counter()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        latency = time.perf_counter() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, got + err
    assert latency < 10.0, latency
    assert "resume with: bpmjax run" in err.strip().splitlines()[-1], err
    with h5py.File(out / "run.h5") as f:
        assert f.attrs["status"] == "interrupted"
        k = int(f["checkpoint"].attrs["steps"])
        assert 16 <= k < 200_000 and f["steps/kinetic"].shape == (k,)
        np.testing.assert_array_equal(f["checkpoint/state/position"][()], f["positions"][-1])
