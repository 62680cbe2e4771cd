"""The native CPU beam kernel (``bpmjax.native``, C++ through XLA FFI) against the pure-JAX closed form.

``beams.loads`` runs the kernel on CPU where it is built and loaded; these tests hold it to the
closed form (``beams._closed_form_loads``) to round-off on random beams (finite and near-zero
rotations, exactly undeformed, half and fully broken ones, every breakage mode, with and without
disorder and twist in the breakage angle), over more beams than one thread's chunk, under ``vmap``,
and through derivatives (the rule stays the reference's).  The fallback tests run whether or not the
kernel is built: ``BPMJAX_NATIVE=0`` and a library that fails to load must give the closed form itself.
The kernel's atan2 is the polynomial of ``beams._atan2`` (the same coefficients; its error against
NumPy is tested in tests/test_beam_loads.py); it computes no sin or cos.
"""
import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax import native
from bpmjax.core import beams
from bpmjax.core.build import build_model, make_params
from helpers import jittered_block
from test_beam_loads import MODES, _rel, block_model, deformed

HERE = os.path.dirname(os.path.abspath(__file__))
needs_kernel = pytest.mark.skipif(not native.available(), reason=f"native kernel not available: {native.unavailable_reason()}")
# measured max |native - closed form| / max |closed form| per output: float64 2e-15 (forces of the
# 27-sphere block, mode "off"), float32 2.2e-6 (torques); the float32 bound is the closed form's own
# against the reference (tests/test_beam_loads.py)
TOL = {"float64": 1e-12, "float32": 3e-5}
ROUND = {"float64": 1e-14, "float32": 1e-6}  # a batched call against single ones: round-off
PARAMS = dict(strain_threshold=1e-2, angle_threshold=0.5, soft_temperature=0.1)


def _both(model, params, position, quaternion, damage, threads=None):
    spec, topo = model.spec, model.topology

    def nat(params, topo, position, quaternion, damage):
        eps_th, ang_th = beams.thresholds(spec, params, topo)
        return native.loads(spec, beams.section(params, topo), eps_th, ang_th, params.soft_temperature, topo,
                            position, quaternion, damage, threads=threads)

    args = (params, topo, position, quaternion, damage)
    out = jax.jit(nat)(*args)
    ref = jax.jit(beams._closed_form_loads, static_argnums=0)(spec, *args)
    return out, ref


def _check(out, ref, tol, what=""):
    for name, a, b in zip(("force", "torque", "damage", "energy"), out, ref):
        assert np.all(np.isfinite(np.asarray(a))), (what, name)
        assert _rel(a, b) <= tol, (what, name, _rel(a, b))


def _truth(model, params, position, quaternion, damage):
    """The closed form of a float32 case evaluated in float64 (its inputs widened, not re-rounded)."""
    wide = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating)
                                  else a, (params, model.topology, position, quaternion, damage))
    return jax.jit(beams._closed_form_loads, static_argnums=0)(dataclasses.replace(model.spec, precision="float64"), *wide)


def _check_float32(model, params, args, out, ref, what=""):
    """float32: the kernel as far from the float64 loads as the float32 closed form is (within 2x, or 1e-6)."""
    truth = _truth(model, params, *args)
    for name, a, b, t in zip(("force", "torque", "damage", "energy"), out, ref, truth):
        assert np.all(np.isfinite(np.asarray(a))), (what, name)
        assert _rel(a, t) <= max(2.0 * _rel(b, t), 1e-6), (what, name, _rel(a, t), _rel(b, t))


@needs_kernel
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("mode", MODES)
def test_native_equals_closed_form(precision, mode):
    model, x = block_model(precision, mode)
    params = make_params(model.spec, **PARAMS)
    for seed in range(3):
        _check(*_both(model, params, *deformed(model, x, seed)), TOL[precision], (precision, mode, seed))


@needs_kernel
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_native_disorder_and_twist_in_angle(precision):
    x, r, pairs = jittered_block(3)
    model = build_model(x, r, pairs, breakage="soft", precision=precision, disorder=True, twist_in_angle=True)
    params = make_params(model.spec, weibull_modulus=3.0, **PARAMS)
    for seed in range(2):
        _check(*_both(model, params, *deformed(model, x, seed)), TOL[precision], seed)


