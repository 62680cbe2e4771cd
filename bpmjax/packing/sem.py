"""Seed expansion method (SEM): constructive sphere packing inside a signed distance boundary.

A seed of four mutually touching spheres is placed at the deepest point of the boundary.  Its four
faces are the first *bases*: triples of touching spheres.  On a base a new sphere of a drawn radius
is placed touching all three (:func:`tangent_centres`: two candidates, one each side of the base
plane); a candidate is accepted when it lies inside the boundary and overlaps no sphere.  Each
accepted sphere opens new bases with every pair of touching spheres around it.  Two additions make
the front dense up to the boundary:

- *wall bases*: two touching spheres near the boundary and the boundary itself; the new sphere
  touches both spheres and the wall (:func:`wall_tangent_centres`);
- *retries*: a candidate that overlaps a sphere X slides into the pockets next to X, i.e. the bases
  made of X and two of the three base spheres (one retry generation, ``retry_depth``).

Candidates wait in a pool and are accepted nearest the seed first, so the specimen grows from the
seed outwards.  When the front is exhausted, refilling retries the bases left empty with smaller
radii, in levels falling geometrically from ``r_min`` to ``r_fill_min``.

Speed comes from working in batches: a batch of bases is solved, tested against the boundary and
against a uniform grid of cell lists in flat NumPy arrays at once, and conflicts inside a batch of
accepted candidates are resolved greedily in priority order (:func:`_first_fit`).  All lengths in
metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from bpmjax.core.errors import InputError

from bpmjax.packing.sdf import SDF

#: overlap allowed between spheres, as a fraction of r_max: round-off of the tangency solves only
OVERLAP_RTOL = 1e-9
#: third index of a wall base: two spheres and the boundary
WALL = -1

#: Bases are int64 rows ``(i, j, k, depth)``: three sphere indices (``k = WALL`` for a wall base)
#: and the retry generation that produced the base (0 for bases opened by a new sphere).
_NO_BASES = np.zeros((0, 4), dtype=np.int64)


def tangent_centres(c1, c2, c3, r1, r2, r3, r):
    """Centres of the spheres of radius ``r`` touching three given spheres (closed form).

    c1, c2, c3 (K, 3) m: centres of the base spheres; r1, r2, r3 (K,) m their radii; r (K,) m the
    new radius.  Trilateration in the frame ``ex`` along c1->c2, ``ey`` in the base plane,
    ``ez = ex x ey``: the new centre p satisfies ``|p - c_k| = r_k + r`` for k = 1, 2, 3.
    Returns ``(above, below, ok)``: above (K, 3) on the side of ``(c2-c1) x (c3-c1)``, below (K, 3)
    its mirror image in the base plane, ok (K,) bool, False where no such sphere exists (the three
    distances cannot meet: ``r`` is too small to bridge the base, or the centres are collinear).
    """
    c1, c2, c3 = (np.asarray(c, dtype=np.float64) for c in (c1, c2, c3))
    d1, d2, d3 = (np.asarray(rk, dtype=np.float64) + r for rk in (r1, r2, r3))
    e = c2 - c1
    d = np.linalg.norm(e, axis=-1)
    ex = e / d[:, None]
    v = c3 - c1
    i = np.einsum("kj,kj->k", v, ex)
    w = v - i[:, None] * ex
    j = np.linalg.norm(w, axis=-1)
    collinear = j <= 1e-12 * d
    j = np.where(collinear, 1.0, j)
    ey = w / j[:, None]
    ez = np.cross(ex, ey)
    x = (d1**2 - d2**2 + d**2) / (2.0 * d)
    y = (d1**2 - d3**2 + i**2 + j**2 - 2.0 * i * x) / (2.0 * j)
    z2 = d1**2 - x**2 - y**2
    ok = (z2 >= 0.0) & ~collinear
    z = np.sqrt(np.where(ok, z2, 0.0))
    foot = c1 + x[:, None] * ex + y[:, None] * ey
    return foot + z[:, None] * ez, foot - z[:, None] * ez, ok


def wall_tangent_centres(boundary: SDF, c1, c2, r1, r2, r, margin: float = 0.0,
                         tol: float = 1e-12, iterations: int = 12):
    """Centres of the spheres of radius ``r`` touching two spheres and, from inside, the boundary.

    c1, c2 (K, 3) m and r1, r2 (K,) m: the two spheres; r (K,) m the new radius.  The centres that
    touch both spheres form a circle about the line c1-c2; on it a secant iteration in the angle
    solves ``boundary(p) = -(r + margin)`` (``margin`` m keeps the sphere just inside).  The two
    starting angles come from the boundary's tangent plane at the circle's centre, one each side
    of the plane through the two centres and the wall normal.  Returns ``(first, second, ok)``:
    centres (K, 3) each and ok (K, 2) bool, True where the iteration met the boundary to ``tol`` m.
    """
    c1, c2 = np.asarray(c1, dtype=np.float64), np.asarray(c2, dtype=np.float64)
    target = -(np.asarray(r, dtype=np.float64) + margin)
    d1, d2 = r1 + r, r2 + r
    e = c2 - c1
    d = np.linalg.norm(e, axis=-1)
    u = e / d[:, None]
    x = (d1**2 - d2**2 + d**2) / (2.0 * d)
    rho = np.sqrt(np.maximum(d1**2 - x**2, 0.0))
    middle = c1 + x[:, None] * u
    step = 1e-6 * d[:, None]
    normal = np.stack([boundary(middle + step * axis) - boundary(middle - step * axis)
                       for axis in np.eye(3)], axis=-1) / (2.0 * step)
    e1 = normal - np.einsum("kj,kj->k", normal, u)[:, None] * u
    slope = np.linalg.norm(e1, axis=-1)
    e1 = e1 / np.where(slope > 0, slope, 1.0)[:, None]
    e2 = np.cross(u, e1)
    cosine = (target - boundary(middle)) / np.where(rho * slope > 0, rho * slope, 1.0)
    usable = (rho > 0) & (slope > 1e-3) & (np.abs(cosine) <= 1.0)
    start = np.arccos(np.clip(cosine, -1.0, 1.0))

    def on_circle(theta):
        return middle + rho[:, None] * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)

    centres, ok = [], []
    for theta in (start, -start):
        previous = theta + 1e-3
        previous_miss = boundary(on_circle(previous)) - target
        miss = boundary(on_circle(theta)) - target
        for _ in range(iterations):
            change = miss - previous_miss
            moving = (change != 0) & (np.abs(miss) > tol)
            if not np.any(moving & usable):
                break
            new = theta - miss * (theta - previous) / np.where(moving, change, 1.0)
            previous, previous_miss = theta, miss
            theta = np.where(moving, new, theta)
            miss = boundary(on_circle(theta)) - target
        centres.append(on_circle(theta))
        ok.append(usable & (np.abs(miss) <= tol))
    return centres[0], centres[1], np.stack(ok, axis=1)


@dataclass(frozen=True)
class SEMPacking:
    """Result of :func:`sem_pack`: ``positions`` (N, 3) m, ``radii`` (N,) m; the first ``n_front``
    spheres come from the advancing front, the rest from refilling."""

    positions: np.ndarray
    radii: np.ndarray
    n_front: int


class _Spheres:
    """Growable store of centres (n, 3) m and radii (n,) m."""

    def __init__(self, capacity: int = 1024):
        self.positions = np.zeros((capacity, 3))
        self.radii = np.zeros(capacity)
        self.n = 0

    def add(self, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Append spheres; returns their indices."""
        if self.n + len(radii) > len(self.radii):
            extra = max(len(self.radii), len(radii))
            self.positions = np.concatenate([self.positions, np.zeros((extra, 3))])
            self.radii = np.concatenate([self.radii, np.zeros(extra)])
        index = np.arange(self.n, self.n + len(radii))
        self.positions[index] = centres
        self.radii[index] = radii
        self.n += len(radii)
        return index


