"""A scene plan and the one builder: ``build(plan) -> Built(model, params, state, dt, ...)``.

Every road from a configuration to a runnable simulation ends here: a scene file
(``bpmjax.io.scene``), a UCS config (``bpmjax.scenes.ucs``), and through them a
calibration candidate or a sweep member.  A plan is host data in SI units: the
particles, the beam pairs, the groups and walls, and the validated config sections
(``[beams]``, ``[contacts]``, ``[damping]``, ``[simulation]``) with their defaults
filled in.  ``build`` maps the sections onto ``build_model`` (the static ``Spec``:
which physics is compiled) and ``make_params`` (the traced numbers), evaluates the
loads at rest and chooses the time step, all in one place.

The time step: ``make_params`` is called with ``dt = 0``.  That is not a placeholder
but the rest state's meaning (``engine.init`` evaluates the loads at dt = 0: no step
has been taken); the critical step is computed from those parameters (it does not
depend on dt) and only then is the chosen step set.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from bpmjax.contacts.stage import make_contact_params, make_wall_params
from bpmjax.core import beams as beam_loads
from bpmjax.core import engine
from bpmjax.core.build import Group, build_model, initial_velocities, make_params
from bpmjax.core.engine import particle_mass
from bpmjax.core.timestep import TimeStepError, choose_time_step
from bpmjax.io.config import MAX_MATERIALS, SceneError

#: the per-material parameters of a plan and the keys they come from (for messages)
MATERIAL_KEYS = (("beams", "youngs_modulus"), ("beams", "poisson"), ("beams", "diameter_ratio"),
                 ("beams", "strain_threshold"), ("beams", "angle_threshold"), ("beams", "weibull_modulus"),
                 ("beams", "volumetric_stiffness"), ("particles", "density"))
#: the key behind each parameter array (for messages; walls are [[walls]] of a scene, [platens] of a UCS test)
_PARAM_KEYS = {
    "beam_youngs_modulus": "[beams] youngs_modulus", "beam_poisson": "[beams] poisson",
    "diameter_ratio": "[beams] diameter_ratio", "strain_threshold": "[beams] strain_threshold",
    "angle_threshold": "[beams] angle_threshold", "weibull_modulus": "[beams] weibull_modulus",
    "density": "[particles] density", "damping_local": "[damping] local", "damping_viscous": "[damping] viscous",
    "soft_temperature": "[beams] soft_temperature", "gravity": "[simulation] gravity",
    "group_velocity": "[[groups]] velocity", "group_angular_velocity": "[[groups]] angular_velocity",
    "group_force": "[[groups]] force", "group_torque": "[[groups]] torque",
    "volumetric_stiffness": "[beams] volumetric_stiffness",
}
#: the largest skin of the contact list, in largest radii: beyond it every particle is a candidate
#: of every other (the list grows as N^2) while nothing gets more exact
MAX_SKIN_RADII = 4.0
#: headroom kept below the largest number of the precision for the squared frequencies of the
#: network (the time-step estimate sums them over neighbours and multiplies them by vectors)
_FREQUENCY_HEADROOM = 1e-6


@dataclasses.dataclass
class Plan:
    """Everything the builder needs (host side, SI units).

    ``beams``: youngs_modulus, poisson, diameter_ratio, strain_threshold, angle_threshold,
    weibull_modulus (None: no disorder), seed, breakage, twist_in_angle, soft_temperature,
    volumetric_stiffness (absent or 0 everywhere: the volumetric term is not compiled)
    (each material value a scalar or a list per material tag).  ``damping``: local, viscous.
    ``simulation``: dt (s or "auto"), dt_safety, precision, gravity (3-vector or None),
    rotation.  ``contacts``: youngs_modulus, poisson, restitution, friction, skin,
    capacity_factor, max_speed, steps_per_contact (None: no contacts compiled).  ``walls``:
    dicts with point, normal, velocity, youngs_modulus, poisson, friction (need contacts).
    ``source``: the file the plan came from, for messages.
    """

    positions: np.ndarray  # (N,3) m
    radii: np.ndarray  # (N,) m
    material: np.ndarray  # (N,) int material tags
    beam_pairs: np.ndarray  # (B,2)
    beams: dict
    damping: dict
    simulation: dict
    density: Any = 2650.0  # kg/m^3, scalar or per material
    contacts: dict | None = None
    walls: Sequence[dict] = ()
    groups: Sequence[Group] = ()
    n_materials: int | None = None
    source: str = "<plan>"

    def materials(self) -> int:
        """Material count: the largest tag + 1, or the longest per-material list."""
        if self.n_materials is not None:
            return int(self.n_materials)
        # the per-material keys only: [beams] pairs is a list too (one entry per beam, not per material)
        lengths = [len(v) for _, v in self.material_values() if isinstance(v, list)]
        tags = int(np.max(self.material)) + 1 if len(self.material) else 1
        return max([tags] + lengths)

    def material_values(self):
        """((section, key), value) of every per-material parameter."""
        for section, key in MATERIAL_KEYS:
            yield (section, key), self.density if section == "particles" else self.beams.get(key)


@dataclasses.dataclass
class Built:
    """A ready simulation: model (static spec + topology), params (traced), state at rest, time step."""

    model: Any
    params: Any
    state: Any
    dt: float  # s, the step in params
    critical_time_step: dict  # s, by mechanism ("beams", "contacts") and "critical"
    groups: list


def _check_materials(plan: Plan) -> int:
    """The material count, after checking every per-material list against it (messages name the key)."""
    m = plan.materials()
    if m > MAX_MATERIALS:
        raise SceneError(f"{plan.source}: {m} material tags (particle tags or per-material lists); at most "
                         f"{MAX_MATERIALS} are supported")
    for (section, key), value in plan.material_values():
        if isinstance(value, list) and len(value) != m:
            raise SceneError(f"{plan.source}: [{section}] {key}: {len(value)} values, but the scene has {m} material "
                             f"tags; give one value per tag, or one number for all")
    return m


def _check_scales(plan: Plan, model, params, state):
    """Refuse numbers a run cannot represent or step, before the time-step estimate (LAPACK, ARPACK) meets them.

    Every parameter must be finite in the model's precision (rigid walls excepted), masses and beam
    stiffnesses positive and finite, the network's squared frequencies (stiffness / mass) far below the
    precision's largest number, and the state at rest finite.  What overflows is reported, not warned."""
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        _check_scales_quietly(plan, model, params, state)