@needs_kernel
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_native_at_rest_is_zero(precision):
    """At rest (every rotation exactly zero: the small-angle and Taylor branches, 0/0 guarded) the kernel
    is finite and loads nothing beyond round-off: within the tolerance of a loaded state's forces."""
    model, x = block_model(precision, "hard")
    params = make_params(model.spec, **PARAMS)
    n, b = len(x), model.spec.n_beams
    dtype = model.spec.dtype
    q = jnp.zeros((n, 4), dtype).at[:, 0].set(1.0)
    out, ref = _both(model, params, jnp.asarray(x, dtype), q, jnp.zeros(b, dtype))
    loaded, _ = _both(model, params, *deformed(model, x, 0))
    for a, r_, scale in zip(out, ref, loaded):
        a, r_ = np.asarray(a), np.asarray(r_)
        assert np.all(np.isfinite(a))
        tol = TOL[precision] * float(np.max(np.abs(np.asarray(scale))))
        assert np.max(np.abs(a)) <= tol and np.max(np.abs(a - r_)) <= tol
    np.testing.assert_array_equal(np.asarray(out[2]), 0.0)


@needs_kernel
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_native_threads_many_beams(precision):
    """More beams than one worker's chunk (4096): 1 and 2 workers, and the pool's size, all equal the closed form."""
    x, r, pairs = jittered_block(12, seed=1)
    model = build_model(x, r, pairs, breakage="straight_through", precision=precision)
    assert model.spec.n_beams > 2 * 4096
    params = make_params(model.spec, **PARAMS)
    args = deformed(model, x, 4, position_scale=5e-6)
    results = {}
    for threads in (1, 2, 0):
        out, ref = _both(model, params, *args, threads=threads)
        if precision == "float64":
            _check(out, ref, TOL[precision], threads)
        else:  # measured: torques 3.3e-5 from the float32 closed form, each 1e-5 from the float64 loads
            _check_float32(model, params, args, out, ref, threads)
        results[threads] = out
    # the damage of a beam does not depend on how the beams were split
    np.testing.assert_array_equal(np.asarray(results[1][2]), np.asarray(results[2][2]))


def _hlo_calls_kernel(model, params, x):
    args = (model.spec, params, model.topology, *deformed(model, x, 0))
    return "bpmjax_beam_loads" in jax.jit(beams.loads, static_argnums=0).lower(*args).as_text()


@needs_kernel
def test_loads_dispatches_to_native():
    model, x = block_model("float64", "hard")
    assert _hlo_calls_kernel(model, make_params(model.spec, **PARAMS), x)
    assert native.isa() in ("avx2", "baseline")


@needs_kernel
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_native_vmap_equals_loop(precision):
    """vmap over configurations (parameters shared) and over a parameter (configuration shared)."""
    model, x = block_model(precision, "soft")
    spec, topo = model.spec, model.topology
    params = make_params(spec, **PARAMS)
    configs = [deformed(model, x, seed) for seed in range(3)]
    stacked = [jnp.stack(c) for c in zip(*configs)]
    f = jax.jit(beams.loads, static_argnums=0)
    batched = jax.jit(jax.vmap(beams.loads, in_axes=(None, None, None, 0, 0, 0)), static_argnums=0)(spec, params, topo,
                                                                                                      *stacked)
    for k, c in enumerate(configs):
        one = f(spec, params, topo, *c)
        ref = jax.jit(beams._closed_form_loads, static_argnums=0)(spec, params, topo, *c)
        for a, b, r_ in zip(batched, one, ref):  # batched and single calls differ in the last bit (the sections)
            assert _rel(a[k], b) <= ROUND[precision] and _rel(b, r_) <= TOL[precision]
    moduli = jnp.asarray([1e9, 1e10, 3e10], spec.dtype)

    def with_modulus(e):
        return beams.loads(spec, params._replace(beam_youngs_modulus=jnp.full_like(params.beam_youngs_modulus, e)), topo,
                           *configs[0])

    batched = jax.jit(jax.vmap(with_modulus))(moduli)
    for k, e in enumerate(moduli):
        for a, b in zip(batched, jax.jit(with_modulus)(e)):
            assert _rel(a[k], b) <= ROUND[precision]


