"""Contacts through the real engine step: Hertz impact and restitution, friction on an
incline, wall reactions, momentum, list overflow and regrowth, tangential history across
rebuilds, and the beam/contact hand-over when a beam breaks.

Every expected number is a closed form (Hertz, Coulomb, rigid-body kinematics); the
kernels alone are tested in ``test_contact_kernels.py``.  float64 throughout (conftest).
Each scenario builds one model (module fixture or a single call) so that it compiles once.
"""
import dataclasses
import math

import jax
import numpy as np
import pytest

from bpmjax.core import engine
from bpmjax.host import runner
from bpmjax.core.build import Group, build_model, make_params
from bpmjax.contacts.stage import critical_time_step, make_contact_params, make_wall_params
from bpmjax.contacts.hertz import effective_moduli
from bpmjax.core.errors import Error

# engine.init evaluated eagerly dispatches the neighbour build op by op (seconds);
# jitted it compiles once per model.
init = jax.jit(engine.init)

RHO = 2650.0  # kg/m^3, make_params' default density
R = 1e-3  # m
NO_BEAMS = np.zeros((0, 2), np.int64)


def sphere_mass(r):
    return RHO * 4.0 / 3.0 * np.pi * np.asarray(r) ** 3


def hertz_force(e_star, r_star, delta):
    return 4.0 / 3.0 * e_star * np.sqrt(r_star) * np.maximum(delta, 0.0) ** 1.5


def hertz_energy(e_star, r_star, delta):
    return 8.0 / 15.0 * e_star * np.sqrt(r_star) * np.maximum(delta, 0.0) ** 2.5


# ====================================================================== 1. head-on impact
E_IMP, NU_IMP, V_IMP = 70e9, 0.25, 1.0  # Pa, -, m/s (relative speed)


@pytest.fixture(scope="module")
def impact():
    """Two equal free spheres touching at t = 0, approaching head-on at V_IMP; one group each
    (no constraint) so that the measures carry their centres every step."""
    x = np.array([[0.0, 0.0, 0.0], [2.0 * R, 0.0, 0.0]])
    groups = [Group("a", [0]), Group("b", [1])]
    model = build_model(x, np.full(2, R), NO_BEAMS, groups=groups, contacts=True, max_speed=V_IMP)
    m_star, r_star = 0.5 * sphere_mass(R), 0.5 * R
    e_star = float(effective_moduli(E_IMP, NU_IMP, E_IMP, NU_IMP)[0])
    t_hertz = 2.87 * (m_star**2 / (r_star * e_star**2 * V_IMP)) ** 0.2
    delta_max = (15.0 * m_star * V_IMP**2 / (16.0 * e_star * math.sqrt(r_star))) ** 0.4
    dt = t_hertz / 400.0
    n_steps = 600  # the most damped case (e = 0.3) lasts about 1.2 t_H

    def collide(restitution):
        cp = make_contact_params(model.spec, E_IMP, NU_IMP, restitution, 0.5)
        p = make_params(model.spec, groups, contact=cp, dt=dt)
        s = init(model, p, x, velocity=np.array([[0.5 * V_IMP, 0, 0], [-0.5 * V_IMP, 0, 0]]))
        final, meas = engine.advance(model, p, s, n_steps)
        c = np.asarray(meas.group_position)
        overlap = 2.0 * R - np.linalg.norm(c[:, 1] - c[:, 0], axis=1)
        assert int(final.error) == 0
        return final, meas, overlap

    return dict(collide=collide, t_hertz=t_hertz, delta_max=delta_max, dt=dt)


def test_elastic_impact_duration_and_overlap_match_hertz(impact):
    # e = 1 gives b = 0 exactly: the elastic limit, no damping, in which the closed forms hold
    final, meas, overlap = impact["collide"](1.0)
    t = np.asarray(meas.time)
    k = int(np.argmax(overlap < 0))  # first step after separation
    assert k > 0 and np.all(overlap[:k] > 0)
    # separation time by linear interpolation of the overlap between the two steps
    t_sep = t[k - 1] + overlap[k - 1] / (overlap[k - 1] - overlap[k]) * impact["dt"]
    assert t_sep == pytest.approx(impact["t_hertz"], rel=0.02)
    assert overlap.max() == pytest.approx(impact["delta_max"], rel=0.02)
    # the contact stored the Hertz energy of the overlap: at the deepest step, all kinetic energy
    e_star = float(effective_moduli(E_IMP, NU_IMP, E_IMP, NU_IMP)[0])
    np.testing.assert_allclose(
        np.asarray(meas.contact_energy), hertz_energy(e_star, 0.5 * R, overlap), rtol=1e-9, atol=1e-20
    )


