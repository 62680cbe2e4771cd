"""The host loop: chunks of jitted steps, checks between chunks, outputs as it goes.

Each chunk of ``output_every`` steps runs as ``engine.advance`` calls (one ``lax.scan``
each, see "Calls and chunks" below); after every call the host checks the state, and
only then hands the chunk to the writer:

* **non-finite state** (``Error.NAN``, set inside the step): a position or velocity is
  NaN or infinite;
* **neighbour overflow** (``Error.NEIGHBOUR_OVERFLOW``, set inside the step): the contact
  list is full; the runner grows it and reruns the call, at most ``MAX_REALLOCATIONS``
  times per call;
* **energy growth** (``Error.ENERGY_GROWTH``, host-only): the energy balance residual
  ``R = (kinetic + beam + contact energy) - external work + dissipated`` (external work
  includes the work of moving walls, computed here from their reactions) has grown
  since the first step by more than ``energy_tolerance`` x the energy scale of the run,
  the largest of |E|, |work| and dissipated seen so far.  Only growth is flagged:
  broken beams take their stored energy with them and contact damping is not
  book-kept, so both only lower ``R``;
* **domain** (``Error.DOMAIN``, host-only): a particle centre outside the box ``domain``.

A fault raises ``SimulationError`` once, naming the step, the quantity and the likely
cause (time step, loading speed, overlapping input); ``err.result`` holds what was
run before the faulty call, so writers can keep it (status "failed: ...").

Calls and chunks: a chunk of ``output_every`` steps (the callbacks' unit) runs as one
jitted call, or as several of at most :func:`call_steps` steps (about a second each) when
it is longer, so that a stop request (``interrupt``: SIGINT / SIGTERM through
:class:`StopRequest`) is seen within about a second; the checks run after every call.
Splitting a chunk changes no number (the step is the same compiled loop body; measured
bit for bit on CPU in float32 and float64).

Stops and resumes: a run that ``interrupt`` stops returns with ``interrupted`` set;
:meth:`RunResult.checkpoint` is everything that continues it exactly (the last ``State``,
every leaf of it, the contact capacity reached, the steps and per-step measures so far,
the energy check's sums), and ``run(..., resume=checkpoint)`` continues from it to the
result, bit for bit, of a run that was never stopped (the same calls from there on).

The last frame: frames at t = 0, after every ``frame_every`` steps (at a chunk's end), and
always the final state (end of steps, stop criterion, fault, interrupt).
"""
from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import threading
import time as _time
from typing import Callable

import jax
import numpy as np
from tqdm import tqdm

from bpmjax.contacts import neighbours
from bpmjax.contacts import stage as contact_stage
from bpmjax.core import engine
from bpmjax.core.model import Measure
from bpmjax.core.errors import MAX_REALLOCATIONS, Error, SimulationError, describe  # MAX_REALLOCATIONS: also runner.MAX_REALLOCATIONS

# The measured energy of velocity Verlet is not its conserved (shadow) energy H~: a mode of
# frequency w stepped at dt swings between H~ and H~ / (1 - c), c = (w dt / 2)^2.  So in a
# stable linear run E0 >= (1 - c) max E, and the growth ratio the check uses,
# (E - E0) / max E, stays below c = (dt / dt_crit)^2: 0.25 at dt_safety 0.5, 0.81 at 0.9.
# 0.5 covers every step up to 0.7 x critical; an instability (energy multiplied every step)
# drives the ratio to 1 and passes it within a chunk.
DEFAULT_ENERGY_TOLERANCE = 0.5
# the default domain: the initial bounding box grown by this many times its largest side
# (plus the largest diameter) on every side; flyrock leaves the neighbour grid long before
DEFAULT_DOMAIN_MARGIN = 10.0


# Steps per jitted call, at most: the budget of element-steps (particles + beams + contact pair
# slots) of about one second on 2 CPU cores (the default UCS specimen, 979 + 3464 + 4542 elements,
# measured 2.2 ms per float32 step and 3.6 ms per float64 step), so that a stop request is seen
# within about a second.  Rounded down to a power of two: a few call lengths, compiled once each.
STEP_BUDGET = 4_000_000


