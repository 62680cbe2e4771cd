# The blast scene's non-reflecting boundary (Lysmer-Kuhlemeyer dashpots, docs/blast.md "Boundaries"), measured:
# a plane compressional pulse runs down a packed, bonded bar and leaves through its bottom face.  A gauge slice
# half-way down records the mass-weighted mean axial velocity v(t) of its spheres: the coherent (plane-wave) part
# of the motion.  In one medium the energy flux of a travelling wave is Z A v^2, so the reflected fraction is
# int v^2 over the reflected pulse's passage / int v^2 over the incident one's.  The coherent pulse also loses
# energy on the way to the bottom and back (scattering into an incoherent coda in the random network: the energy
# still in the bar once the pulse has left is mostly this coda, spread along the bar), so the dashpot cases are
# also given as a fraction of what a free end (|r| = 1) returns to the same gauge.  The same bar with the bottom
# held ("fixed") or with nothing on it ("free") keeps all the energy and returns most of it to the gauge.
#
# The bar is a blast block (``blast.build_blast``, float64, gravity off, free sides) whose bottom is
# "non_reflecting": its dashpot matrices are the scene's own.  One model is compiled for the module; the cases
# differ in traced numbers only:
#   * "affine": the scene's matrices as built (c_p, c_s the affine estimate, ``blast.wave_speeds``);
#   * "measured": the same matrices times c_measured / c_p (the wave speed of this bar measured in the free case);
#   * "free": the matrices zeroed (what a "free" bottom builds with gravity off: nothing applied);
#   * "fixed": the bottom face's particles frozen from t = 0 (``BlastState.frozen``: they stand still, as the
#     scene's fixed group holds them).
# The pulse is the blast pressure law's table form on the top face: the borehole axis is put 10 km above the bar
# and horizontal, so that n_i, the unit vector from the axis to a top particle, is -z to 1e-6; the shares are the
# top face's (``blast.face_shares`` of the bar turned upside down).  P(t) = P0 sin^2(pi t / T) for 0 < t < T.
#
# What to expect (derived here, not taken from a run).  A bar of impedance Z1 = rho_b c A ending on a dashpot of
# Z2 = rho_b c_d A reflects R = ((Z1 - Z2) / (Z1 + Z2))^2 = ((c - c_d) / (c + c_d))^2 of a long wave's energy.  The
# network is discrete: a chain of masses m, springs k and spacing a ending on the dashpot sqrt(k m) (its long-wave
# impedance, which is rho_b c A) reflects |r| = tan(kappa a / 4) at wavenumber kappa (u_n = e^{-i kappa n} +
# r e^{i kappa n} in k (u_1 - u_0) = -c_d du_0/dt, with omega sqrt(m/k) = 2 sin(kappa/2)).  Over the pulse's
# spectrum, with tan x ~ x and kappa = omega / c, the energy-weighted mean of (omega a / 4c)^2 is (a / 4c)^2
# <omega^2>, and for sin^2(pi t/T) <omega^2> = int f'^2 / int f^2 = (pi/T)^2 (T/2) / (3T/8) = (4/3) (pi/T)^2:
# R_discrete = (4/3) (pi a / (4 c T))^2.  The bound asserted is R_impedance + R_discrete plus an allowance for
# what neither model has (the bar's free sides and lateral motion, the uneven bottom layer of a packing, the
# dashpots on the outermost spheres only), ALLOWANCE below.
import math

import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.core import engine
from bpmjax.packing.sdf import Box
from bpmjax.packing.specimen import pack
from bpmjax.scenes import blast

WIDTH, R_MIN, R_MAX = 0.03, 0.0035, 0.0045  # m: about 3.5 mean diameters across
WAVELENGTH_D = 16.0  # the pulse's length c_affine T in mean sphere diameters (12 at the measured speed)
LENGTH_WAVELENGTHS = 2.0  # the bar's length in pulse lengths (of the affine speed; the measured one is slower)
P0 = 1.0e6  # Pa: strains about 1e-5, far below breakage
CALL = 4  # steps per jitted call (velocities sampled every call)
GAUGE = 0.5  # the gauge slice's height, in bar lengths (one mean diameter either side)
ALLOWANCE = 0.03  # the effects neither closed form holds (see the header)
SLOWEST = 0.6  # the free run is long enough for a network down to this fraction of the affine speed


