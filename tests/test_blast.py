# The blast scene (bpmjax.scenes.blast) and its per-step loads (bpmjax.core.blastload).
# Two small models, each compiled once for the module: a ring of free spheres about a borehole axis (the pulse's
# impulse and momentum, closed forms) and a packed two-layer block of a few hundred spheres (shares, zero pressure,
# energy balance, the outputs).
import csv
import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad

from bpmjax.core import blastload, engine
from bpmjax.core.blastload import BlastParams, BlastSpec
from bpmjax.core.build import build_model, make_params
from bpmjax.io.config import SceneError
from bpmjax.scenes import blast

# a 0.2 m block of two layers, spheres of 14-19 mm: a few hundred spheres
TINY = dict(
    overrides={"specimen": {"size": [0.2, 0.2, 0.2], "r_min": 0.014, "r_max": 0.019},
               "borehole": {"radius": 0.025, "charge_length": 0.07, "stemming": 0.06},
               "simulation": {"precision": "float64"},
               "contacts": {"youngs_modulus": 5.0e10, "poisson": 0.25, "restitution": 0.5, "friction": 0.5},
               "output": {"times": [1.0e-4, 2.0e-4]}},
    # per-layer contacts: the top layer its own, the bottom [contacts]'; the top's spheres lighter, so that the
    # contact step must be taken for them
    layers=[{"name": "top", "thickness": 0.1, "youngs_modulus": 5e12, "density": 2300.0,
             "contact_youngs_modulus": 3.0e10, "contact_poisson": 0.2, "restitution": 0.3, "friction": 0.8},
            {"name": "bottom", "thickness": 0.1}],
)
TOP_CONTACTS = {"youngs_modulus": 3.0e10, "poisson": 0.2, "restitution": 0.3, "friction": 0.8}
BOTTOM_CONTACTS = TINY["overrides"]["contacts"]  # the bottom layer falls back to [contacts]


# ---------------------------------------------------------------- the pulse, closed forms
def test_pulse_peaks_at_sqrt2_ln2_over_b_with_value_p_max():
    # dP/dt = 4 P_max (-B/sqrt2 e^{-Bt/sqrt2} + sqrt2 B e^{-sqrt2 B t}) = 0  <=>  e^{Bt/sqrt2} = 2
    # <=> t* = sqrt2 ln2 / B; there e^{-Bt*/sqrt2} = 1/2 and e^{-sqrt2 B t*} = (1/2)^2, so P = 4 P_max (1/2 - 1/4)
    p_max, b = 2.5e8, 1.3e4
    t_star = math.sqrt(2.0) * math.log(2.0) / b
    assert blastload.pulse_peak_time(b) == pytest.approx(t_star, rel=1e-15)
    p = lambda t: float(blastload.pulse_exponential(jnp.asarray(t, jnp.float64), p_max, b))  # noqa: E731
    assert p(t_star) == pytest.approx(p_max, rel=1e-13)
    for dt in (1e-3 * t_star, 1e-2 * t_star):
        assert p(t_star - dt) < p(t_star) and p(t_star + dt) < p(t_star)
    assert p(0.0) == 0.0 and p(-1e-6) == 0.0
    # the derivative at t* (autodiff) vanishes, relative to the pulse's scale P_max B
    dp = jax.grad(lambda t: blastload.pulse_exponential(t, p_max, b))(jnp.asarray(t_star, jnp.float64))
    assert abs(float(dp)) < 1e-9 * p_max * b


def test_pulse_impulse_closed_form_against_quadrature():
    p_max, b = 1e9, 1e4
    for t_end in (1e-5, 2e-4, 5e-3):
        numeric, _ = quad(lambda t: 4 * p_max * (math.exp(-b * t / math.sqrt(2)) - math.exp(-math.sqrt(2) * b * t)),
                          0.0, t_end, epsabs=0.0, epsrel=1e-12)
        assert blastload.pulse_impulse(t_end, p_max, b) == pytest.approx(numeric, rel=1e-10)
    assert blastload.pulse_impulse(1.0, p_max, b) == pytest.approx(2 * math.sqrt(2) * p_max / b, rel=1e-12)


# ---------------------------------------------------------------- a ring of free spheres about the axis
RING_P, RING_B = 1e8, 2e4  # Pa, 1/s


