"""Batched sweeps (calibrate.sweep): batch = one by one, sharded = one device, failures isolated, resume."""
import json
import os
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from bpmjax.core.errors import Error
from bpmjax.scenes.ucs import build_ucs, load_config, load_specimen
from calibrate.sweep import Range, Sweeper, design, read_sweep_file, run_members, run_sweep_file
from bpmjax.io.scene import SceneError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# a small, fast UCS test (242 spheres, float64; at 84 spheres the platens carry 2 MPa through a few contacts
# and no beam breaks) run to 0.3 % strain: every member has the same length
UCS_TOML = """
[specimen]
diameter = 0.010
height = 0.020
r_min = 0.0008
r_max = 0.0011
seed = 3
[platens]
speed = 0.4
[simulation]
precision = "float64"
output_every = 2000
"""
STRAIN_END, N_POINTS, BATCH = 0.003, 6, 4
NAMES = ("strain_threshold", "time_step_factor")
# four members; the strain thresholds are low enough for beams to break within the run
MEMBERS = {"strain_threshold": np.array([5.0e-4, 8.0e-4, 1.2e-3, 2.0e-3]), "time_step_factor": np.array([1.0, 0.9, 1.0, 0.8])}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    (d / "ucs.toml").write_text(UCS_TOML)
    cfg = load_config(str(d / "ucs.toml"))
    # packed from the config as the CLI does: the resume test's runs then compile the same program
    # (the session's compilation cache serves it)
    return build_ucs(cfg, specimen=load_specimen(cfg)), d


@pytest.fixture(scope="module")
def sweeper(setup):
    return Sweeper(setup[0], NAMES, STRAIN_END, N_POINTS)


@pytest.fixture(scope="module")
def batched(sweeper):
    return run_members(sweeper, MEMBERS, np.arange(4), BATCH)


def test_member_equals_the_ucs_command_of_the_same_parameters(setup, batched, tmp_path):
    """Two roads to one number: sweep members against ``bpmjax ucs`` run with the member's
    parameters written into its config file (float64: equal to round-off, breaking beams included)."""
    from bpmjax.cli import main
    from bpmjax.packing.specimen import write_specimen

    base, d = setup
    write_specimen(tmp_path / "spec.h5", load_specimen(load_config(str(d / "ucs.toml"))))
    dt = float(base.params.dt)
    assert np.all(batched.status == 0), batched.messages
    assert np.nanmax(batched.curves["broken_beams"]) > 0  # the members do break beams: not only the elastic part
    # two of the four members against the command (each a whole CLI run): the one that breaks most beams
    # and the one with the smallest time step (it ends first: NaN past its end below)
    for i in (0, 3):
        factor, threshold = float(MEMBERS["time_step_factor"][i]), float(MEMBERS["strain_threshold"][i])
        cfg = tmp_path / f"member{i}.toml"
        # the member's time step, its threshold, and the strain its fixed-length run covers
        cfg.write_text(UCS_TOML + f"dt = {dt * factor!r}\n[beams]\nstrain_threshold = {threshold!r}\n"
                       f"[loading]\nstrain_limit = {STRAIN_END * factor!r}\n")
        out = tmp_path / f"out{i}"
        code = main(["ucs", "--config", str(cfg), "--specimen", str(tmp_path / "spec.h5"), "--out", str(out),
                     "--quiet", "--allow-dynamic", "--allow-no-peak"])
        assert code == 0
        summary = json.loads((out / "summary.json").read_text())
        for key in ("ucs_mpa", "young_gpa", "young_secant_gpa", "poisson", "peak_strain", "broken_fraction"):
            assert batched.metrics[key][i] == pytest.approx(summary[key], rel=1e-9, abs=1e-12), (i, key)
        curve = np.genfromtxt(out / "curve.csv", delimiter=",", names=True)
        single = np.interp(batched.strain, curve["axial_strain"], curve["axial_stress_MPa"], left=np.nan, right=np.nan)
        both = np.isfinite(single) & np.isfinite(batched.curves["axial_stress_MPa"][i])
        assert both.sum() >= 3
        # curve.csv carries 9 significant digits
        np.testing.assert_allclose(batched.curves["axial_stress_MPa"][i][both], single[both], rtol=2e-8)
    # a member with a smaller time step covers less strain: NaN past its end, never extrapolated
    assert np.isnan(batched.curves["axial_stress_MPa"][3][-1]) and np.isfinite(batched.curves["axial_stress_MPa"][0][-1])


@pytest.mark.slow  # 49 s (a second 4-member sweep); benchmarks/validation.py runs it
def test_unstable_member_is_flagged_and_isolated(sweeper, batched):
    """A time step 4x the chosen one (about 2x the critical step) blows up that member only."""
    bad = {k: v.copy() for k, v in MEMBERS.items()}
    bad["time_step_factor"][1] = 4.0
    res = run_members(sweeper, bad, np.arange(4), BATCH)
    assert res.status[1] & Error.NAN, res.messages[1]
    assert "NaN" in res.messages[1] and "time step" in res.messages[1]
    assert np.isnan(res.metrics["ucs_mpa"][1])
    for i in (0, 2, 3):
        assert res.status[i] == 0
        np.testing.assert_allclose(res.curves["axial_stress_MPa"][i], batched.curves["axial_stress_MPa"][i],
                                   rtol=1e-10, atol=1e-12, equal_nan=True)
        assert res.metrics["ucs_mpa"][i] == pytest.approx(batched.metrics["ucs_mpa"][i], rel=1e-10)


