# The blast's energy balance (bpmjax.scenes.blast.energy_balance) with every sink measured on its own
# (bpmjax.core.engine._blast_sinks): it must close to velocity Verlet's own error, O(dt^2).
#
# Derived tolerance.  Each work is booked as dt F_k . v_k (full-step velocities), which is exactly the kinetic
# energy a load at step k gives across its two half kicks; the stored energies are functions of the state.  What
# is left in closing_error is the scheme's energy error, e(dt) = C dt^2 + O(dt^3), so running the same case at
# dt, dt/2 and dt/4 must show (1) an observed order log2(|e1 - e2| / |e2 - e4|) near 2 and (2) |e(dt)| within
# what that dt^2 law predicts from the difference of two runs, |e(dt)| ~ 4/3 |e(dt) - e(dt/2)| (Richardson),
# with a factor 2 for the higher-order terms.  A sink that was not booked (or booked twice) is a term that does
# not shrink with dt: it fails (2) as soon as it exceeds the integration error.
#
# Models (float64, each compiled once for the module): a 4 x 4 x 3 lattice block of bonded spheres with a
# pressure on its four central columns, dashpots on five faces and contacts (the breakage cases); two spheres
# in a damped Hertz impact; two bonded spheres pulled apart until their beam breaks.
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.contacts.hertz import effective_moduli
from bpmjax.contacts.stage import make_contact_params
from bpmjax.core import engine, timestep
from bpmjax.core.blastload import BlastParams, BlastSpec
from bpmjax.core.build import Group, build_model, make_params
from bpmjax.scenes import blast

jax.config.update("jax_enable_x64", True)

RHO = 2650.0  # kg/m^3
NO_BEAMS = np.zeros((0, 2), np.int64)


def blast_params(n, *, p_max=0.0, decay=1.0, area=None, dashpot=None, box=10.0):
    return BlastParams(
        p_max=jnp.asarray(p_max), decay=jnp.asarray(decay), table_time=jnp.asarray([0.0, 1.0]), table_pressure=jnp.zeros(2),
        axis_point=jnp.zeros(3), axis_direction=jnp.asarray([0.0, 0.0, -1.0]),
        wall_area=jnp.zeros(n) if area is None else jnp.asarray(area),
        dashpot_matrix=jnp.zeros((n, 3, 3)) if dashpot is None else jnp.asarray(dashpot), support=jnp.zeros((n, 3)),
        flight_low=jnp.full(3, -box), flight_high=jnp.full(3, box))


def with_blast(model, **spec):
    return dataclasses.replace(model, spec=dataclasses.replace(model.spec, blast=BlastSpec(**spec)))


class Setup:
    """What energy_balance reads of a BlastSetup."""

    def __init__(self, model, params):
        self.model, self.params = model, params


def balance(model, params, state, meas):
    return blast.energy_balance(Setup(model, params), state, float(np.asarray(meas.contact_energy)[-1]))


def observed_order(e):
    return math.log2(abs(e[0] - e[1]) / abs(e[1] - e[2]))


def assert_closes_at_second_order(e, scale):
    """e: closing errors at dt, dt/2, dt/4 (J); scale: the energy put in (J)."""
    # the three runs differ (an order is measurable: equal errors would mean the step size changed nothing)
    assert all(math.isfinite(v) for v in e) and e[0] != e[1] and e[1] != e[2], e
    assert 1.6 < observed_order(e) < 2.4, e
    for coarse, fine in ((e[0], e[1]), (e[1], e[2])):
        assert abs(coarse) <= 2.0 * (4.0 / 3.0) * abs(coarse - fine), e
    # and an absolute bound of the scheme: a mode at omega dt = 0.4 (the step below) holds its energy to
    # (omega dt)^2 / 4 = 4 % in velocity Verlet; the balance is far inside it
    assert abs(e[0]) < 0.04 * scale


# ---------------------------------------------------------------- the lattice block
R = 0.01  # m
NX, NY, NZ = 4, 4, 3
CHUNK, BASE = 50, 400  # steps per call, steps of the coarsest run


