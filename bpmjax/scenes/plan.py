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
from bpmjax.core import engine
from bpmjax.core.build import Group, build_model, initial_velocities, make_params
from bpmjax.core.timestep import TimeStepError, choose_time_step
from bpmjax.io.config import SceneError


@dataclasses.dataclass
class Plan:
    """Everything the builder needs (host side, SI units).

    ``beams``: youngs_modulus, poisson, diameter_ratio, strain_threshold, angle_threshold,
    weibull_modulus (None: no disorder), seed, breakage, twist_in_angle, soft_temperature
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
        lengths = [len(v) for v in list(self.beams.values()) + [self.density] if isinstance(v, list)]
        tags = int(np.max(self.material)) + 1 if len(self.material) else 1
        return max([tags] + lengths)


@dataclasses.dataclass
class Built:
    """A ready simulation: model (static spec + topology), params (traced), state at rest, time step."""

    model: Any
    params: Any
    state: Any
    dt: float  # s, the step in params
    critical_time_step: dict  # s, by mechanism ("beams", "contacts") and "critical"
    groups: list


def build(plan: Plan) -> Built:
    """The one builder: (model, params, state) and the time step of a plan."""
    bm, sim, dmp, ct = plan.beams, plan.simulation, plan.damping, plan.contacts
    x = np.asarray(plan.positions, np.float64)
    r = np.asarray(plan.radii, np.float64)
    walls = list(plan.walls)
    if walls and ct is None:
        raise SceneError(f"{plan.source}: walls need contact properties (a [contacts] section)")
    contact_kw = {}
    if ct is not None:
        contact_kw = dict(contacts=True, skin=ct["skin"], capacity_factor=ct["capacity_factor"],
                          max_speed=ct["max_speed"], steps_per_contact=ct["steps_per_contact"])
    try:
        model = build_model(
            x, r, np.asarray(plan.beam_pairs).reshape(-1, 2),
            groups=list(plan.groups), particle_material=np.asarray(plan.material), n_materials=plan.materials(),
            seed=bm["seed"], breakage=bm["breakage"], twist_in_angle=bm["twist_in_angle"],
            disorder=bm["weibull_modulus"] is not None, rotation=sim.get("rotation", True),
            gravity=sim.get("gravity") is not None, local_damping=dmp["local"] > 0, viscous_damping=dmp["viscous"] > 0,
            precision=sim["precision"], n_walls=len(walls), **contact_kw,
        )
        kw = dict(
            beam_youngs_modulus=bm["youngs_modulus"], beam_poisson=bm["poisson"], diameter_ratio=bm["diameter_ratio"],
            strain_threshold=bm["strain_threshold"], angle_threshold=bm["angle_threshold"],
            soft_temperature=bm["soft_temperature"], density=plan.density, damping_local=dmp["local"],
            damping_viscous=dmp["viscous"], gravity=sim.get("gravity") or (0.0, 0.0, 0.0),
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
    state = engine.init(model, rest, x, v0, w0)
    try:
        dt, crit = choose_time_step(model, rest, state, sim["dt"], sim["dt_safety"])
    except TimeStepError as e:
        raise SceneError(f"{plan.source}: [simulation] dt: {e}") from None
    params = rest._replace(dt=rest.dt * 0 + dt)
    return Built(model, params, state, float(dt), crit, list(plan.groups))
