"""One error table (bpmjax.core.errors), the capped contact-list reallocation, and what the
command lines do with each kind of exception (exit codes 2 / 3 / 70)."""
import os
import subprocess
import sys
import types
from collections import namedtuple

import numpy as np
import pytest

import bpmjax.core.model as model_module
from bpmjax.core import errors
from bpmjax.core.errors import (
    HOST_ONLY,
    MAX_REALLOCATIONS,
    TRACED,
    Error,
    InputError,
    SimulationError,
    describe,
)
from bpmjax.host import runner

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPORT = "internal error (a bug in bpmjax, not in your input): please report it with the traceback above"


# ---------------------------------------------------------------- the table
def test_every_error_bit_has_a_message_and_a_side():
    assert [(e.name, int(e)) for e in Error] == [("NAN", 1), ("NEIGHBOUR_OVERFLOW", 2), ("ENERGY_GROWTH", 4), ("DOMAIN", 8)]
    for e in Error:
        assert e.message and e.message == describe(e)
        assert (e in TRACED) != (e in HOST_ONLY)  # set inside the step, or checked by the host: one of the two
    assert [e.name for e in Error if e.traced] == ["NAN", "NEIGHBOUR_OVERFLOW"]
    assert TRACED | HOST_ONLY == Error.NAN | Error.NEIGHBOUR_OVERFLOW | Error.ENERGY_GROWTH | Error.DOMAIN
    assert "[contacts] capacity_factor" in Error.NEIGHBOUR_OVERFLOW.message


def test_describe_combines_bits():
    assert describe(0) == "no error"
    both = describe(int(Error.NAN | Error.DOMAIN))
    assert both == f"{Error.NAN.message}; {Error.DOMAIN.message}"
    assert describe(np.int32(2)) == Error.NEIGHBOUR_OVERFLOW.message  # what State.error holds
    assert "unknown error bits 0x10" in describe(16 | 1)


def test_the_codes_live_in_errors_only():
    assert not any(k.startswith("ERR_") for k in dir(model_module))
    assert not any(k.startswith("ERR_") for k in dir(errors))  # one name per code: Error.NAN, ...


def test_input_errors_are_value_errors_with_one_base():
    from bpmjax.core.timestep import TimeStepError
    from bpmjax.io.scene import SceneError
    from bpmjax.packing.specimen import SpecimenError
    from calibrate.targets import TargetError

    for cls in (SceneError, SpecimenError, TargetError, TimeStepError):
        assert issubclass(cls, InputError) and issubclass(cls, ValueError)
    assert not issubclass(SimulationError, InputError)


# ---------------------------------------------------------------- capped reallocation
def _fake_run(monkeypatch, overflowing):
    """runner.run on a stand-in model whose chunks overflow while ``overflowing(chunk, attempt)``."""
    nspec = types.SimpleNamespace(capacity=100, cell_capacity=8, n_particles=50, skin=1e-4)
    model = types.SimpleNamespace(spec=types.SimpleNamespace(n_walls=0, contacts=types.SimpleNamespace(neighbours=nspec)))
    params = types.SimpleNamespace(dt=1e-6)
    calls = {"advance": 0, "grow": 0, "chunk": 0, "attempt": 0}

    def advance(model, params, state, n):
        calls["advance"] += 1
        code = int(Error.NEIGHBOUR_OVERFLOW) if overflowing(calls["chunk"], calls["attempt"]) else 0
        calls["attempt"] += 1
        if not code:
            calls["chunk"] += 1
            calls["attempt"] = 0
        new = types.SimpleNamespace(error=np.int32(code), contact=types.SimpleNamespace(neighbours=None))
        return new, namedtuple("Measure", "error")(np.full(n, code, np.int32))

    def grow(model, state, overflowed):
        calls["grow"] += 1
        n = model.spec.contacts.neighbours
        bigger = types.SimpleNamespace(**{**vars(n), "capacity": 2 * n.capacity})
        spec = types.SimpleNamespace(n_walls=0, contacts=types.SimpleNamespace(neighbours=bigger))
        return types.SimpleNamespace(spec=spec), state

    monkeypatch.setattr(runner.engine, "advance", advance)
    monkeypatch.setattr(runner, "grow_contact_capacity", grow)

    def go(**kw):
        return runner.run(model, params, types.SimpleNamespace(), 40, 10, keep_frames=False, energy_tolerance=None,
                          domain=None, **kw)

    return go, calls