@pytest.fixture(scope="module")
def ring():
    """12 free spheres (no beams, no contacts) in two rings of 6 about the z axis, each with wall share A_k;
    heavy, so that they hardly move while the pulse acts (n_i stays radial)."""
    angles = np.arange(6) * np.pi / 3
    x = np.concatenate([np.stack([0.05 * np.cos(angles + s), 0.05 * np.sin(angles + s), np.full(6, z)], 1)
                        for s, z in ((0.0, 0.02), (np.pi / 6, 0.06))])
    r = np.full(12, 0.01)
    area = np.concatenate([np.full(6, 1.0e-4), np.full(6, 2.0e-4)])  # m^2, one share per ring
    model = build_model(x, r, np.zeros((0, 2), int))
    spec = BlastSpec(pulse="exponential", dashpots=False, flight=True)
    model = dataclasses.replace(model, spec=dataclasses.replace(model.spec, blast=spec))
    n = len(x)
    bp = BlastParams(p_max=jnp.asarray(RING_P), decay=jnp.asarray(RING_B), table_time=jnp.asarray([0.0, 1.0]),
                     table_pressure=jnp.zeros(2), axis_point=jnp.zeros(3), axis_direction=jnp.asarray([0.0, 0.0, -1.0]),
                     wall_area=jnp.asarray(area), dashpot_matrix=jnp.zeros((n, 3, 3)), support=jnp.zeros((n, 3)),
                     flight_low=jnp.full(3, -10.0), flight_high=jnp.full(3, 10.0))
    dt = 1e-7
    params = make_params(model.spec, density=1e7, dt=dt)._replace(blast=bp)
    state = engine.init(model, params, x)
    steps = 4000  # 0.4 ms: 8 peak times
    final, meas = engine.advance(model, params, state, steps)
    return dict(model=model, params=params, x=x, area=area, final=final, meas=meas, t_end=steps * dt)


def test_impulse_delivered_equals_the_integral_of_p_a(ring):
    final, x, area = ring["final"], ring["x"], ring["area"]
    mass = np.asarray(engine.particle_mass(ring["params"], ring["model"].topology)[0])
    v = np.asarray(final.velocity)
    radial = x.copy()
    radial[:, 2] = 0.0
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    impulse = blastload.pulse_impulse(float(final.time), RING_P, RING_B)
    # each sphere's radial momentum is its own A_i int P dt (Verlet's trapezoidal impulse: error O(dt^2))
    np.testing.assert_allclose(mass * np.sum(v * radial, 1), area * impulse, rtol=1e-5)
    # the pressure's work book-kept in the state equals the kinetic energy it gave (nothing else acts); the
    # engine's work quadrature, dt F_{n+1} . (v_{n+1/2} + v_{n+1}) / 2, is first order for a force varying in
    # time: its relative error is of the order of B dt = 2e-3 (measured 2.3e-4)
    kinetic = 0.5 * np.sum(mass * np.sum(v**2, 1))
    b_dt = RING_B * float(ring["params"].dt)
    assert float(final.blast.pressure_work) == pytest.approx(kinetic, rel=b_dt)
    assert float(final.external_work) == pytest.approx(float(final.blast.pressure_work), rel=1e-12)


def test_symmetric_borehole_gives_zero_net_momentum(ring):
    final = ring["final"]
    mass = np.asarray(engine.particle_mass(ring["params"], ring["model"].topology)[0])
    p = mass[:, None] * np.asarray(final.velocity)
    scale = np.sum(np.linalg.norm(p, axis=1))
    assert scale > 0
    assert np.linalg.norm(p.sum(0)) < 1e-12 * scale


# ---------------------------------------------------------------- the packed block
@pytest.fixture(scope="module")
def tiny():
    cfg = blast.load_config(**TINY)
    return blast.build_blast(cfg)


