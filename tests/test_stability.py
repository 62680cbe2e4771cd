"""Numerical stability on hard cases (issue 9), small sizes; the long versions are benchmarks/stability.py.

Each case states its pass criterion and where the number comes from.  One model per
scenario (module fixtures) so that each compiles once.
"""
import json

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.contacts import stage as contact_stage
from bpmjax.core import engine
from bpmjax.host import runner
from bpmjax.packing.bonding import bond_pairs
from bpmjax.core.build import build_model, check_overlaps, make_params
from bpmjax.cli import main
from bpmjax.contacts.stage import make_contact_params, make_wall_params
from bpmjax.core.errors import Error, SimulationError
from bpmjax.io.scene import SceneError, build_scene, parse_scene
from bpmjax.core.timestep import TimeStepError, choose_time_step, critical_time_step
from helpers import jittered_block

init = jax.jit(engine.init)
RHO = 2650.0  # kg/m^3, make_params' default density
E_B = 1e10  # Pa


def energy_terms(meas):
    e = np.asarray(meas["kinetic"], float) + np.asarray(meas["beam_energy"], float) + np.asarray(meas["contact_energy"], float)
    return e, np.asarray(meas["external_work"], float), np.asarray(meas["dissipated"], float)


def lattice(n, spacing=2e-3, gap=0.02):
    """Simple cubic n^3 spheres of radius (1 - gap) spacing / 2 (no overlaps), bonded to the 6 nearest."""
    g = np.arange(n) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    r = np.full(len(x), 0.5 * (1.0 - gap) * spacing)
    return x, r, bond_pairs(x, r, gap_tolerance=2.5 * gap)


# ====================================================================== 1. time step at 0.9 / 1.1 x critical
BLOCK_THRESHOLDS = dict(strain_threshold=1e-3, angle_threshold=1e-2)
UNBREAKABLE = dict(strain_threshold=1e3, angle_threshold=1e3)


@pytest.fixture(scope="module")
def blocks():
    """The jittered 27-sphere block (hard breakage) in float64 and float32, and its critical step.

    The critical step does not change under rigid motion, so the translated and spun copies use it too."""
    x, r, pairs = jittered_block(3)
    m64 = build_model(x, r, pairs, breakage="hard")
    m32 = build_model(x, r, pairs, breakage="hard", precision="float32")
    p64 = make_params(m64.spec, beam_youngs_modulus=E_B, **UNBREAKABLE)
    crit = critical_time_step(m64, p64, init(m64, p64, x))["critical"]
    return x, m64, m32, crit


@pytest.fixture(scope="module")
def free_block(blocks):
    """A free, undamped, unbreakable block, every mode excited by random velocities."""
    x, model, _, crit = blocks
    params = make_params(model.spec, beam_youngs_modulus=E_B, **UNBREAKABLE)
    v = np.random.default_rng(1).normal(0.0, 0.1, x.shape)  # m/s (strains ~ v / wave speed ~ 5e-5)
    w = np.random.default_rng(2).normal(0.0, 100.0, x.shape)  # rad/s
    v -= v.mean(0)
    state = init(model, params, x, v, w)
    return model, params, state, crit


def test_09_critical_step_stays_in_the_verlet_energy_band(free_block):
    """Pass: E(t)/E(0) within [1 - c, 1/(1 - c)], c = (dt/dt_crit)^2 = 0.81.

    Velocity Verlet conserves a shadow energy H~; the measured energy of a mode swings between
    H~ and H~/(1 - (w dt/2)^2), so for a stable linear network both E(0) and E(t) lie in
    [H~, H~/(1 - c)].  The runner's energy check is given 0.9 (> c, see runner.run)."""
    model, params, state, crit = free_block
    c = 0.9**2
    res = runner.run(model, params._replace(dt=jnp.asarray(0.9 * crit)), state, 3000, 1000, energy_tolerance=0.9,
                     critical_time_step=crit, keep_frames=False)
    e, work, diss = energy_terms(res.measures)
    assert res.steps == 3000 and np.all(work == 0) and np.all(diss == 0)
    ratio = e / float(e[0])
    assert (1 - c) <= ratio.min() and ratio.max() <= 1 / (1 - c), (ratio.min(), ratio.max())


