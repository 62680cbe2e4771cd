"""Derived UCS metrics from a stress–strain curve (ISRM / ASTM conventions).

The same functions run on simulated and on laboratory curves, so E, nu and UCS
are always computed the same way.  Inputs are NumPy arrays: axial strain
(fraction, compression positive), axial stress (any unit; outputs carry it),
optional lateral strain (fraction, extension negative as measured: a bulging
specimen has negative lateral strain) and broken-beam counts.

* First loading branch: the curve up to the first point where the stress has fallen below
  (1 - ``FAILURE_DROP``) x the peak so far, once that peak is at least ``BRANCH_FLOOR`` x the
  curve's maximum (and, for a simulated curve, once beams have broken).  A failed specimen
  that stiffens again on its debris (a fixed-length run continues past failure) does not
  move the metrics: they are those of the first branch.
* UCS: the peak axial stress of the first branch; ``peak_strain`` the axial strain there.
* E tangent: least-squares slope of the pre-peak curve over
  sigma in [0.4, 0.6] x UCS (the tangent at 50 % of peak, ISRM), falling back
  to the two points bracketing 50 % when the window holds fewer than 3 points.
* E secant: sigma_50 / eps_50, eps_50 interpolated at the first crossing of 50 %.
* Poisson's ratio: -(d eps_lat / d eps_ax) over the same window.
* Crack-initiation stress: the stress at which the broken-beam count first
  exceeds 2 % of its value at the peak (breakage starts to accelerate there); the UCS
  itself when no beam has broken by the peak but some break after it (a specimen that fails
  at its first crack: measured on one seed of eight at the main job's point); NaN when none
  breaks.
"""
from __future__ import annotations

import numpy as np

WINDOW = (0.4, 0.6)
CI_FRACTION = 0.02
# The first loading branch ends at a drop of 20 % below the peak so far.  Chosen between the
# brittle drop of a failing specimen (to 50-60 % of the peak within a few curve points, where
# the UCS run stops) and the small steps of pre-peak cracking (a few per cent on a few hundred
# spheres); a drop that never recovers is failure whatever its size.
FAILURE_DROP = 0.2
# ... counted only once the peak so far is half the curve's maximum: seating noise at the start
# of a lab curve (or a simulated start-up transient) is not a peak
BRANCH_FLOOR = 0.5


#: metric of ``ucs_metrics`` (stress unit MPa) -> (name in summaries and targets, factor to that unit)
LABELS = {"ucs": ("ucs_mpa", 1.0), "young_tangent": ("young_gpa", 1e-3), "young_secant": ("young_secant_gpa", 1e-3),
          "poisson": ("poisson", 1.0), "peak_strain": ("peak_strain", 1.0),
          "crack_initiation_stress": ("crack_initiation_mpa", 1.0), "peak_lateral_strain": ("peak_lateral_strain", 1.0),
          "post_peak_modulus": ("post_peak_modulus_gpa", 1e-3)}
# The post-peak modulus is the secant from the peak to the first point of the post-peak branch below this
# fraction of it, on the platen's axial strain (a gauge over the central half unloads once the specimen
# fails, so its strain does not run on past the peak).  0.7: inside the range every UCS run covers (the
# scene stops at ``stop_fraction`` 0.6 of the peak by default), and past the first small drops of cracking.
POST_PEAK_FRACTION = 0.7


def labelled(m) -> dict:
    """The metrics ``m`` (keys of ``ucs_metrics``, moduli in MPa; floats or traced arrays) under the names
    and units of summaries and targets (ucs_mpa, young_gpa (GPa), ...): the one place they are renamed."""
    return {LABELS[k][0]: v * LABELS[k][1] for k, v in m.items() if k in LABELS}


def rising_points(strain) -> np.ndarray:
    """Where ``strain`` reaches a new largest value (bool mask, the first point included): the points at which stress
    is a function of strain.  A gauge strain stalls and unloads at stress drops (before the peak too, by round-off in
    float32), so a curve compared at given strains is read on these points."""
    x = np.asarray(strain)
    return np.concatenate([[True], x[1:] > np.maximum.accumulate(x)[:-1]]) if len(x) else np.zeros(0, bool)


