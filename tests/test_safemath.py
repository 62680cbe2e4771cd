"""bpmjax.core.safemath.dot: the written-out short-axis sum is the reduction's value (to round-off) and gradient."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bpmjax.core.safemath import dot


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape", [(5, 3), (2, 7, 4), (6, 1), (4, 9)])
def test_dot_equals_the_reduction(dtype, shape):
    """jnp.sum over the last axis to round-off: within 4 ulps of the sum of |a_k b_k| (XLA may contract a
    multiply-add into one rounding; 9 > the unrolled length: the reduction itself), keepdims included,
    under jit and vmap, and broadcast as the walls use it."""
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs x64")
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal(shape), dtype)
    b = jnp.asarray(rng.standard_normal(shape), dtype)
    eps = np.finfo(dtype).eps

    def close(got, a, b):
        want = np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1)
        bound = 4 * eps * np.sum(np.abs(np.asarray(a, np.float64) * np.asarray(b, np.float64)), axis=-1)
        assert got.dtype == dtype
        assert np.all(np.abs(np.asarray(got, np.float64).reshape(want.shape) - want) <= bound)

    close(jax.jit(dot)(a, b), a, b)
    close(jax.jit(lambda a, b: dot(a, b, keepdims=True))(a, b)[..., 0], a, b)
    close(jax.vmap(dot)(a, b), a, b)
    # broadcasting, as the walls use it: (N, 1, 3) . (1, W, 3) -> (N, W)
    w = jnp.asarray(rng.standard_normal((2, shape[-1])), dtype)
    x = a.reshape(-1, 1, shape[-1])
    close(jax.jit(dot)(x, w[None]), np.broadcast_to(x, (x.shape[0], 2, shape[-1])), np.broadcast_to(w[None], (x.shape[0], 2, shape[-1])))


def test_dot_gradient():
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.standard_normal((4, 3)))
    b = jnp.asarray(rng.standard_normal((4, 3)))
    g = jax.grad(lambda a: jnp.sum(jnp.sin(dot(a, b))))(a)
    want = jax.grad(lambda a: jnp.sum(jnp.sin(jnp.sum(a * b, -1))))(a)
    np.testing.assert_allclose(g, want, rtol=1e-12 if a.dtype == np.float64 else 1e-6)