def test_11_critical_step_is_refused_or_stopped(free_block):
    """Pass: 1.1 x critical is refused by the time-step guard, and when forced past it the runner stops
    with a message naming the step, the quantity and the time step (never a written-out result)."""
    model, params, state, crit = free_block
    with pytest.raises(TimeStepError, match="above the critical step"):
        choose_time_step(model, params, state, 1.1 * crit)
    with pytest.raises(SimulationError) as err:
        runner.run(model, params._replace(dt=jnp.asarray(1.1 * crit)), state, 6000, 1000, critical_time_step=crit)
    msg = str(err.value)
    assert err.value.code & (Error.NAN | Error.ENERGY_GROWTH)
    assert f"stopped at step {err.value.step}" in msg and "1.1 x the critical step" in msg, msg
    assert err.value.result.steps < 6000


# ====================================================================== 2. float32 against float64
def test_float32_tracks_float64_over_a_few_thousand_steps(blocks, free_block):
    """The free block at 0.5 x critical in float32 and float64 from the same state, 2000 steps.

    Pass: |E32 - E64| / E0 < eps32 (|x|max / u) sqrt(n): a float32 position carries a rounding of
    eps32 |x|, the vibration displacement is u ~ v_rms / w_max, so each step's energy is off by
    about eps32 |x| / u of E, as a random walk over n steps.  The long run (where float32 stops
    being trustworthy) is benchmarks/stability.py."""
    model64, params64, state64, crit = free_block
    x, _, model32, _ = blocks
    params32 = make_params(model32.spec, beam_youngs_modulus=E_B, dt=0.5 * crit, **UNBREAKABLE)
    s32 = init(model32, params32, x, np.asarray(state64.velocity), np.asarray(state64.angular_velocity))
    n = 2000
    m32 = runner.run(model32, params32, s32, n, 1000, keep_frames=False).measures
    m64 = runner.run(model64, params64._replace(dt=jnp.asarray(0.5 * crit)), state64, n, 1000, keep_frames=False).measures
    e32 = np.asarray(m32["kinetic"], float) + np.asarray(m32["beam_energy"], float)
    e64 = np.asarray(m64["kinetic"]) + np.asarray(m64["beam_energy"])
    assert np.all(np.isfinite(e32))
    # float64 at 0.5 x critical: inside its band [1 - c, 1/(1 - c)], c = 0.25
    assert 0.75 <= e64.min() / e64[0] and e64.max() / e64[0] <= 1 / 0.75
    v = np.asarray(state64.velocity)
    u = np.sqrt(np.mean(np.sum((v - v.mean(0)) ** 2, 1))) / (2.0 / crit)
    bound = np.finfo(np.float32).eps * np.max(np.abs(x)) / u * np.sqrt(n)
    dev = np.max(np.abs(e32 - e64)) / e64[0]
    assert dev < bound, (dev, bound)


