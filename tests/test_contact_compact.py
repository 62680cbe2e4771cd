"""Contacts only where they can load (issue #16 item 2): the compact contact stage equals the
reference path.

``ContactSpec(compact=True)`` (the default) evaluates the Hertz law only on the candidate slots
(no beam, or a broken one, recorded per slot when the list is built) and sphere-wall contacts
only on the spheres touching a wall; ``compact=False`` is the previous path (every slot, a
binary search for bonded pairs each step).  Each scene runs both through the real engine step.

Tolerances: one evaluation of the stage (``test_one_evaluation_is_bit_for_bit``) takes, per
slot and per sphere-wall pair, the same arithmetic on the same numbers, and each particle's sums
the same non-zero terms in the same order (the zeros of the skipped slots left out; the wall
loads as (-f0) + (-f1) for -(f0 + f1), equal in IEEE arithmetic): forces, torques, the pair and
wall history are compared bit for bit; the total contact energy and the wall reactions are sums
over another set of terms, compared to 1e-13 relative.  Over a run, inside ``lax.scan``, XLA
fuses the two programs differently and the trajectories part by an ulp now and then (seen:
3 of 375 coordinates by 4e-16 relative after 600 steps), which the collisions then amplify, so
the runs are compared to 1e-9 of each quantity's largest magnitude (the differences seen in a
2000-step exploratory run of such a block: 1e-12 relative and below).  float64 (conftest).
"""
import dataclasses

import jax
import numpy as np
import pytest

from bpmjax.contacts import neighbours
from bpmjax.contacts import stage as contact_stage
from bpmjax.contacts.stage import make_contact_params, make_wall_params
from bpmjax.core import engine
from bpmjax.core.build import build_model, make_params
from bpmjax.core.errors import Error
from bpmjax.host import runner
from bpmjax.packing.bonding import bond_pairs

init = jax.jit(engine.init)

SPACING = 1e-3  # m
E, NU, REST, MU = 10e9, 0.25, 0.5, 0.5
SPEED = 1.0  # m/s, closing speed of the block's faces
SKIN = 4e-5  # m: small, so that the lists are rebuilt during the runs
DT = 1e-7  # s (about 0.4 x the critical step of the 1 mm, 10 GPa block)
STEPS = CHUNK = 400  # one call per run: one compilation per model
STATE_FIELDS = ("position", "velocity", "angular_velocity", "force", "torque", "damage")


def block(n=5, jitter=0.02, seed=0):
    """A jittered cubic block of bonded spheres (gaps 0-0.08 mm) and an initial damage that breaks
    30 % of its beams, so that broken pairs touch within a few hundred steps."""
    rng = np.random.default_rng(seed)
    g = np.arange(n) * SPACING
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + rng.uniform(-jitter, jitter, x.shape) * SPACING
    r = np.full(len(x), 0.48 * SPACING)
    pairs = bond_pairs(x, r, gap_tolerance=0.3)
    return x, r, pairs, (rng.uniform(size=len(pairs)) < 0.3).astype(np.float64)


def compression(x, speed=SPEED):
    """Affine field closing the block along z at +-speed on its faces, bulging in x, y by half."""
    c = 0.5 * (x.min(0) + x.max(0))
    rate = speed / (0.5 * (x.max(0) - x.min(0)))[2]
    v = np.empty_like(x)
    v[:, 2] = -rate * (x[:, 2] - c[2])
    v[:, :2] = 0.5 * rate * (x[:, :2] - c[:2])
    return v


def variant(model, compact, **capacities):
    """``model`` with ``ContactSpec.compact`` and the neighbour spec's capacities replaced."""
    c = model.spec.contacts
    c = dataclasses.replace(c, compact=compact, neighbours=dataclasses.replace(c.neighbours, **capacities))
    return dataclasses.replace(model, spec=dataclasses.replace(model.spec, contacts=c))


def platens(spec, x, r, speed=SPEED):
    wall = dict(youngs_modulus=E, poisson=NU, friction=MU)
    lo, hi = x[:, 2].min() - r.max(), x[:, 2].max() + r.max()
    return make_wall_params(spec, [dict(point=[0, 0, lo], normal=[0, 0, 1], velocity=[0, 0, speed], **wall),
                                   dict(point=[0, 0, hi], normal=[0, 0, -1], velocity=[0, 0, -speed], **wall)])


def run(model, params, x, v, damage=None, steps=STEPS):
    return runner.run(model, params, init(model, params, x, velocity=v, damage=damage), steps, output_every=CHUNK)


