"""Beam network from a packing: bond every pair whose gap is below a tolerance."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def bond_pairs(positions, radii, gap_tolerance: float = 0.05) -> np.ndarray:
    """Pairs (B, 2), i < j, sorted, whose surface gap is below ``gap_tolerance`` x mean radius sum.

    positions (N, 3) m, radii (N,) m.  The gap of a pair is ``|x_j - x_i| - (r_i + r_j)``;
    overlapping pairs (negative gap) are bonded too.
    """
    x = np.asarray(positions, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or r.shape != (x.shape[0],):
        raise ValueError(f"positions must be (N,3) and radii (N,), got {x.shape} and {r.shape}")
    if len(r) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    tol = gap_tolerance * 2.0 * float(np.mean(r))
    reach = 2.0 * float(np.max(r)) + tol
    pairs = cKDTree(x).query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.sort(pairs, axis=1)
    gap = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1) - r[pairs[:, 0]] - r[pairs[:, 1]]
    pairs = pairs[gap < tol]
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order].astype(np.int64)


def coordination_number(pairs, n: int) -> float:
    """Mean number of beams per particle, 2B/N."""
    return 2.0 * len(pairs) / max(n, 1)
