"""The optional many-body volumetric term (bpmjax/core/volumetric.py, docs/physics.md "Volumetric term").

U = sum_i 1/2 kappa E_b V_i g_i (J_i - 1)^2, J_i = det B_i / det A_i: its forces are -dU/dx, it is
objective, zero at rest, exact under affine maps (J_i = det F), adds bulk and no first-order shear
stiffness, conserves energy in a run, is finite where a neighbourhood is degenerate, and raises the
Poisson's ratio of a UCS test.  Small systems, compiled once per module.
"""
import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.core import engine, volumetric
from bpmjax.core.build import build_model, make_params
from bpmjax.core.timestep import critical_time_step
from bpmjax.io.config import SceneError
from bpmjax.io.scene import build_scene, parse_scene
from helpers import jittered_block

KAPPA = 0.05
E_B = 1e10


def _rotation(seed=1):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))  # a proper rotation


@pytest.fixture(scope="module", params=["float64", "float32"])
def block(request):
    """A jittered 3 x 3 x 3 block (27 spheres, face diagonals bonded), the term on, breakage off."""
    x, r, pairs = jittered_block(3, seed=3)
    model = build_model(x, r, pairs, breakage="off", volumetric=True, precision=request.param)
    params = make_params(model.spec, beam_youngs_modulus=E_B, volumetric_stiffness=KAPPA)
    dtype = model.spec.dtype
    weight = jnp.ones(model.spec.n_beams, dtype)
    x = np.asarray(x, dtype).astype(np.float64)  # the positions the model's rest state was taken from
    energy = jax.jit(lambda z: volumetric.energy(params, model.topology, z, weight))
    loads = jax.jit(lambda z: volumetric.loads(params, model.topology, z, weight))
    hood = jax.jit(lambda z: volumetric.neighbourhoods(params, model.topology, z, weight))
    return dict(x=x, r=r, model=model, params=params, dtype=dtype, energy=energy, loads=loads, hood=hood,
                volume=4.0 / 3.0 * np.pi * r**3)


def _tol(block, f64, f32):
    return f64 if block["dtype"] == jnp.float64 else f32


# ---------------------------------------------------------------- switched off unless configured
SCENE = """
[simulation]
steps = 10
precision = "float64"
[particles]
positions = [[0.0, 0.0, 0.0], [0.002, 0.0, 0.0], [0.0, 0.002, 0.0], [0.0, 0.0, 0.002], [0.002, 0.002, 0.002]]
radii = [0.001, 0.001, 0.001, 0.001, 0.001]
[beams]
pairs = [[0, 1], [0, 2], [0, 3], [1, 4], [2, 4], [3, 4], [1, 2]]
youngs_modulus = 1e10
breakage = "off"
"""


def _built(extra=""):
    return build_scene(parse_scene("v.toml", SCENE + extra))


def test_off_by_default_and_compiled_only_when_asked():
    """No key, or the key at 0: the spec has no volumetric stage (the step's program is the one of before);
    a positive value switches it on and lands in the parameters."""
    assert parse_scene("v.toml", SCENE).beams["volumetric_stiffness"] == 0.0
    assert parse_scene("v.toml", SCENE + "volumetric_stiffness = 0.0\n").beams["volumetric_stiffness"] == 0.0
    m0, p0, _, _ = _built()
    m2, p2, _, _ = _built("volumetric_stiffness = 0.02\n")
    assert m0.spec.volumetric is False and m0.spec.n_materials == 1
    assert m2.spec.volumetric is True and m2.spec == dataclasses.replace(m0.spec, volumetric=True)
    np.testing.assert_array_equal(np.asarray(p0.volumetric_stiffness), [0.0])
    np.testing.assert_array_equal(np.asarray(p2.volumetric_stiffness), [0.02])
    with pytest.raises(SceneError, match="volumetric_stiffness"):
        parse_scene("v.toml", SCENE + "volumetric_stiffness = -0.1\n")