def assert_same(res, ref, tol=1e-9):
    def check(a, b, name):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        if b.size == 0:
            assert a.shape == b.shape, name
            return
        np.testing.assert_allclose(a, b, rtol=0, atol=tol * max(np.abs(b).max(), 1e-300), err_msg=name)

    assert res.steps == ref.steps and int(res.state.error) == 0 and int(ref.state.error) == 0
    for name in STATE_FIELDS:
        check(getattr(res.state, name), getattr(ref.state, name), name)
    check(res.state.contact.history, ref.state.contact.history, "contact history")
    if ref.state.contact.wall_history is not None:
        check(res.state.contact.wall_history, ref.state.contact.wall_history, "wall history")
    for name in ("kinetic", "beam_energy", "contact_energy", "wall_force", "broken"):
        check(res.measures[name], ref.measures[name], name)


@pytest.fixture(scope="module")
def bonded():
    """The block compressed by its own velocity field: beams break, broken pairs touch."""
    x, r, pairs, damage = block()
    model = build_model(x, r, pairs, contacts=True, breakage="hard", max_speed=2 * SPEED, capacity_factor=3.0, skin=SKIN)
    params = make_params(model.spec, beam_youngs_modulus=E, dt=DT,
                         contact=make_contact_params(model.spec, E, NU, REST, MU))
    return model, params, x, compression(x), damage


def test_bonded_block_with_breakage_equals_the_reference(bonded):
    model, params, x, v, damage = bonded
    ample = model.spec.contacts.neighbours.capacity  # the candidate list cannot overflow
    ref = run(variant(model, False), params, x, v, damage)
    res = run(variant(model, True, candidate_capacity=ample), params, x, v, damage)
    # beams broke during the run, so slots became candidates, and the broken pairs touched
    broken = ref.measures["broken"]
    assert broken[0] < broken[-1]
    assert np.count_nonzero(ref.measures["contact_energy"] > 0) > STEPS // 4
    nl = res.state.contact.neighbours
    assert int(nl.n_candidates) > 0 and int(nl.rebuilds) > 0 and not bool(nl.stale)
    # the bonds recorded per slot are the binary search's
    from bpmjax.contacts import hertz
    topo = model.topology
    pos, found = hertz.find_pairs(topo.beam_sorted_pairs, nl.pairs)
    np.testing.assert_array_equal(np.asarray(nl.bond), np.where(found, np.asarray(topo.beam_sorted_index)[pos], -1))
    assert_same(res, ref)


def test_contacts_only_scene_equals_the_reference():
    """No beams at all: a loose cloud of spheres with random velocities colliding."""
    rng = np.random.default_rng(3)
    g = np.arange(5) * 2.1e-3
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + rng.uniform(-2e-4, 2e-4, (125, 3))
    r = rng.uniform(0.8e-3, 1.0e-3, len(x))
    v = rng.normal(0.0, 1.0, x.shape)
    model = build_model(x, r, np.zeros((0, 2), np.int64), contacts=True, max_speed=4.0, capacity_factor=3.0, skin=SKIN)
    params = make_params(model.spec, dt=DT, contact=make_contact_params(model.spec, E, NU, REST, MU))
    ref = run(variant(model, False), params, x, v)
    res = run(variant(model, True), params, x, v)
    assert np.count_nonzero(ref.measures["contact_energy"] > 0) > STEPS // 4
    assert_same(res, ref)


@pytest.fixture(scope="module")
def ucs():
    """The bonded block between two platens closing at SPEED (a UCS-like compression)."""
    x, r, pairs, damage = block()
    model = build_model(x, r, pairs, contacts=True, breakage="hard", max_speed=2 * SPEED, capacity_factor=3.0, skin=SKIN,
                        n_walls=2)
    params = make_params(model.spec, beam_youngs_modulus=E, dt=DT,
                         contact=make_contact_params(model.spec, E, NU, REST, MU), walls=platens(model.spec, x, r))
    ample = model.spec.contacts.neighbours.capacity
    ref = run(variant(model, False), params, x, np.zeros_like(x), damage)
    return model, params, x, ample, ref, damage


def test_compression_between_two_walls_equals_the_reference(ucs):
    model, params, x, ample, ref, damage = ucs
    res = run(variant(model, True, candidate_capacity=ample, wall_capacity=len(x)), params, x, np.zeros_like(x),
              damage)
    wf = ref.measures["wall_force"]
    assert wf[-1, 0, 2] < 0 < wf[-1, 1, 2]  # the block pushes the platens apart
    assert ref.measures["broken"][-1] > 0
    assert int(res.state.contact.neighbours.n_wall_contacts) > 0
    assert_same(res, ref)