def test_wall_shares_add_up_to_the_charged_wall_area(tiny):
    cfg = tiny.config
    bh = cfg["borehole"]
    assert tiny.charged_area == pytest.approx(2 * math.pi * bh["radius"] * bh["charge_length"], rel=1e-15)
    assert tiny.wall_area.sum() == pytest.approx(tiny.charged_area, rel=1e-12)
    # the exposed spheres border the hole's charged part; every other sphere has no share
    x = np.asarray(tiny.specimen.positions)
    r = np.asarray(tiny.specimen.radii)
    exposed = tiny.wall_area > 0
    rho = np.hypot(x[:, 0] - bh["center"][0], x[:, 1] - bh["center"][1])
    assert exposed.sum() >= 6
    gap = rho[exposed] - r[exposed] - bh["radius"]  # from the hole's wall to the sphere's near side
    assert np.all(gap > -1e-12)
    # most touch the wall; a ray through a gap of this coarse packing reaches a sphere further out (it is the
    # wall there), never beyond the candidates' band of 4 largest radii
    assert np.median(gap) < 2 * r.max() and np.all(gap < 4 * r.max())
    z0 = blast.hole_bottom(cfg)
    assert np.all((x[exposed, 2] > z0 - r.max()) & (x[exposed, 2] < z0 + bh["charge_length"] + r.max()))
    # each face's shares add up to the face's area
    lx, ly, lz = cfg["specimen"]["size"]
    areas = {"x-": ly * lz, "x+": ly * lz, "y-": lx * lz, "y+": lx * lz, "z-": lx * ly}
    for face, shares in tiny.faces.items():
        assert shares.sum() == pytest.approx(areas[face], rel=1e-12)


def test_wall_shares_of_a_hand_made_wall():
    # four spheres touching a hole of radius 1 at 0, 90, 180, 270 degrees, one behind the first (in its shadow)
    x = np.array([[1.1, 0, 0.5], [0, 1.1, 0.5], [-1.1, 0, 0.5], [0, -1.1, 0.5], [1.35, 0, 0.5]])
    r = np.array([0.1, 0.1, 0.1, 0.1, 0.1])
    shares = blast.wall_shares(x, r, (0.0, 0.0), 1.0, 0.45, 0.55, patch=0.01)
    assert shares.sum() == pytest.approx(2 * math.pi * 1.0 * 0.1, rel=1e-12)
    assert shares[4] == 0.0
    # the symmetric four share equally, to one patch (the angular grid of 629 rays puts 0 degrees off-centre)
    np.testing.assert_allclose(shares[:4], shares.sum() / 4, rtol=1.0 / 100)


def test_zero_pressure_breaks_no_beam(tiny):
    bp = tiny.params.blast._replace(p_max=jnp.zeros_like(tiny.params.blast.p_max))
    params = tiny.params._replace(blast=bp)
    final = tiny.state
    for _ in range(16):  # the run's call length: the program run_blast uses
        final, meas = engine.advance(tiny.model, params, final, blast.CALL_STEPS)
    assert float(meas.broken[-1]) == 0.0
    assert float(final.blast.pressure_work) == 0.0
    # gravity and the bottom's support keep the block near rest: speeds below a mm/s
    assert float(np.abs(np.asarray(final.velocity)).max()) < 1e-3


