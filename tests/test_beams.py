"""Beam physics against closed forms and autodiff (docs/physics.md, "Verification cases with closed forms")."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.core import beams, engine
from bpmjax.core import quaternion as quat
from bpmjax.core.build import Group, build_model, make_params
from helpers import chain, jittered_block, perpendicular

E, NU, BETA, RHO = 1.0e10, 0.25, 1.0 / 6.0, 2650.0
TOL = {"float64": 1e-9, "float32": 2e-4}


def section_constants(L0, beta=BETA):
    d = beta * L0
    A = np.pi * d**2 / 4
    inertia = np.pi * d**4 / 64
    return A, inertia, 2 * inertia, E / (2 * (1 + NU))


def random_state(model, x, seed, scale=1e-6, rot=1e-3):
    rng = np.random.default_rng(seed)
    n = len(x)
    dx = rng.normal(size=(n, 3)) * scale
    q = np.asarray(quat.from_rotation_vector(jnp.asarray(rng.normal(size=(n, 3)) * rot)))
    dtype = model.spec.dtype
    return jnp.asarray(x + dx, dtype), jnp.asarray(q, dtype)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_loads_are_minus_energy_gradient(precision):
    x, r, pairs = jittered_block(3)
    model = build_model(x, r, pairs, breakage="off", precision=precision)
    params = make_params(model.spec)
    topo = model.topology
    pos, q = random_state(model, x, 1)
    force, torque, _, _ = beams.loads(model.spec, params, topo, pos, q, jnp.zeros(model.spec.n_beams, pos.dtype))

    # independent path: exact rotations q <- exp(delta) q (not the first-order form used inside)
    sec = beams.section(params, topo)

    def total(p, delta):
        qq = quat.multiply(quat.from_rotation_vector(delta), q)
        return jnp.sum(beams.energies(sec, topo, beams.kinematics(topo, p, qq)))

    gx, gr = jax.grad(total, argnums=(0, 1))(pos, jnp.zeros_like(pos))
    scale = float(jnp.max(jnp.abs(force)))
    assert scale > 0
    np.testing.assert_allclose(np.asarray(force), -np.asarray(gx), atol=TOL[precision] * scale * 10)
    tscale = float(jnp.max(jnp.abs(torque)))
    np.testing.assert_allclose(np.asarray(torque), -np.asarray(gr), atol=TOL[precision] * tscale * 10)
    # Newton's third law: no net force, no net moment about the origin
    assert float(jnp.abs(jnp.sum(force, 0)).max()) < TOL[precision] * scale * len(x)
    moment = jnp.sum(jnp.cross(pos, force) + torque, 0)
    assert float(jnp.abs(moment).max()) < TOL[precision] * scale * 1e-3 * len(x) * 10


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_objectivity_rigid_motion_loads_nothing(precision):
    x, r, pairs = jittered_block(3)
    model = build_model(x, r, pairs, breakage="off", precision=precision)
    params = make_params(model.spec)
    rng = np.random.default_rng(7)
    axis = rng.normal(size=3)
    rotvec = 2.5 * axis / np.linalg.norm(axis)  # a large rotation, 143 degrees
    qr = np.asarray(quat.from_rotation_vector(jnp.asarray(rotvec)))
    rot = np.asarray(quat.rotate(jnp.asarray(np.tile(qr, (len(x), 1))), jnp.asarray(x)))
    pos = rot + np.array([3.0, -2.0, 5.0])  # and far from the origin
    q = np.tile(qr, (len(x), 1))
    dtype = model.spec.dtype
    force, torque, _, energy = beams.loads(
        model.spec, params, model.topology, jnp.asarray(pos, dtype), jnp.asarray(q, dtype), jnp.zeros(model.spec.n_beams, dtype)
    )
    A = section_constants(1e-3)[0]
    # loads measured against the axial force of a unit strain; positions ~5 m carry round-off eps*5/1e-3
    eps = np.finfo(np.dtype(precision)).eps
    assert float(jnp.max(jnp.abs(force))) < 50 * eps * 5.0 / 1e-3 * E * A
    assert float(jnp.max(jnp.abs(torque))) < 50 * eps * 5.0 / 1e-3 * E * A * 1e-3


def test_axial_stiffness_and_period():
    L0 = 1e-3
    x = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0]])
    r = np.full(2, 0.5 * L0)
    model = build_model(x, r, [[0, 1]], breakage="off")
    A, inertia, J, G = section_constants(L0)
    k = E * A / L0
    mass = RHO * 4 / 3 * np.pi * (0.5 * L0) ** 3
    period = 2 * np.pi * np.sqrt(mass / (2 * k))
    dt = period / 400
    params = make_params(model.spec, dt=dt)
    stretch = 1e-6 * L0
    s = engine.init(model, params, x + np.array([[0, 0, 0], [stretch, 0, 0]]))
    np.testing.assert_allclose(float(s.force[1, 0]), -k * stretch, rtol=1e-9)
    n_steps = 400 * 5
    _, meas = engine.advance(model, params, s, n_steps)
    ext = np.asarray(meas.beam_energy)  # energy oscillates at twice the frequency of the extension
    # period from the upward zero crossings of the energy around its mean
    e = ext - ext.mean()
    t = np.asarray(meas.time)
    up = np.nonzero((e[:-1] < 0) & (e[1:] >= 0))[0]
    tc = t[up] - e[up] * (t[up + 1] - t[up]) / (e[up + 1] - e[up])
    measured = 2 * np.mean(np.diff(tc))
    np.testing.assert_allclose(measured, period, rtol=2e-3)


def _static_solve(model, params, x, n_steps, chunk=20000):
    s = engine.init(model, params, x)
    for _ in range(n_steps // chunk):
        s, meas = engine.advance(model, params, s, chunk)
    return s, meas


@pytest.fixture(scope="module")
def cantilever():
    n_beams, L0 = 10, 1e-3
    x, r, pairs, d = chain(n_beams, L0)
    return x, r, pairs, d, n_beams * L0


def test_cantilever_tip_load(cantilever):
    x, r, pairs, d, L = cantilever
    A, inertia, J, G = section_constants(1e-3)
    P = 1e-4 * 3 * E * inertia / L**2  # tip deflection 1e-4 L: linear regime
    load_dir = perpendicular(d)
    groups = [Group("root", [0], fixed=True), Group("tip", [len(x) - 1], force=(P * load_dir).tolist())]
    model = build_model(x, r, pairs, groups=groups, breakage="off", local_damping=True)
    params = make_params(model.spec, groups, damping_local=0.7, dt=1.0)
    from bpmjax.core.timestep import choose_time_step

    dt, _ = choose_time_step(model, params, engine.init(model, params, x), "auto", 0.9)
    params = params._replace(dt=jnp.asarray(dt))
    # measured: the tip deflection is within 8e-7 of its closed form after 60,000 steps (1.5e-5 after 40,000)
    s, meas = _static_solve(model, params, x, 60000)
    tip = np.asarray(s.position[-1]) - x[-1]
    deflection = tip @ load_dir
    expected = P * L**3 / (3 * E * inertia)
    np.testing.assert_allclose(deflection, expected, rtol=5e-3)
    # tip rotation: the rotation of the tip particle about d x load_dir
    qt = s.quaternion[-1]
    rotvec = np.asarray(quat.rotation_vector_between(jnp.asarray(d), quat.rotate(qt, jnp.asarray(d))))
    np.testing.assert_allclose(rotvec @ np.cross(d, load_dir), P * L**2 / (2 * E * inertia), rtol=5e-3)
    assert float(jnp.max(jnp.abs(s.velocity))) * 1e-3 < expected  # at rest


def test_cantilever_torsion(cantilever):
    x, r, pairs, d, L = cantilever
    A, inertia, J, G = section_constants(1e-3)
    T = 1e-3 * G * J / L  # 1e-3 rad twist
    groups = [Group("root", [0], fixed=True), Group("tip", [len(x) - 1], torque=(T * d).tolist())]
    model = build_model(x, r, pairs, groups=groups, breakage="off", local_damping=True)
    params = make_params(model.spec, groups, damping_local=0.7, dt=1.0)
    from bpmjax.core.timestep import choose_time_step

    dt, _ = choose_time_step(model, params, engine.init(model, params, x), "auto", 0.9)
    params = params._replace(dt=jnp.asarray(dt))
    s, _ = _static_solve(model, params, x, 40000)
    q = np.asarray(s.quaternion[-1])
    angle = 2 * np.arctan2(np.asarray(q[1:]) @ d, q[0])
    np.testing.assert_allclose(angle, T * L / (G * J), rtol=5e-3)


def _energy_drift(model, params, s0, dt, t_end):
    p = params._replace(dt=jnp.asarray(dt, model.spec.dtype))
    n = int(round(t_end / dt))
    _, meas = engine.advance(model, p, s0, n)
    total = np.asarray(meas.kinetic + meas.beam_energy)
    e0 = total[0]
    return np.max(np.abs(total - e0)) / e0


# float32: 47 s beside another test file; slow (benchmarks/validation.py runs it), float64 stays
@pytest.mark.parametrize("precision", ["float64", pytest.param("float32", marks=pytest.mark.slow)])
def test_energy_conservation_converges_as_dt_squared(precision):
    x, r, pairs = jittered_block(3, seed=3)
    model = build_model(x, r, pairs, breakage="off", precision=precision)
    params = make_params(model.spec, dt=1.0)
    rng = np.random.default_rng(5)
    s0 = engine.init(model, params, x, velocity=rng.normal(size=x.shape) * 0.1, angular_velocity=rng.normal(size=x.shape) * 100.0)
    from bpmjax.core.timestep import critical_time_step

    crit = critical_time_step(model, params, s0)["critical"]
    t_end = 400 * crit
    d1 = _energy_drift(model, params, s0, 0.2 * crit, t_end)
    d2 = _energy_drift(model, params, s0, 0.1 * crit, t_end)
    assert d1 < 0.05
    if precision == "float64":
        assert 3.0 < d1 / d2 < 5.0, (d1, d2)
    else:
        # float32: where the time-step error dominates (0.2 x critical) the drift is float64's; at
        # 0.1 x critical the rounding of the energy measure (a few 1e-3 of E here) stops the dt^2
        # convergence, so only "smaller than at 0.2" is asserted there
        ref = build_model(x, r, pairs, breakage="off", precision="float64")
        ref_params = make_params(ref.spec, dt=1.0)
        ref_s0 = engine.init(ref, ref_params, x, velocity=np.asarray(s0.velocity, float),
                             angular_velocity=np.asarray(s0.angular_velocity, float))
        d1_64 = _energy_drift(ref, ref_params, ref_s0, 0.2 * crit, t_end)
        assert d1 == pytest.approx(d1_64, rel=0.02), (d1, d1_64)
        assert d2 < d1, (d1, d2)