def test_persistent_overflow_stops_after_the_cap(monkeypatch):
    go, calls = _fake_run(monkeypatch, lambda chunk, attempt: True)
    with pytest.raises(SimulationError) as err:
        go()
    assert calls["grow"] == MAX_REALLOCATIONS and calls["advance"] == MAX_REALLOCATIONS + 1
    e = err.value
    assert e.code == Error.NEIGHBOUR_OVERFLOW and e.quantity == "neighbour overflow"
    assert e.value == 100 * 2**MAX_REALLOCATIONS  # the capacity reached, also in the message
    msg = str(e)
    assert f"{100 * 2 ** MAX_REALLOCATIONS} pairs" in msg and f"after {MAX_REALLOCATIONS} reallocations" in msg
    assert "[contacts] capacity_factor" in msg and "[contacts] skin" in msg
    assert e.result is not None and e.result.steps == 0
    assert runner.MAX_REALLOCATIONS == MAX_REALLOCATIONS == errors.MAX_REALLOCATIONS


def test_the_cap_counts_per_chunk(monkeypatch):
    """Every chunk may overflow a few times (the list grows as the specimen crushes): only a chunk that
    keeps overflowing stops the run."""
    go, calls = _fake_run(monkeypatch, lambda chunk, attempt: attempt < 3)
    res = go(max_reallocations=3)
    assert res.steps == 40 and calls["grow"] == 4 * 3  # 4 chunks, 3 reallocations each: 12 > the cap of 3
    go, calls = _fake_run(monkeypatch, lambda chunk, attempt: chunk == 2)
    with pytest.raises(SimulationError, match="after 2 reallocations") as err:
        go(max_reallocations=2)
    assert err.value.result.steps == 20  # the two sound chunks are kept


