"""The closed-form beam loads as a native CPU kernel (C++, XLA FFI), with the pure-JAX fallback.

``beam_loads.cc`` is built at install into ``_beam_loads*.so`` beside this file (setup.py, an
optional extension: an install without a C++ compiler succeeds and has no kernel).  ``available()``
loads it on first use and registers its two handlers (float32, float64) with XLA for the CPU
platform; it answers False, and ``beams.loads`` keeps the pure-JAX closed form, when the library is
missing or fails to load, or when ``BPMJAX_NATIVE=0`` is set.  The kernel is only ever the primal of
``beams.loads``: its derivatives stay those of ``beams.loads_reference`` (``jax.custom_jvp``).
"""
from __future__ import annotations

import ctypes
import functools
import glob
import os

import jax
import jax.numpy as jnp
import numpy as np

_TARGETS = {jnp.dtype(jnp.float32): "bpmjax_beam_loads_f32", jnp.dtype(jnp.float64): "bpmjax_beam_loads_f64"}
_MODES = {"off": 0, "hard": 1, "soft": 2, "straight_through": 3}
_state: dict = {}


def library_path():
    """The built kernel's path, or None (``BPMJAX_NATIVE_LIB`` names another build)."""
    path = os.environ.get("BPMJAX_NATIVE_LIB")
    if path:
        return path
    here = os.path.dirname(os.path.abspath(__file__))
    found = sorted(glob.glob(os.path.join(here, "_beam_loads*.so")) + glob.glob(os.path.join(here, "_beam_loads*.pyd")))
    return found[0] if found else None


def _load():
    if os.environ.get("BPMJAX_NATIVE", "1") == "0":
        return "disabled by BPMJAX_NATIVE=0"
    path = library_path()
    if path is None:
        return "not built (no _beam_loads library beside bpmjax/native/__init__.py)"
    try:
        lib = ctypes.cdll.LoadLibrary(path)
        for symbol, name in (("BpmjaxBeamLoadsF32", _TARGETS[jnp.dtype(jnp.float32)]),
                             ("BpmjaxBeamLoadsF64", _TARGETS[jnp.dtype(jnp.float64)])):
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    except (OSError, AttributeError, RuntimeError, ValueError) as err:
        return f"failed to load {path}: {err}"
    _state["lib"] = lib
    return None


def available() -> bool:
    """Whether the native kernel is loaded and registered (loads it on first call)."""
    if "why" not in _state:
        _state["why"] = _load()
    return _state["why"] is None


def unavailable_reason():
    """None when the kernel is available, else why not."""
    available()
    return _state["why"]


def supports(dtype) -> bool:
    """Whether the kernel is available for arrays of this dtype (float32, float64)."""
    return jnp.dtype(dtype) in _TARGETS and available()


def loads(spec, sec, eps_th, ang_th, soft_temperature, topo, position, quaternion, damage, threads=None):
    """``beams._closed_form_loads`` by the native kernel (its values only: no derivative rule of its own).

    ``sec``: ``beams.section``; ``eps_th``, ``ang_th``: ``beams.thresholds`` (scalars or (B,)).
    Returns (force (N, 3), torque (N, 3), damage (B,), energy ()).  ``threads``: workers at most
    (the calling thread and threads - 1 tasks on XLA's intra-op pool); None: ``BPMJAX_NATIVE_THREADS``,
    else 0, the pool's size.  Under ``vmap`` every member runs in one call, one after the other.
    """
    if not available():
        raise RuntimeError(f"the native beam kernel is not available: {unavailable_reason()}")
    if threads is None:
        threads = int(os.environ.get("BPMJAX_NATIVE_THREADS", "0"))
    dtype = position.dtype
    n, b = position.shape[0], topo.beam_i.shape[0]
    shapes = (jax.ShapeDtypeStruct((n, 3), dtype), jax.ShapeDtypeStruct((n, 3), dtype),
              jax.ShapeDtypeStruct((b,), dtype), jax.ShapeDtypeStruct((), dtype))
    call = jax.ffi.ffi_call(_TARGETS[jnp.dtype(dtype)], shapes, vmap_method="expand_dims")
    as_float = functools.partial(jnp.asarray, dtype=dtype)
    ops = (position, quaternion, damage, jnp.asarray(topo.beam_i, jnp.int32), jnp.asarray(topo.beam_j, jnp.int32),
           as_float(topo.beam_axis_i), as_float(topo.beam_axis_j), as_float(topo.beam_perp_i), as_float(topo.beam_perp_j),
           as_float(topo.beam_length0), as_float(sec.axial), as_float(sec.bending), as_float(sec.torsion),
           jnp.broadcast_to(as_float(eps_th), (b,)), jnp.broadcast_to(as_float(ang_th), (b,)), as_float(soft_temperature))
    return tuple(call(*ops, mode=np.int32(_MODES[spec.breakage]), twist_in_angle=bool(spec.twist_in_angle),
                      threads=np.int64(threads)))


def isa():
    """The instruction set the kernel runs on ("avx2" or "baseline"), or None when it is not available."""
    if not available():
        return None
    return "avx2" if _state["lib"].BpmjaxBeamLoadsIsa() == 1 else "baseline"
