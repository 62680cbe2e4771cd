"""Build a model, its parameters and an initial state from plain arrays (host side, NumPy).

This is the notebook entry point; scene files (``scene.py``) end here too.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from bpmjax.contacts.neighbours import allocate
from bpmjax.contacts.stage import ContactSpec
from bpmjax.core.errors import InputError
from bpmjax.core.model import Model, Params, Spec, Topology, material_array


@dataclasses.dataclass
class Group:
    """A named set of particles with boundary conditions (SI units).

    ``velocity``/``angular_velocity`` are prescribed every step; ``initial_*`` are set
    once; ``force``/``torque`` act on every particle of the group.
    """

    name: str
    indices: Sequence[int]
    fixed: bool = False
    velocity: Sequence[float] | None = None
    angular_velocity: Sequence[float] | None = None
    initial_velocity: Sequence[float] | None = None
    initial_angular_velocity: Sequence[float] | None = None
    force: Sequence[float] | None = None
    torque: Sequence[float] | None = None


def _perpendicular(n):
    """A unit vector perpendicular to each row of n (B,3)."""
    ref = np.zeros_like(n)
    k = np.argmin(np.abs(n), axis=1)
    ref[np.arange(len(n)), k] = 1.0
    e = np.cross(n, ref)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def weibull_draws(n_beams: int, seed: int = 0) -> np.ndarray:
    """(2, B) uniform draws in the open interval (0, 1) of disorder seed ``seed`` ([beams] seed): row 0 for the
    strain thresholds' Weibull factors, row 1 for the angle thresholds'.  Open so that the Weibull transform stays
    finite.  The one definition: a seed ensemble (``calibrate.ensemble``) gives its member of seed s the draws a
    build with ``seed=s`` has."""
    rng = np.random.default_rng(seed)
    return rng.uniform(np.finfo(np.float64).eps, 1.0 - np.finfo(np.float64).eps, size=(2, n_beams))


def build_topology(positions, radii, beam_pairs, particle_material=None, groups=(), seed=0) -> Topology:
    """Topology arrays from a packing and its beam pairs (B,2)."""
    x = np.asarray(positions, np.float64)
    r = np.asarray(radii, np.float64)
    n = len(x)
    pairs = np.asarray(beam_pairs, np.int64).reshape(-1, 2)
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= n):
        raise InputError(f"beam pairs must index particles 0..{n - 1}; got indices {pairs.min()}..{pairs.max()}")
    if np.any(pairs[:, 0] == pairs[:, 1]):
        k = int(np.nonzero(pairs[:, 0] == pairs[:, 1])[0][0])
        raise InputError(f"beam {k} joins particle {pairs[k, 0]} to itself")
    mat = np.zeros(n, np.int32) if particle_material is None else np.asarray(particle_material, np.int32)
    i, j = pairs[:, 0], pairs[:, 1]
    chord = x[j] - x[i]
    length = np.linalg.norm(chord, axis=1)
    if np.any(length <= 0):
        k = int(np.nonzero(length <= 0)[0][0])
        raise InputError(f"beam {k} joins coincident particles {i[k]} and {j[k]}")
    n0 = chord / length[:, None] if len(pairs) else np.zeros((0, 3))
    e0 = _perpendicular(n0) if len(pairs) else np.zeros((0, 3))
    u = weibull_draws(len(pairs), seed)

    g_count = len(groups)
    group = np.full(n, g_count, np.int32)
    fixed = np.zeros(g_count + 1, bool)
    vset = np.zeros(g_count + 1, bool)
    wset = np.zeros(g_count + 1, bool)
    for k, g in enumerate(groups):
        idx = np.asarray(g.indices, np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
            raise InputError(f"group {g.name!r}: indices must lie in 0..{n - 1}")
        taken = idx[group[idx] != g_count]
        if len(taken):
            other = groups[group[taken[0]]].name
            raise InputError(f"group {g.name!r}: particle {taken[0]} already belongs to group {other!r}")
        group[idx] = k
        fixed[k] = bool(g.fixed)
        vset[k] = g.velocity is not None
        wset[k] = g.angular_velocity is not None
    order = np.lexsort((j, i)) if len(pairs) else np.zeros(0, np.int64)
    # a beam joining two materials takes the lower tag (documented rule)
    beam_mat = np.minimum(mat[i], mat[j]).astype(np.int32) if len(pairs) else np.zeros(0, np.int32)
    return Topology(
        radius=r,
        particle_material=mat,
        beam_i=i.astype(np.int32),
        beam_j=j.astype(np.int32),
        beam_material=beam_mat,
        beam_length0=length,
        beam_axis_i=n0,
        beam_axis_j=n0.copy(),
        beam_perp_i=e0,
        beam_perp_j=e0.copy(),
        beam_u_strain=u[0],
        beam_u_angle=u[1],
        group=group,
        group_fixed=fixed,
        group_velocity_set=vset,
        group_angular_set=wset,
        beam_sorted_pairs=np.stack([i[order], j[order]], axis=1).astype(np.int32).reshape(-1, 2),
        beam_sorted_index=order.astype(np.int32),
    )


# Input particles closer than this fraction of their radius sum are refused (see check_overlaps).
MIN_SEPARATION = 0.5


def check_overlaps(positions, radii, min_separation: float = MIN_SEPARATION):
    """Refuse near-coincident input particles: centre distance < ``min_separation`` x (r_i + r_j).

    The rule: an overlap up to half the radius sum is accepted (packings carry round-off
    overlaps, jittered and touching bonded spheres a few per cent; a bonded pair carries no
    contact while its beam is intact, an unbonded one is pushed apart by its Hertz contact);
    deeper than that the pair is almost one particle, and once unbonded its contact energy
    ``8/15 E* sqrt(R*) delta^2.5`` throws the particles apart at speeds no time step
    resolves.  Raises ValueError naming the first pairs (indices, distance, radius sum).
    """
    x = np.asarray(positions, np.float64)
    r = np.asarray(radii, np.float64)
    if len(x) < 2 or not min_separation > 0:
        return

    pairs = cKDTree(x).query_pairs(min_separation * 2.0 * float(r.max()), output_type="ndarray")
    if len(pairs) == 0:
        return
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.linalg.norm(x[j] - x[i], axis=1)
    bad = np.nonzero(d < min_separation * (r[i] + r[j]))[0]
    if len(bad) == 0:
        return
    bad = bad[np.lexsort((j[bad], i[bad]))]
    shown = ", ".join(
        f"{int(i[k])} and {int(j[k])} (distance {d[k]:.4g} m, radius sum {r[i[k]] + r[j[k]]:.4g} m)" for k in bad[:5]
    )
    more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
    raise InputError(
        f"{len(bad)} pairs of particles are near-coincident (centre distance below {min_separation:g} x their "
        f"radius sum): {shown}{more}; move or remove one particle of each pair (or repack the specimen)"
    )


def cast_topology(topo: Topology, dtype) -> Topology:
    """Float arrays to the model dtype, integer/bool arrays kept (as jax arrays)."""
    out = {}
    for name, a in topo._asdict().items():
        a = np.asarray(a)
        out[name] = jnp.asarray(a, dtype) if np.issubdtype(a.dtype, np.floating) else jnp.asarray(a)
    return Topology(**out)


def make_params(
    spec: Spec,
    groups=(),
    *,
    beam_youngs_modulus=1e10,
    beam_poisson=0.25,
    diameter_ratio=1.0 / 6.0,
    strain_threshold=1e-3,
    angle_threshold=1e-2,
    weibull_modulus=6.0,
    density=2650.0,
    damping_local=0.0,
    damping_viscous=0.0,
    soft_temperature=0.02,
    dt=1e-7,
    gravity=(0.0, 0.0, 0.0),
    contact=None,
    walls=None,
    volumetric_stiffness=0.0,
) -> Params:
    """Parameters as arrays of the spec's dtype; per-material entries accept a scalar or a list."""
    dt_ = spec.dtype
    m = spec.n_materials
    g_rows = spec.n_groups + 1

    def group_rows(attr):
        rows = np.zeros((g_rows, 3))
        for k, g in enumerate(groups):
            val = getattr(g, attr)
            if val is not None:
                val = np.asarray(val, np.float64)
                if val.shape != (3,):
                    raise InputError(f"group {g.name!r}: {attr} must be a 3-vector, got {val.tolist()}")
                rows[k] = val
        return jnp.asarray(rows, dt_)

    return Params(
        beam_youngs_modulus=material_array(beam_youngs_modulus, m, "beam youngs_modulus", dt_),
        beam_poisson=material_array(beam_poisson, m, "beam poisson", dt_),
        diameter_ratio=material_array(diameter_ratio, m, "diameter_ratio", dt_),
        strain_threshold=material_array(strain_threshold, m, "strain_threshold", dt_),
        angle_threshold=material_array(angle_threshold, m, "angle_threshold", dt_),
        weibull_modulus=material_array(weibull_modulus, m, "weibull_modulus", dt_),
        density=material_array(density, m, "density", dt_),
        damping_local=jnp.asarray(damping_local, dt_),
        damping_viscous=jnp.asarray(damping_viscous, dt_),
        soft_temperature=jnp.asarray(soft_temperature, dt_),
        dt=jnp.asarray(dt, dt_),
        gravity=jnp.asarray(gravity, dt_),
        group_velocity=group_rows("velocity"),
        group_angular_velocity=group_rows("angular_velocity"),
        group_force=group_rows("force"),
        group_torque=group_rows("torque"),
        contact=contact,
        walls=walls,
        volumetric_stiffness=material_array(volumetric_stiffness, m, "volumetric_stiffness", dt_),
    )


