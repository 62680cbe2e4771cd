"""Specimens: packed spheres and their beams, the HDF5 specimen file, and :func:`pack`.

File layout (one HDF5 file per specimen):

- datasets ``positions`` (N, 3) float64 m, ``radii`` (N,) float64 m, ``layer`` (N,) int64,
  ``beam_pairs`` (B, 2) int64 (i < j, indices into the spheres);
- attributes ``generator`` (str), ``parameters`` (JSON string), ``seed`` (int, -1 when not made
  from a seed), ``bpmjax_version`` (str), plus any scalar statistics of the generator
  (``volume_fraction``, ``coordination``, ...).
"""
from __future__ import annotations

import importlib.metadata
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from bpmjax.core.errors import InputError
from bpmjax.packing.bonding import bond_pairs, coordination_number
from bpmjax.packing.sdf import SDF, make_boundary
from bpmjax.packing.sem import sem_pack

DATASETS = ("positions", "radii", "layer", "beam_pairs")
REQUIRED_ATTRS = ("generator", "parameters", "seed", "bpmjax_version")
#: default radii (m): the default 50 mm x 100 mm cylinder then holds about 21,400 spheres after
#: refilling, as the seed paper's UCS specimen (21,432)
DEFAULT_R_MIN = 1.14e-3
DEFAULT_R_MAX = 1.58e-3
#: the most spheres a specimen may hold (a packing asked for more is refused before it starts,
#: a file holding more is refused before it is read): about 100 times the seed paper's specimen
MAX_SPHERES = 2_000_000
#: the most beams a specimen file may hold (16 per sphere of the largest specimen)
MAX_BEAMS = 16 * MAX_SPHERES
#: the most layers (material tags) a specimen may have
MAX_LAYERS = 1024
#: volume fraction of a random sphere packing, for the estimate of a packing's size
PACKING_FRACTION = 0.64


class SpecimenError(InputError):
    """A specimen (or specimen file) that is malformed; the message says what and what to do."""


def bpmjax_version() -> str:
    """The installed bpmjax version, "0.1.0" when running from a source tree."""
    try:
        return importlib.metadata.version("bpmjax")
    except importlib.metadata.PackageNotFoundError:
        return "0.1.0"


def _first(mask) -> int:
    return int(np.flatnonzero(mask)[0])


def _problem(positions, radii, layer, beam_pairs) -> str | None:
    """What is wrong with the four specimen arrays, or None."""
    arrays = dict(positions=positions, radii=radii, layer=layer, beam_pairs=beam_pairs)
    for name, array in arrays.items():
        real = name in ("positions", "radii")
        if array.dtype.kind not in ("fiu" if real else "iu"):
            wanted = "a numeric" if real else "an integer"
            return f"dataset '{name}' has dtype {array.dtype}, expected {wanted} type"
    n = len(radii) if radii.ndim == 1 else -1
    expected = dict(positions=(n, 3), radii=(n,), layer=(n,),
                    beam_pairs=beam_pairs.shape[:1] + (2,))
    if n < 1:
        return f"dataset 'radii' must have shape (N,) with N >= 1, got {radii.shape}"
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            return f"dataset '{name}' has shape {arrays[name].shape}, expected {shape} for N = {n}"
    for name in ("positions", "radii"):
        finite = np.isfinite(arrays[name]).reshape(n, -1).all(axis=1)
        if not np.all(finite):
            k = _first(~finite)
            return f"dataset '{name}' holds NaN or infinite values (sphere {k}: {arrays[name][k].tolist()})"
    if np.any(radii <= 0):
        k = _first(radii <= 0)
        return f"dataset 'radii' holds radii <= 0 (sphere {k} has radius {float(radii[k]):g} m); every radius must be positive"
    if np.any(layer < 0) or np.any(layer >= MAX_LAYERS):
        k = _first((layer < 0) | (layer >= MAX_LAYERS))
        return (f"dataset 'layer' holds layer index {int(layer[k])} (sphere {k}); layers are integers from 0 to "
                f"{MAX_LAYERS - 1}")
    if len(beam_pairs):
        bad = (beam_pairs < 0).any(axis=1) | (beam_pairs >= n).any(axis=1) | (beam_pairs[:, 0] == beam_pairs[:, 1])
        if np.any(bad):
            k = _first(bad)
            return (f"dataset 'beam_pairs' holds indices outside [0, {n}) or self-pairs (row {k}: "
                    f"{beam_pairs[k].tolist()})")
    return None


