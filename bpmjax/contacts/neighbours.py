"""Fixed-capacity half pair list (i < j) from a folded cell list, under ``jit``.

The design follows JAX-MD's ``partition.py``: a static, hashable
:class:`NeighbourSpec` (capacities, grid) chosen on the host from the data by
:func:`allocate`; traced :func:`build` / :func:`update` that never change an
array shape; padded slots hold the sentinel index ``N``; running out of room sets
an ``overflow`` bit instead of silently dropping pairs, and the host then calls
:func:`reallocate` and reruns the chunk.

Candidate pairs: every pair whose centre distance is below ``r_i + r_j + skin``.
The list stays valid while no particle has moved more than ``skin/2`` since the
last build (then no pair can have closed a gap of ``skin``); :func:`update`
rebuilds under ``lax.cond`` only when that is violated.

Cell list and flyrock
---------------------
Cells are cubes of side ``cell_size >= 2*max(r) + skin``, so both members of any
candidate pair lie in the same or in adjacent cells.  The integer cell lattice
``c = floor((x - origin)/cell_size)`` is *folded* into a fixed grid of
``grid = (gx, gy, gz)`` cells by ``c mod grid`` (periodic wrapping of the
lattice, i.e. modular spatial hashing).  The grid covers the initial bounding box
plus one cell of margin, so inside it no two distinct cells share a slot; a
particle anywhere else (flyrock at 1 km, or ``|x|`` up to ``2**30`` cells; beyond
that the cell index is clipped, which keeps adjacent particles adjacent) still
lands in a valid slot.  Folding preserves adjacency (``(c + s) mod g`` is the
neighbour of ``c mod g``), so no true pair is ever missed; a far particle that
folds onto an occupied cell only adds candidates, and they are rejected by the
real distance check.  The cost is extra candidates and, if many particles fold
onto one cell, a flagged cell overflow.  Each grid dimension is at least 3, which
makes the 27 stencil offsets distinct modulo the grid; with the 13-cell
half stencil plus the own cell every unordered pair is then examined exactly once.

Overflow bits (``NeighbourList.overflow``, int32, sticky across updates):
:data:`PAIR_OVERFLOW` more candidate pairs than ``capacity``;
:data:`CELL_OVERFLOW` a cell holds more than ``cell_capacity`` particles;
:data:`CELL_TOO_SMALL` ``2*max(r) + skin`` exceeds ``cell_size`` (radii grew:
allocate again); :data:`CANDIDATE_OVERFLOW` more contact candidates (slots with no
intact beam) than ``candidate_capacity``; :data:`WALL_OVERFLOW` more touching
sphere-wall pairs than ``wall_capacity`` (both set by ``bpmjax.contacts.stage``).
:func:`overflow_message` turns a code into words.

Bonds per slot: ``NeighbourList.bond`` holds, for each slot, the index of the beam
that joins its pair (or -1).  :func:`build` does not know the beams; it marks the
list ``stale`` and :func:`assign_bonds` (called by the contact stage once after
each build, under ``lax.cond``) fills ``bond`` by a binary search over the sorted
beam keys, so the step itself never searches.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from bpmjax.contacts.hertz import find_pairs
from bpmjax.core.errors import InputError
from bpmjax.core.safemath import dot

PAIR_OVERFLOW = 1
CELL_OVERFLOW = 2
CELL_TOO_SMALL = 4
CANDIDATE_OVERFLOW = 8
WALL_OVERFLOW = 16

# |cell index| is clipped here before the int32 cast (folding makes the value irrelevant)
_CELL_INDEX_LIMIT = 2**30

# The half stencil: the own cell first, then the 13 offsets that are
# lexicographically positive, so that s and -s are never both present.
_HALF_STENCIL = np.array(
    [(0, 0, 0)]
    + [(dx, dy, dz)
       for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
       if (dx, dy, dz) > (0, 0, 0)],
    dtype=np.int32,
)


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class NeighbourSpec:
    """Static layout of a neighbour list (hashable; a pytree without leaves).

    n_particles: N.  capacity: pair slots C.  cell_size: cell side (m),
    ``>= 2*max(r) + skin``.  origin: lab position (m) of the corner of cell (0,0,0).
    grid: folded grid dimensions (each >= 3).  cell_capacity: particles per cell.
    skin: extra reach beyond contact (m).
    batch_axis: name of a ``vmap`` axis over which the rebuild decision is shared
    (None: per list).  Under ``vmap`` a per-member decision turns ``lax.cond`` into a
    select that runs the rebuild branch at every step for every member; sharing it
    (any member needs a rebuild -> all rebuild, which is exact: a list may always be
    rebuilt early) keeps the ``cond``.  The vmap must then be called with
    ``axis_name=batch_axis`` (``calibrate.sweep`` does).
    candidate_capacity: slots of the compact list of contact candidates (pairs with no
    intact beam) that the contact stage evaluates each step (None: a quarter of
    ``capacity``, see :attr:`candidate_slots`).  wall_capacity: touching sphere-wall
    pairs per wall evaluated each step (None: see :attr:`wall_slots`).  Both are
    grown by :func:`reallocate` after a :data:`CANDIDATE_OVERFLOW` / :data:`WALL_OVERFLOW`.
    """

    n_particles: int
    capacity: int
    cell_size: float
    origin: tuple[float, float, float]
    grid: tuple[int, int, int]
    cell_capacity: int
    skin: float
    batch_axis: str | None = None
    candidate_capacity: int | None = None
    wall_capacity: int | None = None

    def __post_init__(self):
        if min(self.grid) < 3 or len(self.grid) != 3:
            raise ValueError(f"grid needs 3 dimensions of at least 3 cells, got {self.grid}")
        if self.capacity < 1 or self.cell_capacity < 1 or not self.cell_size > 0:
            raise ValueError(f"capacities and cell_size must be positive: {self}")

    @property
    def candidate_slots(self) -> int:
        """Static size of the compact candidate list: ``candidate_capacity`` (default
        ``ceil(capacity/4)``), never more than ``capacity`` (then it cannot overflow)."""
        k = math.ceil(self.capacity / 4) if self.candidate_capacity is None else self.candidate_capacity
        return int(min(max(k, 1), self.capacity))

    @property
    def wall_slots(self) -> int:
        """Static size of the touching-sphere list of each wall: ``wall_capacity`` (default
        ``ceil(3 N^(2/3))``, twice a face layer of a compact specimen, with headroom), at most N."""
        k = math.ceil(3.0 * self.n_particles ** (2.0 / 3.0)) if self.wall_capacity is None else self.wall_capacity
        return int(min(max(k, 1), self.n_particles))

    @property
    def n_cells(self) -> int:
        """Number of slots in the folded grid (the hash size)."""
        return self.grid[0] * self.grid[1] * self.grid[2]


class NeighbourList(NamedTuple):
    """Traced pair list.

    pairs: (C, 2) int32, rows (i, j) with i < j, padded with (N, N).
    reference_positions: (N, 3) m, positions at the last build.
    overflow: () int32 bitmask (see module docstring); 0 means the list is exact.
    n_pairs: () int32, candidate pairs found at the last build (may exceed C).
    rebuilds: () int32, rebuilds done by :func:`update` since :func:`build`.
    bond: (C,) int32, the beam joining each slot's pair, or -1 (valid once ``stale`` is False).
    stale: () bool, True from :func:`build` until :func:`assign_bonds` fills ``bond``.
    n_candidates: () int32, most contact candidates seen in one step (for :func:`reallocate`).
    n_wall_contacts: () int32, most touching spheres of one wall seen in one step.
    """

    pairs: jax.Array
    reference_positions: jax.Array
    overflow: jax.Array
    n_pairs: jax.Array
    rebuilds: jax.Array
    bond: jax.Array
    stale: jax.Array
    n_candidates: jax.Array
    n_wall_contacts: jax.Array

    @property
    def did_overflow(self) -> jax.Array:
        """() bool: the list is not exact and the chunk must be rerun."""
        return self.overflow != 0


def overflow_message(code: int) -> str:
    """Human-readable reason for an overflow bitmask (empty string for 0)."""
    code = int(code)
    reasons = []
    if code & PAIR_OVERFLOW:
        reasons.append("more candidate pairs than the pair capacity")
    if code & CELL_OVERFLOW:
        reasons.append("a cell holds more particles than cell_capacity")
    if code & CELL_TOO_SMALL:
        reasons.append("2*max(radius) + skin exceeds cell_size; call allocate() again")
    if code & CANDIDATE_OVERFLOW:
        reasons.append("more contact candidates (pairs without an intact beam) than candidate_capacity")
    if code & WALL_OVERFLOW:
        reasons.append("more spheres touching a wall than wall_capacity")
    return "; ".join(reasons)


def _grid_dims(lo, hi, cell_size, max_cells):
    dims = np.maximum(np.floor((hi - lo) / cell_size).astype(np.int64) + 1, 3)
    total = int(np.prod(dims))
    if total > max_cells:  # e.g. flyrock already present: fold a bounded table
        shrink = (max_cells / total) ** (1.0 / 3.0)
        dims = np.maximum(np.floor(dims * shrink).astype(np.int64), 3)
    return tuple(int(d) for d in dims)


def _host_cell_hash(x, origin, cell_size, grid):
    cell = np.floor((x - np.asarray(origin)) / cell_size)
    cell = np.clip(cell, -_CELL_INDEX_LIMIT, _CELL_INDEX_LIMIT).astype(np.int64)
    folded = np.mod(cell, np.asarray(grid))
    return (folded[:, 0] * grid[1] + folded[:, 1]) * grid[2] + folded[:, 2]


def count_pairs(positions, radii, skin: float) -> int:
    """Host all-pairs count of pairs with centre distance < r_i + r_j + skin."""
    x = np.asarray(positions, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    if len(r) < 2:
        return 0
    pairs = cKDTree(x).query_pairs(2.0 * float(r.max()) + skin, output_type="ndarray")
    if len(pairs) == 0:
        return 0
    d = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1)
    return int(np.sum(d < r[pairs[:, 0]] + r[pairs[:, 1]] + skin))


def allocate(positions, radii, skin: float, capacity_factor: float = 1.5,
             max_cells: int | None = None) -> NeighbourSpec:
    """Choose a :class:`NeighbourSpec` from the data, with headroom.

    positions (N, 3) m, radii (N,) m, skin (m).  The pair capacity is
    ``ceil(capacity_factor * pairs now)`` and the cell capacity
    ``ceil(capacity_factor * fullest cell now)``.  The folded grid covers the
    bounding box plus one cell of margin, capped at ``max_cells`` slots (default
    ``max(27, 4*N)``), beyond which the lattice folds more tightly.
    """
    x = np.asarray(positions, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or r.shape != (x.shape[0],):
        raise ValueError(f"positions must be (N,3) and radii (N,), got {x.shape} and {r.shape}")
    if skin < 0 or capacity_factor < 1:
        raise InputError(f"[contacts] skin must be >= 0 (m) and capacity_factor >= 1, got skin = {skin!r}, "
                         f"capacity_factor = {capacity_factor!r}")
    n = x.shape[0]
    # a few float32 ulps of margin, so that 2*max(r) + skin never rounds above it
    cell_size = (2.0 * float(r.max()) + float(skin)) * (1.0 + 1e-6)
    lo = x.min(axis=0) - cell_size
    hi = x.max(axis=0) + cell_size
    grid = _grid_dims(lo, hi, cell_size, max(27, 4 * n) if max_cells is None else max_cells)
    origin = tuple(float(v) for v in lo)
    counts = np.bincount(_host_cell_hash(x, origin, cell_size, grid))
    return NeighbourSpec(
        n_particles=n,
        capacity=max(math.ceil(capacity_factor * count_pairs(x, r, skin)), 1),
        cell_size=cell_size,
        origin=origin,
        grid=grid,
        cell_capacity=max(math.ceil(capacity_factor * int(counts.max())), 1),
        skin=float(skin),
    )


def reallocate(spec: NeighbourSpec, factor: float = 2.0,
               nl: NeighbourList | None = None) -> NeighbourSpec:
    """A larger spec after an overflow (host side).

    Without ``nl`` every capacity (pair, cell, candidate, wall) grows by ``factor``.  With
    the overflowed ``nl`` (possibly batched by ``vmap``) only what overflowed
    grows, the pair capacity to at least ``factor * n_pairs``, the candidate
    capacity to at least ``factor * n_candidates`` and the wall capacity to at least
    ``factor * n_wall_contacts``.  A :data:`CELL_TOO_SMALL` overflow cannot be fixed
    here and raises.
    """
    if factor <= 1:
        raise ValueError(f"factor must exceed 1, got {factor}")
    if nl is None:
        code, n_found = PAIR_OVERFLOW | CELL_OVERFLOW | CANDIDATE_OVERFLOW | WALL_OVERFLOW, 0
        n_cand = n_wall = 0
    else:
        code = int(np.bitwise_or.reduce(np.asarray(nl.overflow).ravel()))
        n_found = int(np.max(np.asarray(nl.n_pairs)))
        n_cand = int(np.max(np.asarray(nl.n_candidates)))
        n_wall = int(np.max(np.asarray(nl.n_wall_contacts)))
    if code & CELL_TOO_SMALL:
        raise ValueError("neighbour list: " + overflow_message(CELL_TOO_SMALL))
    capacity, cell_capacity = spec.capacity, spec.cell_capacity
    if code & PAIR_OVERFLOW:
        capacity = max(math.ceil(factor * capacity), math.ceil(factor * n_found))
    if code & CELL_OVERFLOW:
        cell_capacity = math.ceil(factor * cell_capacity)
    candidates, walls = spec.candidate_capacity, spec.wall_capacity
    if code & CANDIDATE_OVERFLOW:
        candidates = min(max(math.ceil(factor * spec.candidate_slots), math.ceil(factor * n_cand)), capacity)
    if code & WALL_OVERFLOW:
        walls = min(max(math.ceil(factor * spec.wall_slots), math.ceil(factor * n_wall)), spec.n_particles)
    return dataclasses.replace(spec, capacity=capacity, cell_capacity=cell_capacity,
                               candidate_capacity=candidates, wall_capacity=walls)


def _folded_cells(spec: NeighbourSpec, positions):
    """(N, 3) int32 folded cell coordinates of each particle."""
    origin = jnp.asarray(spec.origin, positions.dtype)
    cell = jnp.floor((positions - origin) / jnp.asarray(spec.cell_size, positions.dtype))
    cell = jnp.clip(cell, -_CELL_INDEX_LIMIT, _CELL_INDEX_LIMIT).astype(jnp.int32)
    return jnp.mod(cell, jnp.asarray(spec.grid, jnp.int32))


def _flat_hash(spec: NeighbourSpec, cells):
    gy, gz = spec.grid[1], spec.grid[2]
    return (cells[..., 0] * gy + cells[..., 1]) * gz + cells[..., 2]


def build(spec: NeighbourSpec, positions, radii) -> NeighbourList:
    """Build the pair list from scratch (traced; ``spec`` is static).

    positions (N, 3) m, radii (N,) m.  Returns every pair i < j with
    ``|x_j - x_i| < r_i + r_j + skin`` in the first ``n_pairs`` rows of ``pairs``
    (unordered), unless ``overflow`` is set.
    """
    with jax.named_scope("neighbour_build"):
        n, cc, n_cells = spec.n_particles, spec.cell_capacity, spec.n_cells
        dtype = positions.dtype
        skin = jnp.asarray(spec.skin, dtype)

        # cell table (n_cells, cc): particle ids per cell, padded with N
        cells = _folded_cells(spec, positions)
        cell_id = _flat_hash(spec, cells)
        order = jnp.argsort(cell_id).astype(jnp.int32)
        sorted_id = cell_id[order]
        first = jnp.searchsorted(sorted_id, sorted_id, side="left").astype(jnp.int32)
        rank = jnp.arange(n, dtype=jnp.int32) - first
        table = jnp.full((n_cells, cc), n, jnp.int32).at[sorted_id, rank].set(order, mode="drop")

        # candidates: own cell (j > i) and the 13 forward cells, (N, 14*cc)
        stencil = jnp.asarray(_HALF_STENCIL)
        neighbour_cells = jnp.mod(cells[:, None, :] + stencil[None, :, :],
                                  jnp.asarray(spec.grid, jnp.int32))
        j = table[_flat_hash(spec, neighbour_cells)]  # (N, 14, cc)
        i = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None, None], j.shape)
        own_cell = (jnp.arange(len(_HALF_STENCIL)) == 0)[None, :, None]
        valid = (j < n) & jnp.where(own_cell, j > i, True)
        i, j, valid = i.reshape(-1), j.reshape(-1), valid.reshape(-1)

        jc = jnp.minimum(j, n - 1)
        d = positions[jc] - positions[i]
        reach = radii[i] + radii[jc] + skin
        valid = valid & (dot(d, d) < reach * reach)

        # compact into (C, 2), rows beyond capacity dropped (and flagged)
        n_pairs = jnp.sum(valid, dtype=jnp.int32)
        slot = jnp.where(valid, jnp.cumsum(valid, dtype=jnp.int32) - 1, spec.capacity)
        rows = jnp.stack([jnp.minimum(i, j), jnp.maximum(i, j)], axis=-1)
        pairs = jnp.full((spec.capacity, 2), n, jnp.int32).at[slot].set(rows, mode="drop")

        overflow = (jnp.where(n_pairs > spec.capacity, PAIR_OVERFLOW, 0)
                    | jnp.where(jnp.max(rank) >= cc, CELL_OVERFLOW, 0)
                    | jnp.where(2 * jnp.max(radii) + skin > spec.cell_size, CELL_TOO_SMALL, 0))
        return NeighbourList(
            pairs=pairs,
            reference_positions=positions,
            overflow=overflow.astype(jnp.int32),
            n_pairs=n_pairs,
            rebuilds=jnp.zeros((), jnp.int32),
            bond=jnp.full((spec.capacity,), -1, jnp.int32),
            stale=jnp.ones((), bool),
            n_candidates=jnp.zeros((), jnp.int32),
            n_wall_contacts=jnp.zeros((), jnp.int32),
        )


def needs_rebuild(spec: NeighbourSpec, nl: NeighbourList, positions) -> jax.Array:
    """() bool: some particle moved more than skin/2 since the last build."""
    d = positions - nl.reference_positions
    half_skin = jnp.asarray(0.5 * spec.skin, positions.dtype)
    return shared_decision(spec, jnp.max(dot(d, d)) > half_skin * half_skin)


def shared_decision(spec: NeighbourSpec, flag) -> jax.Array:
    """``flag`` or'ed over the batch axis of ``spec`` (unchanged without one)."""
    if spec.batch_axis is None:
        return flag
    return jax.lax.pmax(flag.astype(jnp.int32), spec.batch_axis) > 0


