"""Unit quaternions (w, x, y, z), body -> lab, and rotation vectors.

All functions broadcast over leading axes and are safe (finite value and
gradient) at zero rotation.
"""
from __future__ import annotations

import jax.numpy as jnp

from bpmjax.core.safemath import dot, safe_norm


def multiply(p, q):
    """Hamilton product p ⊗ q, shapes (..., 4)."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def rotate(q, v):
    """R(q) v for unit q (..., 4) and v (..., 3)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def _sinc_half_terms(angle2):
    """sin(a/2)/a and cos(a/2) for a^2 = angle2, with a Taylor branch near 0."""
    small = angle2 < 1e-8
    a2 = jnp.where(small, 1.0, angle2)
    a = jnp.sqrt(a2)
    s_big = jnp.sin(0.5 * a) / a
    c_big = jnp.cos(0.5 * a)
    s_small = 0.5 - angle2 / 48.0
    c_small = 1.0 - angle2 / 8.0
    return jnp.where(small, s_small, s_big), jnp.where(small, c_small, c_big)


def from_rotation_vector(theta):
    """exp(theta/2): the unit quaternion rotating by |theta| about theta/|theta|."""
    s, c = _sinc_half_terms(dot(theta, theta))
    return jnp.concatenate([c[..., None], s[..., None] * theta], axis=-1)


def rotate_by_vector(theta, v):
    """Rodrigues: rotate v by the rotation vector theta (safe at theta = 0)."""
    a2 = dot(theta, theta, keepdims=True)
    small = a2 < 1e-8
    a2s = jnp.where(small, 1.0, a2)
    a = jnp.sqrt(a2s)
    A = jnp.where(small, 1.0 - a2 / 6.0, jnp.sin(a) / a)
    B = jnp.where(small, 0.5 - a2 / 24.0, (1.0 - jnp.cos(a)) / a2s)
    tv = jnp.cross(theta, v)
    return v + A * tv + B * jnp.cross(theta, tv)


def rotation_vector_between(a, b):
    """Rotation vector of the smallest rotation taking unit a to unit b.

    angle = atan2(|a x b|, a.b) about (a x b)/|a x b|; near zero the value tends
    to a x b and the gradient stays finite.
    """
    c = jnp.cross(a, b)
    s = safe_norm(c, keepdims=True)
    d = dot(a, b, keepdims=True)
    angle = jnp.arctan2(s, d)
    ok = s > 1e-7 * (1.0 + jnp.abs(d))
    factor = jnp.where(ok, angle / jnp.where(ok, s, 1.0), 1.0 / jnp.where(ok, 1.0, d))
    return factor * c


def normalize(q):
    return q / jnp.sqrt(dot(q, q, keepdims=True))
