"""Small specimens shared by the tests (built from closed-form geometry, not from runs)."""
from __future__ import annotations

import numpy as np

from bpmjax.packing.bonding import bond_pairs


def chain(n_beams: int, spacing: float, direction=(1.0, 2.0, 3.0)):
    """Collinear particles 0..n_beams along ``direction``; beams between neighbours."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    x = np.arange(n_beams + 1)[:, None] * spacing * d[None, :]
    pairs = np.stack([np.arange(n_beams), np.arange(1, n_beams + 1)], axis=1)
    return x, np.full(n_beams + 1, 0.5 * spacing), pairs, d


def jittered_block(n: int = 4, spacing: float = 1e-3, jitter: float = 0.05, seed: int = 0):
    """A simple-cubic block of n^3 spheres with random jitter, bonded with a generous tolerance."""
    rng = np.random.default_rng(seed)
    g = np.arange(n) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + rng.uniform(-jitter, jitter, x.shape) * spacing
    r = np.full(len(x), 0.5 * spacing)
    pairs = bond_pairs(x, r, gap_tolerance=0.6)  # includes face diagonals: a stiff, rotation-coupled network
    return x, r, pairs


def perpendicular(d):
    """A unit vector perpendicular to d."""
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    p = np.cross(d, a)
    return p / np.linalg.norm(p)
