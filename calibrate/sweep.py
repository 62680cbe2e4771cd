"""Batched parameter sweeps of the UCS test: one ``vmap`` over members, sharded over devices.

``sweep(setup, table)`` runs the UCS scene of ``setup`` (``bpmjax.ucs.build_ucs``) for every
row of ``table`` ({parameter: (M,) values, SI}) as one batched program: a fixed number of
steps for every member (a batch cannot stop member by member), in chunks of ``batch_size``
members (``"auto"``: what fits a memory budget, see :func:`auto_batch_size`).  It returns
the curves on a common strain grid and the derived metrics of every member (the UCS
scene's own ``bpmjax.ucs.summarize``, so a sweep member and a single run give the same
numbers), a per-member status (the engine's error bits; 0 = sound) and, optionally, the
gradient of each metric with respect to each swept parameter (one ``vmap`` of ``jacrev``).

Designs (:func:`design`): full grid, Latin hypercube or Sobol (``scipy.stats.qmc``) over
any subset of the parameters, each on a linear or a log range.

Sweepable parameters (SI): the beam parameters of the calibration (``youngs_modulus`` Pa,
``strain_threshold``, ``angle_threshold`` rad, ``diameter_ratio``, ``weibull_modulus``)
and two loading factors, ``platen_speed`` (m/s) and ``time_step_factor`` (x the set-up's
time step).  The beam modulus is swept by similarity (``calibrate.simulator``): the time
step, platen speed and viscous damping follow sqrt(E_b), so every member is as
quasi-static as the base run and covers the same strain.  ``platen_speed`` and
``time_step_factor`` stretch a member's strain axis; its curve is interpolated onto the
common grid (NaN past its own end).

Members are independent: a member that blows up (an unstable time step, say) sets its own
error bits and NaNs and is reported as failed; the others are untouched.  The one shared
decision is the contact list's rebuild (``NeighbourSpec.batch_axis``): any member needing
a rebuild rebuilds every member's list, which is exact (a list may always be rebuilt
early) and keeps the rebuild under ``lax.cond`` instead of a per-member select that would
rebuild every step.  A contact-list overflow in a sound member grows the capacity and
reruns the chunk, as the single-run host loop does.

More than one device: members are laid out over a ``jax.sharding.Mesh`` of all visible
devices (``NamedSharding(mesh, P("devices"))``) and the batched program is a ``jax.shard_map``
over it: each device runs the ``vmap`` of its own members, and the shared decisions (rebuild,
contacts, walls) are shared among a device's members only, so the devices never wait for each
other inside a step.  Letting ``jit`` partition one global ``vmap`` instead turned every shared
decision into a cross-device all-reduce per step: on 2 CPU host devices (2 cores, 412 spheres,
16 members, float32) 0.384 s per member against 0.190 s with ``shard_map`` and 0.32 s for the
loop of single runs (load ~1).  On CPU the host's cores become devices only when asked for
before JAX starts (``jax_num_cpu_devices``, :func:`use_cpu_cores`; ``bpmjax-calibrate sweep``
does it: one device per core).  On several hosts, call
``jax.distributed.initialize()`` in every process first (same script, same sweep file):
``jax.devices()`` is then the global device list, every process builds the same design,
the inputs are made with ``jax.make_array_from_callback`` (each process supplies its own
shards) and the outputs are gathered with ``multihost_utils.process_allgather``; only
process 0 writes files.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from typing import Callable, Sequence

import h5py
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from scipy.stats import qmc
from tqdm import tqdm

from bpmjax.contacts import neighbours
from bpmjax.core.errors import MAX_REALLOCATIONS, Error, InputError, SimulationError, describe
from bpmjax.io.config import SceneError, read_toml, validate_section
from bpmjax.io.plots import save_figure, subplots
from bpmjax.scenes.metrics import labelled
from bpmjax.scenes.ucs import (CURVE_COLUMNS, build_ucs, config_toml, load_config, load_specimen, metric_strain,
                               stop_index, summarize)
from calibrate.defaults import DEFAULT_CONFIG
from calibrate.fit import soft_metrics

from .ensemble import default_threads
from .simulator import UCSProblem

AXIS = "members"
DEVICE_AXIS = "devices"
#: sweepable parameters and their units
PARAMETERS = {
    "youngs_modulus": "Pa",
    "strain_threshold": "1",
    "angle_threshold": "rad",
    "diameter_ratio": "1",
    "weibull_modulus": "1",
    "platen_speed": "m/s",
    "time_step_factor": "1",
}
#: metrics kept per member (keys of ``bpmjax.ucs.summarize``) and their units
METRICS = {
    "ucs_mpa": "MPa",
    "young_gpa": "GPa",
    "young_secant_gpa": "GPa",
    "poisson": "1",
    "peak_strain": "1",
    "crack_initiation_mpa": "MPa",
    "broken_fraction": "1",
    "quasi_static_error": "1",
}
#: metrics with a gradient (the differentiable definitions of ``calibrate.fit.soft_metrics``)
GRADIENT_METRICS = {"ucs_mpa": "MPa", "young_gpa": "GPa", "poisson": "1", "peak_strain": "1"}
CURVES = ("axial_stress_MPa", "lateral_strain", "stress_top_MPa", "stress_bottom_MPa", "broken_beams", "gauge_axial_strain")
ERR_NONFINITE_CURVE = int(Error.NAN)  # a NaN in a member's curve is reported with the NaN bit


# ------------------------------------------------------------------ designs
@dataclasses.dataclass(frozen=True)
class Range:
    """One swept parameter: ``low``..``high`` (SI), ``scale`` "linear" or "log", ``levels`` (grid)."""

    name: str
    low: float
    high: float
    scale: str = "linear"
    levels: int = 3

    def __post_init__(self):
        if self.name not in PARAMETERS:
            raise ValueError(f"unknown parameter {self.name!r}; sweepable: {', '.join(PARAMETERS)}")
        if self.scale not in ("linear", "log"):
            raise ValueError(f"{self.name}: scale must be 'linear' or 'log', got {self.scale!r}")
        if not (math.isfinite(self.low) and math.isfinite(self.high)) or self.high < self.low:
            raise ValueError(f"{self.name}: need finite low <= high, got {self.low!r}, {self.high!r}")
        if self.scale == "log" and self.low <= 0:
            raise ValueError(f"{self.name}: a log range needs low > 0, got {self.low!r}")
        if self.low <= 0 and self.name != "weibull_modulus":
            raise ValueError(f"{self.name}: must be positive, got low = {self.low!r}")
        if self.levels < 1:
            raise ValueError(f"{self.name}: levels must be >= 1, got {self.levels!r}")

    def from_unit(self, u):
        u = np.asarray(u, float)
        if self.scale == "log":
            return np.exp(np.log(self.low) + u * (np.log(self.high) - np.log(self.low)))
        return self.low + u * (self.high - self.low)


def design(ranges: Sequence[Range], kind: str = "lhs", members: int | None = None, seed: int = 0) -> dict:
    """Parameter table {name: (M,) values} of a ``"grid"``, ``"lhs"`` or ``"sobol"`` design.

    grid: every combination of each range's ``levels`` (ends included; M = product of the
    levels).  lhs / sobol: ``members`` points of ``scipy.stats.qmc.LatinHypercube`` /
    scrambled ``Sobol`` (seeded; Sobol is balanced for a power of two).
    """

    ranges = list(ranges)
    if not ranges:
        raise ValueError("a design needs at least one parameter range")
    names = [r.name for r in ranges]
    if len(set(names)) != len(names):
        raise ValueError(f"a parameter appears twice: {names}")
    if kind == "grid":
        axes = [np.linspace(0.0, 1.0, r.levels) if r.levels > 1 else np.array([0.5]) for r in ranges]
        unit = np.array(list(itertools.product(*axes)), float)
    elif kind in ("lhs", "sobol"):
        if not members or members < 1:
            raise ValueError(f"a {kind} design needs members >= 1, got {members!r}")
        if kind == "lhs":
            unit = qmc.LatinHypercube(d=len(ranges), seed=seed).random(members)
        else:
            sampler = qmc.Sobol(d=len(ranges), scramble=True, seed=seed)
            m = math.log2(members)
            unit = sampler.random_base2(int(m)) if m == int(m) else sampler.random(members)
    else:
        raise ValueError(f"design must be 'grid', 'lhs' or 'sobol', got {kind!r}")
    return {r.name: r.from_unit(unit[:, i]) for i, r in enumerate(ranges)}


# ------------------------------------------------------------------ devices
def use_cpu_cores(n: int | None = None) -> int:
    """Make the CPU backend ``n`` devices (default: the cores this process may use), so a sweep on CPU runs
    one share of its members per core (a ``shard_map``: see the module docstring).

    The command calls it, never the library at import: it is a process-wide JAX setting, valid only before
    JAX starts its backends.  Left alone (returns 0) when the user chose already (``JAX_NUM_CPU_DEVICES``,
    or ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``), when ``n`` is 1 or below, or when
    the backends have started (the setting cannot change then).  Returns the count it set.
    """
    if os.environ.get("JAX_NUM_CPU_DEVICES") or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return 0
    if n is None:
        n = default_threads()
    if n <= 1:
        return 0
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:  # the backends are up: too late, keep what there is
        return 0
    return int(n)


# ------------------------------------------------------------------ batch size
def _available_bytes() -> int:
    dev = jax.devices()[0]
    try:
        stats = dev.memory_stats()
        if stats and "bytes_limit" in stats:
            return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    except Exception:  # CPU devices have no memory stats
        pass
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 4 << 30


def member_bytes(setup, n_points: int, curve_every: int, gradients: bool) -> int:
    """Estimated memory of one member (bytes): a model, not a measurement.

    Forward: the state (carried by the scan) and the step's beam and contact temporaries,
    taken as 40 states (a step holds per-beam frames, rotations and loads: tens of
    floats per beam).  Gradients: ``UCSProblem`` checkpoints each curve point, so the
    backward pass keeps ``n_points`` states plus one chunk's residuals (``curve_every`` x
    about 10 states).  ``benchmarks/bench_sweep.py`` reports the real peak beside it.
    """
    state = sum(int(np.asarray(leaf).nbytes) for leaf in jax.tree_util.tree_leaves(setup.state))
    total = 40 * state
    if gradients:
        total += (n_points + 10 * curve_every) * state
    return int(total)


def auto_batch_size(setup, n_points: int, curve_every: int, gradients: bool = False, n_devices: int = 1,
                    fraction: float = 0.5, cap: int = 256) -> int:
    """Members per chunk: ``fraction`` of the free memory (per device) over :func:`member_bytes`,
    at most ``cap`` per device, a multiple of the device count.

    On CPU: one member per device.  There a member's step is compute-bound on one core, and a ``vmap``
    of several members per device costs more per member than one alone once beams break and the
    members' contacts differ (``benchmarks/bench_sweep.py``, 412 spheres to 0.4 % strain, 2 cores, one
    device per core, load 1-1.8: 3.30 members/s at one member per device, 2.53 at 2, 2.31 at 8, 2.19 at 16).
    """
    if jax.devices()[0].platform == "cpu":
        return n_devices
    per_device = max(1, int(fraction * _available_bytes() // max(member_bytes(setup, n_points, curve_every, gradients), 1)))
    return n_devices * max(1, min(per_device, cap))


# ------------------------------------------------------------------ the batched program
@dataclasses.dataclass
class SweepResult:
    """What a sweep gives (numpy; SI unless the name says; see ``METRICS``/``PARAMETERS`` for units)."""

    parameters: dict  # name -> (M,)
    strain: np.ndarray  # (P,) common axial strain grid
    curves: dict  # name -> (M, P) on the common grid (NaN past a member's own end)
    metrics: dict  # name -> (M,)
    status: np.ndarray  # (M,) int32 error bits, 0 = sound
    messages: list  # (M,) text of the status
    gradients: dict | None  # metric -> {parameter -> (M,)} d metric / d parameter (metric unit per SI unit)
    seconds: float
    batch_size: int
    n_steps: int

    @property
    def ok(self) -> np.ndarray:
        return self.status == 0


class Sweeper:
    """The compiled batched run of one UCS set-up over the parameters ``names``.

    ``run_chunk(values)`` runs one chunk ({name: (b,)} with b <= batch_size; padded inside
    to the batch size, so one program is compiled) and returns per-member numpy results.
    """

    def __init__(self, setup, names: Sequence[str], strain_end: float | None = None, n_points: int = 50,
                 gradients: bool = False, devices=None):
        self.names = tuple(names)
        for n in self.names:
            if n not in PARAMETERS:
                raise ValueError(f"unknown parameter {n!r}; sweepable: {', '.join(PARAMETERS)}")
        spec = setup.model.spec
        if "weibull_modulus" in self.names and not spec.disorder:
            raise InputError("weibull_modulus is swept but the UCS config has no disorder: set [beams] weibull_modulus")
        self.gradients = gradients
        self.devices = list(devices if devices is not None else jax.devices())
        if gradients and spec.breakage == "hard":
            # the hard mask has no derivative: run hard forward with the soft derivative backward
            spec = dataclasses.replace(spec, breakage="straight_through")
        self.setup = self._with_batch_axis(setup, spec)
        end = strain_end if strain_end is not None else setup.config["loading"]["strain_limit"]
        # the record has the UCS scene's own resolution ([simulation] curve_every): metrics come
        # from it, exactly as a single run's; n_points only sets what is stored
        self.curve_every = setup.curve_every
        self.n_record = setup.steps_to(end) // self.curve_every
        self.n_points = n_points
        self.problem = UCSProblem(self.setup, self.n_record, self.curve_every, names=self.names)
        self._compiled = None
        self.mesh = None
        if len(self.devices) > 1 or jax.process_count() > 1:

            self.mesh = Mesh(np.asarray(self.devices), (DEVICE_AXIS,))

    @staticmethod
    def _with_batch_axis(setup, spec):
        c = spec.contacts
        if c is not None and c.neighbours is not None:
            c = dataclasses.replace(c, neighbours=dataclasses.replace(c.neighbours, batch_axis=AXIS))
            spec = dataclasses.replace(spec, contacts=c)
        return dataclasses.replace(setup, model=dataclasses.replace(setup.model, spec=spec))

    @property
    def n_steps(self) -> int:
        return self.problem.n_steps

    def strain_grid(self) -> np.ndarray:
        """The common strain grid the curves are stored on: ``n_points`` points from the reference run's
        first curve point to its last."""
        ref = self.problem.strain_grid()
        # a hair inside both ends: a member's recorded strains (mean time x speed) carry round-off
        return np.linspace(ref[0] * (1 + 1e-9), ref[-1] * (1 - 1e-9), self.n_points)

    # -- one member (traced)
    def _member(self, values):
        prob = self.problem

        def run(v):
            out = prob.curve(v)
            # on the strain the UCS scene's summary takes its metrics on ([loading] strain_measure)
            m = soft_metrics(metric_strain(prob.setup.config, out), out["axial_stress_MPa"], out["lateral_strain"])
            # soft_metrics names the tangent modulus "young"
            soft = labelled({"ucs": m["ucs"], "young_tangent": m["young"], "poisson": m["poisson"],
                             "peak_strain": m["peak_strain"]})
            return soft, out

        if not self.gradients:
            _, out = run(values)
            return out, None
        jac, out = jax.jacrev(run, has_aux=True)(values)
        return out, jac

    def _build(self):
        fn = jax.vmap(self._member, axis_name=AXIS)
        if self.mesh is not None:
            # each device its own members' vmap, decisions shared within the device (module docstring); no
            # replication check (check_vma): every output is per member, split like the inputs
            fn = jax.shard_map(fn, mesh=self.mesh, in_specs=PartitionSpec(DEVICE_AXIS),
                               out_specs=PartitionSpec(DEVICE_AXIS), check_vma=False)
        return jax.jit(fn)

    def _inputs(self, values: dict, b: int):
        dtype = self.setup.params.dt.dtype
        host = {k: np.asarray(values[k], dtype) for k in self.names}
        if self.mesh is None:
            return {k: jnp.asarray(v) for k, v in host.items()}

        sharding = NamedSharding(self.mesh, PartitionSpec(DEVICE_AXIS))
        return {k: jax.make_array_from_callback((b,), sharding, lambda idx, v=v: v[idx]) for k, v in host.items()}

    @staticmethod
    def _gather(tree):
        if jax.process_count() > 1:

            tree = multihost_utils.process_allgather(tree, tiled=True)
        return jax.tree_util.tree_map(np.asarray, tree)

    def run_chunk(self, values: dict, batch_size: int) -> dict:
        n = len(np.asarray(values[self.names[0]]))
        nd = len(self.devices)
        b = int(math.ceil(max(batch_size, n) / nd) * nd)
        # pad with copies of the first member (results dropped): one compiled shape
        padded = {k: np.concatenate([np.asarray(values[k], float), np.full(b - n, float(np.asarray(values[k])[0]))])
                  for k in self.names}
        for _ in range(MAX_REALLOCATIONS + 1):
            if self._compiled is None:
                self._compiled = self._build()
            out, jac = self._gather(self._compiled(self._inputs(padded, b)))
            err = np.asarray(out["error"]).astype(np.int64)
            nan = ~np.all(np.isfinite(out["axial_stress_MPa"]), axis=1)
            sound = (err & ~int(Error.NEIGHBOUR_OVERFLOW)) == 0
            if np.any((err[:n] & int(Error.NEIGHBOUR_OVERFLOW) != 0) & sound[:n] & ~nan[:n]):
                self._grow_contacts()
                continue
            break
        else:
            raise SimulationError(f"the contact list still overflowed after {MAX_REALLOCATIONS} reallocations (capacity "
                               f"{self.setup.model.spec.contacts.neighbours.capacity} pairs): the specimen is denser "
                               f"than the list allows; raise [contacts] capacity_factor or lower [contacts] skin")
        status = (err | np.where(nan, ERR_NONFINITE_CURVE, 0))[:n].astype(np.int32)
        res = {k: np.asarray(v)[:n] for k, v in out.items()}
        res["status"] = status
        if jac is not None:
            res["jacobian"] = {m: {p: np.asarray(jac[m][p])[:n] for p in self.names} for m in jac}
        return res

    def _grow_contacts(self):

        spec = self.setup.model.spec
        c = spec.contacts
        c = dataclasses.replace(c, neighbours=neighbours.reallocate(c.neighbours, 2.0))
        spec = dataclasses.replace(spec, contacts=c)
        self.setup = dataclasses.replace(self.setup, model=dataclasses.replace(self.setup.model, spec=spec))
        self.problem = UCSProblem(self.setup, self.n_record, self.curve_every, names=self.names)
        self._compiled = None

    # -- host post-processing of one member
    def member_result(self, values: dict, raw: dict, i: int) -> dict:
        """Curves on the common grid and metrics of member ``i`` of a chunk's ``raw`` output.

        The metrics are the UCS scene's own (``bpmjax.scenes.ucs.summarize``) on the member's full
        record up to where a single run would have stopped (``stop_index``): a fixed-length
        member runs on past failure, a single run does not.
        """

        own = {k: np.asarray(raw[k][i], float) for k in CURVE_COLUMNS}
        status = int(raw["status"][i])
        grid = self.strain_grid()
        curves = {k: np.interp(grid, own["axial_strain"], own[k], left=np.nan, right=np.nan) for k in CURVES}
        metrics = {k: float("nan") for k in METRICS}
        if status == 0:
            end = stop_index(own, self.setup.config["loading"]["stop_fraction"])
            s = summarize(self.setup, {k: v[: end + 1] for k, v in own.items()}, (end + 1) * self.curve_every, 0.0)
            metrics = {k: float(s[k]) for k in METRICS}
        return {"curves": curves, "metrics": metrics, "status": status,
                "message": "ok" if status == 0 else describe(status)}


def sweep(setup, table: dict, *, strain_end: float | None = None, n_points: int = 50, batch_size="auto",
          gradients: bool = False, devices=None, progress: bool = False,
          on_chunk: Callable | None = None) -> SweepResult:
    """Run the UCS test of ``setup`` for every member of ``table`` ({name: (M,)} SI values).

    ``strain_end``: axial strain every member runs to (default the config's [loading]
    strain_limit); ``n_points`` curve points.  ``batch_size``: members per chunk (an int,
    or "auto").  ``devices``: the mesh (default all visible).  ``on_chunk(indices,
    results)`` is called after each chunk (the CLI writes the file there).
    """
    names = list(table)
    values = {k: np.asarray(table[k], float).ravel() for k in names}
    m = len(values[names[0]])
    if any(len(v) != m for v in values.values()):
        raise ValueError("every parameter of the table needs the same number of members")
    sweeper = Sweeper(setup, names, strain_end, n_points, gradients, devices)
    return run_members(sweeper, values, np.arange(m), batch_size, progress, on_chunk)


def run_members(sweeper: Sweeper, values: dict, todo, batch_size="auto", progress: bool = False,
                on_chunk: Callable | None = None, result: SweepResult | None = None) -> SweepResult:
    """Run the members ``todo`` (indices into ``values``) in chunks; fills and returns ``result``."""
    names = sweeper.names
    nd = len(sweeper.devices)
    if batch_size == "auto":
        batch_size = auto_batch_size(sweeper.setup, sweeper.n_record, sweeper.curve_every, sweeper.gradients, nd)
    batch_size = int(math.ceil(min(int(batch_size), max(len(todo), 1)) / nd) * nd)
    if result is None:
        result = empty_result(sweeper, values, batch_size)
    t0 = time.perf_counter()
    bar = None
    if progress:

        bar = tqdm(total=len(todo), desc="sweep", unit="member", dynamic_ncols=True)
    try:
        for start in range(0, len(todo), batch_size):
            idx = np.asarray(todo[start:start + batch_size])
            chunk_values = {k: values[k][idx] for k in names}
            raw = sweeper.run_chunk(chunk_values, batch_size)
            for j, i in enumerate(idx):
                r = sweeper.member_result(chunk_values, raw, j)
                for k in CURVES:
                    result.curves[k][i] = r["curves"][k]
                for k in METRICS:
                    result.metrics[k][i] = r["metrics"][k]
                result.status[i] = r["status"]
                result.messages[i] = r["message"]
                if result.gradients is not None:
                    for mk in GRADIENT_METRICS:
                        for p in names:
                            result.gradients[mk][p][i] = raw["jacobian"][mk][p][j]
            result.seconds += time.perf_counter() - t0
            t0 = time.perf_counter()
            if on_chunk is not None:
                on_chunk(idx, result)
            if bar is not None:
                bar.update(len(idx))
                bar.set_postfix_str(f"failed={int(np.sum(result.status[todo[:start + len(idx)]] != 0))}")
    finally:
        if bar is not None:
            bar.close()
    return result


def empty_result(sweeper: Sweeper, values: dict, batch_size: int) -> SweepResult:
    m = len(values[sweeper.names[0]])
    p = sweeper.n_points
    grads = None
    if sweeper.gradients:
        grads = {mk: {k: np.full(m, np.nan) for k in sweeper.names} for mk in GRADIENT_METRICS}
    return SweepResult(
        parameters={k: np.asarray(values[k], float) for k in sweeper.names},
        strain=sweeper.strain_grid(),
        curves={k: np.full((m, p), np.nan) for k in CURVES},
        metrics={k: np.full(m, np.nan) for k in METRICS},
        status=np.full(m, -1, np.int32),
        messages=["not run"] * m,
        gradients=grads,
        seconds=0.0,
        batch_size=batch_size,
        n_steps=sweeper.n_steps,
    )


# ------------------------------------------------------------------ sweep files (the CLI)
SWEEP_SCHEMA = {
    "design": ("str", "lhs"),
    "members": ("count", 16),
    "seed": ("natural", 0),
    "batch_size": (None, "auto"),
    "gradients": ("bool", False),
    "strain_end": ("open_fraction", None),
    "n_points": ("count", 50),
    "config": ("str", None),
    "specimen": ("str", None),
}
RANGE_SCHEMA = {"low": ("number", None), "high": ("number", None), "scale": ("str", "linear"), "levels": ("count", 3)}
#: the most members a sweep file may ask for (sweep.h5 keeps every member's curves and metrics)
MAX_MEMBERS = 100_000
#: the most points per stored curve ([sweep] n_points)
MAX_POINTS = 10_000


@dataclasses.dataclass
class SweepFile:
    """A validated sweep file: ``[sweep]`` options and ``[parameters.NAME]`` ranges (SI)."""

    path: str
    text: str
    options: dict
    ranges: list

    def table(self) -> dict:
        o = self.options
        return design(self.ranges, o["design"], o["members"], o["seed"])


def read_sweep_file(path: str, text: str | None = None) -> SweepFile:
    """Read and check a sweep file; errors name the file, the table and the key (SceneError)."""

    text, data = read_toml(path, text)
    for section in data:
        if section not in ("sweep", "parameters"):
            raise SceneError(f"{path}: unknown section [{section}]; a sweep file has [sweep] and [parameters.NAME]")
    opts = validate_section(path, "sweep", data.get("sweep", {}), SWEEP_SCHEMA)
    if opts["design"] not in ("grid", "lhs", "sobol"):
        raise SceneError(f'{path}: [sweep] design: expected "grid", "lhs" or "sobol", got {opts["design"]!r}')
    b = opts["batch_size"]
    if not (b == "auto" or (isinstance(b, int) and not isinstance(b, bool) and b >= 1)):
        raise SceneError(f'{path}: [sweep] batch_size: expected "auto" or a positive integer, got {str(b)[:40]!r}')
    if opts["members"] > MAX_MEMBERS:
        raise SceneError(f"{path}: [sweep] members: {opts['members']} members; a sweep file may ask for at most "
                         f"{MAX_MEMBERS} (run a larger design as several sweeps)")
    if not 3 <= opts["n_points"] <= MAX_POINTS:
        raise SceneError(f"{path}: [sweep] n_points: expected 3 to {MAX_POINTS} points per curve, got {opts['n_points']}")
    here = os.path.dirname(os.path.abspath(path)) if path and not path.startswith("<") else os.getcwd()
    for key in ("config", "specimen"):
        if opts[key] is not None and not os.path.isabs(opts[key]):
            opts[key] = os.path.join(here, opts[key])
    params = data.get("parameters")
    if not isinstance(params, dict) or not params:
        raise SceneError(f"{path}: no [parameters.NAME] table: name at least one of {', '.join(PARAMETERS)} "
                         f"with low and high (SI units)")
    ranges = []
    for name, given in params.items():
        where = f"parameters.{name}"
        if name not in PARAMETERS:
            raise SceneError(f"{path}: [{where}]: unknown parameter; sweepable: "
                             + ", ".join(f"{k} ({u})" for k, u in PARAMETERS.items()))
        r = validate_section(path, where, given, RANGE_SCHEMA)
        for key in ("low", "high"):
            if r[key] is None:
                raise SceneError(f"{path}: [{where}] {key}: required ({PARAMETERS[name]})")
        if name == "weibull_modulus" and r["low"] <= 0:  # every swept parameter is positive
            raise SceneError(f"{path}: [{where}] low: must be positive (a Weibull modulus), got {r['low']:g}")
        if r["levels"] > MAX_MEMBERS:
            raise SceneError(f"{path}: [{where}] levels: at most {MAX_MEMBERS}, got {r['levels']}")
        try:
            ranges.append(Range(name, r["low"], r["high"], r["scale"], r["levels"]))
        except ValueError as e:
            raise SceneError(f"{path}: [{where}]: {e}") from None
    if opts["design"] == "grid":
        size = math.prod(r.levels for r in ranges)
        if size > MAX_MEMBERS:
            raise SceneError(f"{path}: [parameters.*] levels: the grid has {size} members (the product of the levels); "
                             f"a sweep file may ask for at most {MAX_MEMBERS}: use fewer levels")
    return SweepFile(path, text, opts, ranges)


def _write_h5(path: str, result: SweepResult, done: np.ndarray, attrs: dict):
    """The whole file, written to ``path.tmp`` and renamed: a stop mid-write never corrupts it."""

    tmp = path + ".tmp"
    with h5py.File(tmp, "w") as f:
        for k, v in attrs.items():
            f.attrs[k] = v
        g = f.create_group("parameters")
        for k, v in result.parameters.items():
            g.create_dataset(k, data=v).attrs["units"] = PARAMETERS[k]
        f.create_dataset("strain", data=result.strain).attrs["units"] = "1 (axial strain, compression positive)"
        g = f.create_group("curves")
        for k, v in result.curves.items():
            g.create_dataset(k, data=v).attrs["units"] = "MPa" if k.endswith("MPa") else "1"
        g = f.create_group("metrics")
        for k, v in result.metrics.items():
            g.create_dataset(k, data=v).attrs["units"] = METRICS[k]
        f.create_dataset("status", data=result.status).attrs["meaning"] = (
            "engine error bits (bpmjax.core.errors.Error): 0 sound, -1 not run; status_text says why")
        f.create_dataset("status_text", data=np.asarray(result.messages, dtype=object), dtype=h5py.string_dtype())
        f.create_dataset("done", data=done)
        if result.gradients is not None:
            g = f.create_group("gradients")
            g.attrs["meaning"] = ("d metric / d parameter at each member (metric unit per parameter SI unit), of the "
                                  "differentiable metric definitions (softmax peak, Gaussian 50 % window: "
                                  "calibrate.fit.soft_metrics) through a straight-through run")
            for mk, per in result.gradients.items():
                gm = g.create_group(mk)
                for p, v in per.items():
                    gm.create_dataset(p, data=v).attrs["units"] = f"{GRADIENT_METRICS[mk]} / {PARAMETERS[p]}"
    os.replace(tmp, path)


def read_sweep_h5(path: str) -> tuple[SweepResult, np.ndarray, dict]:
    """(result, done mask, attributes) of a ``sweep.h5``."""

    with h5py.File(path, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        grads = None
        if "gradients" in f:
            grads = {mk: {p: f["gradients"][mk][p][()] for p in f["gradients"][mk]} for mk in f["gradients"]}
        res = SweepResult(
            parameters={k: f["parameters"][k][()] for k in f["parameters"]},
            strain=f["strain"][()],
            curves={k: f["curves"][k][()] for k in f["curves"]},
            metrics={k: f["metrics"][k][()] for k in f["metrics"]},
            status=f["status"][()],
            messages=[s.decode() if isinstance(s, bytes) else str(s) for s in f["status_text"][()]],
            gradients=grads,
            seconds=float(attrs.get("seconds", 0.0)),
            batch_size=int(attrs.get("batch_size", 0)),
            n_steps=int(attrs.get("n_steps", 0)),
        )
        done = f["done"][()].astype(bool)
    return res, done, attrs


def run_sweep_file(path: str, out_dir: str, overwrite: bool = False, progress: bool = True,
                   on_chunk: Callable | None = None, log=print) -> SweepResult:
    """The CLI's job: run (or resume) the sweep of ``path``; writes ``out_dir/sweep.h5`` and ``sweep.png``.

    An existing ``sweep.h5`` of the same sweep file is resumed: members marked done are
    kept and never rerun, the rest run in chunks.  One of another sweep file is refused
    unless ``overwrite``.
    """


    sf = read_sweep_file(path)
    o = sf.options
    cfg = load_config(o["config"] or DEFAULT_CONFIG)
    table = sf.table()
    names = list(table)
    m = len(table[names[0]])
    os.makedirs(out_dir, exist_ok=True)
    h5_path = os.path.join(out_dir, "sweep.h5")
    result, done = None, np.zeros(m, bool)
    if os.path.exists(h5_path) and not overwrite:
        old, old_done, attrs = read_sweep_h5(h5_path)
        if attrs.get("sweep") != sf.text:
            raise SceneError(f"{h5_path} holds another sweep (its [sweep]/[parameters] differ from {path}): "
                             f"choose another --out, or pass --overwrite to discard it")
        result, done = old, old_done
        log(f"resuming {h5_path}: {int(done.sum())} of {m} members done, {m - int(done.sum())} to run")
    specimen = load_specimen(cfg, o["specimen"])
    setup = build_ucs(cfg, specimen=specimen)
    sweeper = Sweeper(setup, names, o["strain_end"], o["n_points"], o["gradients"])
    nd = len(sweeper.devices)
    batch = o["batch_size"]
    if batch == "auto":
        batch = auto_batch_size(sweeper.setup, sweeper.n_record, sweeper.curve_every, sweeper.gradients, nd)
    if result is None:
        result = empty_result(sweeper, table, batch)
    attrs = {
        "sweep": sf.text, "sweep_file": os.path.abspath(path), "ucs_config": config_toml(cfg),
        "design": o["design"], "members": m, "n_steps": sweeper.n_steps, "n_points": sweeper.n_points,
        "dt_s": float(setup.params.dt), "n_particles": setup.model.spec.n_particles, "n_beams": setup.n_beams,
        "batch_size": int(batch), "devices": ", ".join(str(d) for d in sweeper.devices),
        "units": "parameters SI (see each dataset's units); stresses MPa, moduli GPa, strains fractions",
    }
    batch = int(math.ceil(min(int(batch), m) / nd) * nd)  # no chunk larger than the sweep
    log(f"sweep: {m} members ({o['design']}) over {', '.join(names)}; {setup.model.spec.n_particles} spheres, "
        f"{sweeper.n_steps} steps each, batches of {batch} on {nd} device(s)")
    writer = jax.process_index() == 0

    def chunk_done(idx, res):
        done[idx] = True
        if writer:
            _write_h5(h5_path, res, done, {**attrs, "seconds": res.seconds})
        if on_chunk is not None:
            on_chunk(idx, res)

    todo = np.nonzero(~done)[0]
    result.batch_size = int(batch)
    run_members(sweeper, table, todo, batch, progress, chunk_done, result)
    if writer:
        _write_h5(h5_path, result, done, {**attrs, "seconds": result.seconds})
        plot_sweep(result, os.path.join(out_dir, "sweep.png"), {r.name: r.scale for r in sf.ranges})
    return result


def plot_sweep(result: SweepResult, path: str, scales: dict | None = None,
               metrics: Sequence[str] = ("ucs_mpa", "young_gpa", "poisson", "peak_strain")):
    """Each metric against each parameter (sound members; failed ones counted in the title)."""

    names = list(result.parameters)
    ok = result.status == 0
    fig, axes = subplots(len(metrics), len(names), figsize=(3.2 * len(names), 2.4 * len(metrics)),
                             squeeze=False, sharex="col")
    for j, p in enumerate(names):
        x = result.parameters[p]
        for i, mk in enumerate(metrics):
            ax = axes[i, j]
            ax.scatter(x[ok], result.metrics[mk][ok], s=12)
            if (scales or {}).get(p) == "log":
                ax.set_xscale("log")
            if j == 0:
                ax.set_ylabel(f"{mk} ({METRICS[mk]})")
            if i == len(metrics) - 1:
                ax.set_xlabel(f"{p} ({PARAMETERS[p]})")
    failed = int(np.sum(result.status > 0))
    fig.suptitle(f"sweep: {len(ok)} members, {int(ok.sum())} sound, {failed} failed")
    save_figure(fig, path)