def check_precision(precision: str):
    """float64 needs jax_enable_x64; the library never flips it, so say what to do."""

    if precision == "float64" and not jax.config.jax_enable_x64:
        raise RuntimeError(
            "precision 'float64' needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) "
            "before building the model (the bpmjax CLI does this for you), or use precision 'float32'"
        )


def build_model(
    positions,
    radii,
    beam_pairs,
    *,
    groups: Sequence[Group] = (),
    particle_material=None,
    n_materials: int | None = None,
    seed: int = 0,
    contacts: bool = False,
    skin: float | None = None,
    capacity_factor: float = 1.5,
    max_speed: float = 1.0,
    steps_per_contact: float = 20.0,
    min_separation: float = MIN_SEPARATION,
    **spec_options,
) -> Model:
    """A ``Model`` from arrays. ``spec_options`` are ``Spec`` fields (breakage, precision, gravity, n_walls, ...).

    ``contacts=True`` compiles particle-particle Hertz–Mindlin contacts with a neighbour
    list of skin ``skin`` (m; default 0.2 x mean radius) sized ``capacity_factor`` x the
    pairs found now.  Walls (``n_walls`` > 0) need contact parameters too.

    Particles closer than ``min_separation`` x their radius sum are refused with their
    indices (``check_overlaps``; 0 turns the check off).
    """
    precision = spec_options.get("precision", "float64")
    check_precision(precision)
    # the rest state (beam lengths and directions) from the positions the model will hold: a float32 model built
    # from float64 positions started with every beam strained by the rounding of its ends (measured: 1.7e-6 J of
    # beam energy at rest with beam diameter = length on the 412-sphere calibration specimen, 1e-25 J in float64;
    # the energy check then stopped the run at step 4)
    positions = np.asarray(positions, np.float64).astype(np.dtype(precision)).astype(np.float64)
    check_overlaps(positions, radii, min_separation)
    topo = build_topology(positions, radii, beam_pairs, particle_material, groups, seed)
    if n_materials is None:
        n_materials = int(np.max(topo.particle_material)) + 1 if len(topo.particle_material) else 1
    external = any(g.force is not None or g.torque is not None for g in groups)
    spec_options.setdefault("external_loads", external)
    if contacts or spec_options.get("n_walls", 0):

        nspec = None
        if contacts:
            sk = 0.2 * float(np.mean(topo.radius)) if skin is None else float(skin)
            nspec = allocate(np.asarray(positions, np.float64), topo.radius, sk, capacity_factor)
        spec_options["contacts"] = ContactSpec(nspec, max_speed=max_speed, steps_per_contact=steps_per_contact)
    spec = Spec(
        n_particles=len(topo.radius),
        n_beams=len(topo.beam_i),
        n_materials=n_materials,
        n_groups=len(groups),
        **spec_options,
    )
    return Model(spec, cast_topology(topo, spec.dtype))


def initial_velocities(model: Model, groups: Sequence[Group]):
    """(N,3) velocity and angular velocity from the groups' initial_* (and prescribed) values."""
    n = model.spec.n_particles
    v = np.zeros((n, 3))
    w = np.zeros((n, 3))
    for g in groups:
        idx = np.asarray(g.indices, np.int64)
        if g.initial_velocity is not None:
            v[idx] = g.initial_velocity
        if g.initial_angular_velocity is not None:
            w[idx] = g.initial_angular_velocity
    return v, w