# ====================================================================== 3. large rigid motion
@pytest.mark.parametrize("precision, offset", [("float64", 1e3), ("float32", 1e-2)])
def test_spinning_far_from_origin_keeps_its_beams(blocks, precision, offset):
    """A bonded block translated to ``offset`` m, moving at 100 m/s and spinning at 5000 rad/s.

    Pass: no beam breaks and the stored energy stays below 10 x the centrifugal stretch's
    (strain rho w^2 R^2 / E ~ 1e-5, well under the threshold 1e-3).  Each drift x += v dt rounds
    to eps |x|, a random walk of eps |x| sqrt(n) over n steps: float64 at 1 km gives 3e-12 m, float32
    at 1 cm (the block travels 8 cm) 3e-7 m, both below threshold x L0 = 1e-6 m.  float32 further out
    is not trustworthy: measured, 121 of 162 beams break at 1 m (2e-6 m of walk)."""
    x, m64, m32, crit = blocks
    model = m64 if precision == "float64" else m32
    c = x.mean(0)
    params = make_params(model.spec, beam_youngs_modulus=E_B, dt=0.5 * crit, **BLOCK_THRESHOLDS)
    omega = np.array([0.0, 0.0, 5000.0])  # rad/s
    v = np.array([100.0, 0.0, 0.0]) + np.cross(omega, x - c)
    w = np.broadcast_to(omega, x.shape)
    state = init(model, params, x + offset, v, w)
    # domain off: at 100 m/s the block leaves the default domain (its box + 10 sizes) on purpose
    res = runner.run(model, params, state, 1000, 1000, keep_frames=False, domain=None)
    radius = float(np.max(np.linalg.norm(x - c, axis=1)))
    turned = 5000.0 * 1000 * 0.5 * crit
    assert turned > 0.5  # rad: a real rotation, not a nudge
    assert np.max(res.measures["broken"]) == 0
    e_kin = float(res.measures["kinetic"][0])
    stretch = RHO * 5000.0**2 * radius**2 / E_B
    assert np.max(res.measures["beam_energy"]) < 10 * stretch * e_kin, (np.max(res.measures["beam_energy"]), stretch * e_kin)


# ====================================================================== 4. impact on a wall
V_IMPACT = 30.0  # m/s


@pytest.fixture(scope="module")
def cube():
    """27 bonded spheres (simple cubic, 2 % gaps) just above a wall z = 0, contacts and viscous damping on.

    The time step is 0.2 x the contact limit (closed form; the beams' own limit is 17 x larger here)."""
    x, r, pairs = lattice(3)
    x = x + np.array([0.0, 0.0, r[0] + 1e-5])
    model = build_model(x, r, pairs, breakage="hard", contacts=True, n_walls=1, viscous_damping=True, max_speed=V_IMPACT)

    def params_for(restitution=1.0, friction=0.0, viscous=500.0, **thresholds):
        cp = make_contact_params(model.spec, E_B, 0.25, restitution, friction)
        wp = make_wall_params(model.spec, [dict(point=[0, 0, 0], normal=[0, 0, 1], youngs_modulus=E_B, poisson=0.25, friction=friction)])
        p = make_params(model.spec, beam_youngs_modulus=E_B, damping_viscous=viscous, contact=cp, walls=wp, dt=1.0, **thresholds)
        dt = 0.2 * contact_stage.critical_time_step(model, p, None)
        return p._replace(dt=jnp.asarray(dt))

    return model, x, params_for


def test_impact_closes_the_energy_balance(cube):
    """The cube hits the wall at 30 m/s (unbreakable beams, e = 1, no friction, viscous damping).

    Pass: no NaN, it bounced, and kinetic + elastic + dissipated stays within 1 % of the initial
    energy: at 0.2 x the critical step, c = 0.04, and the measured Verlet energy differs from the
    conserved one by at most c / (1 - c) = 4 % of the vibration energy, itself a fraction of the total."""
    model, x, params_for = cube
    params = params_for(**UNBREAKABLE)
    state = init(model, params, x, np.broadcast_to([0.0, 0.0, -V_IMPACT], x.shape))
    res = runner.run(model, params, state, 3000, 500, keep_frames=False)
    e, work, diss = energy_terms(res.measures)
    e0 = float(engine.kinetic_energy(params, model.topology, state))
    assert np.all(np.isfinite(e)) and np.all(work == 0)
    assert np.min(res.measures["wall_force"][:, 0, 2]) < 0  # the wall was hit (pushed down)
    assert float(np.mean(res.state.velocity[:, 2])) > 0  # and the cube bounced
    assert np.max(diss) > 1e-2 * e0  # damping took a measurable share
    assert np.max(np.abs(e + diss - e0)) < 1e-2 * e0, np.max(np.abs(e + diss - e0)) / e0