@pytest.fixture(scope="module")
def block():
    g = np.stack(np.meshgrid(np.arange(NX), np.arange(NY), np.arange(NZ), indexing="ij"), -1).reshape(-1, 3)
    x = (g - np.array([(NX - 1) / 2, (NY - 1) / 2, 0.0])) * 2 * R  # touching spheres, bonded to their 6 neighbours
    pairs = np.array([(a, b) for a in range(len(g)) for b in range(a + 1, len(g)) if np.abs(g[a] - g[b]).sum() == 1])
    n = len(x)
    model = with_blast(build_model(x, np.full(n, R), pairs, contacts=True, max_speed=20.0),
                       pulse="exponential", dashpots=True, flight=True)
    cp = make_contact_params(model.spec, 5e9, 0.25, 0.5, 0.5)
    params = make_params(model.spec, contact=cp, beam_youngs_modulus=5e9, strain_threshold=2e-3, angle_threshold=2e-2,
                         diameter_ratio=0.5, density=RHO, dt=1e-7)._replace(blast=blast_params(n))
    crit = timestep.critical_time_step(model, params, engine.init(model, params, x))["critical"]
    dt = 0.2 * crit  # omega_max dt = 0.4
    mass = RHO * 4.0 / 3.0 * math.pi * R**3
    face = (g[:, 0] == 0) | (g[:, 0] == NX - 1) | (g[:, 1] == 0) | (g[:, 1] == NY - 1) | (g[:, 2] == 0)
    # dashpots c = 0.2 m omega_max: c dt / m = 0.08, well inside the damped step's limit
    dashpot = np.where(face[:, None, None], 0.2 * mass * (2.0 / crit) * np.eye(3)[None], 0.0)
    central = (np.abs(x[:, 0]) < 1.5 * R) & (np.abs(x[:, 1]) < 1.5 * R) & (g[:, 2] >= 1)
    area = np.where(central, (2 * R) ** 2, 0.0)

    def run(p_max, refine):
        bp = blast_params(n, p_max=p_max, decay=1.0 / (40 * dt), area=area, dashpot=dashpot, box=6 * R)
        p = params._replace(dt=jnp.asarray(dt / refine), blast=bp)
        state = engine.init(model, p, x)
        history = []
        for _ in range(refine * BASE // CHUNK):
            state, meas = engine.advance(model, p, state, CHUNK)
            history.append((float(state.blast.contact_dissipated), float(state.blast.beam_broken)))
        assert int(state.error) == 0
        return balance(model, p, state, meas), float(meas.broken[-1]), np.array(history)

    # a weak pulse (nothing breaks) and one that breaks beams: each at dt, dt/2, dt/4
    return {name: [run(p_max, k) for k in (1, 2, 4)] for name, p_max in (("weak", 1e5), ("strong", 1e7))}


def test_balance_without_breakage_closes_to_the_schemes_error(block):
    runs = block["weak"]
    for e, broken, _ in runs:
        assert broken == 0.0
        assert e["pressure_work_j"] > 0 and e["absorbed_boundaries_j"] > 0
    assert_closes_at_second_order([e["closing_error_j"] for e, _, _ in runs], runs[0][0]["pressure_work_j"])


def test_balance_with_breakage_and_contacts_closes_to_the_schemes_error(block):
    runs = block["strong"]
    for e, broken, _ in runs:
        assert broken > 0
        assert e["contact_dissipated_j"] > 0 and e["beam_broken_j"] > 0
    e = [r[0]["closing_error_j"] for r in runs]
    assert_closes_at_second_order(e, runs[0][0]["pressure_work_j"])
    # the terms the balance books are not small beside what is left: it would not close without them
    first = runs[0][0]
    assert first["contact_dissipated_j"] + first["beam_broken_j"] > 100 * abs(e[0])


def test_sinks_are_nonnegative_nondecreasing_and_zero_where_nothing_happens(block):
    for e, _, history in block["weak"]:
        # no beam broke and the bonded lattice has no touching unbonded pair: nothing to book
        assert e["contact_dissipated_j"] == 0.0 and e["beam_broken_j"] == 0.0 and e["contact_unworked_j"] == 0.0
    for e, _, history in block["strong"]:
        assert np.all(history >= 0.0)
        assert np.all(np.diff(history, axis=0) >= 0.0)  # beams only break; contact dissipation only grows
        assert history[-1, 0] > 0 and history[-1, 1] > 0


# ---------------------------------------------------------------- two spheres: a damped Hertz impact
RS, E_C, NU_C, V_REL, REST = 1e-3, 70e9, 0.25, 1.0, 0.5


@pytest.fixture(scope="module")
def impact():
    x = np.array([[0.0, 0.0, 0.0], [2.0 * RS, 0.0, 0.0]])
    model = with_blast(build_model(x, np.full(2, RS), NO_BEAMS, contacts=True, max_speed=V_REL), pulse=None)
    m_star, r_star = 0.5 * RHO * 4.0 / 3.0 * math.pi * RS**3, 0.5 * RS
    e_star = float(effective_moduli(E_C, NU_C, E_C, NU_C)[0])
    t_hertz = 2.87 * (m_star**2 / (r_star * e_star**2 * V_REL)) ** 0.2

    def collide(steps_per_contact, friction, v_tangential):
        cp = make_contact_params(model.spec, E_C, NU_C, REST, friction)
        p = make_params(model.spec, contact=cp, density=RHO, dt=t_hertz / steps_per_contact)._replace(blast=blast_params(2))
        v0 = np.array([[0.5 * V_REL, 0.5 * v_tangential, 0.0], [-0.5 * V_REL, -0.5 * v_tangential, 0.0]])
        s = engine.init(model, p, x, velocity=v0)
        ke0 = float(engine.kinetic_energy(p, model.topology, s))
        final = s
        for _ in range(3 * steps_per_contact // 10):  # 3 contact times: they have separated
            final, meas = engine.advance(model, p, final, 10)
        assert float(meas.contact_energy[-1]) == 0.0
        lost = ke0 - float(engine.kinetic_energy(p, model.topology, final))
        return dict(lost=lost, booked=float(final.blast.contact_dissipated) + float(final.blast.contact_unworked),
                    dissipated=float(final.blast.contact_dissipated), ke0=ke0, velocity=np.asarray(final.velocity))

    return dict(collide=collide, m_star=m_star)


def test_head_on_impact_dissipates_one_minus_e_squared_of_the_kinetic_energy(impact):
    runs = [impact["collide"](k, 0.5, 0.0) for k in (20, 40, 80)]
    ke_rel = 0.5 * impact["m_star"] * V_REL**2
    for r in runs:
        assert r["ke0"] == pytest.approx(ke_rel, rel=1e-12)  # equal and opposite: all of it relative
    # the booked dissipation is the kinetic energy the run lost, to the scheme's O(dt^2)
    err = [r["booked"] - r["lost"] for r in runs]
    assert_closes_at_second_order(err, ke_rel)
    # and the restitution's: e_measured from the rebound speeds gives (1 - e^2) of it
    fine = runs[-1]
    v = fine["velocity"]
    e_measured = (v[1, 0] - v[0, 0]) / V_REL
    assert fine["booked"] == pytest.approx((1.0 - e_measured**2) * ke_rel, rel=2 * abs(err[-1]) / fine["lost"] + 1e-9)
    # the law's restitution is e within the 3 % tests/test_contacts.py holds it to: 2 e^2 3 % / (1 - e^2) in energy
    assert fine["booked"] == pytest.approx((1.0 - REST**2) * ke_rel, rel=2 * REST**2 * 0.03 / (1 - REST**2))


def test_oblique_impact_with_coulomb_slip_is_booked_to_second_order(impact):
    # friction 0.3 at a tangential speed of 0.8 of the normal: the contact slides (the cap's work is booked)
    runs = [impact["collide"](k, 0.3, 0.8) for k in (20, 40, 80)]
    err = [r["booked"] - r["lost"] for r in runs]
    assert_closes_at_second_order(err, runs[0]["ke0"])
    # sliding dissipates more than the normal damping alone
    head_on = impact["collide"](80, 0.5, 0.0)
    assert runs[-1]["dissipated"] > 1.05 * head_on["dissipated"]


# ---------------------------------------------------------------- a beam pulled to break
def test_beam_pulled_apart_releases_half_k_delta_squared():
    L0, e_beam, beta, eps_th, u, dt = 2e-3, 1e10, 0.5, 1e-3, 0.01, 1e-8
    x = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0]])
    groups = [Group("a", [0], velocity=[0, 0, 0], angular_velocity=[0, 0, 0]),
              Group("b", [1], velocity=[u, 0, 0], angular_velocity=[0, 0, 0])]
    model = with_blast(build_model(x, np.full(2, 0.5 * L0), [[0, 1]], groups=groups), pulse=None)
    p = make_params(model.spec, groups, beam_youngs_modulus=e_beam, diameter_ratio=beta, strain_threshold=eps_th,
                    angle_threshold=1.0, dt=dt)._replace(blast=blast_params(2))
    s = engine.init(model, p, x)
    n = int(1.5 * eps_th * L0 / (u * dt))  # past the break
    s, meas = engine.advance(model, p, s, n)
    assert float(meas.broken[-1]) == 1.0
    k = e_beam * math.pi * (beta * L0) ** 2 / 4.0 / L0  # E A / L0
    # it broke at the first step whose stretch reached eps_th L0; the booked energy is the mean of the beam's
    # energy there and one step before: between 1/2 k (eps_th L0 - u dt)^2 and 1/2 k (eps_th L0 + u dt)^2
    delta = eps_th * L0
    released = float(s.blast.beam_broken)
    assert 0.5 * k * (delta - u * dt) ** 2 <= released <= 0.5 * k * (delta + u * dt) ** 2
    assert released == pytest.approx(0.5 * k * delta**2, rel=2 * u * dt / delta)
    # the work the prescribed motion did went into the beam, and all of it left with the break
    assert float(s.external_work) == pytest.approx(released, rel=2 * u * dt / delta)