@pytest.mark.parametrize("restitution", [0.3, 0.6, 0.9])
def test_rebound_speed_ratio_is_the_restitution(impact, restitution):
    final, meas, overlap = impact["collide"](restitution)
    assert overlap[-1] < 0 and np.asarray(meas.contact_energy)[-1] == 0.0  # separated
    v = np.asarray(final.velocity)
    ratio = (v[1, 0] - v[0, 0]) / V_IMP
    assert ratio == pytest.approx(restitution, rel=0.03)
    np.testing.assert_allclose(v[:, 1:], 0.0, atol=1e-12)  # head-on stays head-on
    assert abs(v[0, 0] + v[1, 0]) < 1e-12  # equal masses: centre of mass at rest


# ====================================================================== 2. incline
# rotation=False: a free sphere on an incline *rolls* at any angle (a = 5/7 g sin a, static
# friction suffices while mu >= 2/7 tan a), so it never shows the Coulomb threshold; a sphere
# that cannot rotate is a sliding block, which sticks below atan(mu) and slides above it.
E_W, NU_W, MU_W, G = 1e9, 0.25, 0.5, 9.81


@pytest.fixture(scope="module")
def incline():
    groups = [Group("ball", [0])]
    model = build_model(
        np.zeros((1, 3)), np.full(1, R), NO_BEAMS, groups=groups, n_walls=1, gravity=True, rotation=False
    )
    mass = float(sphere_mass(R))
    e_star, g_star = (float(v) for v in effective_moduli(E_W, NU_W, E_W, NU_W))
    dt, n_steps = 5e-6, 4000  # normal period about 2e-4 s (40 steps); 20 ms on the slope

    def run(angle_deg):
        a = math.radians(angle_deg)
        normal = np.array([math.sin(a), 0.0, math.cos(a)])  # plane through 0, tilted about y
        down = np.array([math.cos(a), 0.0, -math.sin(a)])  # down-slope unit vector
        # start at the static Hertz overlap of the normal load, at rest, spring unloaded
        delta0 = (3.0 * mass * G * math.cos(a) / (4.0 * e_star * math.sqrt(R))) ** (2.0 / 3.0)
        x0 = (R - delta0) * normal[None, :]
        cp = make_contact_params(model.spec, E_W, NU_W, 0.3, 0.0)
        wp = make_wall_params(model.spec, [dict(point=[0, 0, 0], normal=normal, youngs_modulus=E_W, poisson=NU_W, friction=MU_W)])
        p = make_params(model.spec, groups, contact=cp, walls=wp, dt=dt, gravity=(0.0, 0.0, -G))
        final, meas = engine.advance(model, p, init(model, p, x0), n_steps)
        assert int(final.error) == 0
        c = np.asarray(meas.group_position)[:, 0]
        s_t = 8.0 * g_star * math.sqrt(R * delta0)
        return dict(
            a=a,
            t=np.asarray(meas.time),
            slope=(c - x0) @ down,
            off=(c - x0) @ normal,
            creep=mass * G * math.sin(a) / s_t,  # static tangential spring stretch
            s_t=s_t,
            final=final,
            mass=mass,
            delta0=delta0,
        )

    return run


@pytest.mark.parametrize("angle", [15.0, 25.0])  # atan(0.5) = 26.57 deg
def test_sphere_sticks_below_friction_angle(incline, angle):
    r = incline(angle)
    # only the elastic creep of the tangential spring.  Released at rest with the spring
    # unloaded, a block under a load F = m g sin a with a friction cap C = mu m g cos a
    # overshoots (undamped) to 2 F/k if C >= 2 F, else it slips at x = C/k and stops at
    # C^2/(2 k (C - F)); damping only shortens that.  Sliding would go 1e4 times further.
    f_over_c = math.tan(r["a"]) / MU_W
    overshoot = max(2.0, 1.0 / (2.0 * f_over_c * (1.0 - f_over_c)))
    assert np.max(np.abs(r["slope"])) < overshoot * r["creep"]
    assert abs(r["slope"][-1]) < overshoot * r["creep"]
    # at rest, the tangential spring carries the down-slope weight: S_t |xi| = m g sin a
    xi = np.linalg.norm(np.asarray(r["final"].contact.wall_history)[0, 0])
    assert r["s_t"] * xi == pytest.approx(r["mass"] * G * math.sin(r["a"]), rel=1e-3)
    assert np.linalg.norm(np.asarray(r["final"].velocity)) < 1e-3 * G * r["t"][-1]


