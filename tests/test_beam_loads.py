"""Closed-form beam loads (``beams.loads``) against the reverse-mode reference (``beams.loads_reference``).

Values: random deformed configurations (position perturbations from 0 to 2 % of the spacing,
finite rotations from 0 to 3 rad, beams left exactly undeformed, damaged beams), every breakage
mode, float64 to 1e-10 relative and float32 to a stated tolerance.  Derivatives: ``loads`` is a
``jax.custom_jvp`` whose rule is the reference's jvp, so gradients, jvps, vmaps and
linearisations through rollouts must give what the reference gives; so must the critical
time step.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.core import beams, engine
from bpmjax.core import quaternion as quat
from bpmjax.core.build import build_model, make_params
from bpmjax.core.timestep import beam_critical_time_step
from helpers import jittered_block

MODES = ["off", "hard", "soft", "straight_through"]
# float32: max |closed form - reference| / max |reference| of each output, measured 1.3e-6 at most
# (damage and torques, large rotations; the two float32 paths are equally far from the float64 loads)
TOL = {"float64": 1e-10, "float32": 3e-5}


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = np.max(np.abs(b))
    return np.max(np.abs(a - b)) / scale if scale > 0 else np.max(np.abs(a - b))


def deformed(model, x, seed, position_scale=2e-5):
    """(position, quaternion, damage): a random deformed configuration of a bonded block.

    Per particle: a position perturbation of 0, 1e-9, 1e-6 or ``position_scale`` m and a rotation
    of 0, 1e-9, 1e-5, 1e-4 (the Taylor switch of the transport), 1e-3, 0.3, 1.5 or 3 rad about a
    random axis; a quarter of the particles stay exactly where they are, unrotated, so some beams
    are exactly undeformed.  Damage: 0, 1/2, 1 and uniform values."""
    rng = np.random.default_rng(seed)
    n = len(x)
    dx = rng.normal(size=(n, 3)) * rng.choice([0.0, 1e-9, 1e-6, position_scale], size=(n, 1))
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rot = axis * rng.choice([0.0, 1e-9, 1e-5, 1e-4, 1e-3, 0.3, 1.5, 3.0], size=(n, 1))
    still = rng.uniform(size=n) < 0.25
    dx[still] = 0.0
    rot[still] = 0.0
    q = np.asarray(quat.from_rotation_vector(jnp.asarray(rot)))
    b = model.spec.n_beams
    damage = rng.choice([0.0, 0.0, 0.5, 1.0], size=b)
    damage = np.where(rng.uniform(size=b) < 0.3, rng.uniform(size=b), damage)
    if model.spec.breakage == "hard":
        damage = np.round(damage)
    dtype = model.spec.dtype
    return jnp.asarray(x + dx, dtype), jnp.asarray(q, dtype), jnp.asarray(damage, dtype)


def block_model(precision, breakage, **kw):
    """(model, rest positions) of 27 spheres bonded to their face and face-diagonal neighbours."""
    x, r, pairs = jittered_block(3)
    return build_model(x, r, pairs, breakage=breakage, precision=precision, **kw), x


def both(model, params, position, quaternion, damage):
    args = (model.spec, params, model.topology, position, quaternion, damage)
    fast = jax.jit(beams.loads, static_argnums=0)(*args)
    ref = jax.jit(beams.loads_reference, static_argnums=0)(*args)
    return fast, ref


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("mode", MODES)
def test_closed_form_equals_reference(precision, mode):
    model, x = block_model(precision, mode)
    # thresholds where a part of the beams breaks in this configuration (p spans ~0.1 .. 100)
    params = make_params(model.spec, strain_threshold=1e-2, angle_threshold=0.5, soft_temperature=0.1)
    for seed in range(3):
        fast, ref = both(model, params, *deformed(model, x, seed))
        for name, a, b in zip(("force", "torque", "damage", "energy"), fast, ref):
            assert _rel(a, b) < TOL[precision], (name, seed, _rel(a, b))
        if mode != "off":
            d = np.asarray(ref[2])
            assert 0 < np.mean(d > 0.99) < 1, "some beams broken, some not"


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_closed_form_equals_reference_twist_in_angle_and_disorder(precision):
    model, x = block_model(precision, "soft", twist_in_angle=True, disorder=True)
    assert model.spec.disorder and model.spec.twist_in_angle
    params = make_params(model.spec, strain_threshold=1e-2, angle_threshold=0.5, weibull_modulus=3.0)
    fast, ref = both(model, params, *deformed(model, x, 11))
    for name, a, b in zip(("force", "torque", "damage", "energy"), fast, ref):
        assert _rel(a, b) < TOL[precision], (name, _rel(a, b))


def test_float32_closed_form_is_as_close_to_float64_as_the_reference():
    (m64, x), (m32, _) = block_model("float64", "off"), block_model("float32", "off")
    p64, p32 = make_params(m64.spec), make_params(m32.spec)
    pos, q, dmg = deformed(m64, x, 4)
    f64 = beams.loads_reference(m64.spec, p64, m64.topology, pos, q, dmg)
    fast, ref = both(m32, p32, pos.astype(jnp.float32), q.astype(jnp.float32), dmg.astype(jnp.float32))
    for k in range(2):
        assert _rel(fast[k], f64[k]) < 3.0 * _rel(ref[k], f64[k]) + 1e-6, (k, _rel(fast[k], f64[k]), _rel(ref[k], f64[k]))


def test_single_beam_every_orientation():
    """One beam, 2,000 random configurations (vmapped), each compared on its own scale: rotations
    up to pi at either end, stretch and compression up to 20 %."""
    x = np.array([[0.0, 0.0, 0.0], [1e-3, 2e-4, -1e-4]])
    model = build_model(x, np.full(2, 5e-4), [[0, 1]], breakage="off")
    params = make_params(model.spec)
    spec, topo = model.spec, model.topology
    rng = np.random.default_rng(3)
    k = 2000
    pos = x[None] + rng.normal(size=(k, 2, 3)) * 1e-4
    axis = rng.normal(size=(k, 2, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    # half the ends turned by up to pi, half by 1e-9 .. 1 rad (log-uniform)
    angle = np.where(rng.uniform(size=(k, 2, 1)) < 0.5, rng.uniform(0, np.pi, (k, 2, 1)), 10.0 ** rng.uniform(-9, 0, (k, 2, 1)))
    q = quat.from_rotation_vector(jnp.asarray(axis * angle))
    dmg = jnp.zeros((k, 1))

    def run(fn):
        return jax.jit(jax.vmap(lambda p, qq, d: fn(spec, params, topo, p, qq, d)))(jnp.asarray(pos), q, dmg)

    fast, ref = run(beams.loads), run(beams.loads_reference)
    for name, a, b in zip(("force", "torque"), fast[:2], ref[:2]):
        a, b = np.asarray(a).reshape(k, -1), np.asarray(b).reshape(k, -1)
        scale = np.max(np.abs(b), axis=1)
        err = np.max(np.abs(a - b), axis=1) / scale
        assert np.max(err) < 1e-10, (name, np.max(err), int(np.argmax(err)))
    np.testing.assert_allclose(np.asarray(fast[3]), np.asarray(ref[3]), rtol=1e-10)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_atan2_polynomial_matches_numpy(dtype):
    rng = np.random.default_rng(0)
    y = rng.normal(size=20000) * 10.0 ** rng.uniform(-30, 5, 20000)
    x = rng.normal(size=20000) * 10.0 ** rng.uniform(-30, 5, 20000)
    special = np.array([0.0, -0.0, 1.0, -1.0, 1e-30, -1e-30])
    y = np.concatenate([y, np.repeat(special, 6), np.tan(np.pi / 8) * np.ones(3), [1.0, -1.0]]).astype(dtype)
    x = np.concatenate([x, np.tile(special, 6), np.ones(3), [1.0, 1.0]]).astype(dtype)
    got = np.asarray(beams._atan2(jnp.asarray(y), jnp.asarray(x)), np.float64)
    want = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    ulp = np.spacing(np.maximum(np.abs(want), np.finfo(dtype).tiny).astype(dtype)).astype(np.float64)
    assert np.max(np.abs(got - want) / ulp) <= 3.0
    np.testing.assert_array_equal(np.signbit(got), np.signbit(want))


# ---------------------------------------------------------------- derivatives
def test_derivatives_of_loads_are_the_references():
    """grad, jvp, second order and vmap of beams.loads itself (float64, soft breakage)."""
    model, x = block_model("float64", "soft")
    spec, topo = model.spec, model.topology
    params = make_params(spec, strain_threshold=1e-2, angle_threshold=0.5, soft_temperature=0.3)
    pos, q, dmg = deformed(model, x, 5)
    rng = np.random.default_rng(1)
    wf = jnp.asarray(rng.normal(size=pos.shape))
    wd = jnp.asarray(rng.normal(size=dmg.shape))

    def scalar(fn, p, x, qq, d):
        f, t, d2, e = fn(spec, p, topo, x, qq, d)
        return jnp.sum(f * wf) * 1e2 + jnp.sum(t * wf) * 1e5 + jnp.sum(d2 * wd) + e * 1e3

    g_fast = jax.jit(jax.grad(lambda *a: scalar(beams.loads, *a), argnums=(0, 1, 2, 3)))(params, pos, q, dmg)
    g_ref = jax.jit(jax.grad(lambda *a: scalar(beams.loads_reference, *a), argnums=(0, 1, 2, 3)))(params, pos, q, dmg)
    for a, b in zip(jax.tree_util.tree_leaves(g_fast), jax.tree_util.tree_leaves(g_ref)):
        assert _rel(a, b) < 1e-10
    for name in ("beam_youngs_modulus", "strain_threshold", "angle_threshold", "soft_temperature"):
        assert float(jnp.abs(getattr(g_ref[0], name)[...]).max()) > 0, name

    dp = jax.tree_util.tree_map(jnp.zeros_like, params)._replace(
        beam_youngs_modulus=params.beam_youngs_modulus * 0.1, angle_threshold=params.angle_threshold * 0.1)
    tangents = (dp, jnp.asarray(rng.normal(size=pos.shape)) * 1e-6, jnp.asarray(rng.normal(size=q.shape)) * 1e-3,
                jnp.asarray(rng.normal(size=dmg.shape)) * 1e-2)
    def jvp(fn):
        return jax.jit(lambda pr, tg: jax.jvp(lambda p, x, qq, d: fn(spec, p, topo, x, qq, d), pr, tg)[1])(
            (params, pos, q, dmg), tangents)

    t_fast, t_ref = jvp(beams.loads), jvp(beams.loads_reference)
    for a, b in zip(t_fast, t_ref):
        assert _rel(a, b) < 1e-10

    # second order: Hessian-vector product of the energy, and the jvp of the gradient
    def energy(fn, x):
        return fn(spec, params, topo, x, q, dmg)[3]

    def hvp(fn):
        return jax.jit(lambda x, v: jax.jvp(jax.grad(lambda y: energy(fn, y)), (x,), (v,))[1])(pos, tangents[1])

    h_fast, h_ref = hvp(beams.loads), hvp(beams.loads_reference)
    assert _rel(h_fast, h_ref) < 1e-10

    # vmap over parameters agrees with a loop
    moduli = jnp.array([5e9, 1e10, 3e10])
    def with_modulus(e):
        return beams.loads(spec, params._replace(beam_youngs_modulus=e[None]), topo, pos, q, dmg)

    batched = jax.jit(jax.vmap(with_modulus))(moduli)
    one_jit = jax.jit(with_modulus)
    for k, e in enumerate(moduli):
        one = one_jit(e)
        for a, b in zip(batched, one):
            assert _rel(a[k], b) < 1e-10


def _rollout_case(mode):
    """A block stretched and spun a little (float64), soft/straight_through thresholds reached in
    the first steps; 6 steps at a quarter of the critical step."""
    x, r, pairs = jittered_block(3)
    model = build_model(x, r, pairs, breakage=mode, precision="float64")
    params = make_params(model.spec, strain_threshold=1e-3, angle_threshold=1e-2, soft_temperature=0.2, dt=1.0)
    rng = np.random.default_rng(2)
    x0 = x + rng.normal(size=x.shape) * 1e-6
    q0 = np.asarray(quat.from_rotation_vector(jnp.asarray(rng.normal(size=x.shape) * 5e-3)))
    v0 = (x - x.mean(0)) * 50.0
    w0 = rng.normal(size=x.shape) * 200.0
    state = engine.init(model, params, x0, velocity=v0, angular_velocity=w0, quaternion=q0)
    dt = 0.25 * beam_critical_time_step(model, params, state)
    params = params._replace(dt=jnp.asarray(dt))
    return model, params, state, jnp.asarray(x0)


def _loss(model, params, state, x0, weights, n_steps=6):
    final, meas = engine.rollout(model, params, state._replace(position=x0), n_steps)
    return (jnp.sum(meas.beam_energy) * 1e3 + jnp.sum(final.position * weights) * 1e3
            + jnp.sum(final.angular_velocity * weights) * 1e-3 + jnp.sum(final.damage))


@pytest.fixture
def reference_path(monkeypatch):
    """Swap the reference into beams.loads (the engine looks it up when a rollout is traced)."""

    def use():
        monkeypatch.setattr(beams, "loads", beams.loads_reference)

    return use


# reverse mode through rollouts, two paths each: 53-83 s per case beside other jobs (load ~4); slow like
# test_engine's rollout gradients (the per-call derivatives are checked above, in the default suite)
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["soft", "straight_through"])
def test_rollout_gradient_matches_reference(mode, reference_path):
    model, params, state, x0 = _rollout_case(mode)
    weights = jnp.asarray(np.random.default_rng(4).normal(size=x0.shape))

    def grads():  # a new function each time: traced (and the loads path looked up) afresh
        return jax.jit(jax.grad(lambda p, x: _loss(model, p, state, x, weights), argnums=(0, 1)))(params, x0)

    fast = grads()
    reference_path()
    ref = grads()
    assert float(jnp.sum(ref[0].strain_threshold != 0)) > 0  # damage develops: the thresholds are in the gradient
    for name in ("beam_youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio"):
        a, b = getattr(fast[0], name), getattr(ref[0], name)
        assert float(jnp.abs(b).max()) > 0, name
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, err_msg=name)
    assert _rel(fast[1], ref[1]) < 1e-10


@pytest.mark.slow  # five rollout compiles: 68-87 s beside other jobs
def test_rollout_jvp_linearize_and_vmap_match(reference_path):
    model, params, state, x0 = _rollout_case("soft")
    rng = np.random.default_rng(6)
    dx = jnp.asarray(rng.normal(size=x0.shape)) * 1e-7
    dp = jax.tree_util.tree_map(jnp.zeros_like, params)._replace(
        beam_youngs_modulus=params.beam_youngs_modulus * 0.01, strain_threshold=params.strain_threshold * 0.01)

    def final(p, x):
        s, meas = engine.rollout(model, p, state._replace(position=x), 6)
        return s.position, s.quaternion, s.damage, meas.beam_energy

    def jvp():  # a new function each time: traced (and the loads path looked up) afresh
        return jax.jit(lambda *a: jax.jvp(final, a[:2], a[2:]))(params, x0, dp, dx)

    out_fast, t_fast = jvp()
    t_lin = jax.jit(lambda *a: jax.linearize(final, *a[:2])[1](*a[2:]))(params, x0, dp, dx)
    # vmap over the beam modulus against a loop
    moduli = params.beam_youngs_modulus[0] * jnp.array([0.8, 1.0, 1.3])

    def with_modulus(e):
        return final(params._replace(beam_youngs_modulus=e[None]), x0)

    batched = jax.jit(jax.vmap(with_modulus))(moduli)
    one = jax.jit(with_modulus)
    loop = [one(e) for e in moduli]
    reference_path()
    out_ref, t_ref = jvp()
    for a, b in zip(out_fast, out_ref):
        assert _rel(a, b) < 1e-10
    assert float(jnp.abs(t_ref[2]).max()) > 0  # the damage moves with the parameters
    for a, b, c in zip(t_fast, t_lin, t_ref):
        assert _rel(a, c) < 1e-10
        assert _rel(b, c) < 1e-10
    for k in range(len(moduli)):
        for a, b in zip(batched, loop[k]):
            assert _rel(a[k], b) < 1e-10


@pytest.mark.parametrize("n_side", [0, pytest.param(3, marks=pytest.mark.slow)])
def test_critical_time_step_from_the_loads_jacobian(n_side):
    """The stiffness timestep uses (Hessian of the energy) is minus the Jacobian of beams.loads at
    rest: the critical step from the dense Jacobian equals beam_critical_time_step (a single
    beam: its dense path; 27 spheres: Lanczos, tol 1e-6)."""
    if n_side:
        x, r, pairs = jittered_block(n_side)
    else:
        x, r, pairs = np.array([[0.0, 0.0, 0.0], [1e-3, 3e-4, 1e-4]]), np.full(2, 5e-4), [[0, 1]]
    model = build_model(x, r, pairs, breakage="off", precision="float64")
    params = make_params(model.spec)
    state = engine.init(model, params, x)
    spec, topo = model.spec, model.topology
    n = len(x)

    def minus_loads(z):
        dx, rot = z[: 3 * n].reshape(n, 3), z[3 * n:].reshape(n, 3)
        qq = quat.multiply(quat.from_rotation_vector(rot), state.quaternion)
        f, t, _, _ = beams.loads(spec, params, topo, state.position + dx, qq, state.damage)
        return -jnp.concatenate([f.ravel(), t.ravel()])

    K = np.asarray(jax.jit(jax.jacfwd(minus_loads))(jnp.zeros(6 * n)))
    mass, inertia = engine.particle_mass(params, topo)
    s = np.concatenate([np.repeat(1 / np.sqrt(np.asarray(mass)), 3), np.repeat(1 / np.sqrt(np.asarray(inertia)), 3)])
    lam = np.max(np.linalg.eigvalsh(0.5 * (K + K.T) * s[:, None] * s[None, :]))
    np.testing.assert_allclose(2 / np.sqrt(lam), beam_critical_time_step(model, params, state), rtol=1e-10 if not n_side else 1e-5)
    assert np.abs(K - K.T).max() < 1e-8 * np.abs(K).max()  # at rest the Jacobian is the symmetric Hessian