def _bar_config(length):
    return blast.load_config(overrides={
        "specimen": {"size": [WIDTH, WIDTH, length], "r_min": R_MIN, "r_max": R_MAX},
        # the scene needs a borehole: a 0.1 mm one in a corner, empty (no sphere centre lies that close to an edge)
        "borehole": {"center": [0.5 * WIDTH - 2e-4, 0.5 * WIDTH - 2e-4], "radius": 1e-4, "stemming": 0.01,
                     "charge_length": 0.01},
        "pulse": {"table": [[0.0, 0.0], [1.0, 0.0]]},  # replaced below (traced numbers)
        "boundaries": {"sides": "free", "bottom": "non_reflecting"},
        "simulation": {"precision": "float64", "gravity": [0.0, 0.0, 0.0], "dt_safety": 0.8},
    }, layers=[{"name": "bar", "thickness": length}])


@pytest.fixture(scope="module")
def bar():
    d_mean = R_MIN + R_MAX  # float64: tests/conftest.py enables it
    length0 = LENGTH_WAVELENGTHS * WAVELENGTH_D * d_mean
    spec = pack(Box((WIDTH, WIDTH, length0)), r_min=R_MIN, r_max=R_MAX, seed=0, gap_tolerance=0.2)
    cfg = _bar_config(length0)
    setup = blast.build_blast(cfg, specimen=spec)
    c_affine, _ = setup.wave_speeds[0]
    x = np.asarray(spec.positions)
    r = np.asarray(spec.radii)
    top = blast.face_shares(x * np.array([1.0, 1.0, -1.0]) + np.array([0.0, 0.0, length0]), r, cfg["specimen"]["size"])["z-"]
    bottom = setup.faces["z-"] > 0
    gauge_height = GAUGE * length0
    gauge = np.abs(x[:, 2] - gauge_height) < d_mean
    return dict(setup=setup, length=length0, x=x, top=top, bottom=bottom, mass=setup.mass, c_affine=c_affine,
                d_mean=d_mean, matrix=np.asarray(setup.params.blast.dashpot_matrix), gauge=gauge,
                gauge_height=gauge_height)


def _run(bar, scale, freeze_bottom, duration, t_end):
    """Drive the top with the sin^2 pulse of ``duration`` s and run to ``t_end`` s: per step the time, the energy in
    the bar (kinetic + beams + contacts, J) and the external work (J); per call the mass-weighted mean axial
    velocity of the gauge slice (m/s) and the kinetic-energy centroid height (m)."""
    s = bar["setup"]
    tt = np.linspace(0.0, duration, 65)
    bp = s.params.blast._replace(
        wall_area=jnp.asarray(bar["top"]), axis_point=jnp.asarray([0.0, 0.0, 1.0e4]),
        axis_direction=jnp.asarray([1.0, 0.0, 0.0]), table_time=jnp.asarray(tt),
        table_pressure=jnp.asarray(P0 * np.sin(np.pi * tt / duration) ** 2),
        dashpot_matrix=jnp.asarray(bar["matrix"] * scale))
    params = s.params._replace(blast=bp)
    state = s.state
    if freeze_bottom:
        state = state._replace(blast=state.blast._replace(frozen=jnp.asarray(bar["bottom"])))
    t, e, w, tc, zc, vg = [], [], [], [], [], []
    z, m, gauge = bar["x"][:, 2], bar["mass"], bar["gauge"]
    for _ in range(int(math.ceil(t_end / s.dt / CALL))):
        state, meas = engine.advance(s.model, params, state, CALL)
        t.append(np.asarray(meas.time))
        e.append(np.asarray(meas.kinetic) + np.asarray(meas.beam_energy) + np.asarray(meas.contact_energy))
        w.append(np.asarray(meas.external_work))
        v = np.asarray(state.velocity)
        k = m * np.sum(v**2, axis=1)
        tc.append(float(state.time))
        zc.append(float(np.sum(k * z) / max(np.sum(k), 1e-300)))
        vg.append(float(np.sum(m[gauge] * v[gauge, 2]) / np.sum(m[gauge])))
    assert int(state.error) == 0
    return dict(t=np.concatenate(t), e=np.concatenate(e), work=np.concatenate(w), tc=np.asarray(tc),
                zc=np.asarray(zc), vg=np.asarray(vg), absorbed=float(state.blast.absorbed))


