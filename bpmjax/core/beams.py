"""Co-rotational Euler–Bernoulli beams between spheres, and their breakage.

Kinematics (docs/physics.md): chord n = (x_j - x_i)/L, axial strain
eps = (L - L0)/L0, end rotations theta_k = rotation vector taking n to the end
tangent t_k = R(q_k) a_k (a_k: the reference chord stored in body frame k), and
twist phi = signed angle about n between the two ends' perpendiculars after each
is transported back onto the chord (rotated by -theta_k).  Rigid motions change
none of these, so they load nothing (objectivity).

Energy of one beam (matrix displacement method, Euler–Bernoulli)::

    U = 1/2 (E A / L0) (L - L0)^2
      + (2 E I / L0) (|theta_i|^2 + theta_i . theta_j + |theta_j|^2)
      + 1/2 (G J / L0) phi^2

with d = beta L0, A = pi d^2/4, I = pi d^4/64, J = 2 I, G = E / (2 (1 + nu)).
Loads are exactly minus the derivatives of U (weighted by 1 - damage) with respect to the
positions and to small lab-frame rotations of each particle.  ``loads`` writes them out in
closed form (the derivation is in ``_closed_form_loads``): one fused pass over the beams with
every 3-vector held as three (B,) arrays, gathered and scattered per component.  The
reference is ``loads_reference``: one reverse pass (``jax.vjp``) of the per-beam energies of
``kinematics``/``energies``, exact by construction; the tests hold the two equal to round-off
(tests/test_beam_loads.py).  Derivatives of ``loads`` (calibration gradients through rollouts,
``jax.jvp``/``linearize``/``vmap``) are those of the reference: ``loads`` is a ``jax.custom_jvp``
whose rule is the jvp of ``loads_reference``, so the closed form is only ever the primal.
``timestep`` differentiates ``kinematics``/``energies`` directly and is unchanged.

Breakage (Kun & Herrmann 1996): p = (max(eps,0)/eps_th)^2 + max(|theta_i|,|theta_j|)/theta_th,
a beam breaks irreversibly when p >= 1 (hard mode), or accumulates damage
D = max(D, sigmoid((p - 1)/tau)) in the soft mode, whose limit tau -> 0 is the hard one.
A third mode, "straight_through", runs the hard model forward and differentiates it as
if it were the soft one (the calibration's default: its forward run is the truth); see
``effective_damage``.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from bpmjax import native
from bpmjax.core import quaternion as quat
from bpmjax.core.safemath import _tiny, safe_norm, safe_sqrt


class BeamKinematics(NamedTuple):
    strain: jnp.ndarray  # (B,) axial strain
    theta_i: jnp.ndarray  # (B,3) rad, rotation of end i relative to the chord
    theta_j: jnp.ndarray  # (B,3)
    twist: jnp.ndarray  # (B,) rad
    length: jnp.ndarray  # (B,) m


class BeamSection(NamedTuple):
    axial: jnp.ndarray  # (B,) E A / L0, N/m
    bending: jnp.ndarray  # (B,) E I / L0, N m
    torsion: jnp.ndarray  # (B,) G J / L0, N m


def section(params, topo) -> BeamSection:
    """Stiffness constants of every beam from the parameters (computed in the step)."""
    m = topo.beam_material
    E = params.beam_youngs_modulus[m]
    nu = params.beam_poisson[m]
    L0 = topo.beam_length0
    d = params.diameter_ratio[m] * L0
    A = jnp.pi * d**2 / 4.0
    inertia = jnp.pi * d**4 / 64.0
    G = E / (2.0 * (1.0 + nu))
    return BeamSection(axial=E * A / L0, bending=E * inertia / L0, torsion=G * 2.0 * inertia / L0)


def kinematics(topo, position, quaternion, drot=None) -> BeamKinematics:
    """Beam deformation measures. ``drot`` (N,3): an extra small lab rotation per
    particle (zero in use; the variable that torques are the gradient against)."""
    i, j = topo.beam_i, topo.beam_j
    qi, qj = quaternion[i], quaternion[j]
    ti = quat.rotate(qi, topo.beam_axis_i)
    tj = quat.rotate(qj, topo.beam_axis_j)
    ui = quat.rotate(qi, topo.beam_perp_i)
    uj = quat.rotate(qj, topo.beam_perp_j)
    if drot is not None:
        ri, rj = drot[i], drot[j]
        ti = ti + jnp.cross(ri, ti)
        tj = tj + jnp.cross(rj, tj)
        ui = ui + jnp.cross(ri, ui)
        uj = uj + jnp.cross(rj, uj)
    chord = position[j] - position[i]
    length = safe_norm(chord)
    n = chord / jnp.where(length > 0, length, 1.0)[:, None]
    strain = (length - topo.beam_length0) / topo.beam_length0
    theta_i = quat.rotation_vector_between(n, ti)
    theta_j = quat.rotation_vector_between(n, tj)
    pi_ = quat.rotate_by_vector(-theta_i, ui)
    pj_ = quat.rotate_by_vector(-theta_j, uj)
    twist = jnp.arctan2(jnp.sum(n * jnp.cross(pi_, pj_), -1), jnp.sum(pi_ * pj_, -1))
    return BeamKinematics(strain, theta_i, theta_j, twist, length)


def energies(sec: BeamSection, topo, kin: BeamKinematics):
    """Per-beam strain energy U (B,), J."""
    dL = kin.strain * topo.beam_length0
    ti, tj = kin.theta_i, kin.theta_j
    bend = jnp.sum(ti * ti + ti * tj + tj * tj, axis=-1)
    return 0.5 * sec.axial * dL**2 + 2.0 * sec.bending * bend + 0.5 * sec.torsion * kin.twist**2


def weibull_factors(u, modulus):
    """Mean-one Weibull factors from uniform draws u in (0,1): (-ln(1-u))^(1/m) / Gamma(1+1/m)."""
    inv = 1.0 / modulus
    return (-jnp.log1p(-u)) ** inv / jnp.exp(jax.scipy.special.gammaln(1.0 + inv))


def thresholds(spec, params, topo):
    """Per-beam strain and angle thresholds (B,), with disorder when the spec asks for it."""
    m = topo.beam_material
    eps_th = params.strain_threshold[m]
    ang_th = params.angle_threshold[m]
    if spec.disorder:
        wm = params.weibull_modulus[m]
        eps_th = eps_th * weibull_factors(topo.beam_u_strain, wm)
        ang_th = ang_th * weibull_factors(topo.beam_u_angle, wm)
    return eps_th, ang_th


def breakage_measure(spec, params, topo, kin: BeamKinematics):
    """Kun–Herrmann p_b (B,): >= 1 means broken."""
    return _breakage(spec, params, topo, kin.strain, jnp.sum(kin.theta_i**2, -1), jnp.sum(kin.theta_j**2, -1),
                     kin.twist)


def _breakage(spec, params, topo, strain, ti2, tj2, twist):
    """``breakage_measure`` from the squared end rotations |theta_i|^2, |theta_j|^2 (B,)."""
    eps_th, ang_th = thresholds(spec, params, topo)
    if spec.twist_in_angle:
        ti2 = ti2 + twist**2
        tj2 = tj2 + twist**2
    # max(|theta_i|, |theta_j|) = sqrt(max(|theta_i|^2, |theta_j|^2)): one safe sqrt
    ang = safe_sqrt(jnp.maximum(ti2, tj2))
    tension = jnp.maximum(strain, 0.0) / eps_th
    return tension**2 + ang / ang_th


def update_damage(spec, params, damage, p):
    """Irreversible damage update from the breakage measure."""
    if spec.breakage == "off":
        return damage
    if spec.breakage == "hard":
        return jnp.maximum(damage, (p >= 1.0).astype(damage.dtype))
    # soft, and straight_through: the running maximum of the smooth step (for straight_through
    # it is the bookkeeping of the smooth model; ``effective_damage`` turns it into the hard one)
    step = jax.nn.sigmoid((p - 1.0) / params.soft_temperature)
    return jnp.maximum(damage, step)


def effective_damage(spec, damage):
    """The damage that weights the beams' loads (B,).

    "straight_through": the stored damage S is the soft model's running max of
    sigmoid((p - 1)/tau); S >= 1/2 exactly when p has reached 1 (sigmoid is monotone), so
    (S >= 1/2) is the hard model's broken mask, and adding S - stop_gradient(S) (zero)
    gives it the soft model's derivative. Two other designs were tried and dropped (docs/design.md):
    a stored hard mask with max(D, hard + s - sg(s)) loses the gradient (a broken beam ties at 1
    and max halves the cotangent every step), and D + (1 - sg(D)) (hard + s - sg(s)) sums the
    smooth step's derivative over every step, a backward pass with no forward counterpart.
    """
    if spec.breakage == "straight_through":
        return (damage >= 0.5).astype(damage.dtype) + (damage - jax.lax.stop_gradient(damage))
    return damage


def released_energy(spec, params, topo, position, quaternion, damage_before, damage_after):
    """() J: the strain energy the beams give up when their damage goes from ``damage_before`` to
    ``damage_after`` at this configuration: the sum of (w_before - w_after) U, w = 1 - effective damage,
    U the beam's energy (``kinematics`` and ``energies``, the energy ``loads`` uses).  A beam that breaks
    (hard mode) gives its whole U; an unchanged one nothing."""
    kin = kinematics(topo, position, quaternion)
    u = energies(section(params, topo), topo, kin)
    drop = effective_damage(spec, damage_after) - effective_damage(spec, damage_before)
    return jnp.sum(drop * u)


def broken_count(spec, damage):
    """Broken beams (hard, straight_through) or the sum of damage (soft): () float."""
    if spec.breakage == "straight_through":
        return jnp.sum(damage >= 0.5).astype(damage.dtype)
    return jnp.sum(damage)


# ---------------------------------------------------------------- loads
def loads(spec, params, topo, position, quaternion, damage):
    """Beam forces and torques on every particle, the new damage and the beam energy.

    Returns (force (N,3) N, torque (N,3) N m, damage (B,), energy () J).
    Damage is updated from the current configuration first, so a beam that breaks
    in this step carries nothing in it.  Closed form (``_closed_form_loads``); its
    derivatives of every order are those of ``loads_reference`` (``jax.custom_jvp``).
    """
    return _loads(spec, params, topo, position, quaternion, damage)


def loads_reference(spec, params, topo, position, quaternion, damage):
    """``loads`` by one reverse pass of the energy: the reference and the derivative rule.

    The per-beam energies of ``kinematics`` and ``energies`` are pulled back (``jax.vjp``)
    with the weights 1 - damage to the positions and to small lab-frame rotations ``drot``.
    """
    sec = section(params, topo)
    n = position.shape[0]
    drot0 = jnp.zeros((n, 3), position.dtype)

    def per_beam(x, drot):
        kin = kinematics(topo, x, quaternion, drot)
        return energies(sec, topo, kin), kin

    u, pullback, kin = jax.vjp(per_beam, position, drot0, has_aux=True)
    damage = update_damage(spec, params, damage, breakage_measure(spec, params, topo, kin))
    weight = 1.0 - effective_damage(spec, damage)
    grad_x, grad_rot = pullback(weight)
    return -grad_x, -grad_rot, damage, jnp.sum(weight * u)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _loads(spec, params, topo, position, quaternion, damage):
    return _primal_loads(spec, params, topo, position, quaternion, damage)


def _primal_loads(spec, params, topo, position, quaternion, damage):
    """The closed form's values: on CPU by the native kernel where it is built and loads
    (``bpmjax.native``; ``BPMJAX_NATIVE=0`` turns it off, tests/test_native.py ties the two),
    elsewhere and otherwise by ``_closed_form_loads``.  Chosen while traced."""
    args = (params, topo, position, quaternion, damage)
    if not native.supports(position.dtype):
        return _closed_form_loads(spec, *args)
    return jax.lax.platform_dependent(*args, cpu=functools.partial(_native_loads, spec),
                                      default=functools.partial(_closed_form_loads, spec))


def _native_loads(spec, params, topo, position, quaternion, damage):
    eps_th, ang_th = thresholds(spec, params, topo)
    return native.loads(spec, section(params, topo), eps_th, ang_th, params.soft_temperature, topo, position,
                        quaternion, damage)


def _is_zero_tangent(t):
    return isinstance(t, SymbolicZero) or getattr(t, "dtype", None) == jax.dtypes.float0


def _loads_jvp(spec, primals, tangents):
    """Primal: the closed form.  Tangent: the jvp of ``loads_reference``, with respect to the
    inputs that carry a tangent only (topology and unused parameters stay constants).  The primal
    is ``_loads`` itself, so that a derivative of this rule (second order) takes this rule again:
    the native kernel has no derivative of its own."""
    out = _loads(spec, *primals)
    leaves, tree = jax.tree_util.tree_flatten(primals)
    t_leaves = tree.flatten_up_to(tangents)
    live = [k for k, t in enumerate(t_leaves) if not _is_zero_tangent(t)]
    if not live:
        return out, tuple(jnp.zeros_like(o) for o in out)

    def reference(*xs):
        full = list(leaves)
        for k, x in zip(live, xs):
            full[k] = x
        return loads_reference(spec, *jax.tree_util.tree_unflatten(tree, full))

    _, t_out = jax.jvp(reference, tuple(leaves[k] for k in live), tuple(t_leaves[k] for k in live))
    return out, t_out


_loads.defjvp(_loads_jvp, symbolic_zeros=True)


class _Vec:
    """A 3-vector of (B,) component arrays (structure of arrays) with the operations the loads need."""

    __slots__ = ("x", "y", "z")

    def __init__(self, x, y, z):
        self.x, self.y, self.z = x, y, z

    @classmethod
    def rows(cls, a):
        return cls(a[:, 0], a[:, 1], a[:, 2])

    def __add__(self, o):
        return _Vec(self.x + o.x, self.y + o.y, self.z + o.z)

    def __sub__(self, o):
        return _Vec(self.x - o.x, self.y - o.y, self.z - o.z)

    def __neg__(self):
        return _Vec(-self.x, -self.y, -self.z)

    def __rmul__(self, s):  # scalar (B,) or Python number times vector
        return _Vec(s * self.x, s * self.y, s * self.z)

    def __truediv__(self, s):
        return _Vec(self.x / s, self.y / s, self.z / s)

    def dot(self, o):
        return self.x * o.x + self.y * o.y + self.z * o.z

    def cross(self, o):
        return _Vec(self.y * o.z - self.z * o.y, self.z * o.x - self.x * o.z, self.x * o.y - self.y * o.x)


# atan(t) = t + t z Q(z), z = t^2, |t| <= tan(pi/8): Q is the Chebyshev interpolant of
# (atan(sqrt z)/sqrt z - 1)/z on [0, tan(pi/8)^2] (degree 10 for float64, 4 for float32),
# written in powers of z.  Max relative error of atan on that interval: 2.2e-16 evaluated in
# float64, 6.2e-8 in float32 (1 ulp); tests/test_beam_loads.py checks _atan2 against NumPy.
_ATAN_Q64 = (-0.33333333333333337, 0.2000000000001009, -0.1428571428767295, 0.11111111222122698,
             -0.09090911683368488, 0.07692323632052853, -0.06666210518415606, 0.05870948160002082,
             -0.05144073179256513, 0.040727189825702906, -0.020807810698170226)
_ATAN_Q32 = (-0.3333333181341924, 0.1999955007591084, -0.1426423255294967, 0.10746298433482565,
             -0.06459376275820125)
_TAN_PI_8 = 0.41421356237309503


def _atan2(y, x):
    """atan2 as a polynomial (XLA:CPU calls libm's atan2 element by element: 22 ns each;
    this one vectorises). Within 3 ulp of atan2, signed zeros included."""
    coef = _ATAN_Q64 if x.dtype == jnp.float64 else _ATAN_Q32
    ax, ay = jnp.abs(x), jnp.abs(y)
    big, small = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = small / jnp.where(big > 0, big, 1.0)  # in [0, 1]
    reduce = t > _TAN_PI_8
    t = jnp.where(reduce, (t - 1.0) / (t + 1.0), t)  # atan t = pi/4 + atan((t - 1)/(t + 1))
    z = t * t
    q = coef[-1]
    for c in coef[-2::-1]:
        q = q * z + c
    r = t + t * (z * q)
    r = jnp.where(reduce, math.pi / 4 + r, r)
    r = jnp.where(ay > ax, math.pi / 2 - r, r)
    r = jnp.where(jnp.signbit(x), math.pi - r, r)
    return jnp.where(jnp.signbit(y), -r, r)


def _rotate(qw, qv, v):
    """R(q) v with q = (qw, qv), the formula of ``quaternion.rotate``."""
    t = 2.0 * qv.cross(v)
    return v + qw * t + qv.cross(t)


class _End(NamedTuple):
    """One end's rotation theta = rotation vector taking the chord n to the tangent t."""

    t: _Vec  # end tangent
    c: _Vec  # n x t
    s: jnp.ndarray  # |c|
    d: jnp.ndarray  # n . t
    angle: jnp.ndarray  # atan2(s, d)
    ok: jnp.ndarray  # the rotation's regular branch (``rotation_vector_between``)
    f: jnp.ndarray  # theta = f c: angle/s, or 1/d on the small-angle branch
    theta: _Vec