@pytest.mark.parametrize("angle", [30.0, 40.0])
def test_sphere_slides_above_friction_angle_with_coulomb_acceleration(incline, angle):
    r = incline(angle)
    expected = G * (math.sin(r["a"]) - MU_W * math.cos(r["a"]))
    half = len(r["t"]) // 2  # the start-up stick of the spring is over by then
    accel = 2.0 * np.polyfit(r["t"][half:], r["slope"][half:], 2)[0]
    assert accel == pytest.approx(expected, rel=0.02)
    assert r["slope"][-1] > 1e4 * r["creep"]  # a real slide, not creep
    assert np.max(np.abs(r["off"])) < 0.5 * r["delta0"]  # it stays on the plane


# ====================================================================== 3. wall reactions
def test_wall_reaction_on_a_held_sphere_is_the_hertz_force():
    """A fixed sphere, a rigid-body-moving wall approaching at v: undamped (e = 1), so the
    reaction is exactly the Hertz force of the overlap delta(t) = v t - gap of the kinematics."""
    groups = [Group("held", [0], fixed=True)]
    model = build_model(np.zeros((1, 3)), np.full(1, R), NO_BEAMS, groups=groups, n_walls=1)
    v_wall, gap, dt, n = 2e-3, 2e-7, 1e-6, 1000  # 2 um travel: 1.8 um of overlap
    e_wall, nu_wall = 3e9, 0.3
    cp = make_contact_params(model.spec, E_W, NU_W, 1.0, 0.5)
    wp = make_wall_params(
        model.spec,
        [dict(point=[0, 0, R + gap], normal=[0, 0, -1], velocity=[0, 0, -v_wall],
              youngs_modulus=e_wall, poisson=nu_wall, friction=0.5)],
    )
    p = make_params(model.spec, groups, contact=cp, walls=wp, dt=dt)
    final, meas = engine.advance(model, p, init(model, p, np.zeros((1, 3))), n)
    t = np.asarray(meas.time)
    delta = v_wall * t - gap
    e_star = float(effective_moduli(E_W, NU_W, e_wall, nu_wall)[0])
    expected = hertz_force(e_star, R, delta)
    wf = np.asarray(meas.wall_force)[:, 0]
    np.testing.assert_allclose(wf[:, 2], expected, rtol=1e-8, atol=1e-12 * expected.max())
    np.testing.assert_allclose(wf[:, :2], 0.0, atol=1e-15)
    # what holds the sphere sees the opposite force, and the contact energy is Hertz's
    np.testing.assert_allclose(np.asarray(meas.group_force)[:, 0], -wf, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(meas.contact_energy), hertz_energy(e_star, R, delta),
                               rtol=1e-8, atol=1e-12 * hertz_energy(e_star, R, delta).max())
    apart = delta < -1e-12  # (the wall point accumulates v dt: the touch step is round-off)
    assert np.all(wf[apart] == 0.0) and np.count_nonzero(apart) > 50