@pytest.fixture(scope="module")
def tiny_run(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("blast")
    return blast.run_blast(tiny, out_dir=str(out)), out


def test_blast_run_energy_balance_and_outputs(tiny_run, tiny):
    res, out = tiny_run
    s = res.summary
    e = s["energy"]
    assert e["pressure_work_j"] > 0
    assert e["absorbed_boundaries_j"] > 0
    # every sink is book-kept (tests/test_blast_energy.py checks the balance's O(dt^2) convergence): what is
    # left is velocity Verlet's energy error, at most (omega_max dt)^2 / 4 of the energy put in, with
    # omega_max dt = 2 dt / dt_crit = 2 dt_safety; before the contact dissipation and the broken beams'
    # energy were booked it was 48 % of the pressure's work on this block, which this bound rejects
    assert e["contact_dissipated_j"] > 0 and e["beam_broken_j"] > 0
    safety = tiny.dt / tiny.critical_time_step["critical"]
    assert abs(e["closing_error_j"]) < safety**2 * (e["pressure_work_j"] + e["other_work_j"])
    for name in blast.OUTPUTS:
        assert os.path.exists(out / name), name
    with open(out / "fragments.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == blast.FRAGMENT_COLUMNS
    times = sorted({float(r["time_ms"]) for r in rows})
    assert len(times) == 2
    last = [r for r in rows if float(r["time_ms"]) == times[-1]]
    assert sum(float(r["mass_kg"]) for r in last) == pytest.approx(float(np.sum(tiny.mass)), rel=1e-5)
    assert len(last) == s["fragment_count"]
    loaded = json.loads((out / "summary.json").read_text())
    assert loaded["particles"] == tiny.model.spec.n_particles
    assert set(loaded["broken_fraction_per_layer"]) == {"top", "bottom"}


# ---------------------------------------------------------------- per-layer contacts
def test_per_layer_contact_properties_per_particle(tiny):
    cp = tiny.params.contact
    top = tiny.layer_index == 0  # [[layers]] index 0: the top
    assert 0 < top.sum() < len(top)
    for field in ("youngs_modulus", "poisson", "restitution", "friction"):
        value = np.asarray(getattr(cp, field))
        assert value.shape == top.shape, field
        np.testing.assert_array_equal(value[top], TOP_CONTACTS[field])
        np.testing.assert_array_equal(value[~top], BOTTOM_CONTACTS[field])
    # a layer's tag follows the height of its centre (the interface at z = 0.1 m)
    z = np.asarray(tiny.state.position)[:, 2]
    assert np.all(z[top] >= 0.1) and np.all(z[~top] < 0.1)
    # layers that agree give one number (the program of a block of one contact material is unchanged)
    one = blast.load_config(overrides=TINY["overrides"], layers=[{"thickness": 0.2}])
    assert blast.contact_values(one, np.zeros(3, int))["friction"] == 0.5


def test_a_pair_across_the_interface_combines_by_the_hertz_rule(tiny):
    # one sphere of each layer, pressed by delta and sliding: the force from the two particles' own params
    from bpmjax.contacts import hertz

    top = np.nonzero(tiny.layer_index == 0)[0][0]
    bottom = np.nonzero(tiny.layer_index == 1)[0][0]
    cp = hertz.ContactParams(*(jnp.asarray(np.asarray(f)[[top, bottom]]) for f in tiny.params.contact))
    r = np.asarray(tiny.model.topology.radius)[[top, bottom]]
    m = tiny.mass[[top, bottom]]
    t, b = TOP_CONTACTS, BOTTOM_CONTACTS
    e_star = 1.0 / ((1 - t["poisson"] ** 2) / t["youngs_modulus"] + (1 - b["poisson"] ** 2) / b["youngs_modulus"])
    g_star = 1.0 / (2 * (2 - t["poisson"]) * (1 + t["poisson"]) / t["youngs_modulus"]
                    + 2 * (2 - b["poisson"]) * (1 + b["poisson"]) / b["youngs_modulus"])
    r_star, m_star = r[0] * r[1] / r.sum(), m[0] * m[1] / m.sum()
    delta = 1e-4 * r_star
    x = np.array([[0.0, 0.0, 0.0], [r.sum() - delta, 0.0, 0.0]])
    dt = 1e-7
    s_n, s_t = 2 * e_star * math.sqrt(r_star * delta), 8 * g_star * math.sqrt(r_star * delta)
    e_mean = 0.5 * (t["restitution"] + b["restitution"])
    beta = math.log(e_mean) / math.sqrt(math.log(e_mean) ** 2 + math.pi**2)
    gamma_n = -2 * math.sqrt(5 / 6) * beta * math.sqrt(s_n * m_star)
    gamma_t = -2 * math.sqrt(5 / 6) * beta * math.sqrt(s_t * m_star)
    approach = 0.05  # m/s
    for slide in (1e-4, 10.0):  # m/s along y: sticking, then sliding
        v = np.array([[0.0, 0.0, 0.0], [-approach, slide, 0.0]])
        force, _, _, _ = hertz.contact_forces(jnp.asarray([[0, 1]], jnp.int32), jnp.asarray([True]), jnp.asarray(x),
                                              jnp.asarray(v), jnp.zeros((2, 3)), jnp.asarray(r), jnp.asarray(m),
                                              jnp.zeros((1, 3)), cp, dt)
        f = np.asarray(force)[1]
        f_n = 4 / 3 * e_star * math.sqrt(r_star) * delta**1.5 + gamma_n * approach
        assert f[0] == pytest.approx(f_n, rel=1e-10)
        stick = -(s_t * dt + gamma_t) * slide  # the spring's first step xi = v_t dt, and its damping
        mu = 0.5 * (t["friction"] + b["friction"])
        assert f[1] == pytest.approx(stick if abs(stick) < mu * f_n else -mu * f_n, rel=1e-10)
        assert (abs(stick) < mu * f_n) == (slide < 1.0)


def test_contact_time_step_is_the_lightest_spheres(tiny):
    # the Hertz limit of the smallest sphere at the smallest density, with the stiffest E and nu of any layer
    ct = tiny.config["contacts"]
    r = float(np.min(np.asarray(tiny.model.topology.radius)))
    e = max(TOP_CONTACTS["youngs_modulus"], BOTTOM_CONTACTS["youngs_modulus"])
    nu = min(TOP_CONTACTS["poisson"], BOTTOM_CONTACTS["poisson"])

    def limit(rho):
        m_star, r_star, e_star = 0.5 * rho * 4 / 3 * math.pi * r**3, 0.5 * r, e / (2 * (1 - nu**2))
        v = ct["max_speed"]
        delta = (15 * m_star * v**2 / (16 * e_star * math.sqrt(r_star))) ** 0.4
        omega = math.sqrt(2 * e_star * math.sqrt(r_star * delta) / m_star)
        t_h = 2.87 * (m_star**2 / (r_star * e_star**2 * v)) ** 0.2
        return min(2 / omega, t_h / ct["steps_per_contact"])

    lightest = limit(TINY["layers"][0]["density"])
    assert tiny.critical_time_step["contacts"] == pytest.approx(lightest, rel=1e-9)
    assert lightest < limit(2650.0)  # the bottom's heavier spheres would allow a longer step
    assert tiny.dt <= tiny.config["simulation"]["dt_safety"] * tiny.critical_time_step["critical"] * (1 + 1e-12)


# ---------------------------------------------------------------- the crater
def _lattice(n_xy=20, n_z=15, r=0.01, hole=0.03, hole_bottom=0.2):
    """A simple cubic lattice of spheres of radius r touching (spacing 2r) in [-n_xy r, n_xy r]^2 x [0, 2 n_z r],
    less a vertical borehole of radius ``hole`` from the top down to ``hole_bottom``."""
    g = -n_xy * r + r + 2 * r * np.arange(n_xy)
    zs = r + 2 * r * np.arange(n_z)
    x = np.stack(np.meshgrid(g, g, zs, indexing="ij"), -1).reshape(-1, 3)
    in_hole = (np.hypot(x[:, 0], x[:, 1]) - r < hole) & (x[:, 2] > hole_bottom)
    return x[~in_hole], np.full(int((~in_hole).sum()), r)


def test_crater_of_a_cone_removed_from_a_lattice():
    r, top, hole = 0.01, 0.3, 0.03
    x, radii = _lattice(r=r, hole=hole)
    rho, depth_below_top = np.hypot(x[:, 0], x[:, 1]), top - x[:, 2]
    for depth, radius in ((0.1, 0.15), (0.06, 0.09)):
        cone = depth_below_top < depth * (1 - rho / radius)  # a cone of this depth on the axis, radius at the top
        got = blast.crater(x, radii, cone, top, (0.0, 0.0), hole, 0.2)
        assert got["particles"] == int(cone.sum())
        # within a particle size: the lattice's spheres inside the cone reach to its surface to within 2r; its
        # deepest solid point is at the hole's wall (the apex is in the hole): depth (1 - hole / radius)
        at_wall = depth * (1 - hole / radius)
        assert abs(got["depth_m"] - at_wall) < 2 * r and got["depth_m"] <= at_wall + r
        assert abs(got["radius_m"] - radius) < 2 * r and got["radius_m"] <= radius + r
    # lost spheres apart from the hole do not make a crater: a pocket under an intact surface (a camouflet)
    # and a patch of spall at the surface far from the hole
    pocket = np.hypot(x[:, 0] - 0.1, x[:, 1]) + np.abs(x[:, 2] - 0.1) < 0.04
    spall = (np.hypot(x[:, 0] + 0.15, x[:, 1] + 0.15) < 0.03) & (depth_below_top < 0.02)
    assert pocket.sum() > 0 and spall.sum() > 0
    got = blast.crater(x, radii, cone | pocket | spall, top, (0.0, 0.0), hole, 0.2)
    assert got["particles"] == int(cone.sum())
    assert set(got["indices"].tolist()) == set(np.nonzero(cone)[0].tolist())
    nothing = blast.crater(x, radii, pocket | spall, top, (0.0, 0.0), hole, 0.2)
    assert nothing["depth_m"] == 0.0 and nothing["radius_m"] == 0.0 and nothing["particles"] == 0
    # the crushed wall of the charge alone, below an intact collar, is no crater either
    wall = (rho < hole + 3 * r) & (x[:, 2] < 0.2) & (x[:, 2] > 0.12)
    assert blast.crater(x, radii, wall, top, (0.0, 0.0), hole, 0.12)["particles"] == 0


def test_top_surface_particles_of_a_lattice():
    x, radii = _lattice(n_xy=6, n_z=4)
    seen = blast.top_surface_particles(x, radii, 0.08, (0.0, 0.0), 0.0)
    np.testing.assert_array_equal(seen, x[:, 2] == x[:, 2].max())


# ---------------------------------------------------------------- fly speeds
def test_flyrock_plot_with_and_without_flyrock(tmp_path):
    pytest.importorskip("matplotlib")
    rng = np.random.default_rng(0)
    blast.plot_flyrock(str(tmp_path / "some.png"), rng.uniform(5, 60, 40), [(1e-3, rng.uniform(0, 20, 12)),
                                                                           (2e-3, np.zeros(0))])
    blast.plot_flyrock(str(tmp_path / "none.png"), np.zeros(0), [(1e-3, np.zeros(0))])
    for name in ("some.png", "none.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    p = blast.percentiles([1.0, 2.0, 3.0, 4.0, 5.0])
    assert p == {"p10": pytest.approx(1.4), "p50": 3.0, "p90": pytest.approx(4.6)}
    assert blast.percentiles([]) == {"p10": None, "p50": None, "p90": None}


def test_summary_fly_speeds_and_crater_agree_with_the_outputs(tiny_run, tiny):
    res, out = tiny_run
    s = json.loads((out / "summary.json").read_text())
    launch = np.asarray(res.final_state.blast.launch_speed)[np.asarray(res.final_state.blast.frozen)]
    if len(launch):
        assert s["launch_speed_p90_m_per_s"] == pytest.approx(float(np.percentile(launch, 90)))
    else:
        assert s["launch_speed_p50_m_per_s"] is None and s["flyrock_particles"] == 0
    with open(out / "fragments.csv") as fh:
        rows = list(csv.DictReader(fh))
    for entry in s["fragments_at"]:
        speeds = [float(r["speed_m_per_s"]) for r in rows if float(r["time_ms"]) == pytest.approx(entry["time_ms"], rel=1e-5)
                  and r["fragment"] != "0" and r["flyrock_particles"] == "0"]
        assert entry["detached_fragments"] == len(speeds)
        if speeds:
            assert entry["detached_speed_p50_m_per_s"] == pytest.approx(float(np.median(speeds)), rel=1e-5)
    lx, ly, lz = tiny.config["specimen"]["size"]
    assert s["crater_depth_m"] == s["fragments_at"][-1]["crater_depth_m"]
    assert 0.0 <= s["crater_depth_m"] <= lz and 0.0 <= s["crater_radius_m"] <= math.hypot(lx, ly) / 2
    assert "not measured" not in s["units"]


# ---------------------------------------------------------------- fragments
def test_fragments_of_a_hand_made_graph():
    # 7 particles: 0-1-2 a chain (intact), 3-4 broken, 4-5 intact, 6 alone
    pairs = np.array([[0, 1], [1, 2], [3, 4], [4, 5]])
    intact = np.array([True, True, False, True])
    count, labels = blast.fragment_labels(7, pairs, intact)
    assert count == 4
    assert labels[0] == labels[1] == labels[2] == 0  # the largest first
    assert labels[4] == labels[5] == 1
    assert labels[3] == 2 and labels[6] == 3  # singles, by their index
    count, labels = blast.fragment_labels(7, pairs, np.ones(4, bool))
    assert count == 3 and labels[3] == labels[4] == labels[5] == 1


def test_passing_curve_and_x50():
    d = np.array([10.0, 20.0, 40.0])
    m = np.array([1.0, 1.0, 2.0])
    size, passing = blast.passing_curve(d, m)
    np.testing.assert_allclose(passing, [0.25, 0.5, 1.0])
    assert blast.x50(d, m) == pytest.approx(20.0)
    # a Rosin-Rammler sample is fitted back
    xs = np.geomspace(1, 300, 60)  # P(300 mm) = 1 - 3e-10: the sample's mass is all there
    p = 1 - np.exp(-math.log(2) * (xs / 30.0) ** 1.5)
    mass = np.diff(np.concatenate([[0.0], p]))
    rr = blast.rosin_rammler(xs, mass)
    assert rr["x50_mm"] == pytest.approx(30.0, rel=1e-3) and rr["uniformity"] == pytest.approx(1.5, rel=1e-3)


# ---------------------------------------------------------------- bad configs: one clear line each
@pytest.mark.parametrize("text, key, what", [
    ("[borehole]\nradius = -0.05\n", "[borehole] radius", "positive"),
    ("[borehole]\ncenter = [0.35, 0.0]\n", "[borehole] center", "outside the block"),
    ("[borehole]\ncharge_length = 0.5\nstemming = 0.2\n", "[borehole] charge_length", "bottom"),
    ("[pulse]\nb = 0.0\n", "[pulse] b", "must be positive"),
    ("[pulse]\nb = -1e4\n", "[pulse] b", "must be positive"),
    ("[boundaries]\nsides = \"absorbing\"\n", "[boundaries] sides", "non_reflecting"),
    ("[output]\ntimes = [0.002, 0.001]\n", "[output] times", "increasing"),
    ("[[layers]]\nthickness = 0.6\nfriction = -0.1\n", "[layers 0] friction", ">= 0"),
    ("[[layers]]\nthickness = 0.6\nrestitution = 1.5\n", "[layers 0] restitution", "at most 1"),
    ("[[layers]]\nthickness = 0.6\ncontact_poisson = 0.5\n", "[layers 0] contact_poisson", "Poisson"),
    ("[[layers]]\nthickness = 0.3\n[[layers]]\nthickness = 0.3\ncontact_youngs_modulus = 0\n",
     "[layers 1] contact_youngs_modulus", "positive"),
])
def test_bad_config_values_get_one_clear_message(text, key, what):
    with pytest.raises(SceneError) as err:
        blast.load_config(text=text)
    message = str(err.value)
    assert key in message and what in message
    assert "\n" not in message
    assert message.startswith("<config>:")


def test_layers_must_add_up_to_the_block_height():
    with pytest.raises(SceneError, match=r"\[\[layers\]\] thickness: the layers add up to 0.5 m"):
        blast.load_config(text="[[layers]]\nthickness = 0.2\n[[layers]]\nthickness = 0.3\n")


def test_axis_ray_casting_is_the_brute_force_one():
    # the faces' k-d tree ray casting (first_hits_along_axis) against every ray tested on every sphere
    # (first_hits): the same first sphere for every ray, hits and rays through gaps alike, in each direction
    rng = np.random.default_rng(7)
    n = 300  # sparse enough that every projection has gaps
    centres = np.column_stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.0, 0.05, n)])
    radii = rng.uniform(0.004, 0.007, n)
    for axis, sign in ((0, 1), (0, -1), (1, 1), (2, -1)):
        u, v = [k for k in range(3) if k != axis]
        origins = np.zeros((1500, 3))
        origins[:, u] = rng.uniform(centres[:, u].min(), centres[:, u].max(), 1500)
        origins[:, v] = rng.uniform(centres[:, v].min(), centres[:, v].max(), 1500)
        origins[:, axis] = -1.0 if sign > 0 else 1.0
        directions = np.zeros((1500, 3))
        directions[:, axis] = sign
        brute = blast.first_hits(origins, directions, centres, radii)
        fast = blast.first_hits_along_axis(origins, axis, sign, centres, radii)
        np.testing.assert_array_equal(fast, brute)
        # both kinds of ray occur: some pass through gaps (no sphere within its radius of the ray)
        d = np.hypot(centres[None, :, u] - origins[:, None, u], centres[None, :, v] - origins[:, None, v])
        assert 0 < np.sum(~np.any(d < radii[None, :], axis=1)) < 1500