def _check_scales_quietly(plan: Plan, model, params, state):
    spec, topo, src = model.spec, model.topology, plan.source
    prec = spec.precision
    largest = float(np.finfo(np.dtype(spec.dtype)).max)
    arrays = [(_PARAM_KEYS.get(name, name), value) for name, value in params._asdict().items()
              if name not in ("contact", "walls", "blast")]
    if params.contact is not None:
        arrays += [(f"[contacts] {name}", value) for name, value in params.contact._asdict().items()]
    if params.walls is not None:  # a rigid wall's modulus is inf
        arrays += [(f"wall {name}", value) for name, value in params.walls._asdict().items() if name != "youngs_modulus"]
    for key, value in arrays:
        if not np.all(np.isfinite(np.asarray(value))):
            raise SceneError(f"{src}: {key}: not a finite number in {prec} (its largest is {largest:.3g}); give the "
                             f"value in SI units, or use precision \"float64\"")
    mass, inertia = (np.asarray(a, np.float64) for a in particle_mass(params, topo))
    bad = ~(np.isfinite(mass) & (mass > 0) & np.isfinite(inertia) & (inertia > 0))
    if np.any(bad):
        k = int(np.nonzero(bad)[0][0])
        rho = float(np.asarray(params.density)[int(np.asarray(topo.particle_material)[k])])
        raise SceneError(f"{src}: particle {k} has mass {mass[k]:.3g} kg and moment of inertia {inertia[k]:.3g} kg m^2 "
                         f"in {prec} (density {rho:.6g} kg/m^3, radius {float(np.asarray(topo.radius)[k]):.6g} m): not "
                         f"positive finite numbers; check [particles] density and the radii (SI units: kg/m^3, m)")
    if spec.n_beams:
        sec = beam_loads.section(params, topo)
        i, j = np.asarray(topo.beam_i), np.asarray(topo.beam_j)
        m_min = np.minimum(mass[i], mass[j])
        j_min = np.minimum(inertia[i], inertia[j])
        stiff = {k: np.asarray(v, np.float64) for k, v in sec._asdict().items()}
        for name, k_b in stiff.items():
            bad = ~(np.isfinite(k_b) & (k_b > 0))
            if np.any(bad):
                b = int(np.nonzero(bad)[0][0])
                raise SceneError(f"{src}: beam {b} (particles {i[b]} and {j[b]}) has {name} stiffness {k_b[b]:.3g} in "
                                 f"{prec}: not a positive finite number; check [beams] youngs_modulus, poisson and "
                                 f"diameter_ratio (SI units)")
        w2 = np.maximum(stiff["axial"] / m_min, np.maximum(stiff["bending"], stiff["torsion"]) / j_min)
        if not np.all(w2 < _FREQUENCY_HEADROOM * largest):
            b = int(np.argmax(w2))
            raise SceneError(f"{src}: beam {b} (particles {i[b]} and {j[b]}) is so stiff for its particles' masses that "
                             f"its frequency squared ({w2[b]:.3g} 1/s^2) is beyond what {prec} can step; check [beams] "
                             f"youngs_modulus and [particles] density (SI units: Pa, kg/m^3)")
    for name in ("position", "force", "torque"):
        value = getattr(state, name, None)
        if value is not None and not np.all(np.isfinite(np.asarray(value))):
            raise SceneError(f"{src}: the particles' {name}s at rest are not finite in {prec}; check the positions, "
                             f"radii and moduli (SI units: m, Pa), or use precision \"float64\"")