def test_free_sphere_squeezed_between_walls_is_quasi_static_hertz():
    """A free sphere between a fixed floor and a slowly descending lid of other moduli.

    Quasi-statically both reactions equal one F, and the lid travel d = v t is the sum of
    the two Hertz approaches: d = (3F/(4 sqrt R))^(2/3) (E1*^-2/3 + E2*^-2/3), so
    F(t) = (v t / c)^1.5.  Departures: the normal damping force gamma*delta_dot (about
    0.03 |b| F here, 0.2 % at e = 0.8) and the ring-down of the first touch; 1 % covers both
    over the second half of the squeeze (d from 1 to 2 um, 17 sphere periods)."""
    groups = [Group("ball", [0])]
    model = build_model(np.zeros((1, 3)), np.full(1, R), NO_BEAMS, groups=groups, n_walls=2)
    e1, nu1, e2, nu2 = 2e9, 0.3, 5e9, 0.2
    v_wall, dt, n = 5e-4, 2e-7, 10_000
    cp = make_contact_params(model.spec, E_W, NU_W, 0.8, 0.5)
    wp = make_wall_params(
        model.spec,
        [dict(point=[0, 0, -R], normal=[0, 0, 1], youngs_modulus=e1, poisson=nu1, friction=0.3),
         dict(point=[0, 0, R], normal=[0, 0, -1], velocity=[0, 0, -v_wall], youngs_modulus=e2, poisson=nu2, friction=0.3)],
    )
    p = make_params(model.spec, groups, contact=cp, walls=wp, dt=dt)
    final, meas = engine.advance(model, p, init(model, p, np.zeros((1, 3))), n)
    assert int(final.error) == 0
    es1 = float(effective_moduli(E_W, NU_W, e1, nu1)[0])
    es2 = float(effective_moduli(E_W, NU_W, e2, nu2)[0])
    t = np.asarray(meas.time)
    c = (3.0 / (4.0 * math.sqrt(R))) ** (2.0 / 3.0) * (es1 ** (-2.0 / 3.0) + es2 ** (-2.0 / 3.0))
    f_qs = (v_wall * t / c) ** 1.5
    wf = np.asarray(meas.wall_force)[:, :, 2]
    late = slice(n // 2, None)
    np.testing.assert_allclose(-wf[late, 0], f_qs[late], rtol=0.01)  # floor pushed down
    np.testing.assert_allclose(wf[late, 1], f_qs[late], rtol=0.01)  # lid pushed up
    # and each reaction is the Hertz force of that wall's own overlap (from the sphere position)
    z = np.asarray(meas.group_position)[:, 0, 2]
    lid = np.asarray(meas.wall_position)[:, 1, 2]
    np.testing.assert_allclose(-wf[late, 0], hertz_force(es1, R, R - (z - (-R)))[late], rtol=0.01)
    np.testing.assert_allclose(wf[late, 1], hertz_force(es2, R, R - (lid - z))[late], rtol=0.01)
    np.testing.assert_allclose(lid, R - v_wall * t, rtol=1e-12)


# ====================================================================== 4./5. clouds
def cloud(n, seed=0, side=12e-3):
    """n non-overlapping spheres (R 0.8-1.2 mm) in a box, converging on its centre with a
    random part, and random spins: a compacting cloud with many collisions."""
    rng = np.random.default_rng(seed)
    xs, rs = [], []
    while len(xs) < n:
        r = rng.uniform(0.8e-3, 1.2e-3)
        x = rng.uniform(0.0, side, 3)
        if all(np.linalg.norm(x - y) > r + s + 0.2e-3 for y, s in zip(xs, rs)):
            xs.append(x)
            rs.append(r)
    x, r = np.array(xs), np.array(rs)
    v = -2.0 * (x - x.mean(0)) / side + rng.normal(scale=0.3, size=x.shape)
    w = rng.normal(scale=300.0, size=x.shape)
    return x, r, v, w


def with_capacity(model, capacity, cell_capacity=None):
    c = model.spec.contacts
    nspec = dataclasses.replace(c.neighbours, capacity=capacity,
                                cell_capacity=cell_capacity or c.neighbours.cell_capacity)
    return dataclasses.replace(model, spec=dataclasses.replace(model.spec, contacts=dataclasses.replace(c, neighbours=nspec)))


N_CLOUD, CLOUD_STEPS, CLOUD_CHUNK = 40, 3000, 500


@pytest.fixture(scope="module")
def clouds():
    """The same compacting cloud (undamped e = 1, friction 0.5) run twice through runner.run:
    once with room for every pair, once from a list far too small."""
    x, r, v, w = cloud(N_CLOUD)
    tight = build_model(x, r, NO_BEAMS, contacts=True, max_speed=3.0, capacity_factor=1.0)
    ample = with_capacity(tight, N_CLOUD * (N_CLOUD - 1) // 2, N_CLOUD)
    cp = make_contact_params(ample.spec, 1e9, 0.25, 1.0, 0.5)
    p = make_params(ample.spec, contact=cp, dt=1e-7)
    dt = 0.5 * critical_time_step(ample, p, None)
    p = make_params(ample.spec, contact=cp, dt=dt)
    # the tight list is far smaller than the pairs the compaction makes
    tight = with_capacity(tight, 2)
    out = {}
    for name, model in (("ample", ample), ("tight", tight)):
        s0 = init(model, p, x, velocity=v, angular_velocity=w)
        out[name] = (model, s0, runner.run(model, p, s0, CLOUD_STEPS, output_every=CLOUD_CHUNK))
    out["params"], out["radius"] = p, r
    return out


def momenta(state, r):
    m = sphere_mass(r)
    inertia = 0.4 * m * r**2
    x, v, w = (np.asarray(a) for a in (state.position, state.velocity, state.angular_velocity))
    p = (m[:, None] * v).sum(0)
    lx = m[:, None] * np.cross(x, v)
    iw = inertia[:, None] * w
    scale_p = np.sum(m * np.linalg.norm(v, axis=1))
    scale_l = np.sum(np.linalg.norm(lx, axis=1)) + np.sum(np.linalg.norm(iw, axis=1))
    return p, lx.sum(0) + iw.sum(0), scale_p, scale_l


def test_many_body_collisions_conserve_linear_and_angular_momentum(clouds):
    model, s0, res = clouds["ample"]
    r = clouds["radius"]
    assert res.steps == CLOUD_STEPS and int(res.state.error) == 0
    assert int(res.state.contact.neighbours.rebuilds) > 0
    ce = res.measures["contact_energy"]
    assert np.count_nonzero(ce > 0) > 0.2 * CLOUD_STEPS  # contacts during a good part of the run
    # friction really acts: spins changed
    assert np.max(np.abs(np.asarray(res.state.angular_velocity) - np.asarray(s0.angular_velocity))) > 10.0
    p0, l0, sp, sl = momenta(s0, r)
    for frame in res.frames[1:]:
        p, l, _, _ = momenta(frame, r)
        # pair forces are equal and opposite; with levers l_i + l_j = |d| to the middle of the
        # overlap, x_j x F - x_i x F + tau_i + tau_j = d x F - |d| n x F_t = 0 exactly, and
        # velocity Verlet keeps sum m x x v + I w when the total moment vanishes at every step
        np.testing.assert_allclose(p, p0, rtol=0, atol=1e-13 * sp)
        np.testing.assert_allclose(l, l0, rtol=0, atol=1e-12 * sl)


def test_overflow_grows_the_list_and_reruns_to_the_same_state(clouds):
    tight_model, s0, res = clouds["tight"]
    ample_model, _, ref = clouds["ample"]
    p = clouds["params"]
    # the tight list does overflow within the run (the runner saw it, grew the list and reran)
    s, overflowed = s0, False
    for _ in range(CLOUD_STEPS // CLOUD_CHUNK):
        s, meas = engine.advance(tight_model, p, s, CLOUD_CHUNK)
        if int(s.error) & Error.NEIGHBOUR_OVERFLOW:
            overflowed = True
            break
    assert overflowed
    assert res.model.spec.contacts.neighbours.capacity > tight_model.spec.contacts.neighbours.capacity
    assert res.steps == CLOUD_STEPS and int(res.state.error) == 0
    assert int(res.state.contact.neighbours.overflow) == 0
    for name in ("position", "velocity", "angular_velocity", "force", "torque"):
        a, b = np.asarray(getattr(res.state, name)), np.asarray(getattr(ref.state, name))
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max(), err_msg=name)
    np.testing.assert_allclose(res.measures["contact_energy"], ref.measures["contact_energy"],
                               rtol=1e-9, atol=1e-12 * ref.measures["contact_energy"].max())


# ====================================================================== 6. history across rebuilds
def dragged_pair(skin):
    """Particles 2 (A) and 3 (B) in contact (B on top of A, overlap 1 um), both translated at
    V along x; B also slides over A at u along y.  Particles 0 and 1, far away, close a gap
    of 40 um: with a tiny skin their pair enters the list at a rebuild, ahead of (2, 3),
    so the contact's slot moves and its history must be carried by pair.  All four move
    with prescribed velocities and no spin, so the kinematics is exact."""
    delta0, V, u = 1e-6, 1.0, 2e-3
    x = np.array([[0.0, 10e-3, 0.0], [2 * R + 40e-6, 10e-3, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 2 * R - delta0]])
    vel = [(V, 0, 0), (V - 0.2, 0, 0), (V, 0, 0), (V, u, 0)]
    groups = [Group(f"p{k}", [k], velocity=vk, angular_velocity=[0, 0, 0]) for k, vk in enumerate(vel)]
    model = build_model(x, np.full(4, R), NO_BEAMS, groups=groups, contacts=True, skin=skin)
    return model, groups, x, delta0, u


def test_tangential_history_survives_list_rebuilds():
    mu, dt, n = 0.3, 1e-6, 200
    runs = {}
    for name, skin in (("large", 3e-3), ("tiny", 1e-5)):
        model, groups, x, delta0, u = dragged_pair(skin)
        cp = make_contact_params(model.spec, E_W, NU_W, 1.0, mu)  # e = 1: no damping
        p = make_params(model.spec, groups, contact=cp, dt=dt)
        s = init(model, p, x)
        pairs0 = np.asarray(s.contact.neighbours.pairs)
        # drag forward, then back twice as long: stick, slip, unload, reverse, slip the other way
        s, m1 = engine.advance(model, p, s, n)
        back = [dataclasses.replace(g, velocity=(1.0, -u, 0)) if g.name == "p3" else g for g in groups]
        p2 = make_params(model.spec, back, contact=cp, dt=dt)
        s, m2 = engine.advance(model, p2, s, n)
        s, m3 = engine.advance(model, p2, s, n)
        assert int(s.error) == 0
        force = np.concatenate([np.asarray(m.group_force)[:, 3] for m in (m1, m2, m3)])
        runs[name] = dict(force=force, state=s, pairs0=pairs0)
    large, tiny = runs["large"], runs["tiny"]
    assert int(large["state"].contact.neighbours.rebuilds) == 0
    assert int(tiny["state"].contact.neighbours.rebuilds) > 10
    # the remap was exercised: (2, 3) sat in slot 0 at the start, behind (0, 1) at the end
    assert tuple(tiny["pairs0"][0]) == (2, 3)
    final_pairs = [tuple(row) for row in np.asarray(tiny["state"].contact.neighbours.pairs)]
    assert final_pairs.index((2, 3)) > final_pairs.index((0, 1))
    f = large["force"]
    np.testing.assert_allclose(tiny["force"], f, rtol=0, atol=1e-12 * np.abs(f).max())

    # the history matters: the tangential force sticks (S_t u t), then slides (mu F_n), then reverses
    e_star, g_star = (float(v) for v in effective_moduli(E_W, NU_W, E_W, NU_W))
    r_star = 0.5 * R
    _, _, _, delta0, u = dragged_pair(1e-5)
    t = dt * np.arange(1, n + 1)
    chord = np.stack([np.zeros(n), u * t, np.full(n, 2 * R - delta0)], axis=1)  # A -> B while dragging forward
    dist = np.linalg.norm(chord, axis=1)
    normal = chord / dist[:, None]
    f_n = np.sum(f[:n] * normal, axis=1)
    f_t = f[:n] - f_n[:, None] * normal
    d = 2 * R - dist
    np.testing.assert_allclose(f_n, hertz_force(e_star, r_star, d), rtol=1e-9)
    s_t = 8 * g_star * np.sqrt(r_star * d)
    spring = s_t * u * t  # the stretch since t = 0 is the slide u t
    stick = spring < mu * f_n * (1 - 1e-6)
    slip = spring > mu * f_n * (1 + 1e-6)
    assert np.count_nonzero(stick) > 10 and np.count_nonzero(slip) > 10
    # friction on B opposes its slide along +y
    np.testing.assert_allclose(f_t[stick, 1], -spring[stick], rtol=1e-6)
    assert np.all(f_t[slip, 1] < 0)
    np.testing.assert_allclose(np.linalg.norm(f_t[slip], axis=1), mu * f_n[slip], rtol=1e-9)
    assert f[-1, 1] == pytest.approx(mu * f[-1, 2], rel=1e-3)  # sliding the other way at the end


# ====================================================================== 7. beams vs contacts
def test_intact_beam_excludes_contact_and_broken_beam_becomes_contact():
    """Two bonded spheres overlapping by 10 um, moved apart and together by prescribed
    velocities: 5 um closer (the beam alone pushes back), then 20 um apart (the beam breaks in
    tension at strain 1e-3, 2 um out, while the spheres still overlap by 8 um: from that step
    on they touch as a contact, until they separate), then 20 um back in (a Hertz contact)."""
    delta_b = 0.01 * R
    L0 = 2 * R - delta_b
    x = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0]])
    e_beam, eps_th = 1e10, 1e-3
    model = build_model(
        x, np.full(2, R), [[0, 1]], contacts=True, skin=0.2 * R,
        groups=[Group("a", [0], velocity=[0, 0, 0], angular_velocity=[0, 0, 0]),
                Group("b", [1], velocity=[0, 0, 0], angular_velocity=[0, 0, 0])],
    )
    cp = make_contact_params(model.spec, E_W, NU_W, 1.0, 0.5)  # e = 1: the contact force is Hertz's alone
    dt, n, u = 1e-7, 100, 0.5  # each chunk moves b by u n dt = 5 um

    def params(speed):
        g = [Group("a", [0], velocity=[0, 0, 0], angular_velocity=[0, 0, 0]),
             Group("b", [1], velocity=[speed, 0, 0], angular_velocity=[0, 0, 0])]
        return make_params(model.spec, g, contact=cp, beam_youngs_modulus=e_beam,
                           strain_threshold=eps_th, angle_threshold=1e-2, dt=dt)

    s = init(model, params(0.0), x)
    chunks = []
    for speed in [-u] + [u] * 4 + [-u] * 4:
        s, meas = engine.advance(model, params(speed), s, n)
        chunks.append(meas)
    assert int(s.error) == 0
    c = np.concatenate([np.asarray(m.group_position) for m in chunks])
    force = np.concatenate([np.asarray(m.group_force) for m in chunks])[:, 1, 0]  # on b, along the chord
    energy = np.concatenate([np.asarray(m.contact_energy) for m in chunks])
    broken = np.concatenate([np.asarray(m.broken) for m in chunks]) > 0
    length = c[:, 1, 0] - c[:, 0, 0]
    overlap = 2 * R - length
    e_star = float(effective_moduli(E_W, NU_W, E_W, NU_W)[0])

    assert not broken[:n].any() and broken[-1]
    k = int(np.argmax(broken))  # the step at which the beam broke: strain just past the threshold
    assert (length[k] - L0) / L0 == pytest.approx(eps_th, abs=u * dt / L0)
    assert overlap[k] > 0.5 * delta_b  # still overlapping when it broke
    assert np.any(overlap[broken] < 0) and overlap[-1] == pytest.approx(delta_b + u * n * dt, rel=1e-9)
    # intact: no contact at all, though the spheres overlap by up to 15 um; the beam's axial force
    np.testing.assert_array_equal(energy[~broken], 0.0)
    area = np.pi / 4 * (L0 / 6) ** 2  # beam diameter L0/6
    np.testing.assert_allclose(force[~broken], -e_beam * area * (length[~broken] - L0) / L0, rtol=1e-6)
    # broken: a Hertz contact whenever they overlap, nothing when apart
    assert np.count_nonzero(energy[broken] > 0) > n
    np.testing.assert_allclose(energy[broken], hertz_energy(e_star, 0.5 * R, overlap[broken]),
                               rtol=1e-9, atol=1e-12 * energy.max())
    np.testing.assert_allclose(force[broken], hertz_force(e_star, 0.5 * R, overlap[broken]),
                               rtol=1e-9, atol=1e-12 * np.abs(force).max())