def _flux(run, t0, t1):
    """int v_gauge^2 dt over [t0, t1] (m^2/s): the gauge section's energy flux up to the factor Z A."""
    sel = (run["tc"] >= t0) & (run["tc"] <= t1)
    return float(np.sum(run["vg"][sel] ** 2) * (run["tc"][1] - run["tc"][0]))


@pytest.fixture(scope="module")
def measured(bar):
    """The four cases, the measured speed and the reflected fractions."""
    length, d, h = bar["length"], bar["d_mean"], bar["gauge_height"]
    duration = WAVELENGTH_D * d / bar["c_affine"]
    # free first: the speed from the kinetic-energy centroid while the whole pulse is inside the bar, before it
    # reaches the bottom (the centroid is at L - c (t - T/2) there)
    free = _run(bar, 0.0, False, duration, 1.5 * length / (SLOWEST * bar["c_affine"]) + 1.5 * duration)
    c = bar["c_affine"]  # a first guess to bound the window, refined once
    for _ in range(2):
        window = (free["tc"] > 1.1 * duration) & (free["tc"] < length / c - 0.1 * duration)
        c = -np.polyfit(free["tc"][window], free["zc"][window], 1)[0]
    assert c > SLOWEST * bar["c_affine"]  # the free run was long enough
    # the gauge at height h sees the incident pulse from (L - h)/c to (L - h)/c + T and the reflected one from
    # (L + h)/c on: windows from 0.3 T before to 1.5 T after (the dispersed pulse is longer than T)
    incident = ((length - h) / c - 0.3 * duration, (length - h) / c + 1.5 * duration)
    reflected = ((length + h) / c - 0.3 * duration, (length + h) / c + 1.5 * duration)
    assert incident[1] < reflected[0]
    out = {"c_measured": c, "duration": duration, "free": free, "windows": (incident, reflected),
           "t_left": length / c + 2.0 * duration}
    for name, scale, freeze in (("affine", 1.0, False), ("measured", c / bar["c_affine"], False), ("fixed", 0.0, True)):
        out[name] = _run(bar, scale, freeze, duration, reflected[1] * 1.01)
    for name in ("free", "affine", "measured", "fixed"):
        run = out[name]
        assert run["tc"][-1] >= reflected[1]
        run["incident"] = float(np.interp(1.2 * duration, run["t"], run["e"]))
        run["reflected_fraction"] = _flux(run, *reflected) / _flux(run, *incident)
        # the energy still in the bar once the pulse has passed the bottom (reflection and the incoherent coda
        # the pulse left behind on its way down)
        run["energy_left_fraction"] = float(np.interp(out["t_left"], run["t"], run["e"]) / run["incident"])
    for name in ("affine", "measured", "fixed"):
        out[name]["reflected_fraction_of_free"] = out[name]["reflected_fraction"] / free["reflected_fraction"]
    print(f"bar: {bar['setup'].model.spec.n_particles} spheres, {length:.3f} m, c affine {bar['c_affine']:.0f} m/s, "
          f"measured {c:.0f} m/s; reflected fractions at the gauge (of the free end's): " + ", ".join(
              f"{k} {out[k]['reflected_fraction']:.4f} ({out[k]['reflected_fraction'] / free['reflected_fraction']:.4f})"
              for k in ("affine", "measured", "free", "fixed")) + "; energy left in the bar: " + ", ".join(
              f"{k} {out[k]['energy_left_fraction']:.3f}" for k in ("affine", "measured", "free", "fixed")))
    return out


