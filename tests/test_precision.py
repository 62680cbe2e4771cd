"""float32 models stay float32 under jax_enable_x64 (the CLIs always turn it on), and the
automatic time step is deterministic (Lanczos from a fixed start vector)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.core import engine
from bpmjax.core.timestep import choose_time_step, critical_time_step
from bpmjax.packing.specimen import pack
from bpmjax.scenes.ucs import build_ucs, load_config


@pytest.fixture(scope="module")
def setup32():
    assert jax.config.jax_enable_x64  # conftest: the suite runs as the CLIs do
    specimen = pack("cylinder", diameter=0.006, height=0.012, r_min=0.001, r_max=0.0014, seed=0)
    # damping on: its constants are mixed into the loads too
    cfg = load_config(overrides={"simulation": {"precision": "float32"}, "damping": {"local": 0.2, "viscous": 10.0}})
    return build_ucs(cfg, specimen=specimen)


def _not_float32(tree, name):
    """Paths of the floating leaves of ``tree`` whose dtype is not float32."""
    out = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        dtype = np.asarray(leaf).dtype if not hasattr(leaf, "dtype") else leaf.dtype
        if jnp.issubdtype(dtype, jnp.floating) and dtype != jnp.float32:
            out.append(f"{name}{jax.tree_util.keystr(path)}: {dtype}")
    return out


def _strong_float64(jaxpr):
    """Equations (sub-jaxprs included) with a float64 output that is not a weakly typed Python scalar."""
    found = []
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            if getattr(v.aval, "dtype", None) == jnp.float64 and not getattr(v.aval, "weak_type", False):
                found.append(str(eqn)[:200])
        for p in eqn.params.values():
            for sub in p if isinstance(p, (list, tuple)) else [p]:
                if hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
                    found += _strong_float64(sub.jaxpr)
                elif hasattr(sub, "eqns"):
                    found += _strong_float64(sub)
    return found


def test_float32_model_stays_float32_under_x64(setup32):
    s = setup32
    assert s.model.spec.precision == "float32"
    bad = _not_float32(s.params, "params") + _not_float32(s.model.topology, "topology") + _not_float32(s.state, "state")
    assert not bad, bad
    state, meas = engine.advance(s.model, s.params, s.state, 4)
    bad = _not_float32(state, "state") + _not_float32(meas, "measure")
    assert not bad, bad
    assert np.all(np.isfinite(np.asarray(state.position))) and int(state.error) == 0
    # nothing inside the step is promoted either (a float64 constant cast back would cost speed)
    jaxpr = jax.make_jaxpr(lambda p, x: engine.step(s.model, p, x))(s.params, s.state)
    promoted = _strong_float64(jaxpr.jaxpr)
    assert not promoted, promoted[:5]


def test_critical_time_step_is_deterministic(setup32):
    s = setup32
    first = critical_time_step(s.model, s.params, s.state)
    second = critical_time_step(s.model, s.params, s.state)
    assert first == second  # exactly, not approximately: the start vector is fixed
    assert all(type(v) is float for v in first.values())  # no numpy float64 to promote float32 arrays
    dt, _ = choose_time_step(s.model, s.params, s.state, "auto", 0.5)
    assert type(dt) is float and dt == 0.5 * first["critical"]