class _Grid:
    """Uniform grid of cell lists in flat arrays: ``slots[cell, k]`` holds sphere indices, -1 empty.

    The cell edge is at least the largest centre distance ever queried, so a query looks at the 27
    cells around a point.  When a cell fills up, the capacity of all cells doubles.
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray, edge: float, capacity: int = 8):
        self.edge = float(edge)
        self.origin = np.asarray(lo, dtype=np.float64) - self.edge
        self.dims = np.ceil((np.asarray(hi) - lo) / self.edge).astype(np.int64) + 3
        self.strides = np.array([self.dims[1] * self.dims[2], self.dims[2], 1])
        shifts = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
        self.offsets = shifts @ self.strides
        n_cells = int(np.prod(self.dims))
        self.slots = np.full((n_cells, capacity), -1, dtype=np.int64)
        self.count = np.zeros(n_cells, dtype=np.int64)

    def cell_of(self, points: np.ndarray) -> np.ndarray:
        """Flat cell index (K,) of points (K, 3) m inside the grid's box."""
        ijk = np.floor((points - self.origin) / self.edge).astype(np.int64)
        return np.clip(ijk, 1, self.dims - 2) @ self.strides

    def insert(self, index: np.ndarray, points: np.ndarray) -> None:
        """Add spheres ``index`` (M,) with centres ``points`` (M, 3) m, in index order per cell."""
        if len(index) == 0:
            return
        cells = self.cell_of(points)
        order = np.argsort(cells, kind="stable")
        cells, index = cells[order], index[order]
        first = np.r_[0, np.flatnonzero(np.diff(cells)) + 1]
        run_length = np.diff(np.r_[first, len(cells)])
        slot = self.count[cells] + np.arange(len(cells)) - np.repeat(first, run_length)
        if slot.max() >= self.slots.shape[1]:
            wider = max(2 * self.slots.shape[1], int(slot.max()) + 1)
            pad = np.full((len(self.slots), wider - self.slots.shape[1]), -1, dtype=np.int64)
            self.slots = np.hstack([self.slots, pad])
        self.slots[cells, slot] = index
        self.count[cells[first]] += run_length

    def near(self, points, radii, spheres: _Spheres, max_gap: float):
        """Stored spheres whose surface gap to query spheres is below ``max_gap`` m.

        points (K, 3) m, radii (K,) m.  Returns ``(query, sphere, gap)``, each (E,), sorted by
        query; ``gap = |x_sphere - x_query| - r_sphere - r_query`` m (negative: overlap).
        """
        cells = self.cell_of(points)
        width = len(self.offsets) * self.slots.shape[1]
        candidates = self.slots[cells[:, None] + self.offsets].reshape(len(points), width)
        query, column = np.nonzero(candidates >= 0)
        sphere = candidates[query, column]
        delta = spheres.positions[sphere] - points[query]
        distance2 = np.einsum("ij,ij->i", delta, delta)
        contact = spheres.radii[sphere] + radii[query]
        keep = distance2 < (contact + max_gap) ** 2
        query, sphere = query[keep], sphere[keep]
        return query, sphere, np.sqrt(distance2[keep]) - contact[keep]


