"""Specimen boundaries as signed distance functions (SDF), in metres.

An SDF maps points ``(..., 3)`` to signed distances ``(...)``: negative inside, zero on the surface,
positive outside.  A sphere of centre ``c`` and radius ``r`` lies inside a boundary when
``sdf(c) <= -r``.  The primitives (:class:`Cylinder`, :class:`Box`, :class:`Column`) are exact
distances; :class:`Intersection` and :class:`Difference` are exact inside (the only side the packer
tests) and lower bounds outside.  Every boundary also knows its bounding box, its volume and the
layer index of points (0 unless wrapped in :class:`Layered`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from bpmjax.core.errors import InputError

#: midpoint-rule cells per axis used by :meth:`SDF.volume` for composed boundaries
VOLUME_QUADRATURE_CELLS = 160


def _points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {p.shape}")
    return p


def _finite_pair(name: str, value) -> tuple[float, float]:
    pair = tuple(float(v) for v in value)
    if len(pair) != 2 or not all(np.isfinite(pair)):
        raise InputError(f"{name} must be two finite numbers (x, y) in m, got {value!r}")
    return pair


def _require_positive(**values) -> None:
    for name, value in values.items():
        if not (np.isfinite(value) and value > 0):
            raise InputError(f"{name} must be a positive length in m, got {value!r}")


def layer_index(z, interfaces) -> np.ndarray:
    """Layer of each height: the number of interface heights at or below it.

    z (...,) m; interfaces (L,) m, strictly increasing.  Layer 0 lies below ``interfaces[0]``,
    layer L above ``interfaces[-1]``.  Returns int64 of z's shape.
    """
    return np.searchsorted(np.asarray(interfaces, dtype=np.float64), np.asarray(z), side="right")


class SDF:
    """Base class of boundaries: ``sdf(points) -> distances``, ``bounds()``, ``volume()``."""

    def __call__(self, points) -> np.ndarray:
        raise NotImplementedError

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box ``(lo (3,), hi (3,))`` in m containing the inside."""
        raise NotImplementedError

    def volume(self) -> float:
        """Inside volume in m^3.

        Composed boundaries integrate the indicator with the midpoint rule on
        ``VOLUME_QUADRATURE_CELLS``^3 cells of the bounding box (relative error 1e-3 or less for
        the shapes here); primitives override it with the closed form.
        """
        lo, hi = self.bounds()
        n = VOLUME_QUADRATURE_CELLS
        step = (hi - lo) / n
        axes = [lo[k] + step[k] * (np.arange(n) + 0.5) for k in range(3)]
        gx, gy = np.meshgrid(axes[0], axes[1], indexing="ij")
        inside = 0
        for z in axes[2]:
            slab = np.stack([gx, gy, np.full_like(gx, z)], axis=-1)
            inside += int(np.count_nonzero(self(slab) <= 0.0))
        return inside * float(np.prod(step))

    def layer_of(self, points) -> np.ndarray:
        """Layer index (int64, shape ``points.shape[:-1]``) of each point; 0 without layers."""
        return np.zeros(_points(points).shape[:-1], dtype=np.int64)

    def describe(self) -> dict:
        """JSON-ready description: the class name and its fields (nested boundaries described)."""
        out = {"type": type(self).__name__}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            out[field.name] = value.describe() if isinstance(value, SDF) else value
        return out


def _exact_from_components(q: np.ndarray) -> np.ndarray:
    """Exact SDF from per-axis signed excesses ``q (..., k)`` (box-like shapes)."""
    outside = np.sqrt(np.sum(np.maximum(q, 0.0) ** 2, axis=-1))
    return outside + np.minimum(np.max(q, axis=-1), 0.0)


@dataclass(frozen=True)
class Cylinder(SDF):
    """Solid cylinder, axis along z: ``diameter`` and ``height`` in m, axis through ``center``
    (x, y) m, bottom face at z = ``base`` m.  The default is the 50 mm x 100 mm UCS specimen."""

    diameter: float = 0.05
    height: float = 0.1
    center: tuple[float, float] = (0.0, 0.0)
    base: float = 0.0

    def __post_init__(self):
        _require_positive(diameter=self.diameter, height=self.height)
        object.__setattr__(self, "center", _finite_pair("center", self.center))
        object.__setattr__(self, "base", float(self.base))

    def __call__(self, points) -> np.ndarray:
        p = _points(points)
        rho = np.hypot(p[..., 0] - self.center[0], p[..., 1] - self.center[1])
        half = 0.5 * self.height
        q = np.stack([rho - 0.5 * self.diameter, np.abs(p[..., 2] - self.base - half) - half], -1)
        return _exact_from_components(q)

    def bounds(self):
        r = 0.5 * self.diameter
        cx, cy = self.center
        return (np.array([cx - r, cy - r, self.base]),
                np.array([cx + r, cy + r, self.base + self.height]))

    def volume(self) -> float:
        return float(np.pi * 0.25 * self.diameter**2 * self.height)


@dataclass(frozen=True)
class Box(SDF):
    """Rectangular block of ``size`` (lx, ly, lz) m, centred on ``center`` (x, y) m, bottom at
    z = ``base`` m."""

    size: tuple[float, float, float] = (0.1, 0.1, 0.1)
    center: tuple[float, float] = (0.0, 0.0)
    base: float = 0.0

    def __post_init__(self):
        size = tuple(float(v) for v in self.size)
        if len(size) != 3:
            raise InputError(f"size must be three lengths (lx, ly, lz) in m, got {self.size!r}")
        _require_positive(lx=size[0], ly=size[1], lz=size[2])
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "center", _finite_pair("center", self.center))
        object.__setattr__(self, "base", float(self.base))

    def _middle(self) -> np.ndarray:
        return np.array([self.center[0], self.center[1], self.base + 0.5 * self.size[2]])

    def __call__(self, points) -> np.ndarray:
        q = np.abs(_points(points) - self._middle()) - 0.5 * np.asarray(self.size)
        return _exact_from_components(q)

    def bounds(self):
        half = 0.5 * np.asarray(self.size)
        return self._middle() - half, self._middle() + half

    def volume(self) -> float:
        return float(np.prod(self.size))


