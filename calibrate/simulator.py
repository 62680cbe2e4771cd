"""The UCS test as a differentiable function of the fitted parameters.

``UCSProblem`` wraps a UCS set-up (``bpmjax.ucs``) with soft breakage and a fixed
number of steps, and maps an unconstrained vector ``u`` to beam parameters through
bounded transforms (log-space sigmoid), so every fitted value stays physical.

Similarity (used as a free shortcut, and tested): with every stiffness (beams,
contacts; rigid platens) multiplied by lambda, the time step, the platen speed and
the viscous damping rescaled by 1/sqrt(lambda), sqrt(lambda) and sqrt(lambda), the
equations of motion are the same in the time t*sqrt(lambda): the run takes the
same number of steps and every stress is exactly lambda times larger.  So the
beam modulus sets E (and UCS) by a pure factor: one elastic run fixes it before
any gradient step, and during the fit it costs nothing to keep it consistent.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from bpmjax.core import engine
from bpmjax.scenes.ucs import radial_strain

FITTABLE = ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio", "weibull_modulus")
# default bounds of each parameter (SI): the transform keeps the fit inside them
BOUNDS = {
    "youngs_modulus": (1e9, 1e16),
    "strain_threshold": (1e-5, 0.1),
    "angle_threshold": (1e-4, 0.5),
    "diameter_ratio": (0.05, 0.5),
    "weibull_modulus": (1.0, 50.0),
}


def to_unconstrained(name: str, value: float) -> float:
    lo, hi = BOUNDS[name]
    f = (np.log(value) - np.log(lo)) / (np.log(hi) - np.log(lo))
    f = np.clip(f, 1e-9, 1 - 1e-9)
    return float(np.log(f / (1 - f)))


def to_physical(name: str, u):
    lo, hi = BOUNDS[name]
    return jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * jax.nn.sigmoid(u))


@dataclasses.dataclass
class UCSProblem:
    """A fixed-length, differentiable UCS run on one specimen.

    ``n_points`` curve points of ``curve_every`` steps each; ``checkpoint``: the
    inside of each curve point's chunk is recomputed in the backward pass, so
    reverse-mode memory is n_points states, not n_points x curve_every.
    """

    setup: object  # bpmjax.ucs.UCSSetup (soft or hard breakage)
    n_points: int
    curve_every: int
    names: Sequence[str] = ("youngs_modulus", "strain_threshold", "angle_threshold")

    def __post_init__(self):
        p = self.setup.params
        self.ref_modulus = float(p.beam_youngs_modulus[0])
        self.ref_dt = float(p.dt)
        self.ref_speed = np.asarray(p.walls.velocity)
        self.ref_speed_top = float(-self.ref_speed[1, 2])  # m/s, the moving (top) platen
        self.ref_viscous = float(p.damping_viscous)
        self.ref_contact = float(p.contact.youngs_modulus)
        self.ratio_contact = self.ref_contact / self.ref_modulus

    @property
    def n_steps(self) -> int:
        return self.n_points * self.curve_every

    def strain_grid(self, values: dict | None = None, xp=np):
        """Axial strain at the middle of each curve point's chunk.

        Independent of the fitted parameters (the similarity keeps dt x speed); a sweep's
        ``time_step_factor`` and ``platen_speed`` (``values``) stretch it.
        """
        s = self.setup
        steps = (np.arange(self.n_points) + 0.5) * self.curve_every + 0.5
        grid = steps * self.ref_dt * self.ref_speed_top / s.height
        if not values:
            return grid
        stretch = values.get("time_step_factor", 1.0) * values.get("platen_speed", self.ref_speed_top) / self.ref_speed_top
        return xp.asarray(grid) * stretch

    def params_from(self, values: dict):
        """Parameters for physical ``values`` {name: scalar (traced)}, with the similarity rescaling."""
        p = self.setup.params
        dtype = p.dt.dtype
        rep = {}
        E = values.get("youngs_modulus", self.ref_modulus)
        lam = E / self.ref_modulus
        root = jnp.sqrt(lam)
        rep["beam_youngs_modulus"] = p.beam_youngs_modulus * 0 + E
        rep["contact"] = p.contact._replace(youngs_modulus=jnp.asarray(E * self.ratio_contact, dtype))
        # sweep-only factors: time step (x time_step_factor) and platen speed (m/s)
        rep["dt"] = jnp.asarray(self.ref_dt / root * values.get("time_step_factor", 1.0), dtype)
        speed = values.get("platen_speed", self.ref_speed_top) / self.ref_speed_top
        rep["walls"] = p.walls._replace(velocity=jnp.asarray(self.ref_speed, dtype) * (root * speed))
        rep["damping_viscous"] = jnp.asarray(self.ref_viscous * root, dtype)
        field = {"strain_threshold": "strain_threshold", "angle_threshold": "angle_threshold",
                 "diameter_ratio": "diameter_ratio", "weibull_modulus": "weibull_modulus"}
        for name, attr in field.items():
            if name in values:
                rep[attr] = getattr(p, attr) * 0 + values[name]
        if "soft_temperature" in values:
            rep["soft_temperature"] = jnp.asarray(values["soft_temperature"], dtype)
        return p._replace(**{k: jnp.asarray(v, dtype) if not hasattr(v, "_fields") else v for k, v in rep.items()})

    def curve(self, values: dict):
        """Stress (MPa) and lateral strain at the strain grid, and broken count: arrays (n_points,)."""
        s = self.setup
        params = self.params_from(values)
        model = s.model
        idx = jnp.asarray(s.lateral_index)
        r0 = jnp.asarray(s.lateral_r0, params.dt.dtype)
        center = jnp.asarray(s.center, params.dt.dtype)
        area = s.area
        # the initial state's loads with these parameters (same positions: zero strain)
        state0 = engine.init(model, params, s.state.position)

        @jax.checkpoint
        def chunk(state, _):
            state, meas = engine.rollout(model, params, state, self.curve_every)
            wf = meas.wall_force
            top = jnp.mean(wf[:, 1, 2]) / area / 1e6
            bot = -jnp.mean(wf[:, 0, 2]) / area / 1e6
            lateral = -radial_strain(state.position[idx][:, :2], center, r0, xp=jnp)
            return state, (0.5 * (top + bot), lateral, meas.broken[-1], top, bot)

        final, (stress, lateral, broken, top, bot) = jax.lax.scan(chunk, state0, None, length=self.n_points)
        return {"stress": stress, "lateral": lateral, "broken": broken, "top": top, "bottom": bot, "error": final.error}