def test_impact_with_breakage_only_loses_energy(cube):
    """The same impact with breakable beams: no NaN, beams break, and the balance residual never grows
    (a broken beam takes its stored energy with it): kinetic + elastic + dissipated <= E0 (1 + 1 %)."""
    model, x, params_for = cube
    params = params_for(strain_threshold=2e-3, angle_threshold=2e-2)
    state = init(model, params, x, np.broadcast_to([0.0, 0.0, -V_IMPACT], x.shape))
    res = runner.run(model, params, state, 3000, 500, keep_frames=False)
    e, work, diss = energy_terms(res.measures)
    e0 = float(engine.kinetic_energy(params, model.topology, state))
    assert np.all(np.isfinite(e))
    assert res.measures["broken"][-1] > 0
    assert np.max(e + diss) < 1.01 * e0


# ====================================================================== 5. overlapping input
def test_near_coincident_particles_are_refused_with_their_indices(tmp_path):
    x, r, pairs = lattice(2)
    x[5] = x[3] + np.array([0.3, 0.0, 0.0]) * 2 * r[3]  # 0.3 x the radius sum apart
    with pytest.raises(ValueError, match=r"3 and 5 \(distance"):
        build_model(x, r, np.zeros((0, 2), int))
    text = f"""
[simulation]
steps = 10
[particles]
positions = {x.tolist()}
radii = {r.tolist()}
[beams]
youngs_modulus = 1.0e10
"""
    p = tmp_path / "overlap.toml"
    p.write_text(text)
    with pytest.raises(SceneError) as err:
        build_scene(parse_scene(str(p)))
    assert "3 and 5" in str(err.value) and "move or remove" in str(err.value) and str(p) in str(err.value)


def test_touching_jittered_and_packed_specimens_are_accepted():
    from bpmjax.packing.specimen import read_specimen
    from bpmjax.scenes.ucs import DEFAULT_SPECIMEN

    x, r, _ = jittered_block(4)  # overlaps up to 10 % of the spacing
    check_overlaps(x, r)
    x, r, _ = lattice(3, gap=0.0)  # touching
    check_overlaps(x, r)
    spec = read_specimen(DEFAULT_SPECIMEN)
    check_overlaps(spec.positions, spec.radii)


# ====================================================================== 6. every beam broken
def test_every_beam_broken_turns_into_debris_and_the_run_goes_on(cube):
    """The cube expanding homogeneously (v = a (x - c)) stretches every beam at the strain rate a:
    all break when a t reaches the threshold, then the debris falls on the wall under contacts only.

    Pass: all beams broken within 2 steps of t = eps_th / a, the run continues to the end without
    an error, the wall carries the debris (force > 0) and the contacts store energy."""
    model, x, params_for = cube
    a, eps_th = 2000.0, 1e-3  # 1/s, -
    params = params_for(restitution=0.5, friction=0.5, viscous=0.0, strain_threshold=eps_th, angle_threshold=1.0)
    dt = float(params.dt)
    c = x.mean(0)
    v = a * (x - c) + np.array([0.0, 0.0, -5.0])
    state = init(model, params, x, v)
    res = runner.run(model, params, state, 3000, 500, keep_frames=False)
    broken = res.measures["broken"]
    n_beams = model.spec.n_beams
    assert broken[-1] == n_beams and res.steps == 3000
    k = int(np.argmax(broken == n_beams))
    # the strain of a beam under v = a (x - c) is a t (a free expansion keeps v)
    assert abs((k + 1) * dt - eps_th / a) <= 2 * dt, ((k + 1) * dt, eps_th / a)
    after = slice(k + 1, None)
    assert np.min(res.measures["wall_force"][after, 0, 2]) < 0  # the debris on the wall, force -z on it
    assert np.max(res.measures["contact_energy"][after]) > 0
    assert np.all(np.isfinite(res.measures["kinetic"]))


