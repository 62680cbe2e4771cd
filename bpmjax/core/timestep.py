"""Critical time step of the explicit scheme, estimated from the model itself.

Velocity Verlet is stable for dt < 2/omega_max, omega_max^2 the largest eigenvalue
of M^-1/2 K M^-1/2, K the stiffness of the whole network (translations and
rotations) at the current state.  K is never formed: Hessian-vector products of
the total beam energy (forward-over-reverse autodiff) feed SciPy's Lanczos solver
(``scipy.sparse.linalg.eigsh``), so the estimate is exact up to the solver's
tolerance rather than a Gershgorin bound (which is 2-4x pessimistic on random
networks).  Lanczos starts from a fixed, seeded vector (``LANCZOS_SEED``), so the
automatic time step is the same number, bit for bit, on every run.  Fixed and
prescribed particles are excluded (their mass counts as
infinite).  Contacts add their own limit (contacts issue) and the smaller wins.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.sparse.linalg import LinearOperator, eigsh

from bpmjax.contacts import stage as contact_stage
from bpmjax.core import beams, volumetric
from bpmjax.core.engine import particle_mass
from bpmjax.core.errors import InputError

# seed of Lanczos' start vector: ARPACK's own random start continues one random stream per
# process, so the n-th estimate of a session differed in its last digits from the first
LANCZOS_SEED = 0


class TimeStepError(InputError):
    """A user time step that cannot be used (above the critical one, not positive, not "auto")."""


def _free_dofs(model):
    spec, topo = model.spec, model.topology
    n = spec.n_particles
    free_t = np.ones(n, bool)
    free_r = np.ones(n, bool)
    if spec.n_groups:
        g = np.asarray(topo.group)
        fixed = np.asarray(topo.group_fixed)[g]
        free_t &= ~(fixed | np.asarray(topo.group_velocity_set)[g])
        free_r &= ~(fixed | np.asarray(topo.group_angular_set)[g])
    if not spec.rotation:
        free_r[:] = False
    return free_t, free_r


@jax.jit
def _scaled_hvp(model, params, x0, q0, damage, s, vec):
    """s * H (s * vec), H the Hessian of the bond energy (beams and the volumetric term) in the particles'
    displacements and rotation vectors at (x0, q0).  The model and the state are arguments, not constants
    closed over: at the paper's 1.7 million beams XLA spent minutes constant-folding gathers of a closure's
    arrays, and one compiled program now serves every call of the same shapes (a calibration's candidates)."""
    spec, topo = model.spec, model.topology
    n = spec.n_particles
    weight = 1.0 - beams.effective_damage(spec, damage)
    sec = beams.section(params, topo)

    def energy(z):
        dx = z[: 3 * n].reshape(n, 3)
        dr = z[3 * n :].reshape(n, 3)
        kin = beams.kinematics(topo, x0 + dx, q0, dr)
        e = jnp.sum(weight * beams.energies(sec, topo, kin))
        if spec.volumetric:  # its stiffness adds to the beams' (the step must stay below the joint limit)
            e = e + volumetric.energy(params, topo, x0 + dx, weight)
        return e

    return s * jax.jvp(jax.grad(energy), (jnp.zeros(6 * n, x0.dtype),), (s * vec,))[1]


def beam_critical_time_step(model, params, state, tol: float = 1e-6) -> float:
    """2/omega_max of the beam network (s), the volumetric term included when the spec has it; inf when
    no beam can vibrate."""
    spec, topo = model.spec, model.topology
    if spec.n_beams == 0:
        return float("inf")
    n = spec.n_particles
    mass, inertia = particle_mass(params, topo)
    free_t, free_r = _free_dofs(model)
    inv_sqrt = np.concatenate(
        [
            np.where(free_t[:, None], 1.0 / np.sqrt(np.asarray(mass, np.float64))[:, None], 0.0) * np.ones((1, 3)),
            np.where(free_r[:, None], 1.0 / np.sqrt(np.asarray(inertia, np.float64))[:, None], 0.0) * np.ones((1, 3)),
        ]
    ).ravel()
    if not np.any(inv_sqrt):
        return float("inf")
    dtype = state.position.dtype
    s = jnp.asarray(inv_sqrt, dtype)

    def matvec(v):
        v = jnp.asarray(np.ravel(v), dtype)
        return np.asarray(_scaled_hvp(model, params, state.position, state.quaternion, state.damage, s, v), np.float64)

    op = LinearOperator((6 * n, 6 * n), matvec=matvec, dtype=np.float64)
    if 6 * n <= 12:
        dense = np.stack([matvec(e) for e in np.eye(6 * n)], axis=1)
        lam = float(np.max(np.linalg.eigvalsh(0.5 * (dense + dense.T))))
    else:
        v0 = np.random.default_rng(LANCZOS_SEED).uniform(-1.0, 1.0, 6 * n) * (inv_sqrt != 0)
        lam = float(eigsh(op, k=1, which="LA", tol=tol, v0=v0, return_eigenvectors=False)[0])
    if lam <= 0:
        return float("inf")
    return float(2.0 / np.sqrt(lam))


def damping_factor(spec, params, omega_max: float) -> float:
    """How much damping shrinks the stable step (<= 1).

    Cundall local damping scales a restoring load by up to (1 + alpha) (the load
    opposes the velocity), so the highest mode is stiffened by that factor:
    dt_crit / sqrt(1 + alpha).  Mass-proportional viscous damping c gives, for the
    velocity-Verlet half-step velocity, omega dt <= 2 (sqrt(1 + zeta^2) - zeta),
    zeta = c / (2 omega).
    """
    factor = 1.0
    if spec.local_damping:
        factor /= np.sqrt(1.0 + float(params.damping_local))
    if spec.viscous_damping and np.isfinite(omega_max) and omega_max > 0:
        zeta = float(params.damping_viscous) / (2.0 * omega_max)
        factor *= np.sqrt(1.0 + zeta**2) - zeta
    return factor


def critical_time_step(model, params, state) -> dict:
    """Critical steps by mechanism (s): {'beams': ..., 'contacts': ..., 'critical': min},
    each including the reduction by damping."""
    raw = {"beams": beam_critical_time_step(model, params, state)}

    c = contact_stage.critical_time_step(model, params, state)
    if c is not None:
        raw["contacts"] = c
    # Python floats, not numpy float64 scalars: those are not weakly typed and would promote a
    # float32 model's arrays to float64 under jax_enable_x64 (e.g. params.dt * 0 + dt)
    out = {k: float(v * damping_factor(model.spec, params, 2.0 / v if np.isfinite(v) else 0.0)) for k, v in raw.items()}
    out["critical"] = min(out.values())
    return out


def choose_time_step(model, params, state, dt="auto", safety: float = 0.5) -> tuple[float, dict]:
    """The step to use: ``safety`` x critical for "auto"; a user step is checked, never silently changed."""
    crit = critical_time_step(model, params, state)
    limit = crit["critical"]
    if isinstance(dt, str):
        if dt != "auto":
            raise TimeStepError(f'dt must be a number of seconds or "auto", got {dt!r}')
        if not np.isfinite(limit):
            # no beam between free particles and no contacts (e.g. a scene without beams or [contacts])
            raise TimeStepError('dt = "auto" takes the step from the stiffness of beams and contacts, and this scene has '
                                'neither (no beam between free particles, no [contacts] section); give dt in seconds')
        return float(safety * limit), crit
    dt = float(dt)
    if dt <= 0:
        raise TimeStepError(f"dt must be positive, got {dt:g} s")
    if dt > limit:
        mech = min((k for k in crit if k != "critical"), key=lambda k: crit[k])
        raise TimeStepError(
            f"time step {dt:.4g} s is above the critical step {limit:.4g} s (limited by {mech}); "
            f'use dt <= {limit:.4g} s, or dt = "auto" with dt_safety < 1'
        )
    return dt, crit