def build(plan: Plan) -> Built:
    """The one builder: (model, params, state) and the time step of a plan.

    A plan without beams (a granular scene: no beam pairs) needs no beam parameters: its beam
    modulus may be None, and its time step comes from the contacts (``dt = "auto"``) or is given."""
    bm, sim, dmp, ct = plan.beams, plan.simulation, plan.damping, plan.contacts
    x = np.asarray(plan.positions, np.float64)
    r = np.asarray(plan.radii, np.float64)
    pairs = np.asarray(plan.beam_pairs).reshape(-1, 2)
    walls = list(plan.walls)
    if walls and ct is None:
        raise SceneError(f"{plan.source}: walls need contact properties (a [contacts] section)")
    if len(pairs) and bm.get("youngs_modulus") is None:
        raise SceneError(f"{plan.source}: [beams] youngs_modulus: required key is missing ({len(pairs)} beams)")
    n_materials = _check_materials(plan)
    kappa = bm.get("volumetric_stiffness")
    kappa = 0.0 if kappa is None else kappa
    # the term is compiled only where some material asks for it (a scene compiles only its physics)
    volumetric_on = bool(np.any(np.asarray(kappa, np.float64) > 0)) and len(pairs) > 0
    contact_kw = {}
    if ct is not None:
        if ct["skin"] is not None and len(r) and ct["skin"] > MAX_SKIN_RADII * float(np.max(r)):
            raise SceneError(f"{plan.source}: [contacts] skin: {ct['skin']:g} m is more than {MAX_SKIN_RADII:g} times the "
                             f"largest radius ({float(np.max(r)):g} m); the skin is a margin of the contact list (default "
                             f"0.2 x the mean radius): give a smaller one")
        contact_kw = dict(contacts=True, skin=ct["skin"], capacity_factor=ct["capacity_factor"],
                          max_speed=ct["max_speed"], steps_per_contact=ct["steps_per_contact"])
    # a value beyond float32 casts to inf: _check_scales names it (no RuntimeWarning lines meanwhile)
    with np.errstate(over="ignore", invalid="ignore"):
        try:
            model = build_model(
                x, r, pairs,
                groups=list(plan.groups), particle_material=np.asarray(plan.material), n_materials=n_materials,
                seed=bm["seed"], breakage=bm["breakage"], twist_in_angle=bm["twist_in_angle"],
                disorder=bm["weibull_modulus"] is not None, rotation=sim.get("rotation", True),
                gravity=sim.get("gravity") is not None, local_damping=dmp["local"] > 0, viscous_damping=dmp["viscous"] > 0,
                precision=sim["precision"], n_walls=len(walls), volumetric=volumetric_on, **contact_kw,
            )
            # no beams: the beam modulus is never used (1 Pa stands for it, any positive number would do)
            modulus = bm["youngs_modulus"] if bm.get("youngs_modulus") is not None else 1.0
            kw = dict(
                beam_youngs_modulus=modulus, beam_poisson=bm["poisson"], diameter_ratio=bm["diameter_ratio"],
                strain_threshold=bm["strain_threshold"], angle_threshold=bm["angle_threshold"],
                soft_temperature=bm["soft_temperature"], density=plan.density, damping_local=dmp["local"],
                damping_viscous=dmp["viscous"], gravity=sim.get("gravity") or (0.0, 0.0, 0.0),
                volumetric_stiffness=kappa,
            )
            if bm["weibull_modulus"] is not None:
                kw["weibull_modulus"] = bm["weibull_modulus"]
            if ct is not None:
                kw["contact"] = make_contact_params(model.spec, ct["youngs_modulus"], ct["poisson"], ct["restitution"],
                                                    ct["friction"])
                if walls:
                    kw["walls"] = make_wall_params(model.spec, walls)
            rest = make_params(model.spec, list(plan.groups), dt=0.0, **kw)
        except ValueError as e:
            if isinstance(e, SceneError):
                raise
            raise SceneError(f"{plan.source}: {e}") from None
    v0, w0 = initial_velocities(model, list(plan.groups))
    with np.errstate(over="ignore", invalid="ignore"):  # positions beyond float32: reported by _check_scales
        state = engine.init(model, rest, x, v0, w0)
    _check_scales(plan, model, rest, state)
    try:
        dt, crit = choose_time_step(model, rest, state, sim["dt"], sim["dt_safety"])
    except TimeStepError as e:
        raise SceneError(f"{plan.source}: [simulation] dt: {e}") from None
    if not (np.isfinite(dt) and dt > 0):
        raise SceneError(f"{plan.source}: [simulation] dt: the automatic time step is {dt:g} s, not a usable step; "
                         f"check the moduli and densities (SI units), or give dt in seconds")
    params = rest._replace(dt=rest.dt * 0 + dt)
    return Built(model, params, state, float(dt), crit, list(plan.groups))