class _Pool:
    """Candidate placements waiting for acceptance, taken nearest the seed first.

    Each item: its base (4,) int, centre (3,) m, radius m and priority (distance from the seed, m).
    """

    def __init__(self):
        self.base = _NO_BASES
        self.centre = np.zeros((0, 3))
        self.radius = np.zeros(0)
        self.priority = np.zeros(0)

    def __len__(self) -> int:
        return len(self.radius)

    def push(self, base, centre, radius, priority) -> None:
        self.base = np.concatenate([self.base, base])
        self.centre = np.concatenate([self.centre, centre])
        self.radius = np.concatenate([self.radius, radius])
        self.priority = np.concatenate([self.priority, priority])

    def pop(self, n: int):
        """The ``n`` items of lowest priority, in priority order: ``(base, centre, radius)``."""
        if n < len(self):
            split = np.argpartition(self.priority, n)
            take, rest = split[:n], split[n:]
        else:
            take, rest = np.arange(len(self)), np.arange(0)
        take = take[np.argsort(self.priority[take], kind="stable")]
        out = self.base[take], self.centre[take], self.radius[take]
        self.base, self.centre = self.base[rest], self.centre[rest]
        self.radius, self.priority = self.radius[rest], self.priority[rest]
        return out


def _first_fit(points: np.ndarray, radii: np.ndarray, reach: float, tol: float) -> np.ndarray:
    """Keep mask (K,) of the greedy pass in index order: a sphere is kept unless it overlaps (by
    more than ``tol`` m) a kept sphere of lower index.  ``reach`` m bounds any radius sum.

    Vectorised by rounds: an undecided sphere with no undecided lower rival is kept and its higher
    rivals are dropped; this reproduces the sequential pass exactly.
    """
    n = len(points)
    keep = np.zeros(n, dtype=bool)
    undecided = np.ones(n, dtype=bool)
    if n > 1:
        lower, higher = cKDTree(points).query_pairs(reach, output_type="ndarray").T
        clash = (np.linalg.norm(points[lower] - points[higher], axis=1)
                 < radii[lower] + radii[higher] - tol)
        lower, higher = lower[clash], higher[clash]
        while len(lower):
            blocked = np.zeros(n, dtype=bool)
            blocked[higher] = True
            won = undecided & ~blocked
            keep |= won
            undecided &= ~won
            undecided[higher[won[lower]]] = False
            live = undecided[lower] & undecided[higher]
            lower, higher = lower[live], higher[live]
    return keep | undecided