@pytest.mark.slow  # 96 s (a fresh process compiles the sharded program); benchmarks/validation.py runs it
def test_sharded_on_four_host_devices_equals_single_device(setup, batched, tmp_path):
    """The batch laid out over a 4-device mesh (XLA host devices) gives the single-device numbers."""
    out = tmp_path / "sharded.npz"
    script = textwrap.dedent(f"""
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        assert len(jax.devices()) == 4, jax.devices()
        from bpmjax.scenes.ucs import build_ucs, load_config, load_specimen
        from calibrate.sweep import sweep
        cfg = load_config({str(setup[1] / 'ucs.toml')!r})
        spec = load_specimen(cfg)
        members = {json.dumps({k: v.tolist() for k, v in MEMBERS.items()})}
        res = sweep(build_ucs(cfg, specimen=spec), members, strain_end={STRAIN_END}, n_points={N_POINTS}, batch_size={BATCH})
        np.savez({str(out)!r}, stress=res.curves["axial_stress_MPa"], status=res.status, ucs=res.metrics["ucs_mpa"])
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", PYTHONPATH=ROOT)
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(out)
    assert np.all(got["status"] == 0)
    scale = np.nanmax(np.abs(batched.curves["axial_stress_MPa"]))
    np.testing.assert_allclose(got["stress"], batched.curves["axial_stress_MPa"], rtol=0, atol=1e-9 * scale, equal_nan=True)
    np.testing.assert_allclose(got["ucs"], batched.metrics["ucs_mpa"], rtol=1e-9)


@pytest.mark.slow  # 134 s (two sweep sessions); benchmarks/validation.py runs it
def test_resume_after_forced_stop_runs_each_member_once(setup):
    """A sweep stopped after its first chunk resumes: no member is run twice, none is lost."""
    d = setup[1]
    text = textwrap.dedent(f"""
        [sweep]
        design = "grid"
        batch_size = {BATCH}
        strain_end = {STRAIN_END}
        n_points = {N_POINTS}
        config = "ucs.toml"
        [parameters.strain_threshold]
        low = 5.0e-4
        high = 2.0e-3
        scale = "log"
        levels = 3
        [parameters.time_step_factor]
        low = 0.9
        high = 1.0
        levels = 2
    """)
    (d / "sweep.toml").write_text(text)
    out = d / "run"
    first = []

    class Stop(Exception):
        pass

    def stop_after_first(idx, res):
        first.extend(int(i) for i in idx)
        raise Stop

    with pytest.raises(Stop):
        run_sweep_file(str(d / "sweep.toml"), str(out), progress=False, on_chunk=stop_after_first, log=lambda *a: None)
    with h5py.File(out / "sweep.h5") as f:
        assert f["done"][()].sum() == BATCH and f.attrs["sweep"] == text
    second = []
    res = run_sweep_file(str(d / "sweep.toml"), str(out), progress=False,
                         on_chunk=lambda idx, r: second.extend(int(i) for i in idx), log=lambda *a: None)
    assert sorted(first) == [0, 1, 2, 3]
    assert sorted(second) == [4, 5]  # only what was not done, each once
    with h5py.File(out / "sweep.h5") as f:
        assert f["done"][()].all()
        assert np.all(f["status"][()] == 0)
        np.testing.assert_allclose(f["parameters/strain_threshold"][()], np.repeat(np.geomspace(5e-4, 2e-3, 3), 2), rtol=1e-12)
        assert f["curves/axial_stress_MPa"].shape == (6, N_POINTS)
        assert f["metrics/ucs_mpa"].attrs["units"] == "MPa"
    assert np.all(np.isfinite(res.metrics["ucs_mpa"]))
    assert (out / "sweep.png").stat().st_size > 0
    # a different sweep file in the same directory is refused, not mixed in
    (d / "other.toml").write_text(text.replace("levels = 3", "levels = 4"))
    with pytest.raises(SceneError, match="another sweep"):
        run_sweep_file(str(d / "other.toml"), str(out), progress=False, log=lambda *a: None)


def test_designs():
    r = [Range("strain_threshold", 1e-3, 1e-2, "log", levels=3), Range("time_step_factor", 0.5, 1.0, levels=2)]
    g = design(r, "grid")
    assert len(g["strain_threshold"]) == 6
    np.testing.assert_allclose(sorted(set(g["strain_threshold"])), [1e-3, np.sqrt(1e-5), 1e-2], rtol=1e-12)
    for kind in ("lhs", "sobol"):
        t = design(r, kind, members=16, seed=2)
        u = np.log(t["strain_threshold"] / 1e-3) / np.log(10.0)  # back to the unit interval
        assert u.min() >= 0 and u.max() <= 1
        # space filling: each of 4 strata of each axis holds 4 of the 16 points (LHS exactly; scrambled Sobol too)
        assert np.all(np.bincount(np.minimum((u * 4).astype(int), 3), minlength=4) == 4)
        v = (t["time_step_factor"] - 0.5) / 0.5
        assert np.all(np.bincount(np.minimum((v * 4).astype(int), 3), minlength=4) == 4)
    with pytest.raises(ValueError, match="log range"):
        Range("strain_threshold", 0.0, 1.0, "log")
    with pytest.raises(ValueError, match="unknown parameter"):
        Range("stiffness", 1.0, 2.0)


@pytest.mark.parametrize("body, match", [
    ("[sweep]\ndesign = 'random'\n[parameters.strain_threshold]\nlow = 1e-3\nhigh = 2e-3\n", "design"),
    ("[sweep]\n", "no \\[parameters.NAME\\]"),
    ("[parameters.stiffness]\nlow = 1\nhigh = 2\n", "unknown parameter"),
    ("[parameters.strain_threshold]\nlow = 1e-3\n", "high: required"),
    ("[parameters.strain_threshold]\nlow = 2e-3\nhigh = 1e-3\n", "low <= high"),
    ("[sweep]\nbatch_size = 0\n[parameters.strain_threshold]\nlow = 1e-3\nhigh = 2e-3\n", "batch_size"),
    ("[sweeps]\n", "unknown section"),
])
def test_sweep_file_errors_name_the_key(tmp_path, body, match):
    p = tmp_path / "bad.toml"
    p.write_text(body)
    with pytest.raises(SceneError, match=match) as e:
        read_sweep_file(str(p))
    assert str(p) in str(e.value)


def test_shipped_sweep_file_is_valid():
    from calibrate.defaults import DEFAULT_SWEEP

    sf = read_sweep_file(DEFAULT_SWEEP)
    t = sf.table()
    assert len(t["strain_threshold"]) == sf.options["members"]


@pytest.mark.slow
def test_two_processes_equal_single_process(setup, batched, tmp_path):
    """Multi-host path: 2 processes (jax.distributed, gloo CPU collectives) x 2 host devices each
    give the single-process numbers; process 0 gathers every member."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    script = textwrap.dedent(f"""
        import sys, jax, numpy as np
        pid = int(sys.argv[1])
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address="127.0.0.1:{port}", num_processes=2, process_id=pid)
        jax.config.update("jax_enable_x64", True)
        assert jax.process_count() == 2 and len(jax.devices()) == 4
        from bpmjax.scenes.ucs import build_ucs, load_config, load_specimen
        from calibrate.sweep import sweep
        cfg = load_config({str(setup[1] / 'ucs.toml')!r})
        members = {json.dumps({k: v.tolist() for k, v in MEMBERS.items()})}
        res = sweep(build_ucs(cfg, specimen=load_specimen(cfg)), members, strain_end={STRAIN_END},
                    n_points={N_POINTS}, batch_size={BATCH})
        np.save({str(tmp_path)!r} + f"/p{{pid}}.npy", res.curves["axial_stress_MPa"])
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", PYTHONPATH=ROOT)
    procs = [subprocess.Popen([sys.executable, "-c", script, str(i)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for i in range(2)]
    logs = [p.communicate(timeout=900)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(log[-2000:] for log in logs)
    scale = np.nanmax(np.abs(batched.curves["axial_stress_MPa"]))
    for i in range(2):
        got = np.load(tmp_path / f"p{i}.npy")
        np.testing.assert_allclose(got, batched.curves["axial_stress_MPa"], rtol=0, atol=1e-9 * scale, equal_nan=True)


def test_use_cpu_cores_splits_the_host_and_respects_the_users_choice():
    """The sweep command's host split: N devices before JAX starts; nothing when the user set the count (or too late)."""
    code = textwrap.dedent("""
        import sys, jax
        from calibrate.sweep import use_cpu_cores
        set_to = use_cpu_cores(int(sys.argv[1]))
        n = len(jax.devices())
        print(set_to, n, use_cpu_cores(3))  # the backends are up now: left alone
    """)
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    for key in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS"):
        env.pop(key, None)
    out = subprocess.run([sys.executable, "-c", code, "2"], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["2", "2", "0"]
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
    out = subprocess.run([sys.executable, "-c", code, "2"], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["0", "3", "0"]


def test_metrics_stop_where_a_single_ucs_run_stops():
    """A fixed-length member that fails, drops and re-hardens: the metrics use the curve up to the UCS
    scene's stop criterion (first point with broken beams below stop_fraction x the peak so far)."""
    from bpmjax.scenes.ucs import stop_index

    sig = np.array([10.0, 50.0, 100.0, 120.0, 80.0, 60.0, 90.0, 150.0])
    broken = np.array([0, 0, 1, 5, 20, 30, 31, 32], float)
    assert stop_index({"axial_stress_MPa": sig, "broken_beams": broken}, 0.6) == 5  # 60 < 0.6 x 120 is false at 4
    assert stop_index({"axial_stress_MPa": sig, "broken_beams": broken * 0}, 0.6) == len(sig) - 1  # nothing broke