# ====================================================================== 7. flyrock
def test_flyrock_leaves_the_neighbour_grid_and_comes_back():
    """A sphere shot at 40 m/s out of the neighbour grid, bounced back by a far wall (e = 1), hits a
    resting sphere head-on.  Pass: it left the grid by more than 5 cells, came back, and the head-on
    elastic collision of equal masses handed over its whole speed (momentum and energy to 1 %)."""
    rr = 1e-3
    x = np.array([[0.0, 0.0, 0.0], [3.0 * rr, 0.0, 0.0]])  # target, projectile
    v0 = 40.0
    model = build_model(x, np.full(2, rr), np.zeros((0, 2), int), contacts=True, n_walls=1, max_speed=v0)
    nspec = model.spec.contacts.neighbours
    grid_end = nspec.origin[0] + nspec.grid[0] * nspec.cell_size
    wall_x = grid_end + 8 * nspec.cell_size
    cp = make_contact_params(model.spec, E_B, 0.25, 1.0, 0.0)
    wp = make_wall_params(model.spec, [dict(point=[wall_x, 0, 0], normal=[-1, 0, 0], youngs_modulus=E_B, poisson=0.25, friction=0.0)])
    params = make_params(model.spec, contact=cp, walls=wp, dt=1.0)
    state = init(model, params, x, np.array([[0.0, 0, 0], [v0, 0, 0]]))
    dt = 0.5 * contact_stage.critical_time_step(model, params, state)  # no beams: the contact limit
    params = params._replace(dt=jnp.asarray(dt))
    travel = 2 * (wall_x - x[1, 0]) + 2 * rr  # m, out and back to the target
    steps = int(1.3 * travel / v0 / dt / 500 + 1) * 500
    far = [0.0]

    def on_chunk(s, meas):
        far[0] = max(far[0], float(s.position[1, 0]))

    res = runner.run(model, params, state, steps, 500, on_chunk=on_chunk, keep_frames=False)
    assert far[0] > grid_end + 5 * nspec.cell_size
    v = np.asarray(res.state.velocity)
    assert v[0, 0] < -0.99 * v0 and abs(v[1, 0]) < 0.01 * v0, v  # the target took the whole speed
    assert int(res.state.contact.neighbours.rebuilds) > 0


# ====================================================================== 8. UCS at 10 x the default speed
@pytest.mark.slow  # 73 s beside another test file (the fit test meets a failing check in real runs too); benchmarks/validation.py runs it
def test_ucs_at_ten_times_the_default_speed_fails_the_quasi_static_check(tmp_path, capsys):
    """The shipped UCS scene at 1 m/s (default 0.1): `bpmjax ucs` exits with code 4 and says why; the
    outputs are written with the status 'not quasi-static'."""
    from bpmjax.scenes.ucs import QS_WARN, UCS_SCHEMA

    speed = 10 * UCS_SCHEMA["platens"]["speed"][1]
    cfg = tmp_path / "fast.toml"
    # stop soon after the peak: the check looks at the pre-peak curve only
    cfg.write_text(f"[platens]\nspeed = {speed}\n[loading]\nstop_fraction = 0.95\n")
    out = tmp_path / "ucs"
    assert main(["ucs", "--config", str(cfg), "--out", str(out), "--quiet"]) == 4
    err = capsys.readouterr().err
    assert "too fast for a quasi-static test" in err and "--allow-dynamic" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["quasi_static"] is False and s["quasi_static_error"] > QS_WARN and s["status"].startswith("not quasi-static")
    with h5py.File(out / "run.h5") as f:
        assert f.attrs["status"].startswith("not quasi-static")


# ====================================================================== detectors (planted faults)
SCENE = """
[simulation]
dt = "auto"
steps = 60
output_every = 10
precision = "float64"

[particles]
positions = [[0.0, 0.0, 0.0], [1.0e-3, 0.0, 0.0], [2.0e-3, 0.0, 0.0]]
radii = [5.0e-4, 5.0e-4, 5.0e-4]

[beams]
youngs_modulus = 1.0e10
breakage = "off"

[[groups]]
name = "spin"
indices = "all"
initial_velocity = [0.0, 0.01, 0.0]
"""


def planted(monkeypatch, at_chunk, fault):
    """engine.advance as the runner sees it, with ``fault(state)`` applied to the input of chunk ``at_chunk``."""
    real = engine.advance
    calls = [0]

    def advance(model, params, state, n):
        calls[0] += 1
        if calls[0] == at_chunk:
            state = fault(state)
        return real(model, params, state, n)

    monkeypatch.setattr(runner.engine, "advance", advance)


