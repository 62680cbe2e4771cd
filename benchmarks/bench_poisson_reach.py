"""Poisson's ratio the beam network can reach: over the diameter ratio and the bonding gap tolerance.

    python benchmarks/bench_poisson_reach.py            # the calibration's default specimen (about 10 min on 2 cores)
    python benchmarks/bench_poisson_reach.py --tiny     # smoke run: one case, a short loading

For issue #14 item 6 (rocks sit at nu = 0.22-0.30; the fit reported 0.123-0.175 reachable over diameter
ratios 1/12-1/3).  Each case is an elastic UCS run (breakage off) of the calibration's default specimen
(calibrate/data/default.toml: 12 mm x 24 mm, about 400 spheres), re-bonded at the gap tolerance (the
packing's positions are kept; only the bonded pairs change, so the coordination number moves), loaded to
0.3 % axial strain, with nu = -d(lateral)/d(axial) from a straight-line fit over the last 80 % of the
loading (the fit's Poisson stage does the same), in float64 by default.  Two platen speeds: the fit's (0.4 m/s) and 4x slower,
with the platens' quasi-static error of each run: a dynamic run's lateral strain lags its axial one.

Writes benchmarks/results/poisson_reach.json (machine, load, every case) and poisson_reach.png.

    python benchmarks/bench_poisson_reach.py --volumetric 0,0.01,0.03,0.1 --betas 1/6,1/3 --gaps 0.2 --speeds 0.1

runs every case once per value of the volumetric term's kappa (``[beams] volumetric_stiffness``,
docs/physics.md) and writes poisson_volumetric.json instead.  Each case also records the core's strains: an
affine fit of the displacements of the particles in the middle 60 % of the height gives the core's axial
strain and its Poisson's ratio, beside the scene's (platen travel) measure.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine import machine_info, write_json  # noqa: E402

STRAIN = 0.003



def rebonded(base, gap: float):
    """The packing ``base`` bonded at gap tolerance ``gap``: (specimen, coordination number 2 B / N)."""
    from bpmjax.packing.bonding import bond_pairs
    from bpmjax.packing.specimen import Specimen

    pairs = bond_pairs(base.positions, base.radii, gap_tolerance=gap)
    spec = Specimen(positions=base.positions, radii=base.radii, layer=base.layer, beam_pairs=pairs,
                    attrs=dict(base.attrs, gap_tolerance=gap))
    return spec, 2.0 * len(pairs) / len(base.radii)

def elastic_poisson(cfg, specimen, beta: float, speed: float, strain: float = STRAIN, precision: str = "float64",
                    volumetric: float | None = None, details: dict | None = None):
    """nu, E (GPa) and the quasi-static error of an elastic run at diameter ratio ``beta`` and ``speed`` m/s.

    ``volumetric``: kappa of the volumetric term (None: the config's).  ``details`` (a dict) receives the time
    step, the steps, and the core's axial strain and Poisson's ratio at the end of the loading (``core_strains``)."""
    from bpmjax.scenes.ucs import build_ucs, replace_config, run_ucs

    beams = {"breakage": "off"}
    if volumetric is not None:
        beams["volumetric_stiffness"] = volumetric
    c = replace_config(cfg, {"beams": beams, "platens": {"speed": speed},
                             "loading": {"strain_limit": strain}, "simulation": {"precision": precision}})
    setup = build_ucs(c, specimen=specimen, values={"diameter_ratio": beta})
    res = run_ucs(setup, quasi_static="ignore")
    eps, lat = res.curve["axial_strain"], res.curve["lateral_strain"]
    sig = res.curve["axial_stress_MPa"]
    sel = eps > 0.2 * eps[-1]
    nu = float(-np.polyfit(eps[sel], lat[sel], 1)[0])
    young = float(np.polyfit(eps[sel], sig[sel], 1)[0]) / 1e3
    if details is not None:
        details.update(dt_s=float(setup.params.dt), steps=int(res.steps), platen_strain=float(eps[-1]),
                       **core_strains(specimen.positions, res.final_state.position))
    return nu, young, float(res.summary["quasi_static_error"]), setup.n_beams


def core_strains(x0, x, fraction: float = 0.6) -> dict:
    """The core's axial strain (compression positive) and Poisson's ratio: an affine least-squares fit of the
    displacements of the particles within the middle ``fraction`` of the height (no platen contact in it)."""
    x0 = np.asarray(x0, np.float64)
    u = np.asarray(x, np.float64) - x0
    z = x0[:, 2]
    core = np.abs(z - 0.5 * (z.min() + z.max())) < 0.5 * fraction * (z.max() - z.min())
    design = np.c_[x0[core] - x0[core].mean(0), np.ones(int(core.sum()))]
    grad = np.linalg.lstsq(design, u[core], rcond=None)[0][:3].T  # du_a / dX_b
    axial = -grad[2, 2]
    return {"core_axial_strain": float(axial), "core_poisson": float(0.5 * (grad[0, 0] + grad[1, 1]) / axial)}


def main_volumetric(args, cfg, base, kappas) -> int:
    """nu and E over kappa of the volumetric term (issue #14 item 6): gap tolerances x diameter ratios x kappas."""
    from bpmjax.core.errors import SimulationError

    gaps = tuple(float(g) for g in (args.gaps or "0.2").split(","))
    betas = tuple(_ratio(b) for b in (args.betas or "1/6,1/3").split(","))
    speeds = tuple(float(v) for v in (args.speeds or str(cfg["platens"]["speed"] / 4)).split(","))
    strain = 0.0005 if args.tiny else STRAIN
    cases = []
    t_all = time.perf_counter()
    for gap in gaps:
        spec, coordination = rebonded(base, gap)
        for beta in betas:
            for speed in speeds:
                for kappa in kappas:
                    t0 = time.perf_counter()
                    details, failed = {}, None
                    try:
                        nu, young, qs, n_beams = elastic_poisson(cfg, spec, beta, speed, strain, args.precision, kappa,
                                                                 details)
                    except SimulationError as err:  # recorded, not hidden
                        nu = young = qs = float("nan")
                        n_beams, failed = len(spec.beam_pairs), str(err)
                    row = dict(gap_tolerance=gap, coordination=coordination, n_beams=n_beams, diameter_ratio=beta,
                               platen_speed_m_s=speed, volumetric_stiffness=kappa, poisson=nu, young_gpa=young,
                               quasi_static_error=qs, seconds=time.perf_counter() - t0, load_avg_1min=os.getloadavg()[0],
                               failed=failed, **details)
                    cases.append(row)
                    print(f"gap {gap:<4g} Z {coordination:5.2f}  beta {beta:6.4f}  speed {speed:5.3g} m/s  kappa {kappa:<6g} "
                          f"nu {nu:6.3f}  E {young:7.2f} GPa  QS {qs * 100:5.1f} %  core: nu "
                          f"{details.get('core_poisson', float('nan')):5.3f}, axial strain "
                          f"{details.get('core_axial_strain', float('nan')) / strain:4.2f} x platen's  dt "
                          f"{details.get('dt_s', float('nan')):.3g} s  ({row['seconds']:.0f} s, load {row['load_avg_1min']:.1f})",
                          flush=True)
    payload = {"machine": machine_info(), "specimen": {"n_spheres": int(len(base.radii)), "config": "calibrate/data/default.toml"},
               "strain": strain, "precision": args.precision, "wall_seconds": time.perf_counter() - t_all, "cases": cases}
    path = write_json("poisson_volumetric", payload, args.out)
    print(f"wrote {path}")
    return 0


def _ratio(text: str) -> float:
    num, _, den = text.partition("/")
    return float(num) / float(den) if den else float(num)


def main(argv=None) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from bpmjax.core.errors import SimulationError
    from bpmjax.scenes.ucs import load_config, load_specimen
    from calibrate.defaults import DEFAULT_CONFIG

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="one case, loaded to 0.05 %% (a smoke run)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--gaps", default=None, help="comma-separated gap tolerances (default 0.05,0.2,0.4)")
    ap.add_argument("--precision", default="float64", choices=("float64", "float32"),
                    help="float64 (default: the physics; float32 runs of thick beams start with rounding energy)")
    ap.add_argument("--volumetric", default=None,
                    help="comma-separated kappa values of the volumetric term ([beams] volumetric_stiffness): run "
                         "nu and E over them instead (writes poisson_volumetric.json)")
    ap.add_argument("--betas", default=None, help="with --volumetric: diameter ratios, e.g. 1/6,1/3 (the default)")
    ap.add_argument("--speeds", default=None, help="with --volumetric: platen speeds m/s (default: the fit's / 4)")
    args = ap.parse_args(argv)
    cfg = load_config(DEFAULT_CONFIG)
    base = load_specimen(cfg)
    if args.volumetric is not None:
        return main_volumetric(args, cfg, base, tuple(float(k) for k in args.volumetric.split(",")))
    gaps = (0.2,) if args.tiny else (0.05, 0.2, 0.4)
    if args.gaps:
        gaps = tuple(float(g) for g in args.gaps.split(","))
    betas = (1 / 6,) if args.tiny else (1 / 24, 1 / 12, 1 / 6, 1 / 3, 2 / 3, 1.0)
    base_speed = cfg["platens"]["speed"]
    speeds = (base_speed,) if args.tiny else (base_speed, base_speed / 4)
    strain = 0.0005 if args.tiny else STRAIN
    cases = []
    t_all = time.perf_counter()
    for gap in gaps:
        spec, coordination = rebonded(base, gap)
        for beta in betas:
            for speed in speeds:
                t0 = time.perf_counter()
                try:
                    nu, young, qs, n_beams = elastic_poisson(cfg, spec, beta, speed, strain, args.precision)
                    failed = None
                except SimulationError as err:  # recorded, not hidden: the case is reported as failed
                    nu = young = qs = float("nan")
                    n_beams, failed = len(spec.beam_pairs), str(err)
                    print(f"gap {gap:g} beta {beta:.4f} speed {speed:g}: run stopped: {err}", flush=True)
                row = dict(gap_tolerance=gap, coordination=coordination, n_beams=n_beams, diameter_ratio=beta,
                           platen_speed_m_s=speed, poisson=nu, young_gpa=young, quasi_static_error=qs,
                           seconds=time.perf_counter() - t0, failed=failed)
                cases.append(row)
                print(f"gap {gap:<5g} Z {coordination:5.2f}  beta {beta:6.4f}  speed {speed:5.3g} m/s  nu {nu:6.3f}  "
                      f"E {young:7.2f} GPa  QS error {qs * 100:5.1f} %  ({row['seconds']:.0f} s)", flush=True)
    payload = {"machine": machine_info(), "specimen": {"n_spheres": int(len(base.radii)), "config": "calibrate/data/default.toml"},
               "strain": strain, "precision": args.precision, "wall_seconds": time.perf_counter() - t_all, "cases": cases}
    for speed in speeds:
        sel = [c for c in cases if c["platen_speed_m_s"] == speed]
        nus = [c["poisson"] for c in sel if c["failed"] is None]
        print(f"speed {speed:g} m/s: nu reachable {min(nus):.3f} .. {max(nus):.3f} over gap tolerances {gaps} and "
              f"diameter ratios {min(betas):.3f} .. {max(betas):.3f}")
        payload[f"range_at_{speed:g}_m_s"] = [min(nus), max(nus)]
    path = write_json("poisson_reach", payload, args.out)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        for j, gap in enumerate(gaps):
            for k, speed in enumerate(speeds):
                sel = [c for c in cases if c["gap_tolerance"] == gap and c["platen_speed_m_s"] == speed]
                ax.plot([c["diameter_ratio"] for c in sel], [c["poisson"] for c in sel], "o-" if k == 0 else "s--",
                        color=f"C{j}", label=f"gap {gap:g} (Z = {sel[0]['coordination']:.1f}), {speed:g} m/s")
        ax.axhspan(0.22, 0.30, color="0.9", label="granites and marbles (0.22-0.30)")
        ax.set_xscale("log")
        ax.set_xlabel("beam diameter / length")
        ax.set_ylabel("Poisson's ratio (elastic)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(os.path.join(os.path.dirname(path), "poisson_reach.png"), dpi=110)
    except ImportError:
        pass
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