def test_term_on_with_zero_stiffness_runs_bit_identically_to_off():
    """kappa = 0 with the stage compiled adds exact zeros: a 200-step run is bit-identical to the plain one."""
    x, r, pairs = jittered_block(3, seed=3)
    rng = np.random.default_rng(2)
    v0 = rng.normal(size=x.shape) * 0.5
    runs = []
    for on in (False, True):
        model = build_model(x, r, pairs, breakage="hard", volumetric=on)
        params = make_params(model.spec, dt=2e-7)
        s = engine.init(model, params, x, velocity=v0)
        runs.append(engine.advance(model, params, s, 200))
    (a, ma), (b, mb) = runs
    assert float(a.damage.sum()) > 0  # beams broke on the way: the weights moved too
    for name in ("position", "velocity", "angular_velocity", "damage"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    np.testing.assert_array_equal(np.asarray(ma.beam_energy), np.asarray(mb.beam_energy))


# ---------------------------------------------------------------- energy and forces
def _rest_bounds(block):
    """Energy and force bounds at rest for a round-off |J - 1| of 1e-12 (float64) or 1e-5 (float32): the
    float32 rest chords (L0 n0, stored) and position differences differ by a few ulp, amplified by A^-1."""
    tol = _tol(block, 1e-12, 1e-5)
    energy = 0.5 * KAPPA * E_B * np.sum(block["volume"]) * tol**2
    force = 10 * KAPPA * E_B * np.max(block["volume"]) / 1e-3 * tol  # K V dJ/dx, dJ/dx ~ 1/spacing
    return energy, force


def test_zero_energy_and_force_at_rest(block):
    f, e = block["loads"](jnp.asarray(block["x"], block["dtype"]))
    e_max, f_max = _rest_bounds(block)
    assert abs(float(e)) <= e_max
    assert float(jnp.max(jnp.abs(f))) <= f_max


def test_forces_are_minus_the_energy_gradient(block):
    """Every force component against a central difference of the energy (float64; float32 checks the
    forces against the float64 ones of the same configuration)."""
    rng = np.random.default_rng(0)
    y = block["x"] + rng.normal(size=block["x"].shape) * 2e-5
    f, e = block["loads"](jnp.asarray(y, block["dtype"]))
    assert float(e) > 0
    if block["dtype"] == jnp.float64:
        h = 1e-9
        fd = np.zeros_like(y)
        for k in range(y.size):
            d = np.zeros(y.size)
            d[k] = h
            d = d.reshape(y.shape)
            fd.flat[k] = -(float(block["energy"](y + d)) - float(block["energy"](y - d))) / (2 * h)
        np.testing.assert_allclose(np.asarray(f), fd, rtol=0, atol=1e-7 * np.max(np.abs(fd)))
    else:
        model64 = build_model(block["x"], block["r"], np.stack([np.asarray(block["model"].topology.beam_i),
                              np.asarray(block["model"].topology.beam_j)], 1), breakage="off", volumetric=True)
        p64 = make_params(model64.spec, beam_youngs_modulus=E_B, volumetric_stiffness=KAPPA)
        f64, e64 = jax.jit(volumetric.loads)(p64, model64.topology, jnp.asarray(y), jnp.ones(model64.spec.n_beams))
        np.testing.assert_allclose(float(e), float(e64), rtol=2e-3)
        np.testing.assert_allclose(np.asarray(f, np.float64), np.asarray(f64), rtol=0, atol=2e-3 * np.max(np.abs(f64)))
    # a pure function of the chords: no net force, no net moment
    y32 = np.asarray(jnp.asarray(y, block["dtype"]), np.float64)
    fn = np.asarray(f, np.float64)
    scale = np.max(np.abs(fn))
    assert np.max(np.abs(fn.sum(0))) <= _tol(block, 1e-12, 1e-5) * scale * len(y)
    assert np.max(np.abs(np.cross(y32 - y32.mean(0), fn).sum(0))) <= _tol(block, 1e-12, 1e-5) * scale * 1e-3 * len(y)


def test_rigid_motion_changes_nothing(block):
    """A rigidly rotated and moved specimen: zero energy and force from rest, and a strained one keeps its
    energy with its forces rotated."""
    R = _rotation()
    shift = np.array([0.3e-3, -1e-3, 2e-3])
    x = block["x"]
    f, e = block["loads"](jnp.asarray(x @ R.T + shift, block["dtype"]))
    e_max, f_max = _rest_bounds(block)
    assert abs(float(e)) <= e_max and float(jnp.max(jnp.abs(f))) <= f_max
    y = x + np.random.default_rng(4).normal(size=x.shape) * 2e-5
    f0, e0 = block["loads"](jnp.asarray(y, block["dtype"]))
    f1, e1 = block["loads"](jnp.asarray(y @ R.T + shift, block["dtype"]))
    np.testing.assert_allclose(float(e1), float(e0), rtol=_tol(block, 1e-10, 2e-3))
    scale = float(jnp.max(jnp.abs(f0)))
    np.testing.assert_allclose(np.asarray(f1), np.asarray(f0) @ R.T, rtol=0, atol=_tol(block, 1e-9, 2e-3) * scale)


@pytest.mark.parametrize("kind", ["dilation", "isochoric", "general"])
def test_affine_maps_give_det_f_exactly(block, kind):
    """x = F X (+ c): every gated particle has J = det F, and U = 1/2 kappa E_b (det F - 1)^2 sum g V.
    An isochoric map (det F = 1, shear and stretch) stores nothing: no first-order shear stiffness."""
    e = 2e-3
    F = {"dilation": (1 + e) * np.eye(3),
         "isochoric": np.array([[1.0, 3e-3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1 + e, 1 / (1 + e), 1.0]),
         "general": np.eye(3) + np.random.default_rng(7).normal(size=(3, 3)) * 2e-3}[kind]
    det = np.linalg.det(F)
    y = block["x"] @ F.T + np.array([1e-4, 2e-4, -1e-4])
    hood = block["hood"](jnp.asarray(y, block["dtype"]))
    gate = np.asarray(hood.gate, np.float64)
    assert np.all(gate > 0.99)  # the block's neighbourhoods are all well shaped
    jm1 = np.asarray(hood.j_minus_one, np.float64)
    np.testing.assert_allclose(jm1, det - 1.0, rtol=0, atol=_tol(block, 1e-12, 2e-6))
    expected = 0.5 * KAPPA * E_B * (det - 1.0) ** 2 * np.sum(gate * block["volume"])
    if kind == "isochoric":
        assert float(block["energy"](jnp.asarray(y, block["dtype"]))) <= _tol(block, 1e-20, 1e-7) * (
            0.5 * KAPPA * E_B * e**2 * np.sum(block["volume"]))
    else:
        np.testing.assert_allclose(float(block["energy"](jnp.asarray(y, block["dtype"]))), expected,
                                   rtol=_tol(block, 1e-9, 2e-3))


def test_bulk_stiffness_added_and_no_shear_stiffness():
    """The derived macroscopic effect under affine strain: d^2U/de^2 = 9 kappa E_b sum g_i V_i along a uniform
    dilation x = (1 + e) X (Delta K = kappa E_b sum g V / V), and 0 along an isochoric shear."""
    x, r, pairs = jittered_block(3, seed=3)
    model = build_model(x, r, pairs, breakage="off", volumetric=True)
    params = make_params(model.spec, beam_youngs_modulus=E_B, volumetric_stiffness=KAPPA)
    weight = jnp.ones(model.spec.n_beams)
    X = jnp.asarray(x)
    shear = jnp.asarray([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])

    def along(path):
        return jax.jit(jax.grad(jax.grad(lambda t: volumetric.energy(params, model.topology, path(t), weight))))(0.0)

    k_bulk = along(lambda t: (1.0 + t) * X)
    k_shear = along(lambda t: X + t * X @ shear.T)
    gate = np.asarray(jax.jit(volumetric.neighbourhoods)(params, model.topology, X, weight).gate)
    np.testing.assert_allclose(float(k_bulk), 9 * KAPPA * E_B * np.sum(gate * 4 / 3 * np.pi * r**3), rtol=1e-12)
    assert abs(float(k_shear)) <= 1e-12 * float(k_bulk)


def test_stiffness_scales_with_the_beam_modulus(block):
    """K_v = kappa E_b: the calibration's similarity E_b -> lambda E_b scales the term's energy and forces by lambda."""
    y = jnp.asarray(block["x"] + np.random.default_rng(5).normal(size=block["x"].shape) * 2e-5, block["dtype"])
    p2 = block["params"]._replace(beam_youngs_modulus=block["params"].beam_youngs_modulus * 3.0)
    w = jnp.ones(block["model"].spec.n_beams, block["dtype"])
    f1, e1 = block["loads"](y)
    f2, e2 = jax.jit(volumetric.loads)(p2, block["model"].topology, y, w)
    np.testing.assert_allclose(float(e2), 3.0 * float(e1), rtol=_tol(block, 1e-14, 1e-6))
    np.testing.assert_allclose(np.asarray(f2), 3.0 * np.asarray(f1), rtol=_tol(block, 1e-13, 1e-5),
                               atol=_tol(block, 1e-12, 1e-5) * float(jnp.max(jnp.abs(f2))))


# ---------------------------------------------------------------- degenerate neighbourhoods, damage
def test_degenerate_neighbourhoods_are_finite_and_contribute_nothing():
    """An isolated sphere, one with a single beam, a collinear chain and a planar star: zero energy, and finite
    gradients with respect to positions, weights and parameters (jax.grad), even strained."""
    x = np.array([[0, 0, 0], [2, 0, 0], [4, 0, 0], [6, 0, 0],  # chain 0-1-2-3
                  [0, 10, 0], [2, 10, 0], [0, 12, 0], [-2, 10, 0], [0, 8, 0],  # planar star around 4
                  [10, 10, 10],  # isolated
                  [20, 0, 0], [22, 0, 0]], float) * 1e-3  # a single beam
    pairs = [[0, 1], [1, 2], [2, 3], [4, 5], [4, 6], [4, 7], [4, 8], [10, 11]]
    model = build_model(x, np.full(len(x), 1e-3), pairs, breakage="off", volumetric=True)
    params = make_params(model.spec, beam_youngs_modulus=E_B, volumetric_stiffness=KAPPA)
    topo = model.topology
    y = jnp.asarray(x + np.random.default_rng(3).normal(size=x.shape) * 5e-5)
    w = jnp.ones(model.spec.n_beams)
    hood = jax.jit(volumetric.neighbourhoods)(params, topo, y, w)
    np.testing.assert_array_equal(np.asarray(hood.gate), 0.0)
    np.testing.assert_array_equal(np.asarray(hood.energy), 0.0)
    gx, gp, gw = jax.jit(jax.grad(volumetric.energy, argnums=(2, 0, 3)))(params, topo, y, w)
    for leaf in [gx, gw] + jax.tree_util.tree_leaves(gp):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_array_equal(np.asarray(gx), 0.0)


def test_a_breaking_beam_fades_the_term_out_smoothly():
    """A sphere with exactly three non-coplanar neighbours: as the soft damage of one beam goes 0 -> 1 its
    energy goes continuously to 0 (the gate closes before A becomes singular), with finite derivatives
    with respect to the weight all the way (at the gate's edges too)."""
    x = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0.3, 0.2, 2]], float) * 1e-3
    model = build_model(x, np.full(4, 1e-3), [[0, 1], [0, 2], [0, 3]], breakage="off", volumetric=True)
    params = make_params(model.spec, beam_youngs_modulus=E_B, volumetric_stiffness=KAPPA)
    y = jnp.asarray(x @ (1.001 * np.eye(3)).T)

    def hood(w3):
        return volumetric.neighbourhoods(params, model.topology, y, jnp.stack([1.0, 1.0, w3]))

    ws = np.linspace(1.0, 0.0, 4001)
    e, d, r = (np.asarray(a) for a in jax.jit(jax.vmap(lambda w: (
        hood(w).energy[0], jax.grad(lambda v: hood(v).energy[0])(w), hood(w).shape[0])))(jnp.asarray(ws)))
    assert e[0] > 0 and e[-1] == 0.0 and np.all(np.isfinite(d))
    # no jump: every step of the energy is within what its (finite) derivative allows
    assert np.max(np.abs(np.diff(e))) <= 1.05 * np.max(np.abs(d)) * (ws[0] - ws[1])
    # the gate closes at r = GATE_LOW, before det A = 0 (w = 0)
    closed = ws[r <= volumetric.GATE_LOW]
    assert closed.size and closed.max() > 0.0
    assert np.all(e[r <= volumetric.GATE_LOW] == 0.0)


