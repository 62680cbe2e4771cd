"""Calibration by gradients: fit beam stiffness and strength to a lab UCS test.

The fit runs in three stages, each using what the physics gives for free:

1. **Poisson's ratio -> diameter ratio** (when ``diameter_ratio`` is fitted and a
   Poisson target is given).  In the elastic network nu depends on the geometry and
   the diameter ratio beta only, not on E_b: a bisection in beta over elastic runs
   (breakage off) finds it, and the reachable range [nu(beta_lo), nu(beta_hi)] is
   reported.  A target outside it is reported as unreachable and beta is left at
   the nearest bound while the rest is still fitted.
2. **Modulus and strength by scaling** (hard runs, no gradient).  Similarity (exact,
   tested): every stress scales with E_b, so E_b sets E.  Threshold scaling (exact for
   a linear quasi-static network): with both thresholds times k the curve up to failure
   becomes k sigma(eps/k), so k sets UCS.  Broyden's method in (log E_b, log k) on the
   hard model, starting from that Jacobian, meets E and UCS in a few hard runs (measured:
   default problem 6 runs, E -2.5 %, UCS +1.4 %, both inside the 3 % tolerance; 242-sphere test specimen 3 runs).
3. **Shape by gradients** (when the targets are not met yet, or a curve is given).
   Adam (optax, clipped) on the unconstrained thresholds (and optionally the Weibull
   modulus) through the UCS run, E_b kept at the best closed-form factor inside the loss
   (E target: E_b * E_t/E_sim; curve: the least-squares stress factor) and corrected by
   similarity after every hard check.  By default the run is the hard model forward with
   the soft model's derivative backward (straight-through, ``bpmjax.beams.effective_damage``):
   the pure soft model peaked at 0.33 % strain where the hard re-run of the same parameters
   peaked at 0.8 % (UCS 195 vs 224 MPa).  Known limit, measured: the backward pass through a
   hard run past crack initiation is chaotic (default problem, d stress/d theta_th: at curve
   point 30 of 60 AD had the wrong sign against a +-5 % finite difference, at point 45 the
   right sign but 2.5 times its size; in one fit the 2nd and 3rd gradients were non-finite);
   non-finite gradients are skipped, never applied.
   Every ``check_every`` iterations the hard model is re-run (``bpmjax.ucs``); the fit stops
   when every target is within its tolerance there.

The truth is the hard model: the final parameters are re-run with hard breakage
and the report (``summary.json``) gives target, achieved and relative error from
that run.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bpmjax.scenes.ucs import build_ucs, config_toml, load_config, run_ucs

from .simulator import BOUNDS, UCSProblem, to_physical, to_unconstrained

METRICS = ("young_gpa", "poisson", "ucs_mpa", "peak_strain")
HISTORY_COLUMNS = ("iteration", "loss", "grad_norm", "seconds", "temperature", "youngs_modulus_pa", "strain_threshold",
                   "angle_threshold", "diameter_ratio", "ucs_mpa", "young_gpa", "poisson", "peak_strain")


@dataclasses.dataclass
class FitOptions:
    """How the fit runs. ``fit`` names the fitted parameters (a mask over FITTABLE)."""

    fit: Sequence[str] = ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio")
    iterations: int = 20
    learning_rate: float = 0.15
    clip: float = 1.0
    temperature_start: float = 0.1
    temperature_end: float = 0.01
    n_points: int = 60
    past_peak: float = 1.5  # simulate to this multiple of the target peak strain
    check_every: int = 4
    beta_iterations: int = 6
    scale_runs: int = 8  # hard runs at most for the modulus / threshold scaling (stage 2); 0: none
    breakage: str = "straight_through"  # the gradient model: "straight_through" (hard forward) or "soft"


def _weight(targets, key) -> float:
    return float(targets.weight.get(key, 1.0))


def _tolerance(targets, key) -> float:
    return float(targets.tolerance.get(key, 0.03))


DERIVED_PEAK_WEIGHT = 0.3  # a peak strain not given is estimated (1.2 UCS/E) and only nudges the fit


def _weighted_slope(x, y, w):
    sw = jnp.sum(w)
    mx, my = jnp.sum(w * x) / sw, jnp.sum(w * y) / sw
    return jnp.sum(w * (x - mx) * (y - my)) / jnp.maximum(jnp.sum(w * (x - mx) ** 2), 1e-30)


def soft_metrics(strain, stress, lateral):
    """Differentiable UCS (MPa), E tangent at 50 % (MPa), nu and peak strain of a curve.

    The same definitions as ``bpmjax.metrics`` with the hard peak and window replaced by a
    softmax peak and a Gaussian window around 50 % of it (weights zero after the peak).
    """
    top = jnp.max(stress)  # not stop_gradient: the loss must be the function its gradient is of
    k = jnp.argmax(stress)
    soft = jax.nn.softmax(stress / (0.01 * top))
    ucs = jnp.sum(soft * stress)
    peak_strain = jnp.sum(soft * strain)
    pre = (jnp.arange(stress.shape[0]) <= k).astype(stress.dtype)
    w = pre * jnp.exp(-(((stress / ucs) - 0.5) / 0.12) ** 2)
    return {"ucs": ucs, "young": _weighted_slope(strain, stress, w), "poisson": -_weighted_slope(strain, lateral, w),
            "peak_strain": peak_strain}


class Fitter:
    """Holds the problem, the targets and the optimiser; ``run`` does the three stages."""

    def __init__(self, targets, curve=None, config=None, specimen=None, options: FitOptions | None = None, log=print):
        from bpmjax.scenes.metrics import ucs_metrics

        self.options = options or FitOptions()
        self.targets = targets
        self.curve = curve
        self.log = log
        self.base_config = config or load_config()
        self.specimen = specimen
        self.simulations = 0
        self.forward_equivalents = 0.0
        t = self.targets
        self.peak_target = t.peak_strain
        if self.peak_target is None and t.ucs_mpa and t.young_gpa:
            self.peak_target = t.ucs_mpa / (t.young_gpa * 1e3) * 1.2  # a damaged curve peaks later than UCS/E
        if curve is not None:
            m = ucs_metrics(curve.axial_strain, curve.axial_stress_mpa)
            self.peak_target = m["peak_strain"]
        if self.peak_target is None:
            raise ValueError("the targets need a peak strain, or both E and UCS, or a curve")
        self.values = {k: self._config_value(k) for k in ("youngs_modulus", "strain_threshold", "angle_threshold",
                                                           "diameter_ratio", "weibull_modulus")}
        self.reachable = {}

    # ------------------------------------------------------------ helpers
    def _config_value(self, name):
        v = self.base_config["beams"][name]
        return float(v[0] if isinstance(v, list) else v)

    def config_for(self, values: dict, breakage: str = "hard", extra: dict | None = None):
        """The UCS config of the given physical values, with the similarity rescaling of speed and damping."""
        base = self.base_config
        lam = values["youngs_modulus"] / self._config_value("youngs_modulus")
        root = math.sqrt(lam)
        over = {
            "beams": {k: float(values[k]) for k in ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio")},
            "platens": {"speed": base["platens"]["speed"] * root},
            "damping": {"viscous": base["damping"]["viscous"] * root},
        }
        over["beams"]["breakage"] = breakage
        if base["beams"]["weibull_modulus"] is not None:
            over["beams"]["weibull_modulus"] = float(values["weibull_modulus"])
        if base["contacts"]["youngs_modulus"] is not None:
            over["contacts"] = {"youngs_modulus": base["contacts"]["youngs_modulus"] * lam}
        for s, d in (extra or {}).items():
            over.setdefault(s, {}).update(d)
        sections = {s: dict(v) for s, v in base.sections.items()}
        for s, d in over.items():
            sections[s].update(d)
        return load_config(text=config_toml(dataclasses.replace(base, sections=sections)))

    def hard_run(self, values: dict):
        """The truth: a hard-breakage UCS run to softening (bpmjax.ucs); returns its summary."""
        import warnings

        cfg = self.config_for(values, "hard")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = run_ucs(build_ucs(cfg, specimen=self.specimen))
        self.simulations += 1
        self.forward_equivalents += 1.0
        return res

    def _problem(self, values, breakage="soft", strain_end=None):
        cfg = self.config_for(values, breakage)
        setup = build_ucs(cfg, specimen=self.specimen)
        strain_per_step = float(setup.params.dt) * setup.speed / setup.height
        end = strain_end or self.options.past_peak * self.peak_target
        every = max(1, int(math.ceil(end / strain_per_step / self.options.n_points)))
        return UCSProblem(setup, self.options.n_points, every)

    # ------------------------------------------------------------ stage 1: Poisson -> beta
    def fit_poisson(self):
        t = self.targets
        if t.poisson is None or "diameter_ratio" not in self.options.fit:
            return
        lo, hi = 1.0 / 12.0, 1.0 / 3.0

        def nu_at(beta):
            v = dict(self.values, diameter_ratio=beta)
            prob = self._problem(v, "off", strain_end=0.5 * self.peak_target)
            out = jax.jit(prob.curve)({"youngs_modulus": jnp.asarray(v["youngs_modulus"])})
            self.simulations += 1
            self.forward_equivalents += 0.5 / self.options.past_peak
            eps = prob.strain_grid()
            stress, lat = np.asarray(out["stress"]), np.asarray(out["lateral"])
            sel = eps > 0.2 * eps[-1]
            return float(-np.polyfit(eps[sel], lat[sel], 1)[0]), float(np.polyfit(eps[sel], stress[sel], 1)[0])

        nu_lo, _ = nu_at(lo)
        nu_hi, _ = nu_at(hi)
        self.reachable["poisson"] = sorted([nu_lo, nu_hi])
        self.log(f"Poisson's ratio reachable with diameter ratio {lo:.3f}..{hi:.3f}: {min(nu_lo, nu_hi):.3f}..{max(nu_lo, nu_hi):.3f}")
        if not (min(nu_lo, nu_hi) <= t.poisson <= max(nu_lo, nu_hi)):
            best = lo if abs(nu_lo - t.poisson) < abs(nu_hi - t.poisson) else hi
            self.values["diameter_ratio"] = best
            self.log(f"target Poisson's ratio {t.poisson:.3f} is unreachable: diameter ratio set to {best:.3f}")
            return
        a, b, fa = lo, hi, nu_lo - t.poisson
        for _ in range(self.options.beta_iterations):
            m = 0.5 * (a + b)
            fm = nu_at(m)[0] - t.poisson
            if (fm < 0) == (fa < 0):
                a, fa = m, fm
            else:
                b = m
        self.values["diameter_ratio"] = 0.5 * (a + b)
        self.log(f"diameter ratio {self.values['diameter_ratio']:.4f} for Poisson's ratio {t.poisson:.3f}")

    # ------------------------------------------------------------ stage 2: scales
    def scale_targets(self):
        """E (GPa) and UCS (MPa) to match by the closed-form scalings: the targets', else the curve's."""
        from bpmjax.scenes.metrics import ucs_metrics

        young, ucs = self.targets.young_gpa, self.targets.ucs_mpa
        if self.curve is not None and (young is None or ucs is None):
            m = ucs_metrics(self.curve.axial_strain, self.curve.axial_stress_mpa)
            young = young if young is not None else m["young_tangent"] / 1e3
            ucs = ucs if ucs is not None else m["ucs"]
        return young, ucs

    def fit_scales(self):
        """Stage 2: the beam modulus by similarity and the strength by threshold scaling, hard runs.

        Similarity (exact): every stress is proportional to E_b, so E_b <- E_b E_t / E.
        Threshold scaling (exact for a linear, quasi-static network, approximate beyond): the
        Kun-Herrmann measure (eps/eps_th)^2 + theta/theta_th is unchanged when the deformation
        and both thresholds are multiplied by k, so the curve up to failure becomes
        k sigma(eps/k): UCS and peak strain scale by k, E not at all. The two are solved
        together (the tangent E at 50 % of the peak feels pre-peak damage, the network is not
        exactly linear) until E and UCS are within tolerance or ``scale_runs`` hard runs are spent.
        """
        young_t, ucs_t = self.scale_targets()
        fit = self.options.fit
        scale_e = young_t is not None and "youngs_modulus" in fit
        scale_k = ucs_t is not None and "strain_threshold" in fit and "angle_threshold" in fit
        self.scale_history = []
        if not (scale_e or scale_k):
            return None
        # Broyden's method in logs: x = (log E_b, log k), r = (log E/E_t, log UCS/UCS_t); the
        # first Jacobian is what the two scalings say ([[1, 0], [1, 1]]: E ~ E_b, UCS ~ E_b k),
        # the updates learn how far pre-peak damage couples E to k on this specimen.
        res, x_prev, r_prev = None, None, None
        jac = np.array([[1.0, 0.0], [1.0, 1.0]])
        base = {k: self.values[k] for k in ("youngs_modulus", "strain_threshold", "angle_threshold")}
        x = np.zeros(2)
        for n in range(self.options.scale_runs):
            res = self.hard_run(self.values)
            s = res.summary
            row = {"run": n + 1, **{k: self.values[k] for k in ("youngs_modulus", "strain_threshold", "angle_threshold")},
                   "young_gpa": s["young_gpa"], "ucs_mpa": s["ucs_mpa"], "peak_strain": s["peak_strain"], "poisson": s["poisson"]}
            self.scale_history.append(row)
            self.log(f"scale run {n + 1}: E = {s['young_gpa']:.2f} GPa, UCS = {s['ucs_mpa']:.1f} MPa")
            if not (math.isfinite(s["young_gpa"]) and s["young_gpa"] > 0 and s["ucs_mpa"] > 0):
                break
            r = np.array([math.log(s["young_gpa"] / young_t) if scale_e else 0.0,
                          math.log(s["ucs_mpa"] / ucs_t) if scale_k else 0.0])
            e_ok = not scale_e or self._within("young_gpa", s["young_gpa"], young_t)
            u_ok = not scale_k or self._within("ucs_mpa", s["ucs_mpa"], ucs_t)
            if (e_ok and u_ok) or n + 1 == self.options.scale_runs:
                break
            if x_prev is not None:
                dx, dr = x - x_prev, r - r_prev
                if dx @ dx > 0:
                    jac = jac + np.outer(dr - jac @ dx, dx) / (dx @ dx)
            on = np.array([scale_e, scale_k])
            step = np.zeros(2)
            sub = jac[np.ix_(on, on)]
            try:
                step[on] = -np.linalg.solve(sub, r[on])
            except np.linalg.LinAlgError:
                step[on] = -r[on]
            step = np.clip(step, -5.0, 5.0)  # never more than a factor e^5 in one run
            x_prev, r_prev, x = x, r, x + step
            self.values["youngs_modulus"] = base["youngs_modulus"] * math.exp(x[0])
            for name in ("strain_threshold", "angle_threshold"):
                self.values[name] = float(np.clip(base[name] * math.exp(x[1]), *BOUNDS[name]))
        return res

    # ------------------------------------------------------------ stage 3: gradients
    def loss_fn(self, prob, grid_stress=None):
        t = self.targets
        names = self.fitted_names()
        fixed = {k: v for k, v in self.values.items() if k not in names}
        lab_peak = None if grid_stress is None else float(np.nanmax(grid_stress))
        mask = None if grid_stress is None else jnp.asarray(np.isfinite(grid_stress))
        lab = None if grid_stress is None else jnp.asarray(np.nan_to_num(grid_stress))
        strain = jnp.asarray(prob.strain_grid())

        def loss(u, temperature, bias=(1.0, 1.0)):
            vals = {k: to_physical(k, u[i]) for i, k in enumerate(names)}
            vals["youngs_modulus"] = jnp.asarray(fixed_e)
            vals["soft_temperature"] = temperature
            for k in ("diameter_ratio", "weibull_modulus"):
                if k not in names:
                    vals[k] = fixed[k]
            out = prob.curve(vals)
            stress = out["stress"]
            m = soft_metrics(strain, stress, out["lateral"])
            # the best modulus factor for these thresholds (similarity: stress scales with E_b)
            if lab is not None and fit_e:
                lam = jnp.sum(mask * stress * lab) / jnp.maximum(jnp.sum(mask * stress**2), 1e-30)
            elif t.young_gpa and fit_e:
                lam = t.young_gpa * 1e3 / (bias[0] * m["young"])
            else:
                lam = 1.0
            terms = {}
            if lab is not None:
                terms["curve"] = jnp.sum(mask * (lam * stress - lab) ** 2) / jnp.sum(mask) / lab_peak**2
            if t.ucs_mpa:
                terms["ucs_mpa"] = _weight(t, "ucs_mpa") * (lam * bias[1] * m["ucs"] / t.ucs_mpa - 1.0) ** 2
            if t.peak_strain:
                terms["peak_strain"] = _weight(t, "peak_strain") * (m["peak_strain"] / t.peak_strain - 1.0) ** 2
            elif lab is None:
                # keeps the peak inside the simulated range when no peak strain is targeted
                terms["peak_strain"] = DERIVED_PEAK_WEIGHT * (m["peak_strain"] / peak_target - 1.0) ** 2
            total = sum(terms.values())
            aux = {"lambda": lam, "ucs": lam * bias[1] * m["ucs"], "young": lam * bias[0] * m["young"],
                   "poisson": m["poisson"],
                   "peak_strain": m["peak_strain"], **{f"term_{k}": v for k, v in terms.items()}}
            return total, aux

        fixed_e = prob.ref_modulus  # the stresses below are at the modulus the problem was built with
        fit_e = "youngs_modulus" in self.options.fit  # else E_b stays as given (lambda = 1)
        peak_target = self.peak_target
        return loss

    def fitted_names(self):
        return [k for k in ("strain_threshold", "angle_threshold", "weibull_modulus") if k in self.options.fit]

    def within_tolerance(self, summary) -> bool:
        t = self.targets
        for key in METRICS:
            target = getattr(t, key)
            if target is None or (key == "poisson" and "poisson" in self.unreachable()):
                continue
            if key == "poisson" and "diameter_ratio" not in self.options.fit:
                continue
            if not self._within(key, summary[key], target):
                return False
        return True

    def _within(self, key, achieved, target) -> bool:
        return abs(achieved / target - 1.0) <= _tolerance(self.targets, key)

    def unreachable(self):
        out = {}
        r = self.reachable.get("poisson")
        if r is not None and self.targets.poisson is not None and not (r[0] <= self.targets.poisson <= r[1]):
            out["poisson"] = r
        return out

    # ------------------------------------------------------------ the whole fit
    def run(self, out_dir: str, resume: bool = False, progress: bool = True):
        opts = self.options
        os.makedirs(out_dir, exist_ok=True)
        state_path = os.path.join(out_dir, "fit_state.npz")
        t_start = time.perf_counter()
        names = self.fitted_names()
        history = []
        start = 0
        saved = None
        scaled = None
        if resume:
            if not os.path.exists(state_path):
                raise FileNotFoundError(f"{state_path}: nothing to resume (run without --resume first)")
            saved = np.load(state_path, allow_pickle=False)
            meta = json.loads(str(saved["meta"]))
            self.values, self.reachable = meta["values"], {k: list(v) for k, v in meta["reachable"].items()}
            history, start = meta["history"], meta["iteration"]
            self.simulations, self.forward_equivalents = meta["simulations"], meta["forward_equivalents"]
            self.log(f"resuming at iteration {start} from {state_path}")
            self.scale_history = meta.get("scale_history", [])
            self.bias = meta.get("bias", [1.0, 1.0])
            self.problem_values = meta.get("problem_values") or dict(self.values)
            self.e_corr = meta.get("e_corr", 1.0)
        else:
            self.bias = [1.0, 1.0]
            self.fit_poisson()
            scaled = self.fit_scales()
            self._save(state_path, None, None, 0, history)  # a resume starts after stages 1-2
            if scaled is not None and self.within_tolerance(scaled.summary):
                self.log("every target within tolerance after the scaling stage: no gradient iteration needed")
                return self._report(out_dir, scaled, history, True, time.perf_counter() - t_start, 0)

        if not resume:
            # the problem is built once at these values; a resume rebuilds it at the same ones, so
            # the strain grid and the step count are the same and nothing but the iteration moves
            self.problem_values, self.e_corr = dict(self.values), 1.0
        prob = self._problem(self.problem_values, opts.breakage)
        grid_stress = None
        if self.curve is not None:
            grid = prob.strain_grid()
            c = self.curve
            grid_stress = np.interp(grid, c.axial_strain, c.axial_stress_mpa, right=np.nan)
        loss = self.loss_fn(prob, grid_stress)
        value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
        optimiser = optax.chain(optax.clip_by_global_norm(opts.clip), optax.adam(opts.learning_rate))
        dtype = prob.setup.params.dt.dtype
        u = jnp.asarray([to_unconstrained(k, self.values[k]) for k in names], dtype)
        opt_state = optimiser.init(u)
        if saved is not None and saved["u"].size:
            u = jnp.asarray(saved["u"], dtype)
            leaves, treedef = jax.tree_util.tree_flatten(opt_state)
            opt_state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(saved[f"opt_{i}"]) for i in range(len(leaves))])
        if start < opts.iterations:
            # one forward run of the problem: its time is the unit of the gradients' cost, and its
            # curve gives the soft metrics (softmax peak, Gaussian window) at the scale stage's
            # last hard run, whose ratios to the report's metrics (bpmjax.metrics) correct the
            # loss, so that the gradient stage starts where the scaling left E and UCS
            out = self._forward(prob, u, opts.temperature_start)
            if not resume and scaled is not None and grid_stress is None:
                raw = soft_metrics(jnp.asarray(prob.strain_grid()), out["stress"], out["lateral"])
                h = scaled.summary
                self.bias = [float(h["young_gpa"] * 1e3 / raw["young"]), float(h["ucs_mpa"] / raw["ucs"])]
                self.log(f"soft-metric corrections from the hard run: E x{self.bias[0]:.4f}, UCS x{self.bias[1]:.4f}")
        bias = jnp.asarray(self.bias, dtype)
        e_ref = self.problem_values["youngs_modulus"]
        e_corr = self.e_corr  # similarity corrections of E_b from the hard checks
        young_t = self.scale_targets()[0] if "youngs_modulus" in opts.fit else None
        ratio = opts.temperature_end / opts.temperature_start
        converged = False
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=opts.iterations, initial=start, desc="fit", unit="it", dynamic_ncols=True, mininterval=0.5)
        it = start
        last_hard = None
        for it in range(start, opts.iterations):
            temperature = opts.temperature_start * ratio ** (it / max(opts.iterations - 1, 1))
            t0 = time.perf_counter()
            (value, aux), grad = value_and_grad(u, jnp.asarray(temperature, dtype), bias)
            if not bool(jnp.all(jnp.isfinite(grad))):
                # a non-finite gradient (a blow-up of the backward pass) must not poison Adam's state
                self.log(f"iteration {it + 1}: non-finite gradient, step skipped")
                grad = jnp.zeros_like(grad)
            grad_norm = float(jnp.linalg.norm(grad))
            updates, opt_state = optimiser.update(grad, opt_state)
            u_new = optax.apply_updates(u, updates)
            seconds = time.perf_counter() - t0
            self.simulations += 1
            # forward-run equivalents: the gradient's time over a forward run's (the first one
            # of a process includes compilation: counted as one)
            self.forward_equivalents += 1.0 if it == start else seconds / self.forward_seconds
            lam = float(aux["lambda"])
            row = {"iteration": it + 1, "loss": float(value), "grad_norm": grad_norm, "seconds": seconds,
                   "temperature": temperature, "youngs_modulus_pa": e_ref * lam * e_corr,
                   **{f"{k}": float(to_physical(k, u[i])) for i, k in enumerate(names)},
                   "diameter_ratio": self.values["diameter_ratio"],
                   "ucs_mpa": float(aux["ucs"]), "young_gpa": float(aux["young"]) / 1e3,
                   "poisson": float(aux["poisson"]), "peak_strain": float(aux["peak_strain"])}
            history.append(row)
            u = u_new
            for i, k in enumerate(names):
                self.values[k] = float(to_physical(k, u[i]))
            self.values["youngs_modulus"] = e_ref * lam * e_corr
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"loss={value:.3g} E={row['young_gpa']:.1f} GPa nu={row['poisson']:.3f} UCS={row['ucs_mpa']:.1f} MPa")
            last_hard = None
            if (it + 1) % opts.check_every == 0 or it + 1 == opts.iterations:
                last_hard = self.hard_run(self.values)
                hard = dict(last_hard.summary)
                history[-1].update({f"hard_{k}": hard[k] for k in METRICS})
                if young_t is not None and hard["young_gpa"] > 0:
                    # similarity (exact): the run at E_b x young_t / E gives E = young_t and every stress
                    # scaled alike; the correction is kept, the final report re-runs it for real
                    fix = young_t / hard["young_gpa"]
                    if abs(fix - 1.0) > 1e-6:
                        e_corr *= fix
                        self.e_corr = e_corr
                        self.values["youngs_modulus"] *= fix
                        hard["young_gpa"] *= fix
                        hard["ucs_mpa"] *= fix
                        last_hard = None
                converged = self.within_tolerance(hard)
            self._save(state_path, u, opt_state, it + 1, history)
            if converged:
                break
        if bar is not None:
            bar.close()
        final = last_hard if last_hard is not None else self.hard_run(self.values)  # the truth: hard breakage
        return self._report(out_dir, final, history, converged, time.perf_counter() - t_start, it + 1 if history else start)

    def _forward(self, prob, u, temperature):
        """One forward run of the problem at ``u`` (compiled first, then timed): its curve."""
        names = self.fitted_names()
        vals = {k: to_physical(k, u[i]) for i, k in enumerate(names)}
        dtype = prob.setup.params.dt.dtype
        vals.update({"youngs_modulus": jnp.asarray(prob.ref_modulus, dtype), "soft_temperature": jnp.asarray(temperature, dtype)})
        f = jax.jit(prob.curve)
        jax.block_until_ready(f(vals)["stress"])
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(vals))
        self.forward_seconds = time.perf_counter() - t0
        self.simulations += 1
        self.forward_equivalents += 1.0
        return out

    def _save(self, path, u, opt_state, iteration, history):
        leaves = [] if opt_state is None else jax.tree_util.tree_leaves(opt_state)
        meta = {"values": self.values, "reachable": self.reachable, "history": history, "iteration": iteration,
                "simulations": self.simulations, "forward_equivalents": self.forward_equivalents,
                "scale_history": getattr(self, "scale_history", []), "bias": getattr(self, "bias", [1.0, 1.0]),
                "problem_values": getattr(self, "problem_values", None), "e_corr": getattr(self, "e_corr", 1.0)}
        tmp = path + ".tmp.npz"
        u = np.zeros(0) if u is None else np.asarray(u)  # none yet: the gradient stage starts from the values
        np.savez(tmp, u=u, meta=json.dumps(meta), **{f"opt_{i}": np.asarray(l) for i, l in enumerate(leaves)})
        os.replace(tmp, path)

    def _report(self, out_dir, final, history, converged, wall, iterations):
        from bpmjax.packing.specimen import write_specimen

        s = final.summary
        t = self.targets
        metrics = {}
        for key in METRICS:
            target = getattr(t, key)
            achieved = float(s[key])
            entry = {"target": target, "achieved": achieved,
                     "relative_error": None if target is None else achieved / target - 1.0,
                     "tolerance": None if target is None else _tolerance(t, key)}
            if key in self.unreachable():
                entry["reachable_range"] = self.unreachable()[key]
                entry["status"] = "unreachable: outside the range the beam network can give (lower the diameter ratio bound or accept)"
            elif target is not None:
                entry["status"] = "within tolerance" if abs(entry["relative_error"]) <= entry["tolerance"] else "outside tolerance"
            metrics[key] = entry
        summary = {
            "metrics": metrics,
            "iterations": iterations,
            "simulations": self.simulations,
            "forward_equivalents": round(self.forward_equivalents, 2),
            "wall_seconds": wall,
            "converged": bool(converged),
            "scale_runs": getattr(self, "scale_history", []),
            "hard_rerun": {k: s[k] for k in ("ucs_mpa", "young_gpa", "young_secant_gpa", "poisson", "peak_strain",
                                              "quasi_static_error", "n_particles", "n_beams", "steps")},
            "units": "ucs MPa, young GPa, strains as fractions",
        }
        units = {"youngs_modulus": "Pa", "strain_threshold": "1", "angle_threshold": "rad", "diameter_ratio": "1",
                 "weibull_modulus": "1"}
        params = {k: {"value": float(v), "unit": units[k], "fitted": k in self.options.fit,
                      "bounds": list(BOUNDS[k])} for k, v in self.values.items()}
        params["youngs_modulus"]["fitted"] = "youngs_modulus" in self.options.fit
        cfg = self.config_for(self.values, "hard")
        spec_path = os.path.join(out_dir, "specimen.h5")
        if self.specimen is not None:
            write_specimen(spec_path, self.specimen)
            cfg["specimen"]["file"] = "specimen.h5"
        with open(os.path.join(out_dir, "calibrated.toml"), "w") as fh:
            fh.write("# written by bpmjax-calibrate fit; rerun with: bpmjax ucs --config calibrated.toml --out DIR\n")
            fh.write(config_toml(cfg))
        for name, obj in (("params.json", params), ("summary.json", summary)):
            with open(os.path.join(out_dir, name), "w") as fh:
                json.dump(obj, fh, indent=2, default=float)
        # written even with no gradient iteration (the scaling stage met every target): header only
        keys = list(dict.fromkeys(k for row in history for k in row)) or list(HISTORY_COLUMNS)
        with open(os.path.join(out_dir, "history.csv"), "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(history)
        try:
            self._plot(out_dir, final, history)
        except ImportError:
            pass
        return summary, params, final

    def _plot(self, out_dir, final, history):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
        c = final.curve
        ax[0].plot(c["axial_strain"] * 100, c["axial_stress_MPa"], label="simulated (hard re-run)")
        if self.curve is not None:
            ax[0].plot(self.curve.axial_strain * 100, self.curve.axial_stress_mpa, "k--", label="lab curve")
        t = self.targets
        if t.ucs_mpa:
            ax[0].axhline(t.ucs_mpa, color="gray", ls=":", label=f"target UCS {t.ucs_mpa:g} MPa")
        if t.young_gpa:
            e = np.linspace(0, self.peak_target, 10)
            ax[0].plot(e * 100, t.young_gpa * 1e3 * e, ":", color="C2", label=f"target E {t.young_gpa:g} GPa")
        ax[0].set_xlabel("axial strain (%)")
        ax[0].set_ylabel("axial stress (MPa)")
        ax[0].legend(fontsize=8)
        if history:
            ax[1].semilogy([h["iteration"] for h in history], [max(h["loss"], 1e-12) for h in history], "o-")
        ax[1].set_xlabel("iteration")
        ax[1].set_ylabel("loss (soft model)")
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, "fit.png"), dpi=110)
        plt.close(fig)
