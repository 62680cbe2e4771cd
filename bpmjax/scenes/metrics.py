"""Derived UCS metrics from a stress–strain curve (ISRM / ASTM conventions).

The same functions run on simulated and on laboratory curves, so E, nu and UCS
are always computed the same way.  Inputs are NumPy arrays: axial strain
(fraction, compression positive), axial stress (any unit; outputs carry it),
optional lateral strain (fraction, extension negative as measured: a bulging
specimen has negative lateral strain) and broken-beam counts.

* UCS: the peak axial stress; ``peak_strain`` the axial strain there.
* E tangent: least-squares slope of the pre-peak curve over
  sigma in [0.4, 0.6] x UCS (the tangent at 50 % of peak, ISRM), falling back
  to the two points bracketing 50 % when the window holds fewer than 3 points.
* E secant: sigma_50 / eps_50, eps_50 interpolated at the first crossing of 50 %.
* Poisson's ratio: -(d eps_lat / d eps_ax) over the same window.
* Crack-initiation stress: the stress at which the broken-beam count first
  exceeds 2 % of its value at the peak (breakage starts to accelerate there).
"""
from __future__ import annotations

import numpy as np

WINDOW = (0.4, 0.6)
CI_FRACTION = 0.02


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


def ucs_metrics(axial_strain, axial_stress, lateral_strain=None, broken=None) -> dict:
    """Dict with ucs, peak_strain, young_tangent, young_secant, poisson, crack_initiation_stress.

    Moduli carry the stress unit of the input (MPa in -> MPa out); NaN where undefined.
    """
    eps = np.asarray(axial_strain, float)
    sig = np.asarray(axial_stress, float)
    if eps.shape != sig.shape or eps.ndim != 1 or len(eps) < 3:
        raise ValueError("axial_strain and axial_stress must be 1-D arrays of the same length (>= 3)")
    k = int(np.nanargmax(sig))
    ucs = float(sig[k])
    out = {
        "ucs": ucs,
        "peak_strain": float(eps[k]),
        "young_tangent": float("nan"),
        "young_secant": float("nan"),
        "poisson": float("nan"),
        "crack_initiation_stress": float("nan"),
    }
    if not ucs > 0:
        return out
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
    if broken is not None:
        b = np.asarray(broken, float)
        if b[k] > 0:
            c = int(np.argmax(b >= CI_FRACTION * b[k]))
            out["crack_initiation_stress"] = float(sig[c])
    return out