# ---------------------------------------------------------------- in the engine
def test_energy_is_conserved_and_the_time_step_accounts_for_the_term():
    """An undamped run of the block with the term on: the measured total energy (kinetic + beams + the term)
    is conserved with a drift that shrinks as dt^2; the term stores a real share of it; the critical step with
    the term is shorter than without, and the step estimate is still stable."""
    x, r, pairs = jittered_block(3, seed=3)
    kappa = 0.5  # a stiff term: its modes set the critical step
    model = build_model(x, r, pairs, breakage="off", volumetric=True)
    params = make_params(model.spec, dt=1.0, volumetric_stiffness=kappa)
    rng = np.random.default_rng(5)
    s0 = engine.init(model, params, x, velocity=rng.normal(size=x.shape) * 0.1)
    crit = critical_time_step(model, params, s0)["critical"]
    plain = build_model(x, r, pairs, breakage="off")
    p_plain = make_params(plain.spec, dt=1.0)
    crit_plain = critical_time_step(plain, p_plain, engine.init(plain, p_plain, x))["critical"]
    assert crit < 0.9 * crit_plain, (crit, crit_plain)
    n = 1000  # every run below is made of 1000-step chunks: one compiled program
    drifts = []
    for f, chunks in ((0.2, 2), (0.1, 4)):  # the same 400 critical steps of time
        p = params._replace(dt=jnp.asarray(f * crit))
        s, totals = s0, []
        for _ in range(chunks):
            s, meas = engine.advance(model, p, s, n)
            totals.append(np.asarray(meas.kinetic + meas.beam_energy))
        total = np.concatenate(totals)
        drifts.append(np.max(np.abs(total - total[0])) / total[0])
    final = s
    e_vol = float(volumetric.energy(params, model.topology, final.position, jnp.ones(model.spec.n_beams)))
    e_all = float(engine.energies(model, params, final)["beam"])
    assert e_vol > 0.1 * e_all, (e_vol, e_all)  # the term carries a real share of the stored energy
    assert drifts[0] < 0.05 and 3.0 < drifts[0] / drifts[1] < 5.0, drifts
    # stable just below the estimate
    p = params._replace(dt=jnp.asarray(0.98 * crit))
    _, meas = engine.advance(model, p, s0, n)
    total = np.asarray(meas.kinetic + meas.beam_energy)
    assert np.max(total[-250:]) < 1.5 * np.max(total[:250])