def test_dashpot_matrices_are_rho_b_c_area_on_the_bottom_face(bar):
    s = bar["setup"]
    c_p, c_s = s.wave_speeds[0]
    rho_b = s.solid_fraction * s.config.layers[0]["density"]
    m = bar["matrix"]
    area = WIDTH * WIDTH
    # sum over the bottom particles of rho_b c A_i (face shares add up to the face's area)
    assert np.sum(m[:, 2, 2]) == pytest.approx(rho_b * c_p * area, rel=1e-12)
    assert np.sum(m[:, 0, 0]) == pytest.approx(rho_b * c_s * area, rel=1e-12)
    assert np.all(m[~bar["bottom"]] == 0.0)  # free sides, free top: nothing else


def test_incident_energy_is_the_pressure_work(measured):
    # before the front reaches the bottom nothing leaves the bar: the energy in it is the work the pressure did
    # (velocity Verlet's energy error is O(dt^2); at dt_safety 0.8 the sharp onset of the load at the top layer
    # gives a few 0.1 %)
    for name in ("free", "affine", "measured", "fixed"):
        run = measured[name]
        work = np.interp(1.2 * measured["duration"], run["t"], run["work"])
        assert run["incident"] == pytest.approx(work, rel=1e-2), name


def test_incident_energy_matches_the_impedance_of_the_measured_speed(bar, measured):
    # a stress P(t) pushed into a bar of impedance rho_b c A carries P^2 A / (rho_b c) per unit time; over the
    # sin^2 pulse int sin^4 = 3T/8.  With the measured c; 15 %: the top layer is not a flat face
    s = bar["setup"]
    rho_b = s.solid_fraction * s.config.layers[0]["density"]
    expected = P0**2 * WIDTH**2 / (rho_b * measured["c_measured"]) * 3.0 * measured["duration"] / 8.0
    assert measured["free"]["incident"] == pytest.approx(expected, rel=0.15)


def test_measured_wave_speed_is_below_the_affine_estimate(bar, measured):
    c, c_aff = measured["c_measured"], bar["c_affine"]
    # affine theory overestimates the network's modulus; the bar's free sides lower it again (bar speed)
    assert 0.5 * c_aff < c < c_aff


def test_fixed_and_free_bottoms_reflect_nearly_all(measured):
    # nothing leaves the bar, and the pulse comes back: at the gauge less than all of it, because the coherent pulse
    # loses energy to the incoherent coda (scattering in the random network) on its way from the gauge to the
    # bottom and back (the energy-left fractions of the dashpot cases show how much coda a pulse leaves behind)
    for name in ("fixed", "free"):
        run = measured[name]
        assert run["energy_left_fraction"] > 0.99, (name, run["energy_left_fraction"])
        assert run["reflected_fraction"] > 0.5, (name, run["reflected_fraction"])
        for dashpot in ("affine", "measured"):
            assert run["reflected_fraction"] > 30.0 * measured[dashpot]["reflected_fraction"], (name, dashpot)


def test_non_reflecting_bottom_reflects_little(bar, measured):
    c, c_aff = measured["c_measured"], bar["c_affine"]
    a = bar["d_mean"]
    r_discrete = 4.0 / 3.0 * (math.pi * a / (4.0 * c * measured["duration"])) ** 2
    for name, c_dash in (("affine", c_aff), ("measured", c)):
        r_imp = ((c - c_dash) / (c + c_dash)) ** 2
        run = measured[name]
        got = run["reflected_fraction_of_free"]  # the gauge's reflected flux over a free end's (|r| = 1) one
        print(f"{name}: reflected {got:.4f} of a free end's, impedance {r_imp:.4f}, discrete {r_discrete:.4f}, c "
              f"{c:.0f} / {c_dash:.0f} m/s; energy left in the bar {run['energy_left_fraction']:.3f}")
        assert got < r_imp + r_discrete + ALLOWANCE, name
        # what left the bar is in BlastState.absorbed (up to the time integration's error, as above)
        assert run["absorbed"] == pytest.approx(run["work"][-1] - run["e"][-1], rel=1e-2, abs=1e-2 * run["work"][-1])
        assert run["energy_left_fraction"] < 0.5  # most of the pulse's energy left through the bottom