def _end(n, t):
    """``quaternion.rotation_vector_between(n, t)`` with the intermediates the loads reuse."""
    c = n.cross(t)
    s2 = c.dot(c)
    nonzero = s2 > _tiny(s2)
    s = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, s2, 1.0)), 0.0)
    d = n.dot(t)
    angle = _atan2(s, d)
    ok = s > 1e-7 * (1.0 + jnp.abs(d))
    f = jnp.where(ok, angle / jnp.where(ok, s, 1.0), 1.0 / jnp.where(ok, 1.0, d))
    return _End(t, c, s, d, angle, ok, f, f * c)


def _transport(end: _End, u: _Vec):
    """p = u rotated by w = -theta (Rodrigues: u + A w x u + B w x (w x u), A = sin a/a,
    B = (1 - cos a)/a^2, a = |theta|, the Taylor branch below a^2 = 1e-8 as in
    ``quaternion.rotate_by_vector``), and what its vector-Jacobian product needs: A, B, the
    a^2-scaled A a^2, B a^2, a^2 dA/d(a^2), a^2 dB/d(a^2) and the common denominator a^2
    (1 on the Taylor branch).

    float64: the rotation is by the end's own angle, so on the regular branch a = atan2(s, d),
    sin a = s/r with r = |(s, d)|, and 1 - cos a = s^2/(r (r + d)) for d > 0: no sin or cos
    (libm, element by element on XLA:CPU; prototype, load ~4: 345 instead of 402 ns per beam).
    float32: sin and cos of a, as the reference has them.  Both are exact to round-off, but
    float32 trajectories then keep the reference's rounding, which the float32 energy-drift
    test of tests/test_beams.py is tuned on (its float32 drift within 2 % of float64's, at one
    seed): over seeds 5-12 of that case the float32/float64 drift ratio ranged 0.98-1.15 with
    either rounding, and seed 5 gave 1.06 with the geometric one.  sin/cos cost ~10 % of the
    float32 closed-form step (167 -> 182 ns per beam-step, load 3.7)."""
    w = -end.theta
    a2 = end.theta.dot(end.theta)
    taylor = a2 < 1e-8
    den = jnp.where(taylor, 1.0, a2)
    if den.dtype == jnp.float64:
        r = jnp.sqrt(end.s * end.s + end.d * end.d)
        sin_a = end.s / r
        one_minus_cos = jnp.where(end.d > 0, end.s * end.s / (r * (r + end.d)), (r - end.d) / r)
        a = jnp.where(taylor, 1.0, end.angle)
    else:
        a = jnp.sqrt(den)
        sin_a, one_minus_cos = jnp.sin(a), 1.0 - jnp.cos(a)
    # sin and cos enter through the two quotients A and B only: XLA:CPU copies sin and cos into
    # every fusion that reads them but computes a quotient once
    A = jnp.where(taylor, 1.0 - a2 / 6.0, sin_a / a)
    B = jnp.where(taylor, 0.5 - a2 / 24.0, one_minus_cos / den)
    A_den, B_den = A * den, B * den
    dA_den = jnp.where(taylor, -1.0 / 6.0, 0.5 * ((1.0 - B_den) - A))  # 1 - B a^2 = cos a
    dB_den = jnp.where(taylor, -1.0 / 24.0, 0.5 * A - B)
    wu = w.cross(u)
    wwu = w.cross(wu)
    p = u + A * wu + B * wwu
    return p, (w, u, wu, wwu, A, B, A_den, B_den, dA_den, dB_den, den)