def test_overflow_is_flagged_and_the_grown_run_equals_the_reference(ucs):
    model, params, x, ample, ref, damage = ucs
    tight = variant(model, True, candidate_capacity=2, wall_capacity=2)
    v = np.zeros_like(x)
    # the tight lists overflow, and say so through the neighbour list's bits and the error bits
    s, meas = engine.advance(tight, params, init(tight, params, x, velocity=v, damage=damage), STEPS)
    code = int(s.contact.neighbours.overflow)
    assert code & neighbours.WALL_OVERFLOW and code & neighbours.CANDIDATE_OVERFLOW, code
    assert not code & (neighbours.PAIR_OVERFLOW | neighbours.CELL_OVERFLOW)
    assert int(s.error) & Error.NEIGHBOUR_OVERFLOW
    assert "candidate_capacity" in neighbours.overflow_message(code)
    # the host grows them (and keeps the exact list: only the candidate/wall capacities changed) and reruns
    res = run(tight, params, x, v, damage)
    grown = res.model.spec.contacts.neighbours
    assert grown.candidate_slots > 2 and grown.wall_slots > 2
    assert grown.capacity == model.spec.contacts.neighbours.capacity
    assert int(res.state.contact.neighbours.overflow) == 0
    assert_same(res, ref)


def test_one_evaluation_is_bit_for_bit(ucs):
    """The stage at the end state of the walls run (broken beams, touching pairs, both platens
    loaded), both paths: the same loads, bit for bit."""
    model, params, x, ample, ref, damage = ucs
    state = ref.state
    mass, _ = engine.particle_mass(params, model.topology)
    stage_loads = jax.jit(contact_stage.loads)
    out = {}
    for compact in (False, True):
        m = variant(model, compact, candidate_capacity=ample, wall_capacity=len(x))
        cstate = state.contact
        if compact:  # as after a list build: the bonds of the slots recorded once
            cstate = cstate._replace(neighbours=neighbours.assign_bonds(
                cstate.neighbours, model.topology.beam_sorted_pairs, model.topology.beam_sorted_index))
        out[compact] = stage_loads(m, params, cstate, state.wall_position, state.position, state.velocity,
                                   state.angular_velocity, mass, state.damage)
    (f0, t0, c0, e0, w0, err0), (f1, t1, c1, e1, w1, err1) = out[False], out[True]
    assert int(err0) == int(err1) == 0
    assert np.count_nonzero(np.asarray(c0.history).any(1)) > 0  # pairs touch
    assert np.count_nonzero(np.asarray(c0.wall_history).any(2)) > 0  # spheres touch the platens
    for name, a, b in (("force", f1, f0), ("torque", t1, t0), ("history", c1.history, c0.history),
                       ("wall history", c1.wall_history, c0.wall_history)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    np.testing.assert_allclose(float(e1), float(e0), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(w1), np.asarray(w0), rtol=0, atol=1e-13 * np.abs(np.asarray(w0)).max())


def test_reallocate_grows_only_what_overflowed():
    spec = neighbours.NeighbourSpec(n_particles=100, capacity=400, cell_size=1.0, origin=(0.0, 0.0, 0.0),
                                    grid=(3, 3, 3), cell_capacity=4, skin=0.1)
    assert spec.candidate_slots == 100 and spec.wall_slots == 65  # ceil(400/4), ceil(3 * 100^(2/3))
    z = np.zeros((), np.int32)
    nl = neighbours.NeighbourList(pairs=None, reference_positions=None, overflow=np.int32(neighbours.CANDIDATE_OVERFLOW),
                                  n_pairs=z, rebuilds=z, bond=None, stale=None, n_candidates=np.int32(130),
                                  n_wall_contacts=np.int32(10))
    grown = neighbours.reallocate(spec, 2.0, nl)
    assert (grown.capacity, grown.cell_capacity, grown.candidate_slots, grown.wall_slots) == (400, 4, 260, 65)
    nl = nl._replace(overflow=np.int32(neighbours.WALL_OVERFLOW), n_wall_contacts=np.int32(80))
    grown = neighbours.reallocate(spec, 2.0, nl)
    assert (grown.candidate_slots, grown.wall_slots) == (100, 100)  # capped at N
    # without a list every capacity grows; never more candidate slots than pair slots
    grown = neighbours.reallocate(spec, 8.0)
    assert (grown.capacity, grown.candidate_slots, grown.wall_slots) == (3200, 800, 100)
    assert dataclasses.replace(spec, candidate_capacity=10**6).candidate_slots == spec.capacity