def test_float32_wall_travel_is_not_biased_by_rounding():
    """A float32 platen at z = 24 mm moving 0.4 m/s, dt 4.77e-8 s: after 30,000 steps it has
    travelled v n dt.  Adding v dt (8.6 ulps of 24 mm) to the position each step would round the
    same way every time: 2.4 % short.  The travel is accumulated from zero instead (State.wall_travel);
    its rounding bound: n steps x half an ulp of the final travel, over the travel, about 0.1 %."""
    model = build_model(np.zeros((1, 3)), np.full(1, R), NO_BEAMS, n_walls=1, precision="float32")
    v, dt, n = 0.4, 4.77e-8, 30_000
    cp = make_contact_params(model.spec, E_W, NU_W, 0.8, 0.5)
    wp = make_wall_params(model.spec, [dict(point=[0, 0, 0.024], normal=[0, 0, -1], velocity=[0, 0, -v], youngs_modulus=E_W, poisson=NU_W, friction=MU_W)])
    p = make_params(model.spec, [], contact=cp, walls=wp, dt=dt)
    final, _ = engine.advance(model, p, init(model, p, np.zeros((1, 3))), n)
    travel = 0.024 - float(final.wall_position[0, 2])
    exact = v * n * float(np.float32(dt))
    bound = n * 0.5 * float(np.spacing(np.float32(exact))) / exact + 2 * float(np.spacing(np.float32(0.024))) / exact
    assert abs(travel / exact - 1) < bound
    assert bound < 2e-3