def call_steps(model) -> int:
    """The most steps one jitted call runs for ``model`` (STEP_BUDGET / its elements, a power of two)."""
    spec = model.spec
    n = int(getattr(spec, "n_particles", 0) or 0) + int(getattr(spec, "n_beams", 0) or 0)
    nspec = getattr(getattr(spec, "contacts", None), "neighbours", None)
    n += int(getattr(nspec, "capacity", 0) or 0)
    k = max(1, STEP_BUDGET // max(n, 1))
    return 1 << (k.bit_length() - 1)


@dataclasses.dataclass
class Checkpoint:
    """Everything that continues a run exactly (``run(..., resume=checkpoint)``).

    ``state``: the last State (every leaf: contact list and tangential history included);
    ``neighbours``: the contact list's layout reached (its capacity may have grown; None
    without a contact list); ``steps``: steps run; ``measures``: the per-step measures so far
    ({name: array over steps}); ``energy``: the energy check's running sums (None: off);
    ``frame_step``: the step of the last frame on the schedule; ``wall_seconds``: wall time so far.
    """

    state: object
    neighbours: object
    steps: int
    measures: dict
    energy: dict | None
    frame_step: int
    wall_seconds: float

    # ---- as plain arrays and attributes (what run.h5 stores under checkpoint/)
    def state_arrays(self) -> dict:
        """{leaf path ("position", "contact/neighbours/pairs", ...): numpy array} of the state."""
        return state_arrays(self.state)

    def attributes(self) -> dict:
        """Scalars and small arrays (HDF5 attributes) of everything but the state and the measures."""
        out = {"steps": int(self.steps), "frame_step": int(self.frame_step), "wall_seconds": float(self.wall_seconds),
               "energy_check": self.energy is not None}
        for k, v in (self.energy or {}).items():
            out[f"energy_{k}"] = np.nan if v is None else float(v)
        n = self.neighbours
        if n is not None:
            out.update({"neighbours_capacity": int(n.capacity), "neighbours_cell_capacity": int(n.cell_capacity),
                        "neighbours_cell_size": float(n.cell_size), "neighbours_origin": np.asarray(n.origin, np.float64),
                        "neighbours_grid": np.asarray(n.grid, np.int64), "neighbours_skin": float(n.skin),
                        "neighbours_n_particles": int(n.n_particles)})
        return out

    @classmethod
    def from_arrays(cls, state_template, arrays: dict, attrs: dict, measures: dict) -> "Checkpoint":
        """The checkpoint stored as ``arrays`` (state leaves) and ``attrs``, with ``state_template``'s
        structure (a freshly built State of the same run: the same leaves, their dtypes)."""
        paths, treedef = jax.tree_util.tree_flatten_with_path(state_template)
        names = [_path_name(p) for p, _ in paths]
        missing = sorted(set(names) - set(arrays))
        extra = sorted(set(arrays) - set(names))
        if missing or extra:
            raise ValueError(f"the stored state does not fit this run: missing {missing}, unexpected {extra}")
        leaves = []
        for (_, leaf), name in zip(paths, names):
            a = np.asarray(arrays[name])
            if a.dtype != np.asarray(leaf).dtype or a.ndim != np.ndim(leaf):
                raise ValueError(f"the stored state's {name} is {a.dtype} {a.shape}, this run's {np.asarray(leaf).dtype} "
                                 f"{np.shape(leaf)}")
            leaves.append(jax.numpy.asarray(a))
        nspec = None
        if "neighbours_capacity" in attrs:
            nspec = neighbours.NeighbourSpec(
                n_particles=int(attrs["neighbours_n_particles"]), capacity=int(attrs["neighbours_capacity"]),
                cell_size=float(attrs["neighbours_cell_size"]),
                origin=tuple(float(v) for v in np.asarray(attrs["neighbours_origin"])),
                grid=tuple(int(v) for v in np.asarray(attrs["neighbours_grid"])),
                cell_capacity=int(attrs["neighbours_cell_capacity"]), skin=float(attrs["neighbours_skin"]))
        energy = None
        if bool(attrs.get("energy_check", False)):
            energy = {k: float(attrs[f"energy_{k}"]) for k in _EnergyCheck.SUMS}
            if not np.isfinite(energy["reference"]):
                energy["reference"] = None
        return cls(jax.tree_util.tree_unflatten(treedef, leaves), nspec, int(attrs["steps"]),
                   {k: np.asarray(v) for k, v in measures.items()}, energy, int(attrs["frame_step"]),
                   float(attrs.get("wall_seconds", 0.0)))


def _path_name(path) -> str:
    parts = []
    for k in path:
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return "/".join(parts)


def state_arrays(state) -> dict:
    """{leaf path: numpy array} of every leaf of a State (None leaves absent), exactly (dtypes kept)."""
    paths, _ = jax.tree_util.tree_flatten_with_path(state)
    return {_path_name(p): np.asarray(leaf) for p, leaf in paths}


def with_neighbours(model, nspec):
    """``model`` with its contact list laid out as ``nspec`` (a checkpoint's grown capacity)."""
    if nspec is None:
        return model
    cspec = model.spec.contacts
    spec = dataclasses.replace(model.spec, contacts=dataclasses.replace(cspec, neighbours=nspec))
    return dataclasses.replace(model, spec=spec)


@dataclasses.dataclass
class RunResult:
    state: object  # final State
    model: object  # the model at the end (its contact capacity may have grown)
    measures: dict  # name -> numpy array over steps (length = steps run)
    frames: list  # host copies of the states written (output_every)
    wall_seconds: float
    steps: int
    interrupted: bool = False  # stopped by ``interrupt`` (``checkpoint()`` continues it)
    energy: dict | None = None  # the energy check's running sums at the end (None: off)
    frame_step: int = 0  # the step of the last frame on the schedule (the final frame may come after it)

    def checkpoint(self) -> Checkpoint:
        """What continues this run exactly (``run(..., resume=...)``)."""
        nspec = getattr(getattr(self.model.spec, "contacts", None), "neighbours", None)
        return Checkpoint(self.state, nspec, self.steps, self.measures, self.energy, self.frame_step, self.wall_seconds)


class Interrupted(KeyboardInterrupt):
    """A run stopped on request (SIGINT / SIGTERM) whose work was kept: ``path`` (run.h5, status
    "interrupted", with the checkpoint that continues it), ``steps`` of ``total`` run, ``frames`` kept."""

    def __init__(self, message: str, path: str | None = None, steps: int = 0, total: int | None = None, frames: int = 0):
        super().__init__(message)
        self.path = path
        self.steps = steps
        self.total = total
        self.frames = frames


class StopRequest:
    """A stop request for ``run(..., interrupt=...)`` set by SIGINT / SIGTERM while it is installed
    (``with StopRequest() as stop: run(..., interrupt=stop)``): the run stops after the call in
    progress and keeps its work.  A second SIGINT raises ``KeyboardInterrupt`` at once (what the
    run has not saved is lost).  Outside the main thread it installs nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, quiet: bool = False):
        self.signum = None
        self.quiet = quiet
        self._previous = {}

    def __call__(self, step=None) -> bool:
        return self.signum is not None

    def _handle(self, signum, frame):
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        if self.signum is None and not self.quiet:
            print(f"\nbpmjax: {signal.Signals(signum).name}: stopping after the steps in progress and keeping the work "
                  f"(Ctrl-C again stops at once and loses what is not saved)", file=sys.stderr, flush=True)
        self.signum = signum

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous = {}
        return False


def interrupt_context(interrupt):
    """A context manager giving the ``interrupt`` callable for ``run``: ``"signals"`` installs a
    :class:`StopRequest` (SIGINT / SIGTERM stop the run and keep its work) while it is open; None or a
    callable (``interrupt(steps_done) -> bool``, e.g. a test's hook) is used as it is."""
    if isinstance(interrupt, str):
        if interrupt != "signals":
            raise ValueError(f'interrupt must be None, a callable or "signals", got {interrupt!r}')
        return StopRequest()
    return contextlib.nullcontext(interrupt)


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _field(m, k):
    return m[k] if isinstance(m, dict) else getattr(m, k)


def _concat(measures: list) -> dict:
    """{name: array over steps} from a list of stacked Measures and/or {name: array} dicts."""
    measures = [m for m in measures if not (isinstance(m, dict) and not m)]
    if not measures:
        return {}
    first = measures[0]
    names = list(first) if isinstance(first, dict) else first._fields
    return {k: np.concatenate([np.asarray(_field(m, k)) for m in measures], axis=0) for k in names}


def _stack(pieces: list):
    """One Measure of the calls of a chunk, concatenated over steps (None: no step)."""
    pieces = [m for m in pieces if not (isinstance(m, dict) and not m)]
    if not pieces:
        return None
    if len(pieces) == 1 and not isinstance(pieces[0], dict):
        return pieces[0]
    kind = next((type(m) for m in pieces if not isinstance(m, dict)), Measure)
    d = _concat(pieces)
    return kind(**{k: d[k] for k in kind._fields})


def grow_contact_capacity(model, state, overflowed_list, factor: float = 2.0):
    """A model with a larger neighbour capacity and ``state`` rebuilt for it (history kept by pair)."""
    cspec = model.spec.contacts
    nspec = neighbours.reallocate(cspec.neighbours, factor, overflowed_list)
    spec = dataclasses.replace(model.spec, contacts=dataclasses.replace(cspec, neighbours=nspec))
    new_model = dataclasses.replace(model, spec=spec)
    cstate = jax.jit(contact_stage.resize, static_argnums=0)(spec, state.contact, state.position, model.topology.radius)
    return new_model, state._replace(contact=cstate)


def default_domain(position, radius, margin: float = DEFAULT_DOMAIN_MARGIN) -> np.ndarray:
    """(2,3) box, m: the bounding box of ``position`` grown by ``margin`` x its largest side + max diameter."""
    x = np.asarray(position, np.float64)
    r = np.asarray(radius, np.float64)
    lo, hi = x.min(0), x.max(0)
    size = float(np.max(hi - lo)) + 2.0 * float(r.max(initial=0.0))
    return np.stack([lo - margin * size, hi + margin * size])


def _as_domain(domain, state, model):
    if domain is None:
        return None
    if isinstance(domain, str):
        if domain != "auto":
            raise ValueError(f'domain must be "auto", None or [[xmin, ymin, zmin], [xmax, ymax, zmax]] (m), got {domain!r}')
        return default_domain(state.position, model.topology.radius)
    box = np.asarray(domain, np.float64)
    if box.shape != (2, 3) or not np.all(box[0] < box[1]):
        raise ValueError(f"domain must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] (m) with min < max, got {np.asarray(domain).tolist()}")
    return box


class _EnergyCheck:
    """Host-side energy balance between chunks (float64 accumulation of the per-step measures)."""

    SUMS = ("reference", "scale", "wall_work")  # the running sums a checkpoint keeps

    def __init__(self, tolerance: float, dt: float, wall_velocity):
        self.tol = float(tolerance)
        self.dt = dt
        self.wall_velocity = wall_velocity  # (W,3) m/s or None
        self.wall_work = 0.0
        self.reference = None
        self.scale = 0.0

    def sums(self) -> dict:
        return {k: getattr(self, k) for k in self.SUMS}

    def restore(self, sums: dict):
        for k in self.SUMS:
            setattr(self, k, sums[k])

    def chunk(self, meas):
        """(index of the first step in the chunk that fails, details) or (None, None); advances the sums."""
        e = (np.asarray(meas.kinetic, np.float64) + np.asarray(meas.beam_energy, np.float64)
             + np.asarray(meas.contact_energy, np.float64))
        work = np.asarray(meas.external_work, np.float64)
        if self.wall_velocity is not None and self.wall_velocity.size:
            # power of the walls on the particles: -(reaction on the wall) . (wall velocity)
            power = -np.einsum("twk,wk->t", np.asarray(meas.wall_force, np.float64), self.wall_velocity)
            wall = self.wall_work + self.dt * np.cumsum(power)
            self.wall_work = float(wall[-1])
            work = work + wall
        diss = np.asarray(meas.dissipated, np.float64)
        residual = e - work + diss
        if self.reference is None:
            self.reference = float(residual[0])
        scale = np.maximum.accumulate(np.maximum.reduce([np.abs(e), np.abs(work), np.abs(diss)]))
        scale = np.maximum(scale, self.scale)
        self.scale = float(scale[-1])
        growth = residual - self.reference
        bad = ~(growth <= self.tol * scale)  # NaN counts as bad (but the NaN bit is reported first)
        if not np.any(bad):
            return None, None
        k = int(np.argmax(bad))
        return k, dict(growth=float(growth[k]), scale=float(scale[k]), energy=float(e[k]), work=float(work[k]), dissipated=float(diss[k]))


def _overflow_detail(model, reallocations: int) -> str:
    nspec = model.spec.contacts.neighbours
    return (
        f"the contact list still overflows after {reallocations} reallocations in one chunk (capacity reached: "
        f"{nspec.capacity} pairs for {nspec.n_particles} particles, {nspec.cell_capacity} particles per cell); "
        f"likely cause: the particles crowd together far beyond the packing (an explosion or a collapse), or the "
        f"skin ({nspec.skin:.3g} m) is large; raise [contacts] capacity_factor to start with more room, lower "
        f"[contacts] skin, or check the time step and the loading"
    )


def _time_step_note(dt: float, critical: float | None) -> str:
    if critical is None or not np.isfinite(critical):
        return f"dt = {dt:.4g} s"
    return f"dt = {dt:.4g} s = {dt / critical:.3g} x the critical step {critical:.4g} s"


def run(
    model,
    params,
    state,
    steps: int,
    output_every: int | None = None,
    *,
    on_frame: Callable | None = None,
    on_chunk: Callable | None = None,
    until: Callable | None = None,
    progress: bool = False,
    keep_frames: bool = True,
    description: str = "run",
    energy_tolerance: float | None = DEFAULT_ENERGY_TOLERANCE,
    domain="auto",
    critical_time_step: float | None = None,
    max_reallocations: int = MAX_REALLOCATIONS,
    frame_every: int | None = None,
    interrupt: Callable | None = None,
    resume: Checkpoint | None = None,
    max_call_steps: int | None = None,
) -> RunResult:
    """Run ``steps`` steps in chunks of ``output_every``; frames at t = 0, after every chunk and at the end.

    ``on_frame(state, measure)`` is called with each frame (a writer; ``measure`` is the
    stacked Measure of the chunk (or of its part run), None for the first frame),
    ``on_chunk(state, measure)`` after each chunk (return a string to show in the progress
    bar); ``until(state, measure)`` returning True stops the run after that chunk (a stop
    criterion).  ``frame_every`` (default: every chunk): frames only at the chunk ends whose
    step count is a multiple of it; the final state is always a frame.

    ``interrupt(steps_done)`` (e.g. a :class:`StopRequest`) is asked before every call; True
    stops the run there: the result has ``interrupted`` set and ``result.checkpoint()``
    continues it.  ``resume``: a :class:`Checkpoint` to continue from (``state`` is then the
    run's initial state, for the default domain; the checkpoint's state, contact capacity,
    measures and check sums replace it; no t = 0 frame).  ``max_call_steps``: the most steps
    per jitted call (default :func:`call_steps` of the model the run starts with: about a
    second); a longer chunk runs as several calls (the numbers are the same).

    Checks after every call (a failed one raises ``SimulationError`` before the call is
    kept; ``err.result`` holds the run up to the last sound call, and the last sound state
    is the last frame):

    * ``energy_tolerance`` (default 0.5; None: off): flag when the energy balance residual
      (kinetic + beam + contact - external work (groups and walls) + dissipated) grew since the
      first step by more than this fraction of the largest of |energy|, |work|, dissipated
      seen so far.  Only growth is flagged.  A stable linear run keeps this ratio below
      (dt / dt_crit)^2 (the measured Verlet energy swings around its conserved shadow energy),
      so 0.5 serves steps up to 0.7 x critical; closer to it raise the tolerance (< 1: an
      instability drives the ratio to 1).
    * ``domain`` (m): ``"auto"`` (default) = the initial bounding box grown by 10 x its largest
      side on every side; a (2,3) box ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``; None: off.
    * ``critical_time_step`` (s, optional) is only quoted in the messages.
    * ``max_reallocations`` (default ``MAX_REALLOCATIONS``): how many times one call may
      overflow the contact list (grown and rerun each time) before the run stops with a
      ``SimulationError`` naming the capacity reached.
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if energy_tolerance is not None and not energy_tolerance > 0:
        raise ValueError(f"energy_tolerance must be positive or None, got {energy_tolerance!r}")
    box = _as_domain(domain, state, model)
    dt = float(params.dt)
    wall_velocity = None
    if model.spec.n_walls and params.walls is not None:
        wall_velocity = np.asarray(params.walls.velocity, np.float64)
    energy = _EnergyCheck(energy_tolerance, dt, wall_velocity) if energy_tolerance is not None else None
    chunk = max(1, min(output_every or steps or 1, steps or 1))
    frame_every = chunk if frame_every is None else max(1, int(frame_every))
    # fixed for the run, from the model it starts with (a resumed run: the same calls as the run it continues)
    per_call = max(1, int(max_call_steps or call_steps(model)))
    frames = []
    measures = []  # stacked Measures of the calls (and the resumed measures, a dict)
    pending = []  # the calls of the chunk in progress
    t0 = _time.perf_counter()
    done = 0
    framed = [0]  # the step of the last frame written
    frame_step = [0]  # the step of the last frame on the schedule
    if resume is not None:
        state = resume.state
        model = with_neighbours(model, resume.neighbours)
        done = int(resume.steps)
        t0 -= float(resume.wall_seconds)
        if resume.measures:
            measures.append(dict(resume.measures))
            start = done - done % chunk  # the chunk in progress began there
            if start < done:
                pending.append({k: np.asarray(v)[start:done] for k, v in resume.measures.items()})
        if energy is not None and resume.energy is not None:
            energy.restore(resume.energy)
        framed[0] = frame_step[0] = int(resume.frame_step)
    bar = None
    last_chunk = [None]  # the Measure of the last finished chunk
    if resume is not None and resume.measures and not pending:
        last_chunk[0] = _stack([{k: np.asarray(v)[max(0, done - chunk):done] for k, v in resume.measures.items()}])

    def emit(s, meas=None, scheduled=True):
        if keep_frames:
            frames.append(_host(s))
        if on_frame is not None:
            on_frame(s, meas)
        framed[0] = done
        if scheduled:
            frame_step[0] = done

    def final_frame():
        """The final state is the last frame (a stop mid-chunk, a partial last chunk, a fault, an interrupt)."""
        if framed[0] != done:
            meas = _stack(pending) if pending else last_chunk[0]
            emit(state, meas, scheduled=False)

    if resume is None:
        emit(state)
    reallocations = 0  # of the call being run
    interrupted = False

    def result():
        return RunResult(state, model, _concat(measures), frames, _time.perf_counter() - t0, done, interrupted,
                         energy.sums() if energy is not None else None, frame_step[0])

    def fail(step, code, quantity, detail, value=None):
        t = step * dt
        raise SimulationError(
            f"stopped at step {step} (t = {t:.6g} s): {quantity}: {detail}", step=step, code=code, quantity=quantity, value=value
        )

    try:
        while done < steps:
            if interrupt is not None and interrupt(done):
                interrupted = True
                break
            end = min(steps, (done // chunk + 1) * chunk)  # the end of the chunk in progress
            n = min(end - done, per_call)
            new_state, meas = engine.advance(model, params, state, n)
            code = int(new_state.error)
            if code == Error.NEIGHBOUR_OVERFLOW:
                if reallocations >= max_reallocations:
                    fail(done + int(np.argmax(np.asarray(meas.error) != 0)) + 1, code, "neighbour overflow",
                         _overflow_detail(model, reallocations), model.spec.contacts.neighbours.capacity)
                # grow the contact list on the host and rerun the call from its start
                model, state = grow_contact_capacity(model, state, new_state.contact.neighbours)
                reallocations += 1
                continue
            if code & Error.NAN:
                first_bad = int(np.argmax((np.asarray(meas.error) & int(Error.NAN)) != 0))
                x, v = np.asarray(new_state.position), np.asarray(new_state.velocity)
                bad = np.nonzero(~(np.all(np.isfinite(x), 1) & np.all(np.isfinite(v), 1)))[0]
                who = f"{len(bad)} particles (first: {bad[0]})" if len(bad) else "some particles"
                fail(
                    done + first_bad + 1,
                    code,
                    "non-finite state",
                    f"the position or velocity of {who} became NaN or infinite; likely cause: the time step "
                    f"({_time_step_note(dt, critical_time_step)}) is too large for the stiffest beam or contact, "
                    f"or overlapping particles in the input; lower dt / dt_safety, or check the packing",
                    len(bad),
                )
            if code:
                first_bad = int(np.argmax(np.asarray(meas.error) != 0))
                fail(done + first_bad + 1, code, "error", describe(code))
            if energy is not None:
                sums = energy.sums()
                k, d = energy.chunk(meas)
                if k is not None:
                    energy.restore(sums)  # the checkpoint of a failed run holds the last sound call's sums
                    fail(
                        done + k + 1,
                        int(Error.ENERGY_GROWTH),
                        "energy growth",
                        f"energy {d['energy']:.4g} J - work put in {d['work']:.4g} J + dissipated {d['dissipated']:.4g} J "
                        f"grew by {d['growth']:.4g} J since the first step, more than energy_tolerance "
                        f"{energy.tol:g} x the run's energy scale {d['scale']:.4g} J; likely cause: the time step "
                        f"({_time_step_note(dt, critical_time_step)}) is too large for the current stiffness, or the "
                        f"loading is too fast; lower dt / dt_safety or the loading speed (or raise energy_tolerance "
                        f"if the run is close to the critical step on purpose)",
                        d["growth"],
                    )
            if box is not None:
                x = np.asarray(new_state.position, np.float64)
                out = np.nonzero(np.any((x < box[0]) | (x > box[1]), axis=1))[0]
                if len(out):
                    i = int(out[0])
                    fail(
                        done + n,
                        int(Error.DOMAIN),
                        "domain",
                        f"{len(out)} particles left the domain {box.tolist()} m (first: particle {i} at "
                        f"{x[i].tolist()} m); likely cause: the numerics exploded (time step "
                        f"{_time_step_note(dt, critical_time_step)}, or overlapping particles in the input), "
                        f"or the domain is too small for the flyrock of this scene (enlarge [simulation] domain)",
                        len(out),
                    )
            state = new_state
            measures.append(meas)
            pending.append(meas)
            done += n
            reallocations = 0
            if progress and bar is None:
                # made after the first call, so that its estimate leaves the compilation out; on a file
                # or a pipe (not a terminal) it writes at most every 30 s
                tty = bool(getattr(sys.stderr, "isatty", lambda: False)())
                bar = tqdm(total=steps, initial=done, desc=description, unit="step", dynamic_ncols=True,
                           mininterval=1.0 if tty else 30.0, maxinterval=10.0 if tty else 1e9)
            elif bar is not None:
                bar.update(n)
            if done < end:
                continue
            chunk_meas = _stack(pending)
            pending = []
            last_chunk[0] = chunk_meas
            if done % frame_every == 0:
                emit(state, chunk_meas)
            note = on_chunk(state, chunk_meas) if on_chunk is not None else None
            if bar is not None and note:
                bar.set_postfix_str(note, refresh=False)
            if until is not None and until(state, chunk_meas):
                break
        final_frame()
    except SimulationError as err:
        final_frame()  # the last sound state
        err.result = result()  # what was run before the failure, for the caller to keep
        raise
    finally:
        if bar is not None:
            bar.close()
    return result()
