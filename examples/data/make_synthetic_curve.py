"""Write granite_synthetic.csv: a synthetic UCS curve shaped after Lac du Bonnet granite's published figures.

It is not a measurement: it stands in for a lab file in the notebooks and the examples, with known
figures, so that what a fit returns can be judged. Axial stress sigma = E0 eps exp(-(eps/eps0)^n / n)
(peak UCS at eps = eps0, nearly linear below half the peak, softening after it); lateral strain
-nu eps - a eps0 (eps/eps0)^m (Poisson's ratio nu in the elastic part, dilatancy towards the peak).
Targets (Martin & Chandler 1994, as in docs/rocks.md): tangent E 69 GPa at 50 % of the peak, nu 0.26,
UCS 200 MPa. E0 and nu are solved so that the metrics the fit reads (bpmjax.scenes.metrics, the ISRM
way: over 40-60 % of the peak) give 69 GPa and 0.26.

Run: python examples/data/make_synthetic_curve.py  (rewrites the CSV beside this file)
"""
import os

import numpy as np
from scipy.optimize import brentq

from bpmjax.scenes.metrics import ucs_metrics

UCS_MPA, YOUNG_GPA, NU = 200.0, 69.0, 0.26
N, M, DILATANCY = 6.0, 6.0, 0.25


def curve(e0_mpa: float, nu0: float = NU, n_points: int = 80):
    eps0 = UCS_MPA / (e0_mpa * np.exp(-1.0 / N))
    eps = np.linspace(0.0, 1.35 * eps0, n_points)
    sigma = e0_mpa * eps * np.exp(-((eps / eps0) ** N) / N)
    lateral = -nu0 * eps - DILATANCY * eps0 * (eps / eps0) ** M
    return eps, sigma, lateral


def metrics(e0_mpa: float, nu0: float = NU) -> dict:
    return ucs_metrics(*curve(e0_mpa, nu0))


def main():
    e0 = brentq(lambda e: metrics(e)["young_tangent"] / 1e3 - YOUNG_GPA, 0.5 * YOUNG_GPA * 1e3, 2.0 * YOUNG_GPA * 1e3)
    nu0 = brentq(lambda v: metrics(e0, v)["poisson"] - NU, 0.5 * NU, 1.5 * NU)
    eps, sigma, lateral = curve(e0, nu0)
    m = metrics(e0, nu0)
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "granite_synthetic.csv")
    with open(path, "w") as fh:
        fh.write("# SYNTHETIC curve (not a measurement), shaped after Lac du Bonnet granite: tangent E 69 GPa,\n"
                 "# Poisson's ratio 0.26, UCS 200 MPa (Martin & Chandler 1994). Written by make_synthetic_curve.py.\n"
                 "# axial_strain and lateral_strain are fractions (compression positive), stress in MPa\n")
        fh.write("axial_strain,axial_stress_MPa,lateral_strain\n")
        for e, s, lat in zip(eps, sigma, lateral):
            fh.write(f"{e:.6e},{s:.4f},{lat:.6e}\n")
    print(f"{path}: {len(eps)} points; tangent E {m['young_tangent'] / 1e3:.2f} GPa, Poisson's ratio {m['poisson']:.3f}, "
          f"UCS {m['ucs']:.1f} MPa at {100 * m['peak_strain']:.3f} % strain")


if __name__ == "__main__":
    main()