# ---------------------------------------------------------------- Poisson's ratio of a UCS test
def test_poisson_ratio_rises_with_the_term_in_a_ucs_test():
    """An elastic UCS run (breakage off) of a small cylinder, quasi-static by the scene's own check: nu and E
    go up with kappa.  One compiled program: the reference run is the same setup with kappa set to 0."""
    from bpmjax.packing.specimen import pack
    from bpmjax.scenes.ucs import build_ucs, load_config, run_ucs

    specimen = pack("cylinder", diameter=0.01, height=0.02, r_min=0.8e-3, r_max=1.1e-3, seed=3, gap_tolerance=0.2,
                    refill=False)
    kappa = 0.03
    cfg = load_config(overrides={
        "beams": {"breakage": "off", "volumetric_stiffness": kappa},
        "platens": {"speed": 0.1},
        "simulation": {"precision": "float32", "curve_every": 20, "output_every": 2000},
        "loading": {"strain_limit": 0.002},
    })
    setup = build_ucs(cfg, specimen=specimen)
    assert setup.model.spec.volumetric
    out = {}
    for k in (0.0, kappa):
        s = setup.with_params(setup.params._replace(volumetric_stiffness=setup.params.volumetric_stiffness * 0 + k))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = run_ucs(s)
        eps, lat, sig = (res.curve[c] for c in ("axial_strain", "lateral_strain", "axial_stress_MPa"))
        sel = eps > 0.2 * eps[-1]
        out[k] = dict(n=specimen.n_spheres, nu=-np.polyfit(eps[sel], lat[sel], 1)[0], E=np.polyfit(eps[sel], sig[sel], 1)[0],
                      qs=res.summary["quasi_static_error"], ok=res.summary["quasi_static"])
    assert out[0.0]["ok"] and out[kappa]["ok"], out
    assert out[kappa]["nu"] > out[0.0]["nu"] + 0.02, out
    assert out[kappa]["E"] > out[0.0]["E"], out