def _deepest_point(boundary: SDF, samples: int = 24) -> tuple[np.ndarray, float]:
    """The midpoint of a ``samples``^3 grid over the bounds farthest inside, and its depth (m)."""
    lo, hi = boundary.bounds()
    axes = [lo[k] + (hi[k] - lo[k]) * (np.arange(samples) + 0.5) / samples for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    distance = boundary(grid)
    best = int(np.argmin(distance))
    return grid[best], float(-distance[best])


def _seed_tetrahedron(boundary: SDF, radii: np.ndarray) -> np.ndarray:
    """Centres (4, 3) m of four mutually touching spheres of ``radii`` (4,) m, centred on the
    deepest point of the boundary; raises ValueError when they do not fit inside."""
    r1, r2, r3, r4 = radii
    c1 = np.zeros(3)
    c2 = np.array([r1 + r2, 0.0, 0.0])
    x = ((r1 + r3) ** 2 - (r2 + r3) ** 2 + (r1 + r2) ** 2) / (2.0 * (r1 + r2))
    c3 = np.array([x, np.sqrt((r1 + r3) ** 2 - x**2), 0.0])
    c4 = tangent_centres(c1[None], c2[None], c3[None], [r1], [r2], [r3], r4)[0][0]
    centres = np.stack([c1, c2, c3, c4])
    centre, depth = _deepest_point(boundary)
    centres += centre - centres.mean(axis=0)
    if np.any(boundary(centres) > -radii):
        raise InputError(
            f"spheres too big for the boundary: a seed of four touching spheres of radius up to "
            f"{radii.max():g} m does not fit (the deepest point found is only {depth:g} m from "
            f"the surface); use smaller radii or a larger specimen")
    return centres


class _Packer:
    """State of one SEM run: spheres, their grid, settings and the seed centre ``origin`` (3,) m."""

    def __init__(self, boundary: SDF, r_max: float, batch_size: int, origin: np.ndarray,
                 progress: tqdm):
        self.boundary = boundary
        self.r_max = r_max
        self.tol = OVERLAP_RTOL * r_max
        self.batch_size = batch_size
        self.origin = origin
        self.progress = progress
        self.spheres = _Spheres()
        self.grid = _Grid(*boundary.bounds(), edge=2.0 * r_max + 2.0 * self.tol)

    def add(self, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Store spheres; returns their indices."""
        index = self.spheres.add(centres, radii)
        self.grid.insert(index, centres)
        self.progress.update(len(index))
        return index

    def blocker(self, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(K,) int: the stored sphere each sphere overlaps most, -1 where it overlaps none."""
        query, sphere, gap = self.grid.near(centres, radii, self.spheres, -self.tol)
        order = np.lexsort((gap, query))
        query, sphere = query[order], sphere[order]
        deepest = np.r_[True, query[1:] != query[:-1]] if len(query) else np.zeros(0, dtype=bool)
        out = np.full(len(radii), -1, dtype=np.int64)
        out[query[deepest]] = sphere[deepest]
        return out

    def near_wall(self, index: np.ndarray) -> np.ndarray:
        """(M,) bool: spheres ``index`` are closer to the boundary than 2 r_max, so a new sphere
        may touch both."""
        s = self.spheres
        return -self.boundary(s.positions[index]) - s.radii[index] < 2.0 * self.r_max

    def bases_around(self, new: np.ndarray) -> np.ndarray:
        """Bases (F, 4) opened by the spheres ``new`` (M,), each exactly once: ``(s, a, b)`` with
        older ``a``, ``b`` touching each other and ``s``, and wall bases ``(s, a, WALL)`` with an
        older ``a`` touching ``s``, both near the boundary."""
        s = self.spheres
        query, other, _ = self.grid.near(s.positions[new], s.radii[new], s, self.tol)
        older = other < new[query]
        query, other = query[older], other[older]
        if len(query) == 0:
            return _NO_BASES
        wall = self.near_wall(new)[query] & self.near_wall(other)
        wall_bases = np.stack([new[query], other, np.full(len(query), WALL)], axis=1)[wall]
        per_sphere = np.bincount(query, minlength=len(new))
        rank = np.arange(len(query)) - np.repeat(np.cumsum(per_sphere) - per_sphere, per_sphere)
        table = np.full((len(new), per_sphere.max()), -1, dtype=np.int64)
        table[query, rank] = other
        first, second = np.triu_indices(table.shape[1], 1)
        row, pair = np.nonzero((table[:, first] >= 0) & (table[:, second] >= 0))
        a, b = table[row, first[pair]], table[row, second[pair]]
        gap = np.linalg.norm(s.positions[a] - s.positions[b], axis=1) - s.radii[a] - s.radii[b]
        triples = np.stack([new[row], a, b], axis=1)[gap <= self.tol]
        return np.pad(np.concatenate([triples, wall_bases]), ((0, 0), (0, 1)))

    @staticmethod
    def retries(bases: np.ndarray, block: np.ndarray, retry_depth: int) -> np.ndarray:
        """Bases (3F', 4) next to the blocking spheres ``block`` (F,) of failed ``bases`` (F, 4):
        the blocker with each pair of the base (wall bases: with each sphere and the wall, and
        with both spheres), one generation deeper; none past ``retry_depth``."""
        young = bases[:, 3] < retry_depth
        (a, b, c, depth), x = bases[young].T, block[young]
        wall = c == WALL
        deeper = depth + 1
        return np.concatenate([
            np.stack([a, b, x, deeper], axis=1),
            np.stack([a, np.where(wall, x, c), np.where(wall, WALL, x), deeper], axis=1),
            np.stack([b, np.where(wall, x, c), np.where(wall, WALL, x), deeper], axis=1)])

    def candidates(self, bases: np.ndarray, draw, retry_depth: int):
        """Solve ``bases`` (F, 4) for radii ``draw(F)`` (m); keep the candidates inside the
        boundary that overlap nothing.  Returns ``(base, centre, radius, empty, retry)``: the kept
        candidates' bases (C, 4), centres (C, 3) m and radii (C,) m, the bases without any
        candidate and the retry bases of the blocked candidates."""
        s = self.spheres
        radius = draw(len(bases))
        centres = np.zeros((len(bases), 2, 3))
        ok = np.zeros((len(bases), 2), dtype=bool)
        wall = bases[:, 2] == WALL
        i, j, k = bases[~wall, :3].T
        above, below, solved = tangent_centres(s.positions[i], s.positions[j], s.positions[k],
                                               s.radii[i], s.radii[j], s.radii[k], radius[~wall])
        centres[~wall] = np.stack([above, below], axis=1)
        ok[~wall] = solved[:, None]
        i, j = bases[wall, :2].T
        first, second, ok[wall] = wall_tangent_centres(
            self.boundary, s.positions[i], s.positions[j], s.radii[i], s.radii[j], radius[wall],
            margin=self.tol, tol=self.tol)
        centres[wall] = np.stack([first, second], axis=1)
        centres, radii = centres.reshape(-1, 3), np.repeat(radius, 2)
        trial = np.flatnonzero(ok.ravel())
        trial = trial[self.boundary(centres[trial]) <= -radii[trial]]
        block = self.blocker(centres[trial], radii[trial])
        retry = self.retries(bases[trial[block >= 0] // 2], block[block >= 0], retry_depth)
        trial = trial[block < 0]
        has = np.zeros(len(bases), dtype=bool)
        has[trial // 2] = True
        return bases[trial // 2], centres[trial], radii[trial], bases[~has], retry

    def advance(self, bases: np.ndarray, draw, retry_depth: int) -> np.ndarray:
        """Run the front from ``bases`` (F, 4) until exhausted, radii from ``draw(n) -> (n,) m``,
        following blocked candidates for ``retry_depth`` generations.
        Returns the distinct bases (D, 4), depth reset to 0, on which nothing was placed."""
        pool = _Pool()
        empty = []

        def enqueue(new_bases):
            while len(new_bases):
                chunk, new_bases = new_bases[:self.batch_size], new_bases[self.batch_size:]
                base, centre, radius, none, retry = self.candidates(chunk, draw, retry_depth)
                pool.push(base, centre, radius, np.linalg.norm(centre - self.origin, axis=1))
                empty.append(none)
                new_bases = np.concatenate([retry, new_bases])

        enqueue(bases)
        while len(pool):
            base, centre, radius = pool.pop(self.batch_size)
            block = self.blocker(centre, radius)
            keep = np.flatnonzero(block < 0)
            keep = keep[_first_fit(centre[keep], radius[keep], 2.0 * self.r_max, self.tol)]
            placed = np.zeros(len(radius), dtype=bool)
            placed[keep] = True
            empty.append(base[~placed])
            new = self.add(centre[keep], radius[keep])
            enqueue(np.concatenate([self.bases_around(new),
                                    self.retries(base[block >= 0], block[block >= 0],
                                                 retry_depth)]))
        empty = np.concatenate(empty)
        empty[:, 3] = 0
        return np.unique(empty, axis=0)


def sem_pack(boundary: SDF, r_min: float | None = None, r_max: float | None = None, *,
             radius_list=None, seed: int = 0, refill: bool = True, r_fill_min: float | None = None,
             refill_levels: int = 3, retry_depth: int = 1, batch_size: int = 4096,
             progress: bool = False) -> SEMPacking:
    """Pack spheres inside ``boundary`` by seed expansion; returns an :class:`SEMPacking`.

    Radii are drawn uniformly in [``r_min``, ``r_max``] m, or uniformly from ``radius_list`` (m)
    when given (r_min and r_max then default to its extremes).  ``retry_depth`` generations of
    retries follow a blocked candidate on the front (0: a blocked candidate is dropped).  With
    ``refill``, the bases left empty are retried in ``refill_levels`` rounds of radii falling
    geometrically from r_min to ``r_fill_min`` m (default r_min / 2), each round uniform in its
    sub-range.  ``seed`` seeds the NumPy Generator: the result is a deterministic function of the
    arguments.  ``batch_size`` bases are solved and candidates accepted per vectorised step
    (speed; results differ slightly with it).  ``progress`` shows a tqdm counter on stderr.
    """
    if radius_list is not None:
        radius_list = np.asarray(radius_list, dtype=np.float64).ravel()
        if radius_list.size == 0 or not np.all(np.isfinite(radius_list)):
            raise InputError("radius_list must hold at least one finite radius in m")
        r_min = float(radius_list.min()) if r_min is None else r_min
        r_max = float(radius_list.max()) if r_max is None else r_max
    if r_min is None or r_max is None:
        raise InputError("give r_min and r_max (m), or radius_list")
    if not (np.isfinite(r_min) and np.isfinite(r_max) and 0 < r_min <= r_max):
        raise InputError(f"need 0 < r_min <= r_max, got r_min = {r_min!r} m, r_max = {r_max!r} m")
    if radius_list is not None and (radius_list.min() < r_min or radius_list.max() > r_max):
        raise InputError(f"radius_list must lie within [r_min, r_max] = [{r_min:g}, {r_max:g}] m")
    r_fill_min = 0.5 * r_min if r_fill_min is None else r_fill_min
    if refill and not 0 < r_fill_min <= r_min:
        raise InputError(f"need 0 < r_fill_min <= r_min, got r_fill_min = {r_fill_min!r} m, "
                         f"r_min = {r_min!r} m")
    if refill and refill_levels < 1:
        raise InputError(f"refill_levels must be at least 1, got {refill_levels!r}")
    if retry_depth < 0 or batch_size < 1:
        raise InputError(f"need retry_depth >= 0 and batch_size >= 1, got {retry_depth!r}, "
                         f"{batch_size!r}")

    rng = np.random.default_rng(seed)

    def uniform(lo, hi):
        return lambda n: rng.uniform(lo, hi, n)

    draw = uniform(r_min, r_max) if radius_list is None else lambda n: rng.choice(radius_list, n)
    with tqdm(unit=" spheres", desc="packing front", disable=not progress) as bar:
        seed_radii = draw(4)
        seed_centres = _seed_tetrahedron(boundary, seed_radii)
        packer = _Packer(boundary, r_max, batch_size, seed_centres.mean(axis=0), bar)
        packer.add(seed_centres, seed_radii)
        faces = np.array([[0, 1, 2, 0], [0, 1, 3, 0], [0, 2, 3, 0], [1, 2, 3, 0]])
        empty = packer.advance(faces, draw, retry_depth)
        n_front = packer.spheres.n
        if refill:
            edges = np.geomspace(r_min, r_fill_min, refill_levels + 1)
            for level, (hi, lo) in enumerate(zip(edges[:-1], edges[1:]), start=1):
                bar.set_description(f"refilling {level}/{refill_levels}")
                empty = packer.advance(empty, uniform(lo, hi), retry_depth=0)
    n = packer.spheres.n
    return SEMPacking(packer.spheres.positions[:n].copy(), packer.spheres.radii[:n].copy(), n_front)
