"""The host loop: chunks of jitted steps, checks between chunks, outputs as it goes.

Each chunk is ``engine.advance`` (one ``lax.scan``) of ``output_every`` steps; after
it the host checks the state and only then hands it to the writer:

* **non-finite state** (``Error.NAN``, set inside the step): a position or velocity is
  NaN or infinite;
* **neighbour overflow** (``Error.NEIGHBOUR_OVERFLOW``, set inside the step): the contact
  list is full; the runner grows it and reruns the chunk, at most ``MAX_REALLOCATIONS``
  times per chunk;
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
run before the faulty chunk, so writers can keep it (status "failed: ...").
"""
from __future__ import annotations

import dataclasses
import time as _time
from typing import Callable

import jax
import numpy as np
from tqdm import tqdm

from bpmjax.contacts import neighbours
from bpmjax.contacts import stage as contact_stage
from bpmjax.core import engine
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


@dataclasses.dataclass
class RunResult:
    state: object  # final State
    model: object  # the model at the end (its contact capacity may have grown)
    measures: dict  # name -> numpy array over steps (length = steps run)
    frames: list  # host copies of the states written (output_every)
    wall_seconds: float
    steps: int


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _concat(measures: list) -> dict:
    if not measures:
        return {}
    names = measures[0]._fields
    return {k: np.concatenate([np.asarray(getattr(m, k)) for m in measures], axis=0) for k in names}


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

    def __init__(self, tolerance: float, dt: float, wall_velocity):
        self.tol = float(tolerance)
        self.dt = dt
        self.wall_velocity = wall_velocity  # (W,3) m/s or None
        self.wall_work = 0.0
        self.reference = None
        self.scale = 0.0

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
) -> RunResult:
    """Run ``steps`` steps in chunks of ``output_every``; frames at t = 0 and after every chunk.

    ``on_frame(state, measure)`` is called with each frame (a writer; ``measure`` is the
    chunk's stacked Measure, None for the first frame), ``on_chunk(state, measure)``
    after each chunk (return a string to show in the progress bar); ``until(state, measure)``
    returning True stops the run after that chunk (a stop criterion).

    Checks between chunks (a failed one raises ``SimulationError`` before the chunk is
    written; ``err.result`` holds the run up to the last sound chunk):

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
    * ``max_reallocations`` (default ``MAX_REALLOCATIONS``): how many times one chunk may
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
    frames = []
    measures = []
    t0 = _time.perf_counter()
    bar = None
    if progress:

        bar = tqdm(total=steps, desc=description, unit="step", dynamic_ncols=True, mininterval=1.0)

    def emit(s, meas=None):
        if keep_frames:
            frames.append(_host(s))
        if on_frame is not None:
            on_frame(s, meas)

    emit(state)
    done = 0
    reallocations = 0  # of the chunk being run

    def result():
        return RunResult(state, model, _concat(measures), frames, _time.perf_counter() - t0, done)

    def fail(step, code, quantity, detail, value=None):
        t = step * dt
        raise SimulationError(
            f"stopped at step {step} (t = {t:.6g} s): {quantity}: {detail}", step=step, code=code, quantity=quantity, value=value
        )

    try:
        while done < steps:
            n = min(chunk, steps - done)
            new_state, meas = engine.advance(model, params, state, n)
            code = int(new_state.error)
            if code == Error.NEIGHBOUR_OVERFLOW:
                if reallocations >= max_reallocations:
                    fail(done + int(np.argmax(np.asarray(meas.error) != 0)) + 1, code, "neighbour overflow",
                         _overflow_detail(model, reallocations), model.spec.contacts.neighbours.capacity)
                # grow the contact list on the host and rerun the chunk from its start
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
                k, d = energy.chunk(meas)
                if k is not None:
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
            done += n
            reallocations = 0
            emit(state, meas)
            note = on_chunk(state, meas) if on_chunk is not None else None
            if bar is not None:
                bar.update(n)
                if note:
                    bar.set_postfix_str(note)
            if until is not None and until(state, meas):
                break
    except SimulationError as err:
        err.result = result()  # what was run before the failure, for the caller to keep
        raise
    finally:
        if bar is not None:
            bar.close()
    return result()