@needs_kernel
@pytest.mark.parametrize("mode", ["straight_through", "off"])
def test_native_gradients_are_the_references(mode):
    """Gradients through ``beams.loads`` (native primal) equal those through ``beams.loads_reference``,
    in positions and in parameters, and under vmap."""
    model, x = block_model("float64", mode)
    spec, topo = model.spec, model.topology
    params = make_params(spec, **PARAMS)
    pos, q, damage = deformed(model, x, 1)
    w = jnp.asarray(np.random.default_rng(0).normal(size=(len(x), 3)))

    def scalar(fn):
        def s(pos, params):
            f, t, d, e = fn(spec, params, topo, pos, q, damage)
            return jnp.sum(w * f) + 1e3 * jnp.sum(w * t) + jnp.sum(d) + 1e2 * e
        return s

    g_nat = jax.jit(jax.grad(scalar(beams.loads), argnums=(0, 1)))(pos, params)
    g_ref = jax.jit(jax.grad(scalar(beams.loads_reference), argnums=(0, 1)))(pos, params)
    for a, b in zip(jax.tree_util.tree_leaves(g_nat), jax.tree_util.tree_leaves(g_ref)):
        assert _rel(a, b) <= 1e-10
    assert _hlo_calls_kernel(model, params, x)
    # jvp: the primal is the kernel's, the tangent the reference's
    v = jnp.asarray(np.random.default_rng(1).normal(size=pos.shape)) * 1e-6
    p_nat, t_nat = jax.jvp(lambda p: beams.loads(spec, params, topo, p, q, damage), (pos,), (v,))
    p_ref, t_ref = jax.jvp(lambda p: beams.loads_reference(spec, params, topo, p, q, damage), (pos,), (v,))
    for a, b in zip(p_nat + t_nat, p_ref + t_ref):
        assert _rel(a, b) <= 1e-10
    # per-example gradients under vmap, against the reference's under vmap (a batched and a single
    # gradient of the reference itself differ by 5e-9 at one of these points: XLA's rounding)
    stacked = jnp.stack([pos, pos + 1e-7, pos - 1e-7])
    gv = jax.jit(jax.vmap(jax.grad(scalar(beams.loads)), in_axes=(0, None)))(stacked, params)
    gr = jax.jit(jax.vmap(jax.grad(scalar(beams.loads_reference)), in_axes=(0, None)))(stacked, params)
    assert _rel(gv, gr) <= 1e-10


_FALLBACK = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, {here!r})
import numpy as np
from bpmjax import native
from bpmjax.core import beams
from bpmjax.core.build import make_params
from test_beam_loads import block_model, deformed, _rel
out = {{"available": native.available(), "why": native.unavailable_reason(), "isa": native.isa()}}
for precision in ("float64", "float32"):
    model, x = block_model(precision, "straight_through")
    params = make_params(model.spec, strain_threshold=1e-2, angle_threshold=0.5, soft_temperature=0.1)
    args = (model.spec, params, model.topology, *deformed(model, x, 2))
    lowered = jax.jit(beams.loads, static_argnums=0).lower(*args)
    got = jax.jit(beams.loads, static_argnums=0)(*args)
    ref = jax.jit(beams._closed_form_loads, static_argnums=0)(*args)
    out[precision] = {{"custom_call": "bpmjax_beam_loads" in lowered.as_text(),
                      "identical": all(bool(np.array_equal(np.asarray(a), np.asarray(b))) for a, b in zip(got, ref)),
                      "rel": max(float(_rel(a, b)) for a, b in zip(got, ref))}}
print("RESULT" + json.dumps(out))
"""


def _run_fallback(env_update):
    env = dict(os.environ, JAX_PLATFORMS="cpu", **env_update)
    proc = subprocess.run([sys.executable, "-c", _FALLBACK.format(here=HERE)], env=env, capture_output=True, text=True,
                          timeout=300, cwd=os.path.dirname(HERE))
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(s for s in proc.stdout.splitlines() if s.startswith("RESULT"))
    return json.loads(line[len("RESULT"):])


@pytest.mark.parametrize("env", [{"BPMJAX_NATIVE": "0"}, {"BPMJAX_NATIVE_LIB": "/nonexistent/_beam_loads.so"}],
                         ids=["disabled", "fails-to-load"])
def test_fallback_is_the_closed_form(env):
    """Without the kernel (turned off, or a library that does not load) ``beams.loads`` is the pure-JAX
    closed form itself: no custom call in the program, identical values.  Runs with or without a build."""
    res = _run_fallback(env)
    assert not res["available"] and res["why"] and res["isa"] is None
    expected = "BPMJAX_NATIVE=0" if "BPMJAX_NATIVE" in env else "failed to load"
    assert expected in res["why"]
    for precision in ("float64", "float32"):
        assert not res[precision]["custom_call"] and res[precision]["identical"]


@needs_kernel
def test_baseline_build_equals_closed_form():
    """The kernel's baseline build (what runs on a CPU without AVX2), forced by BPMJAX_NATIVE_ISA=base."""
    res = _run_fallback({"BPMJAX_NATIVE_ISA": "base"})
    assert res["available"] and res["isa"] == "baseline"
    for precision in ("float64", "float32"):
        assert res[precision]["custom_call"] and res[precision]["rel"] <= TOL[precision]