def first_branch_end(stress, broken=None, drop: float = FAILURE_DROP, floor: float = BRANCH_FLOOR) -> int:
    """Index of the last point of the first loading branch (see the module docstring)."""
    sig = np.asarray(stress, float)
    peak = np.fmax.accumulate(np.where(np.isfinite(sig), sig, -np.inf))
    top = np.nanmax(sig) if np.any(np.isfinite(sig)) else 0.0
    ended = (peak > 0) & (peak >= floor * top) & (sig < (1.0 - drop) * peak)
    if broken is not None:
        ended &= np.asarray(broken, float) > 0
    idx = np.nonzero(ended)[0]
    return int(idx[0]) if len(idx) else len(sig) - 1


def _slope(x, y):
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if len(x) < 2 or np.ptp(x) == 0:
        return float("nan")
    return float(np.polyfit(x, y, 1)[0])


def _window(strain, stress, peak_index, ucs):
    pre = slice(0, peak_index + 1)
    s = stress[pre]
    idx = np.nonzero((s >= WINDOW[0] * ucs) & (s <= WINDOW[1] * ucs))[0]
    if len(idx) >= 3:
        return idx
    # bracketing points of the 50 % crossing
    k = int(np.argmax(s >= 0.5 * ucs))
    return np.array([max(k - 1, 0), k])


def ucs_metrics(axial_strain, axial_stress, lateral_strain=None, broken=None, gauge_strain=None) -> dict:
    """Dict with ucs, peak_strain, peak_index, young_tangent, young_secant, poisson, crack_initiation_stress,
    peak_lateral_strain and post_peak_modulus.

    peak_lateral_strain: the lateral strain at the peak (extension negative, as the lab CSV's column; NaN
    without ``lateral_strain``).  post_peak_modulus: the magnitude of the post-peak secant slope, from the peak
    to the first later point below POST_PEAK_FRACTION of it, on ``axial_strain`` (the platens' strain, which
    keeps growing past the peak; stress unit per unit strain, positive; NaN where the curve does not fall that
    far).  The second sees the brittleness of failure (the Weibull modulus and the threshold ratio), the
    first the dilatancy at failure (cracking in tension).

    Moduli carry the stress unit of the input (MPa in -> MPa out); NaN where undefined.  All of
    them are taken on the first loading branch (:func:`first_branch_end`).  ``gauge_strain``: the
    axial strain the strain metrics (E, nu, peak strain) are taken on when it is not
    ``axial_strain`` (a simulated test's gauge over the central half); same length.
    """
    eps = np.asarray(axial_strain if gauge_strain is None else gauge_strain, float)
    sig = np.asarray(axial_stress, float)
    if eps.shape != sig.shape or eps.ndim != 1 or len(eps) < 3:
        raise ValueError("axial_strain and axial_stress must be 1-D arrays of the same length (>= 3)")
    end = first_branch_end(sig, broken)
    k = int(np.nanargmax(sig[: end + 1]))
    ucs = float(sig[k])
    out = {
        "ucs": ucs,
        "peak_strain": float(eps[k]),
        "peak_index": k,
        "young_tangent": float("nan"),
        "young_secant": float("nan"),
        "poisson": float("nan"),
        "crack_initiation_stress": float("nan"),
        "peak_lateral_strain": float("nan"),
        "post_peak_modulus": float("nan"),
    }
    if not ucs > 0:
        return out
    platen = np.asarray(axial_strain, float)
    below = np.nonzero(sig[k:] < POST_PEAK_FRACTION * ucs)[0]
    if len(below) and platen[k + below[0]] > platen[k]:
        j = k + int(below[0])
        out["post_peak_modulus"] = float((ucs - sig[j]) / (platen[j] - platen[k]))
    w = _window(eps, sig, k, ucs)
    out["young_tangent"] = _slope(eps[w], sig[w])
    pre = sig[: k + 1]
    j = int(np.argmax(pre >= 0.5 * ucs))
    if j > 0:
        f = (0.5 * ucs - pre[j - 1]) / (pre[j] - pre[j - 1])
        e50 = eps[j - 1] + f * (eps[j] - eps[j - 1])
    else:
        e50 = eps[0]
    if e50 > 0:
        out["young_secant"] = 0.5 * ucs / e50
    if lateral_strain is not None:
        lat = np.asarray(lateral_strain, float)
        out["poisson"] = -_slope(eps[w], lat[w])
        out["peak_lateral_strain"] = float(lat[k])
    if broken is not None:
        b = np.asarray(broken, float)
        if b[k] > 0:
            c = int(np.argmax(b >= CI_FRACTION * b[k]))
            out["crack_initiation_stress"] = float(sig[c])
        elif np.nanmax(b) > 0:  # the first beams break after the peak: cracking starts at failure (sigma_ci = UCS)
            out["crack_initiation_stress"] = ucs
    return out