def _closed_form_loads(spec, params, topo, position, quaternion, damage):
    """``loads_reference`` written out: -dU/dx and -dU/d(drot) of every beam by hand.

    Generalised forces (the weight w = 1 - damage folded in): axial N = w k_a (L - L0),
    bending M_i = w k_b (4 theta_i + 2 theta_j), M_j = w k_b (2 theta_i + 4 theta_j), twist
    T = w k_t phi.  The chain rule runs back through ``kinematics`` with every vector taken
    as free; a small lab rotation r_k moves t_k by r_k x t_k and u_k by r_k x u_k.

    * twist phi = atan2(y, z), y = n.(p_i x p_j), z = p_i.p_j, h_t = y^2 + z^2:
      dU/dn = T z (p_i x p_j)/h_t, dU/dp_i = T (z p_j x n - y p_j)/h_t,
      dU/dp_j = T (z n x p_i - y p_i)/h_t.
    * transport p_k = u_k + A w x u_k + B w x (w x u_k), w = -theta_k, g = dU/dp_k, ' = d/d(a^2):
      dU/dw = 2 (A' g.(w x u) + B' g.(w x (w x u))) w + A u x g + B ((w x u) x g + u x (g x w)),
      dU/du_k = g - A w x g + B w x (w x g)   (the transposed rotation);
      G_k = dU/dtheta_k = M_k - dU/dw.
    * end rotation theta_k = f c, c = n x t_k, s = |c|, d = n.t_k, f = atan2(s, d)/s,
      h = s^2 + d^2: G.dtheta = V.dc + kd dd with V = f G + ((d/h - f)/s^2) (G.c) c,
      kd = -(G.c)/h; on the small-angle branch (theta = c/d) V = G/d, kd = -(G.c)/d^2.
      Then dU/dn += t_k x V + kd t_k and dU/dt_k = V x n + kd n.
    * chord n = (x_j - x_i)/L: F_i = N n + (dU/dn - (dU/dn . n) n)/L, F_j = -F_i; torques
      tau_k = dU/dt_k x t_k + dU/du_k x u_k.

    Layout and cost (XLA:CPU, the 10,648-sphere block of benchmarks/bench_beam_loads.py, 30,492
    beams; CPU time per beam, min of 7, one core, load 2.6): float32 reference 384 ns, this 81 ns;
    float64 552 / 161 ns.  (B,) component arrays, four gathers, two scatter-adds per component.
    Measured on the way (prototype, same run each, load ~3-5, so larger figures): the same
    formulas on (B,3) arrays (``jnp.cross``) 451 ns against 118 ns (float32) and 553 against
    246 (float64); stacking the results to (B,3) before one scatter cost 3.5 us per beam
    (XLA:CPU fuses the whole chain into the concatenation, one component at a time,
    unvectorised), hence a scatter per component; ``_atan2`` instead of jnp.arctan2 (libm per
    element) 190 -> 147 ns (float32), 383 -> 345 (float64); G written over its common
    denominator a^2 (XLA:CPU does not copy a division into each consumer, so G is computed once
    instead of in each of the ~12 fusions that read it; ``lax.optimization_barrier`` is dropped
    by XLA:CPU) 303 -> 251 / 518 -> 400 ns.
    """
    sec = section(params, topo)
    i, j = topo.beam_i, topo.beam_j
    dtype = position.dtype
    qi, qj = quaternion[i], quaternion[j]
    qwi, qvi = qi[:, 0], _Vec(qi[:, 1], qi[:, 2], qi[:, 3])
    qwj, qvj = qj[:, 0], _Vec(qj[:, 1], qj[:, 2], qj[:, 3])
    ti = _rotate(qwi, qvi, _Vec.rows(topo.beam_axis_i))
    tj = _rotate(qwj, qvj, _Vec.rows(topo.beam_axis_j))
    ui = _rotate(qwi, qvi, _Vec.rows(topo.beam_perp_i))
    uj = _rotate(qwj, qvj, _Vec.rows(topo.beam_perp_j))
    chord = _Vec.rows(position[j]) - _Vec.rows(position[i])
    l2 = chord.dot(chord)
    nonzero = l2 > _tiny(l2)
    length = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, l2, 1.0)), 0.0)
    l_safe = jnp.where(length > 0, length, 1.0)
    n = chord / l_safe
    L0 = topo.beam_length0
    strain = (length - L0) / L0

    ei, ej = _end(n, ti), _end(n, tj)
    th_i, th_j = ei.theta, ej.theta
    pi_, tri = _transport(ei, ui)
    pj_, trj = _transport(ej, uj)
    pxp = pi_.cross(pj_)
    y, z = n.dot(pxp), pi_.dot(pj_)
    twist = _atan2(y, z)

    # damage, weights and energy: the formulas of breakage_measure, update_damage, energies
    ti2, tj2 = th_i.dot(th_i), th_j.dot(th_j)
    damage = update_damage(spec, params, damage, _breakage(spec, params, topo, strain, ti2, tj2, twist))
    weight = 1.0 - effective_damage(spec, damage)
    dL = strain * L0
    bend = ((th_i.x * th_i.x + th_i.x * th_j.x + th_j.x * th_j.x)
            + (th_i.y * th_i.y + th_i.y * th_j.y + th_j.y * th_j.y)
            + (th_i.z * th_i.z + th_i.z * th_j.z + th_j.z * th_j.z))
    u = 0.5 * sec.axial * dL**2 + 2.0 * sec.bending * bend + 0.5 * sec.torsion * twist**2

    # generalised forces
    axial = weight * sec.axial * dL
    kb = weight * sec.bending
    a_tw = weight * sec.torsion * twist / (y * y + z * z)
    dn = (a_tw * z) * pxp  # dU/dn, collected below
    g_pi = (a_tw * z) * pj_.cross(n) - (a_tw * y) * pj_
    g_pj = (a_tw * z) * n.cross(pi_) - (a_tw * y) * pi_

    def transport_vjp(g, m, tr):
        """(G = dU/dtheta, dU/du) of one end: G = M - dU/dw, written as one quotient over a^2."""
        w, uu, wu, wwu, A, B, A_den, B_den, dA_den, dB_den, den = tr
        k = 2.0 * (dA_den * g.dot(wu) + dB_den * g.dot(wwu))
        dw_num = k * w + A_den * uu.cross(g) + B_den * (wu.cross(g) + uu.cross(g.cross(w)))
        G = (den * m - dw_num) / den
        du = g - A * w.cross(g) + B * w.cross(w.cross(g))
        return G, du

    Gi, g_ui = transport_vjp(g_pi, (4.0 * kb) * th_i + (2.0 * kb) * th_j, tri)
    Gj, g_uj = transport_vjp(g_pj, (2.0 * kb) * th_i + (4.0 * kb) * th_j, trj)

    def end_vjp(G, e: _End):
        """(contribution to dU/dn, dU/dt) of one end through theta = f c."""
        Gc = G.dot(e.c)
        h = e.s * e.s + e.d * e.d
        g = jnp.where(e.ok, (e.d / h - e.f) / jnp.where(e.ok, e.s * e.s, 1.0), 0.0)
        d_safe = jnp.where(e.ok, 1.0, e.d)
        kd = jnp.where(e.ok, -Gc / h, -Gc / (d_safe * d_safe))
        V = e.f * G + (g * Gc) * e.c
        return e.t.cross(V) + kd * e.t, V.cross(n) + kd * n

    dn_i, g_ti = end_vjp(Gi, ei)
    dn_j, g_tj = end_vjp(Gj, ej)
    dn = dn + dn_i + dn_j
    dnn = dn.dot(n)
    f_i = axial * n + (dn - dnn * n) / l_safe
    tau_i = g_ti.cross(ti) + g_ui.cross(ui)
    tau_j = g_tj.cross(tj) + g_uj.cross(uj)

    npart = position.shape[0]

    def scatter(on_i, on_j):
        return jnp.zeros((npart,), dtype).at[i].add(on_i).at[j].add(on_j)

    force = jnp.stack([scatter(f_i.x, -f_i.x), scatter(f_i.y, -f_i.y), scatter(f_i.z, -f_i.z)], -1)
    torque = jnp.stack([scatter(tau_i.x, tau_j.x), scatter(tau_i.y, tau_j.y), scatter(tau_i.z, tau_j.z)], -1)
    return force, torque, damage, jnp.sum(weight * u)