@dataclass(frozen=True)
class Column(SDF):
    """Infinite vertical cylinder of ``radius`` m about the line (x, y) = ``center`` m: the cutter
    of a borehole.  Unbounded, so only usable as the second operand of :class:`Difference`."""

    radius: float
    center: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        _require_positive(radius=self.radius)
        object.__setattr__(self, "center", _finite_pair("center", self.center))

    def __call__(self, points) -> np.ndarray:
        p = _points(points)
        return np.hypot(p[..., 0] - self.center[0], p[..., 1] - self.center[1]) - self.radius


@dataclass(frozen=True)
class Intersection(SDF):
    """Inside both ``a`` and ``b``: ``max(a, b)``.  Layers are those of ``a``."""

    a: SDF
    b: SDF

    def __call__(self, points) -> np.ndarray:
        return np.maximum(self.a(points), self.b(points))

    def bounds(self):
        (lo_a, hi_a), (lo_b, hi_b) = self.a.bounds(), self.b.bounds()
        return np.maximum(lo_a, lo_b), np.minimum(hi_a, hi_b)

    def layer_of(self, points) -> np.ndarray:
        return self.a.layer_of(points)


@dataclass(frozen=True)
class Difference(SDF):
    """Inside ``a`` and outside ``b``: ``max(a, -b)``.  Bounds and layers are those of ``a``."""

    a: SDF
    b: SDF

    def __call__(self, points) -> np.ndarray:
        return np.maximum(self.a(points), -self.b(points))

    def bounds(self):
        return self.a.bounds()

    def layer_of(self, points) -> np.ndarray:
        return self.a.layer_of(points)


@dataclass(frozen=True)
class Layered(SDF):
    """``body`` cut into horizontal layers at the strictly increasing ``interfaces`` heights (m),
    which must lie strictly inside the body's z range.  Same inside as ``body``."""

    body: SDF
    interfaces: tuple[float, ...]

    def __post_init__(self):
        z = tuple(float(v) for v in np.atleast_1d(self.interfaces))
        lo, hi = self.body.bounds()
        if not z or not np.all(np.isfinite(z)) or np.any(np.diff(z) <= 0):
            raise InputError(f"layer interfaces must be strictly increasing heights in m, got {z}")
        if z[0] <= lo[2] or z[-1] >= hi[2]:
            raise InputError(f"layer interfaces {z} m must lie strictly between the body's bottom "
                             f"{lo[2]:g} m and top {hi[2]:g} m")
        object.__setattr__(self, "interfaces", z)

    def __call__(self, points) -> np.ndarray:
        return self.body(points)

    def bounds(self):
        return self.body.bounds()

    def volume(self) -> float:
        return self.body.volume()

    def layer_of(self, points) -> np.ndarray:
        return layer_index(_points(points)[..., 2], self.interfaces)


def borehole(body: SDF, radius: float, center=(0.0, 0.0)) -> Difference:
    """``body`` with a vertical borehole of ``radius`` m about (x, y) = ``center`` m removed.

    The hole must lie inside the body's horizontal extent (a hole that misses the body is refused).
    """
    hole = Column(radius, center)
    lo, hi = body.bounds()
    cx, cy = hole.center
    if cx - radius <= lo[0] or cx + radius >= hi[0] or cy - radius <= lo[1] or cy + radius >= hi[1]:
        raise InputError(f"borehole of radius {radius:g} m at ({cx:g}, {cy:g}) m does not fit "
                         f"inside the body's x range [{lo[0]:g}, {hi[0]:g}] m and y range "
                         f"[{lo[1]:g}, {hi[1]:g}] m")
    return Difference(body, hole)


SHAPES = ("cylinder", "box", "layers", "borehole")


def make_boundary(shape: str = "cylinder", *, diameter: float = 0.05, height: float = 0.1,
                  size=(0.1, 0.1, 0.1), layers=None, borehole_radius: float | None = None,
                  borehole_center=(0.0, 0.0)) -> SDF:
    """Boundary from a shape name, lengths in m.

    ``cylinder``: :class:`Cylinder` (``diameter``, ``height``); ``box``: :class:`Box` (``size``);
    ``layers``: a box cut at the ``layers`` interface heights (required); ``borehole``: a box with
    a vertical hole (``borehole_radius`` required, ``borehole_center``).  ``layers`` given with any
    other shape tags its layers too.
    """
    if shape not in SHAPES:
        raise InputError(f"unknown shape {shape!r}: choose one of {', '.join(SHAPES)}")
    if shape == "layers" and not layers:
        raise InputError("shape 'layers' needs the layer interface heights (--layers z1 z2 ...)")
    if shape == "borehole" and borehole_radius is None:
        raise InputError("shape 'borehole' needs the hole radius (--borehole-radius)")
    body: SDF = Cylinder(diameter, height) if shape == "cylinder" else Box(size)
    if layers:
        body = Layered(body, tuple(layers))
    if shape == "borehole":
        body = borehole(body, borehole_radius, borehole_center)
    return body