FAULTS = {
    "nan": (lambda s: s._replace(velocity=s.velocity.at[1, 0].set(jnp.nan)), "non-finite state", ["particles (first:", "time step"]),
    "energy": (lambda s: s._replace(velocity=s.velocity * 30.0), "energy growth", ["grew by", "energy_tolerance", "loading is too fast"]),
    "domain": (lambda s: s._replace(position=s.position + 10.0), "domain", ["(first: particle 0", "left the domain", "flyrock"]),
}


def check_partial_output(out, step, quantity):
    with h5py.File(out / "run.h5") as f:
        assert f.attrs["status"].startswith(f"failed: stopped at step {step}") and quantity in f.attrs["status"]
        assert f["time"].shape[0] == 3  # t = 0 and the two sound chunks
        assert f["steps/kinetic"].shape[0] == 20
        assert np.all(np.isfinite(f["positions"][()]))
    assert not (out / "run.h5.tmp").exists()


def test_nan_detector_through_the_cli_keeps_the_output(tmp_path, capsys, monkeypatch):
    """Chunks 1 and 2 are sound, a NaN velocity is planted at the start of chunk 3 (steps 21..30).

    Pass: exit code 3; the message names step 21, the quantity and the likely cause; run.h5 keeps
    the frames of t = 0 and two chunks and the per-step measures of 20 steps, status 'failed: ...';
    summary.json says where it failed."""
    fault, quantity, words = FAULTS["nan"]
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE)
    out = tmp_path / "out"
    planted(monkeypatch, 3, fault)
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "stopped at step 21" in err and quantity in err, err
    for w in words:
        assert w in err, err
    check_partial_output(out, 21, quantity)
    s = json.loads((out / "summary.json").read_text())
    assert s["failed_step"] == 21 and s["failed_quantity"] == quantity


@pytest.fixture(scope="module")
def chain_scene():
    return build_scene(parse_scene("scene.toml", text=SCENE))


@pytest.mark.parametrize("name", ["energy", "domain"])
def test_detector_stops_with_step_quantity_cause_and_keeps_the_output(chain_scene, tmp_path, monkeypatch, name):
    """As the NaN case, through runner.run and the writer the commands use.  The energy check is per
    step (step 21), the domain is checked at the chunk's end (step 30)."""
    from bpmjax.io.output import RunWriter

    fault, quantity, words = FAULTS[name]
    model, params, state, info = chain_scene
    out = tmp_path / "out"
    writer = RunWriter(out, model, SCENE)
    planted(monkeypatch, 3, fault)
    with pytest.raises(SimulationError) as err:
        runner.run(model, params, state, 60, 10, on_frame=lambda s, m: writer.append(s, {}), keep_frames=False,
                   critical_time_step=info["critical_time_step"]["critical"])
    writer.close(err.value.result.measures, status=f"failed: {err.value}")
    step = 30 if name == "domain" else 21
    msg = str(err.value)
    assert err.value.step == step and err.value.quantity == quantity and f"stopped at step {step}" in msg, msg
    assert err.value.code == (Error.DOMAIN if name == "domain" else Error.ENERGY_GROWTH)
    for w in words:
        assert w in msg, msg
    assert err.value.result.steps == 20
    check_partial_output(out, step, quantity)


def test_scene_options_for_the_checks(tmp_path):
    text = SCENE.replace('precision = "float64"', 'precision = "float64"\nenergy_tolerance = 0.0\ndomain = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]')
    sc = parse_scene("s.toml", text=text)
    assert sc.simulation["energy_tolerance"] == 0.0 and sc.simulation["domain"] == [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    bad = SCENE.replace('precision = "float64"', 'precision = "float64"\ndomain = [[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]]')
    with pytest.raises(SceneError, match="domain"):
        parse_scene("s.toml", text=bad)
    box = runner.default_domain(np.zeros((2, 3)) + [[0, 0, 0], [1e-3, 0, 0]], np.full(2, 5e-4))
    np.testing.assert_allclose(box, [[-0.02, -0.02, -0.02], [0.021, 0.02, 0.02]])
