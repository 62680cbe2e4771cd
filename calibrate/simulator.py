"""The UCS test as a differentiable function of the fitted parameters.

``UCSProblem`` is a UCS set-up (``bpmjax.scenes.ucs``) run for a fixed number of curve
points: ``curve(values)`` applies the candidate ``values`` by the scene's own
``candidate_params`` (the similarity rescaling lives there, once) and runs the scene's own
traced record (``bpmjax.scenes.ucs.record``: the same measurement as the command's run).
Bounded transforms (log-space sigmoid) map an unconstrained vector to physical values, so
every fitted value stays inside its bounds.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from bpmjax.scenes.ucs import candidate_params, curve_columns, record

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
    """A fixed-length, differentiable UCS run on one set-up.

    ``n_points`` curve points of ``curve_every`` steps each (default: the scene's own
    [simulation] curve_every, so the record has the command's resolution).  Each point's
    chunk is checkpointed: reverse-mode memory is n_points states, not n_points x curve_every.
    """

    setup: object  # bpmjax.scenes.ucs.UCSSetup (soft, straight-through or hard breakage)
    n_points: int
    curve_every: int | None = None
    names: Sequence[str] = ("youngs_modulus", "strain_threshold", "angle_threshold")

    def __post_init__(self):
        if self.curve_every is None:
            self.curve_every = self.setup.curve_every
        self.ref_modulus = float(np.asarray(self.setup.params.beam_youngs_modulus)[0])

    @property
    def n_steps(self) -> int:
        return self.n_points * self.curve_every

    def strain_grid(self) -> np.ndarray:
        """Axial strain of each curve point at the set-up's own parameters (the mean time of each chunk).

        A candidate's modulus keeps it (the similarity keeps dt x speed); a sweep's
        ``time_step_factor`` and ``platen_speed`` stretch it (the record carries each member's own).
        """
        steps = (np.arange(self.n_points) + 0.5) * self.curve_every + 0.5
        return steps * self.setup.strain_per_step

    def metric_strain(self, out: dict):
        """The axial strain the metrics are taken on (``[loading] strain_measure``) of a record ``out`` (``curve``):
        its traced gauge strain, or the platen's (``strain_grid``)."""
        if self.setup.config["loading"]["strain_measure"] == "gauge":
            return out["gauge_axial_strain"]
        return jnp.asarray(self.strain_grid())

    def params_from(self, values: dict):
        """Parameters for physical ``values`` {name: scalar (traced)}: ``bpmjax.scenes.ucs.candidate_params``."""
        return candidate_params(self.setup, values)

    def curve(self, values: dict) -> dict:
        """The record at ``values``: the UCS curve columns (arrays (n_points,), MPa) and ``error`` (bits)."""
        points, final = record(self.setup, self.params_from(values), self.n_points, self.curve_every)
        return {**curve_columns(points), "error": final.error}