def update(spec: NeighbourSpec, nl: NeighbourList, positions, radii) -> NeighbourList:
    """Rebuild under ``lax.cond`` only if :func:`needs_rebuild`; else return ``nl``.

    positions (N, 3) m, radii (N,) m.  Overflow bits accumulate, and ``rebuilds``
    counts the rebuilds, so a chunk of steps can be checked once at its end.
    """
    with jax.named_scope("neighbour_update"):
        def rebuild(old):
            new = build(spec, positions, radii)
            return new._replace(overflow=new.overflow | old.overflow,
                                rebuilds=old.rebuilds + 1,
                                n_candidates=old.n_candidates,
                                n_wall_contacts=old.n_wall_contacts)

        return jax.lax.cond(needs_rebuild(spec, nl, positions), rebuild, lambda old: old, nl)


def assign_bonds(nl: NeighbourList, beam_keys_sorted, beam_sorted_index) -> NeighbourList:
    """``nl`` with ``bond`` filled (the beam of each slot's pair, or -1) and ``stale`` cleared.

    beam_keys_sorted (B, 2) int32 and beam_sorted_index (B,) int32: the beams' (i, j)
    rows in lexicographic order and their beam indices (``hertz.sort_pairs``); None or
    B = 0: no beams.  Padding slots get -1.
    """
    with jax.named_scope("neighbour_bonds"):
        if beam_keys_sorted is None or beam_keys_sorted.shape[0] == 0:
            bond = jnp.full(nl.pairs.shape[:1], -1, jnp.int32)
        else:
            pos, found = find_pairs(beam_keys_sorted, nl.pairs)
            bond = jnp.where(found, beam_sorted_index[pos], -1).astype(jnp.int32)
        return nl._replace(bond=bond, stale=jnp.zeros((), bool))


def compact_indices(mask, capacity: int):
    """The indices where ``mask`` (M,) is true, in order, in a list of ``capacity`` slots padded with M
    (the first ``capacity`` of them: more than that is an overflow the caller flags)."""
    m = mask.shape[0]
    slot = jnp.where(mask, jnp.cumsum(mask, dtype=jnp.int32) - 1, capacity)
    return jnp.full((capacity,), m, jnp.int32).at[slot].set(jnp.arange(m, dtype=jnp.int32), mode="drop")
