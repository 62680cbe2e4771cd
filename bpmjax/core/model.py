"""The three kinds of data, kept apart (docs/design.md).

* ``Spec`` – static and hashable: sizes, capacities and which physics is compiled
  in.  A change of ``Spec`` recompiles; nothing else does.
* ``Topology`` – fixed arrays of the specimen (beam end indices, reference frames
  in the particles' body frames, radii, material tags, groups, disorder draws).
  Traced, but never differentiated or swept.
* ``Params`` – every number a user may calibrate or sweep, as arrays.  Per-material
  parameters have shape (M,) and are gathered by the material tag of each beam or
  particle inside the step, so derived stiffnesses never go stale.
* ``State`` – what evolves: positions, quaternions, velocities, beam damage, time,
  an error code.

All quantities are SI (m, kg, s, Pa, N, rad).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from bpmjax.core.errors import InputError

# the error bits of State.error and their messages: bpmjax.core.errors.Error

BREAKAGE_MODES = ("hard", "soft", "off", "straight_through")


@dataclasses.dataclass(frozen=True)
class Spec:
    """Static model: sizes and the physics switches (hashable; part of the compile key)."""

    n_particles: int
    n_beams: int
    n_materials: int = 1
    n_groups: int = 0
    breakage: str = "hard"  # "hard" | "soft" | "off" | "straight_through" (hard forward, soft gradient)
    twist_in_angle: bool = False  # include torsion in the breakage angle
    volumetric: bool = False  # the many-body volumetric term per particle (core/volumetric.py)
    disorder: bool = False  # per-beam Weibull factors on the thresholds
    rotation: bool = True  # integrate rotations (False: spheres never rotate)
    gravity: bool = False
    local_damping: bool = False
    viscous_damping: bool = False
    external_loads: bool = False  # any group with a force or torque
    precision: str = "float64"
    contacts: Any = None  # contact_stage.ContactSpec or None: no contact search compiled
    n_walls: int = 0
    blast: Any = None  # core.blastload.BlastSpec or None: the blast loads (borehole pulse, dashpots, flyrock)

    def __post_init__(self):
        if self.breakage not in BREAKAGE_MODES:
            raise InputError(f"breakage must be one of {BREAKAGE_MODES}, got {self.breakage!r}")
        if self.precision not in ("float32", "float64"):
            raise InputError(f"precision must be 'float32' or 'float64', got {self.precision!r}")

    @property
    def dtype(self):
        return jnp.float64 if self.precision == "float64" else jnp.float32


class Topology(NamedTuple):
    """Fixed arrays of the specimen. N particles, B beams, G groups, M materials."""

    radius: Any  # (N,) m
    particle_material: Any  # (N,) int32
    beam_i: Any  # (B,) int32
    beam_j: Any  # (B,) int32
    beam_material: Any  # (B,) int32
    beam_length0: Any  # (B,) m, rest length
    beam_axis_i: Any  # (B,3) reference chord n0 in body frame of i
    beam_axis_j: Any  # (B,3) reference chord n0 in body frame of j
    beam_perp_i: Any  # (B,3) a perpendicular e0 in body frame of i (for twist)
    beam_perp_j: Any  # (B,3) the same e0 in body frame of j
    beam_u_strain: Any  # (B,) uniform draws in (0,1) for the Weibull strain factor
    beam_u_angle: Any  # (B,) uniform draws for the angle factor
    group: Any  # (N,) int32, group index, G for "no group"
    group_fixed: Any  # (G+1,) bool
    group_velocity_set: Any  # (G+1,) bool: velocity prescribed every step
    group_angular_set: Any  # (G+1,) bool: angular velocity prescribed every step
    beam_sorted_pairs: Any = None  # (B,2) beam (i, j) rows sorted, to exclude bonded pairs from contacts
    beam_sorted_index: Any = None  # (B,) beam index of each sorted row


class Params(NamedTuple):
    """Calibrated / swept numbers (arrays). Per-material entries have shape (M,)."""

    beam_youngs_modulus: Any  # (M,) Pa
    beam_poisson: Any  # (M,)
    diameter_ratio: Any  # (M,) beam diameter / rest length
    strain_threshold: Any  # (M,) tensile strain at break
    angle_threshold: Any  # (M,) rad
    weibull_modulus: Any  # (M,) (used when Spec.disorder)
    density: Any  # (M,) kg/m^3
    damping_local: Any  # () Cundall alpha, 0..1
    damping_viscous: Any  # () 1/s, mass-proportional
    soft_temperature: Any  # () width of the smooth breakage step (soft mode)
    dt: Any  # () s
    gravity: Any  # (3,) m/s^2
    group_velocity: Any  # (G+1,3) m/s
    group_angular_velocity: Any  # (G+1,3) rad/s
    group_force: Any  # (G+1,3) N on each particle of the group
    group_torque: Any  # (G+1,3) N m on each particle of the group
    contact: Any = None  # contacts.hertz.ContactParams or None
    walls: Any = None  # contacts.walls.WallParams or None
    # (M,) kappa: the volumetric term's bulk stiffness K_v = kappa E_b per particle material (used when
    # Spec.volumetric; make_params always fills it, 0 by default)
    volumetric_stiffness: Any = None
    blast: Any = None  # core.blastload.BlastParams (used when Spec.blast)


class State(NamedTuple):
    """Evolving state. Loads (force, torque) are those of the current positions."""

    position: Any  # (N,3) m
    quaternion: Any  # (N,4) body -> lab, w first
    velocity: Any  # (N,3) m/s
    angular_velocity: Any  # (N,3) rad/s, lab frame
    force: Any  # (N,3) N, total load at the current configuration
    torque: Any  # (N,3) N m
    damage: Any  # (B,) 0 intact .. 1 broken (hard mode: exactly 0 or 1)
    time: Any  # () s
    step: Any  # () int32
    error: Any  # () int32 bitmask of bpmjax.core.errors.Error bits
    dissipated: Any  # () J, work done by local and viscous damping (energy balance; contact damping not book-kept)
    external_work: Any  # () J, work done by prescribed motion, loads and gravity
    contact: Any = None  # contacts.ContactState or None
    wall_position: Any = None  # (W,3) m, a point of each wall now (= walls.point + wall_travel)
    # (W,3) m, each wall's travel since walls.point, accumulated on its own: adding v dt to a
    # position of 24 mm in float32 rounds each 8.6-ulp increment the same way (2.4 % short after
    # 30,000 steps); added to a travel that starts at 0 the rounding stays below 0.1 %
    wall_travel: Any = None
    blast: Any = None  # core.blastload.BlastState (when Spec.blast): pressure work, absorbed energy, flyrock


@functools.partial(jax.tree_util.register_dataclass, data_fields=["topology"], meta_fields=["spec"])
@dataclasses.dataclass(frozen=True)
class Model:
    """A static ``Spec`` (in the pytree's structure, so part of the compile key) and traced ``Topology``."""

    spec: Spec
    topology: Topology


class Measure(NamedTuple):
    """What each step records (the scan outputs): the stress-strain curve is made of these."""

    time: Any  # () s
    kinetic: Any  # () J, translational + rotational
    beam_energy: Any  # () J, the bonds' strain energy: beams, plus the volumetric term when Spec.volumetric
    contact_energy: Any  # () J
    broken: Any  # () number of broken beams (hard) / sum of damage (soft)
    group_force: Any  # (G,3) N, sum of internal loads (beams, contacts, walls) on each group
    group_position: Any  # (G,3) m, centroid of each group
    wall_force: Any  # (W,3) N, force on each wall
    wall_position: Any  # (W,3) m
    dissipated: Any  # () J
    external_work: Any  # () J
    error: Any  # () int32


def material_array(value, n_materials: int, name: str, dtype) -> Any:
    """A scalar or per-material list -> (M,) array; a clear error on the wrong length."""
    arr = jnp.asarray(value, dtype=dtype)
    if arr.ndim == 0:
        return jnp.full((n_materials,), arr, dtype=dtype)
    if arr.shape != (n_materials,):
        raise InputError(
            f"{name}: expected a scalar or a list of {n_materials} values (one per material tag), "
            f"got shape {tuple(arr.shape)}"
        )
    return arr
