"""Breakage, time-step guard, boundary conditions, gradients, vmap and compile caching."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.core import engine
from bpmjax.core.build import Group, build_model, make_params
from bpmjax.core.timestep import TimeStepError, choose_time_step, critical_time_step
from helpers import chain, perpendicular

L0 = 1e-3
EPS_TH, ANG_TH = 2e-3, 2e-2


def pulled_beam(breakage, speed=0.05, angular=None, soft_temperature=0.02):
    """Particle 0 fixed, particle 1 pulled along the beam (or spun about a perpendicular axis)."""
    x = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0]])
    r = np.full(2, 0.5 * L0)
    mover = Group("end", [1], velocity=[speed, 0.0, 0.0]) if angular is None else Group(
        "end", [1], velocity=[0.0, 0.0, 0.0], angular_velocity=angular
    )
    groups = [Group("root", [0], fixed=True), mover]
    model = build_model(x, r, [[0, 1]], groups=groups, breakage=breakage)
    params = make_params(
        model.spec, groups, strain_threshold=EPS_TH, angle_threshold=ANG_TH, soft_temperature=soft_temperature, dt=1e-7
    )
    return model, params, engine.init(model, params, x)


def test_pulled_beam_breaks_within_one_step_of_threshold():
    speed, dt = 0.05, 1e-7
    model, params, s = pulled_beam("hard", speed)
    n = int(1.5 * EPS_TH * L0 / (speed * dt))
    _, meas = engine.advance(model, params, s, n)
    broken = np.asarray(meas.broken)
    k = int(np.argmax(broken > 0))  # index of the first step after which the beam is broken
    strain_at_break = (k + 1) * speed * dt / L0
    step_strain = speed * dt / L0
    assert broken[-1] == 1
    assert EPS_TH - 1e-12 <= strain_at_break <= EPS_TH + step_strain + 1e-12
    # and it carries nothing afterwards
    assert float(meas.beam_energy[k]) == 0.0


def test_bent_beam_breaks_at_angle_threshold():
    omega, dt = 50.0, 1e-7
    model, params, s = pulled_beam("hard", angular=[0.0, 0.0, omega])
    n = int(1.5 * ANG_TH / (omega * dt))
    _, meas = engine.advance(model, params, s, n)
    k = int(np.argmax(np.asarray(meas.broken) > 0))
    angle_at_break = (k + 1) * omega * dt
    assert ANG_TH - 1e-12 <= angle_at_break <= ANG_TH + omega * dt + 1e-12


def test_soft_breakage_tends_to_hard():
    speed, dt = 0.05, 1e-7
    n = int(1.5 * EPS_TH * L0 / (speed * dt))
    model, params, s = pulled_beam("hard", speed)
    hard = np.asarray(engine.advance(model, params, s, n)[1].broken)
    gaps = []
    for tau in (0.1, 0.03, 0.01, 0.003):
        model, params, s = pulled_beam("soft", speed, soft_temperature=tau)
        soft = np.asarray(engine.advance(model, params, s, n)[1].broken)
        gaps.append(np.mean(np.abs(soft - hard)))
        # damage crosses one half where p = 1, i.e. at the threshold strain, for every temperature
        k = int(np.argmax(soft >= 0.5))
        assert abs((k + 1) * speed * dt / L0 - EPS_TH) <= 2 * speed * dt / L0
    assert all(a > b for a, b in zip(gaps, gaps[1:])), gaps
    assert gaps[-1] < 0.01


@pytest.mark.slow  # 65 s beside another test file (a reverse-mode gradient compile); benchmarks/validation.py runs it
def test_straight_through_is_hard_forward_with_a_useful_derivative():
    """Forward: bit for bit the hard model. Backward: finite, and the sign of a hard finite difference."""
    speed, dt = 0.05, 1e-7
    n = int(1.5 * EPS_TH * L0 / (speed * dt))
    model_h, params, s = pulled_beam("hard", speed, soft_temperature=0.1)
    model_s, _, _ = pulled_beam("straight_through", speed, soft_temperature=0.1)
    sh, mh = engine.advance(model_h, params, s, n)
    ss, ms = engine.advance(model_s, params, s, n)
    np.testing.assert_array_equal(np.asarray(ms.broken), np.asarray(mh.broken))
    np.testing.assert_array_equal(np.asarray(ss.position), np.asarray(sh.position))
    assert np.asarray(ss.damage)[0] >= 0.5 and 0 < np.asarray(ms.broken)[-1] == 1

    def stored_energy(model, eps_th):
        p = params._replace(strain_threshold=params.strain_threshold * 0 + eps_th)
        return jnp.sum(engine.advance(model, p, s, n)[1].beam_energy)

    g = jax.grad(lambda e: stored_energy(model_s, e))(jnp.asarray(EPS_TH))
    fd = (stored_energy(model_h, 1.1 * EPS_TH) - stored_energy(model_h, 0.9 * EPS_TH)) / (0.2 * EPS_TH)
    assert np.isfinite(float(g)) and float(fd) > 0  # a stronger beam stores energy for longer
    assert float(g) > 0


def test_step_above_critical_is_refused():
    model, params, s = pulled_beam("off")
    crit = critical_time_step(model, params, s)["critical"]
    with pytest.raises(TimeStepError) as err:
        choose_time_step(model, params, s, 1.1 * crit)
    msg = str(err.value)
    assert f"{1.1 * crit:.4g}" in msg and f"{crit:.4g}" in msg
    dt, _ = choose_time_step(model, params, s, 0.9 * crit)
    assert dt == 0.9 * crit


def test_critical_step_matches_the_instability():
    """Undamped two-particle beam, free: stable at 0.98 x the estimate, unstable at 1.02 x."""
    x = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0]])
    model = build_model(x, np.full(2, 0.5 * L0), [[0, 1]], breakage="off")
    params = make_params(model.spec)
    s = engine.init(model, params, x + np.array([[0, 0, 0], [1e-9, 0, 0]]))
    crit = critical_time_step(model, params, s)["critical"]
    grow = []
    for f in (0.98, 1.02):
        _, meas = engine.advance(model, params._replace(dt=jnp.asarray(f * crit)), s, 2000)
        e = np.asarray(meas.kinetic + meas.beam_energy)
        grow.append(np.max(e[-500:]) / np.max(e[:500]))  # bounded oscillation vs growth
    assert grow[0] < 1.1 and not grow[1] < 1e3, grow


def test_prescribed_velocity_group_moves_exactly():
    model, params, s = pulled_beam("off", speed=0.03)
    dt = float(params.dt)
    s2, meas = engine.advance(model, params, s, 500)
    np.testing.assert_allclose(np.asarray(s2.position[1]), [L0 + 0.03 * 500 * dt, 0.0, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(s2.position[0]), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(meas.group_position[:, 1, 0]), L0 + 0.03 * dt * np.arange(1, 501), atol=1e-15)


# ---------------------------------------------------------------- gradients
N_GRAD_STEPS = 120


@pytest.fixture(scope="module")
def soft_cantilever():
    n_beams = 4
    x, r, pairs, d = chain(n_beams, L0)
    load = perpendicular(d)
    groups = [Group("root", [0], fixed=True), Group("tip", [n_beams], velocity=(0.5 * load).tolist())]
    model = build_model(x, r, pairs, groups=groups, breakage="soft", viscous_damping=True)
    params = make_params(
        model.spec, groups, strain_threshold=1e-3, angle_threshold=5e-3, soft_temperature=0.3, damping_viscous=1e4, dt=1.0
    )
    s0 = engine.init(model, params, x)
    dt, _ = choose_time_step(model, params, s0, "auto", 0.5)
    params = params._replace(dt=jnp.asarray(dt))
    return model, params, s0, load


def _loss_fn(model, s0, load, checkpoints):
    def loss(E, eps_th, base):
        p = base._replace(beam_youngs_modulus=base.beam_youngs_modulus * 0 + E, strain_threshold=base.strain_threshold * 0 + eps_th)
        s0p = engine.init(model, p, s0.position)
        final, meas = engine.rollout(model, p, s0p, N_GRAD_STEPS, checkpoints=checkpoints)
        # reaction at the root (a measured quantity) and a mid-span deflection
        return jnp.sum(meas.group_force[:, 0] @ load) + 1e3 * (final.position[2] @ load)

    return loss


E0, EPS0 = 1e10, 1e-3


class _Grads(dict):
    """Gradients of the plain and the checkpointed loop, each compiled once, when first asked for."""

    def __init__(self, cantilever):
        super().__init__()
        self.cantilever = cantilever

    def __missing__(self, checkpoints):
        model, params, s0, load = self.cantilever
        g = self[checkpoints] = jax.jit(jax.grad(_loss_fn(model, s0, load, checkpoints), argnums=(0, 1)))(E0, EPS0, params)
        return g


@pytest.fixture(scope="module")
def rollout_grads(soft_cantilever):
    return _Grads(soft_cantilever)


# the plain loop's gradient compiles in about 70 s beside another test file: slow (benchmarks/validation.py
# runs it); the checkpointed loop (what the calibration uses) stays in the default run
@pytest.mark.parametrize("checkpoints", [pytest.param(None, marks=pytest.mark.slow), 4])
def test_rollout_gradient_matches_finite_differences(soft_cantilever, rollout_grads, checkpoints):
    model, params, s0, load = soft_cantilever
    loss = _loss_fn(model, s0, load, checkpoints)
    eps0 = EPS0
    g = rollout_grads[checkpoints]
    f = jax.jit(loss)
    for k, (x0, h) in enumerate([(E0, 1e-4 * E0), (eps0, 1e-4 * eps0)]):
        args_p = [E0, eps0]
        args_m = [E0, eps0]
        args_p[k] = x0 + h
        args_m[k] = x0 - h
        fd = (f(*args_p, params) - f(*args_m, params)) / (2 * h)
        assert abs(float(fd)) > 0
        np.testing.assert_allclose(float(g[k]), float(fd), rtol=1e-5)


@pytest.mark.slow  # needs the plain loop's gradient (above)
def test_checkpointed_equals_plain(rollout_grads):
    np.testing.assert_allclose(np.asarray(rollout_grads[None]), np.asarray(rollout_grads[4]), rtol=1e-10)


# ---------------------------------------------------------------- vmap and caching
def test_vmap_equals_loop_and_no_recompile(soft_cantilever):
    model, params, s0, load = soft_cantilever
    traces = []

    def tip_force(E):
        traces.append(1)
        p = params._replace(beam_youngs_modulus=params.beam_youngs_modulus * 0 + E)
        final, meas = engine.rollout(model, p, s0, 50)
        return meas.group_force[-1, 0]

    Es = jnp.array([0.5e10, 1e10, 2e10])
    batched = jax.jit(jax.vmap(tip_force))(Es)
    single = jax.jit(tip_force)
    loop = np.stack([np.asarray(single(E)) for E in Es])
    np.testing.assert_allclose(np.asarray(batched), loop, rtol=1e-8)  # summation order differs
    n_traces = len(traces)
    single(jnp.asarray(3e10, jnp.float64))  # new value, same shape: no new trace
    assert len(traces) == n_traces
    # the library's own chunk function does not recompile for new parameter values either
    engine.advance(model, params, s0, 7)
    size = engine.advance._cache_size()
    engine.advance(model, params._replace(beam_youngs_modulus=params.beam_youngs_modulus * 2), s0, 7)
    assert engine.advance._cache_size() == size


def _primitives(model, params, state):
    jaxpr = jax.make_jaxpr(lambda p, s: engine.step(model, p, s))(params, state)
    names = set()

    def walk(j):
        platform = set()  # outputs of platform_index: the cond they select is jax.lax.platform_dependent's
        for eqn in j.eqns:
            name = eqn.primitive.name
            if name == "platform_index":
                platform.update(eqn.outvars)
            elif name == "cond" and eqn.invars[0] in platform:
                # the beam stage's choice of its CPU kernel (bpmjax.core.beams.loads): resolved when the program
                # is lowered for its device, no branch at run time
                name = "platform_cond"
            names.add(name)
            for v in eqn.params.values():
                for sub in v if isinstance(v, (tuple, list)) else (v,):
                    inner = getattr(sub, "jaxpr", None)  # ClosedJaxpr -> Jaxpr, or a Jaxpr's own eqns
                    if inner is not None or hasattr(sub, "eqns"):
                        walk(getattr(inner, "jaxpr", inner) if inner is not None else sub)

    walk(jaxpr.jaxpr)
    return names, len(jaxpr.jaxpr.eqns)


def test_a_scene_compiles_only_the_physics_it_declares():
    x, r, pairs, _ = chain(3, L0)
    plain = build_model(x, r, pairs, breakage="off")
    p = make_params(plain.spec)
    names, n_plain = _primitives(plain, p, engine.init(plain, p, x))
    assert "sort" not in names and "cond" not in names  # no neighbour search, no rebuild branch
    grav = build_model(x, r, pairs, breakage="off", gravity=True)
    pg = make_params(grav.spec, gravity=(0.0, 0.0, -9.81))
    _, n_grav = _primitives(grav, pg, engine.init(grav, pg, x))
    assert n_grav > n_plain
    from bpmjax.contacts.stage import make_contact_params

    cont = build_model(x, r, pairs, breakage="off", contacts=True)
    pc = make_params(cont.spec, contact=make_contact_params(cont.spec, 1e9, 0.25, 0.5, 0.5))
    names_c, _ = _primitives(cont, pc, engine.init(cont, pc, x))
    assert "cond" in names_c  # the rebuild-on-demand branch of the neighbour list
