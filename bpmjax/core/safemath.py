"""Safe math near zero: the one home for norms, normalisation and angles.

Every function uses the double-``where`` pattern, so neither the value nor the
gradient is NaN at exactly zero (coincident points, zero rotation).
"""
from __future__ import annotations

import jax.numpy as jnp

#: the longest last axis :func:`dot` writes out as adds
_UNROLL = 8


def dot(a, b, keepdims=False):
    """Sum over the last axis of a * b (broadcast), written out as adds for a short axis.

    The value of ``jnp.sum(a * b, axis=-1)`` to round-off (XLA may fuse a multiply and an add), but for a last
    axis of at most 8 (3-vectors, quaternions) it is elementwise work XLA fuses with its neighbours;
    as a reduction, XLA:CPU hands a batched one of shape (M, N, 3) to a library reduce (YNNPACK)
    that costs more than the arithmetic (the vmapped sweep step: ``benchmarks/bench_sweep.py``).
    """
    p = a * b
    k = p.shape[-1]
    if k > _UNROLL:
        return jnp.sum(p, axis=-1, keepdims=keepdims)
    s = p[..., 0]
    for i in range(1, k):
        s = s + p[..., i]
    return s[..., None] if keepdims else s


def _tiny(x):
    # a length^2 below which a vector counts as zero, relative to the dtype
    return jnp.asarray(jnp.finfo(x.dtype).tiny ** 0.5, x.dtype)


def safe_norm(v, axis=-1, keepdims=False):
    """Euclidean norm whose gradient at v = 0 is 0 instead of NaN."""
    s = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    ok = s > _tiny(s)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, s, 1.0)), 0.0)


def safe_normalize(v, axis=-1):
    """v/|v|, and 0 where v = 0 (gradient finite)."""
    n = safe_norm(v, axis=axis, keepdims=True)
    return v / jnp.where(n > 0, n, 1.0)


def safe_divide(a, b):
    """a/b with 0 where b = 0."""
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def safe_sqrt(x):
    """sqrt(max(x, 0)) with a finite gradient at 0."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)