# ---------------------------------------------------------------- command lines
def _one_line(err: str, prefix: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix) and "Traceback" not in err
    return lines[0]


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    from bpmjax.cli import main

    scene = tmp_path / "s.toml"
    scene.write_text("[simulation]\nstepz = 3\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "out")]) == 2
    line = _one_line(capsys.readouterr().err, "bpmjax: error: ")
    assert str(scene) in line and "stepz" in line


def test_user_os_error_exits_2(tmp_path, capsys, monkeypatch):
    import bpmjax.io.scene as scene_module
    from bpmjax.cli import main

    def parse(path):
        raise PermissionError(13, "Permission denied", path)

    monkeypatch.setattr(scene_module, "parse_scene", parse)
    assert main(["run", "x.toml", "--out", str(tmp_path)]) == 2
    assert _one_line(capsys.readouterr().err, "bpmjax: error: ") == "bpmjax: error: x.toml: Permission denied"


@pytest.mark.parametrize("exc", [RuntimeError("boom"), ValueError("a library check, not the user's input")])
def test_internal_error_exits_70_with_the_traceback(tmp_path, capsys, monkeypatch, exc):
    import bpmjax.io.scene as scene_module
    from bpmjax.cli import main

    def parse(path):
        raise exc

    monkeypatch.setattr(scene_module, "parse_scene", parse)
    assert main(["run", "x.toml", "--out", str(tmp_path)]) == 70
    err = capsys.readouterr().err
    assert "Traceback" in err and str(exc) in err
    assert err.strip().splitlines()[-1] == f"bpmjax: {REPORT}"


def test_simulation_error_exits_3(tmp_path, capsys, monkeypatch):
    import bpmjax.io.scene as scene_module
    from bpmjax.cli import main

    def parse(path):
        raise SimulationError("stopped at step 7: non-finite state", step=7, code=int(Error.NAN))

    monkeypatch.setattr(scene_module, "parse_scene", parse)
    assert main(["run", "x.toml", "--out", str(tmp_path)]) == 3
    assert _one_line(capsys.readouterr().err, "bpmjax: run stopped: ")


def test_pack_internal_error_exits_70(tmp_path, capsys, monkeypatch):
    import bpmjax.packing.cli as pack_cli
    from bpmjax.cli import main

    def pack(*a, **k):
        raise RuntimeError("packer bug")

    monkeypatch.setattr(pack_cli, "pack", pack)
    assert main(["pack", "--out", str(tmp_path / "x.h5")]) == 70
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"bpmjax: {REPORT}"
    assert pack_cli.main(["pack", "--out", str(tmp_path / "x.h5")]) == 70


def test_the_command_line_always_enables_x64(tmp_path, monkeypatch, capsys):
    import jax

    import bpmjax.io.scene as scene_module
    from bpmjax.cli import main

    calls = []
    real = jax.config.update
    monkeypatch.setattr(jax.config, "update", lambda k, v: (calls.append((k, v)), real(k, v)))

    def parse(path):
        raise scene_module.SceneError(f"{path}: stop here")

    monkeypatch.setattr(scene_module, "parse_scene", parse)
    assert main(["run", "x.toml", "--out", str(tmp_path)]) == 2
    assert ("jax_enable_x64", True) in calls
    # besides x64, only the persistent compilation cache (bpmjax.host.cache), never the platform or precision
    assert {k for k, _ in calls} <= {"jax_enable_x64", "jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                                     "jax_compilation_cache_max_size"}


def test_calibrate_bad_input_and_internal_error(tmp_path, capsys, monkeypatch):
    from calibrate import targets
    from calibrate.cli import main

    assert main(["fit", "--targets", str(tmp_path / "absent.toml"), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys.readouterr().err, "bpmjax-calibrate: error: ")
    assert "absent.toml" in line

    t = tmp_path / "t.toml"
    t.write_text("[targets]\npoisson = 0.25\n")  # no strain scale: neither peak strain nor E and UCS
    assert main(["fit", "--targets", str(t), "--out", str(tmp_path / "o")]) == 2
    assert "peak_strain" in _one_line(capsys.readouterr().err, "bpmjax-calibrate: error: ")

    def read_targets(path):
        raise ValueError("a plain ValueError is a bug now, not the user's input")

    monkeypatch.setattr(targets, "read_targets", read_targets)
    assert main(["fit", "--targets", str(t), "--out", str(tmp_path / "o")]) == 70
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1] == f"bpmjax-calibrate: {REPORT}"


def test_python_dash_m_bpmjax():
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-m", "bpmjax", "--help"], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "usage: bpmjax" in done.stdout and "run" in done.stdout and "ucs" in done.stdout


# ---------------------------------------------------------------- numbers a run cannot step
TWO = """
[simulation]
dt = "auto"
steps = 10
precision = "{precision}"

[particles]
positions = [[0.0, 0.0, 0.0], [1.0e-3, 0.0, 0.0]{third}]
radii = [5.0e-4, 5.0e-4{third_r}]
density = {density}

[beams]
youngs_modulus = {modulus}
"""


@pytest.mark.parametrize("edit, words", [
    (dict(density="nan"), "[particles] density: expected a positive finite number, got nan"),
    (dict(density="-2650.0"), "[particles] density: expected a positive finite number"),
    (dict(modulus="inf"), "[beams] youngs_modulus: expected a positive finite number, got inf"),
    (dict(density="1e-320"), "particle 0 has mass 0 kg"),  # positive, but no mass in float64
    (dict(modulus="1e308"), "beam 0 (particles 0 and 1)"),  # two particles: the dense eigenvalue path
    (dict(modulus="1e308", third=", [2.0e-3, 0.0, 0.0]", third_r=", 5.0e-4"), "beam 0 (particles 0 and 1)"),  # Lanczos
    (dict(modulus="1e39", precision="float32"), "[beams] youngs_modulus: not a finite number in float32"),
])
def test_numbers_a_run_cannot_step_are_refused_in_one_line(tmp_path, capfd, edit, words):
    """NaN, infinities and numbers beyond the precision end as one line before LAPACK or ARPACK see them
    (capfd: LAPACK writes its complaints straight to the process's stderr)."""
    from bpmjax.cli import main

    values = {**dict(precision="float64", third="", third_r="", density="2650.0", modulus="1.0e10"), **edit}
    scene = tmp_path / "s.toml"
    scene.write_text(TWO.format(**values))
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 2
    captured = capfd.readouterr()
    line = _one_line(captured.err, "bpmjax: error: ")
    assert words in line and str(scene) in line
    assert "DLASCL" not in captured.out + captured.err and "Warning" not in captured.err
    assert not (out / "run.h5").exists() and not (out / "run.h5.tmp").exists()


def test_sweep_resume_without_a_sweep_is_refused(tmp_path, capsys):
    from calibrate.cli import main

    assert main(["sweep", "--resume", "--out", str(tmp_path / "none")]) == 2
    line = _one_line(capsys.readouterr().err, "bpmjax-calibrate: error: ")
    assert "nothing to resume" in line and not (tmp_path / "none").exists()