def _too_large(shapes: dict) -> str | None:
    """Refuse sizes no run can hold before the arrays are read (a damaged header may claim anything)."""
    n = shapes["radii"][0] if len(shapes["radii"]) == 1 else 0
    if n > MAX_SPHERES:
        return f"dataset 'radii' holds {n} spheres, more than the {MAX_SPHERES} a specimen may hold"
    for name, shape in shapes.items():
        size = int(np.prod(shape, dtype=object)) if shape else 1
        limit = 2 * MAX_BEAMS if name == "beam_pairs" else 3 * MAX_SPHERES
        if size > limit:
            return f"dataset '{name}' has shape {shape}, more values than a specimen may hold ({limit})"
    return None


def _frozen(array, dtype) -> np.ndarray:
    out = np.array(array, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Specimen:
    """A packed, bonded specimen.

    positions (N, 3) m; radii (N,) m; layer (N,) int, layer index of each sphere (0 without
    layers); beam_pairs (B, 2) int, the bonded pairs i < j; attrs: generator, parameters (dict),
    seed, bpmjax_version and generator statistics.  Arrays are stored read-only; a malformed
    specimen raises :class:`SpecimenError`.
    """

    positions: np.ndarray
    radii: np.ndarray
    layer: np.ndarray
    beam_pairs: np.ndarray
    attrs: dict = field(default_factory=dict)

    def __post_init__(self):
        arrays = [np.asarray(getattr(self, name)) for name in DATASETS]
        problem = _problem(*arrays)
        if problem:
            raise SpecimenError(f"invalid specimen: {problem}")
        for name, array in zip(DATASETS, arrays):
            dtype = np.float64 if name in ("positions", "radii") else np.int64
            object.__setattr__(self, name, _frozen(array, dtype))
        object.__setattr__(self, "attrs", dict(self.attrs))

    @property
    def n_spheres(self) -> int:
        return len(self.radii)

    @property
    def coordination(self) -> float:
        """Mean number of beams per sphere, 2B/N."""
        return coordination_number(self.beam_pairs, self.n_spheres)


def write_specimen(path, spec: Specimen) -> Path:
    """Write ``spec`` to the HDF5 file ``path`` atomically (a temporary file, then a rename).

    Missing provenance attributes are filled: generator "unknown", parameters {}, seed -1, and
    the running bpmjax version.  Returns the path written.
    """
    path = Path(path)
    attrs = {"generator": "unknown", "parameters": {}, "seed": -1, **spec.attrs,
             "bpmjax_version": spec.attrs.get("bpmjax_version", bpmjax_version())}
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(temporary, "w", track_order=True) as f:
            for name in DATASETS:
                f.create_dataset(name, data=getattr(spec, name), track_times=False)
            for key, value in attrs.items():
                f.attrs[key] = json.dumps(value) if key == "parameters" else value
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def read_specimen(path) -> Specimen:
    """Read and check a specimen file written by :func:`write_specimen`.

    Raises :class:`SpecimenError` naming the file and the fault (not HDF5, corrupt or truncated,
    a missing dataset or attribute, wrong shapes or dtypes, NaN, bad indices) when it is unusable.
    """
    path = Path(path)
    remedy = f"regenerate it, e.g. `bpmjax pack --out {path}`"
    if not path.is_file():
        raise SpecimenError(f"specimen file {path} does not exist; {remedy}")
    if not h5py.is_hdf5(path):
        raise SpecimenError(f"specimen file {path} is not an HDF5 file; {remedy}")
    try:
        with h5py.File(path, "r") as f:
            missing = [name for name in DATASETS if not isinstance(f.get(name), h5py.Dataset)]
            missing += [f"attribute '{key}'" for key in REQUIRED_ATTRS if key not in f.attrs]
            if missing:
                raise SpecimenError(f"specimen file {path} is incomplete: missing "
                                    f"{', '.join(missing)}; {remedy}")
            too_large = _too_large({name: f[name].shape for name in DATASETS})
            if too_large:
                raise SpecimenError(f"specimen file {path} is malformed: {too_large}; {remedy}")
            arrays = [f[name][()] for name in DATASETS]
            attrs = {key: value.item() if isinstance(value, np.generic) else value
                     for key, value in f.attrs.items()}
        attrs["parameters"] = json.loads(attrs["parameters"])
    except SpecimenError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as err:
        raise SpecimenError(f"specimen file {path} is corrupt or truncated ({err}); "
                            f"{remedy}") from err
    problem = _problem(*(np.asarray(a) for a in arrays))
    if problem:
        raise SpecimenError(f"specimen file {path} is malformed: {problem}; {remedy}")
    return Specimen(*arrays, attrs=attrs)


def estimated_spheres(volume: float, r_min: float, r_max: float) -> float:
    """About how many spheres of radii uniform in [r_min, r_max] m fill ``volume`` m^3 (before refilling)."""
    mean_cube = (r_max**4 - r_min**4) / (4.0 * (r_max - r_min)) if r_max > r_min else r_min**3
    return PACKING_FRACTION * volume / (4.0 / 3.0 * np.pi * mean_cube)


def check_packing_size(boundary: SDF, r_min, r_max, radius_list=None):
    """Refuse a packing that would hold more than ``MAX_SPHERES`` spheres, before it starts.

    Radii that are not positive finite numbers are left to the packer's own message."""
    if radius_list is not None:
        radii = np.asarray(radius_list, dtype=np.float64).ravel()
        if radii.size == 0 or not np.all(np.isfinite(radii)) or np.any(radii <= 0):
            return
        r_min = float(radii.min()) if r_min is None else r_min
        r_max = float(radii.max()) if r_max is None else r_max
    try:
        lo, hi = float(r_min), float(r_max)
    except (TypeError, ValueError):
        return
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        return
    with np.errstate(over="ignore"):
        n = estimated_spheres(boundary.volume(), lo, hi)
    if not n <= MAX_SPHERES:
        raise SpecimenError(f"the packing would hold about {n:.3g} spheres (radii {lo:g} to {hi:g} m in "
                            f"{boundary.volume():.3g} m^3), more than the {MAX_SPHERES} a specimen may hold; use "
                            f"larger radii or a smaller specimen (lengths in m)")


def pack(shape: str | SDF = "cylinder", *, diameter: float = 0.05, height: float = 0.1,
         size=(0.1, 0.1, 0.1), layers=None, borehole_radius: float | None = None,
         borehole_center=(0.0, 0.0), r_min: float | None = None, r_max: float | None = None,
         radius_list=None, seed: int = 0, refill: bool = True, r_fill_min: float | None = None,
         refill_levels: int = 3, gap_tolerance: float = 0.05, progress: bool = False) -> Specimen:
    """Pack a specimen by seed expansion, bond it, and return it.  Lengths in m.

    ``shape`` is a boundary (:class:`~bpmjax.packing.sdf.SDF`) or a shape name for
    :func:`~bpmjax.packing.sdf.make_boundary` (``cylinder``, ``box``, ``layers``, ``borehole``)
    with its dimensions (ignored for a boundary).  Radii: uniform in [r_min, r_max] (defaults :data:`DEFAULT_R_MIN`,
    :data:`DEFAULT_R_MAX` unless ``radius_list`` is given), refilling as in
    :func:`~bpmjax.packing.sem.sem_pack`.  Beams join pairs whose gap is below ``gap_tolerance``
    times the mean radius sum (:func:`bpmjax.bonding.bond_pairs`).
    """
    boundary = shape if isinstance(shape, SDF) else make_boundary(
        shape, diameter=diameter, height=height, size=size, layers=layers,
        borehole_radius=borehole_radius, borehole_center=borehole_center)
    if radius_list is None:
        r_min = DEFAULT_R_MIN if r_min is None else r_min
        r_max = DEFAULT_R_MAX if r_max is None else r_max
    if not gap_tolerance >= 0:
        raise SpecimenError(f"gap_tolerance must be >= 0 (a fraction of the mean radius sum), "
                            f"got {gap_tolerance!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SpecimenError(f"seed must be an integer >= 0, got {seed!r}")
    check_packing_size(boundary, r_min, r_max, radius_list)
    packing = sem_pack(boundary, r_min, r_max, radius_list=radius_list, seed=seed, refill=refill,
                       r_fill_min=r_fill_min, refill_levels=refill_levels, progress=progress)
    beams = bond_pairs(packing.positions, packing.radii, gap_tolerance)
    volume = boundary.volume()
    sphere_volume = 4.0 / 3.0 * np.pi * packing.radii**3
    parameters = dict(boundary=boundary.describe(), r_min=r_min, r_max=r_max,
                      radius_list=None if radius_list is None else list(map(float, radius_list)),
                      refill=refill, r_fill_min=r_fill_min, refill_levels=refill_levels,
                      gap_tolerance=gap_tolerance)
    parameters = json.loads(json.dumps(parameters))  # as read back from a file (lists, not tuples)
    attrs = dict(generator="sem", parameters=parameters, seed=int(seed),
                 bpmjax_version=bpmjax_version(), boundary_volume=volume,
                 n_front=packing.n_front,
                 volume_fraction=float(sphere_volume.sum() / volume),
                 volume_fraction_front=float(sphere_volume[:packing.n_front].sum() / volume),
                 coordination=coordination_number(beams, len(packing.radii)))
    return Specimen(packing.positions, packing.radii, boundary.layer_of(packing.positions), beams,
                    attrs)
