"""``bpmjax-calibrate`` (also ``python -m calibrate``): fit beam parameters to a lab UCS test.

Errors in the user's input (``InputError``: file, line or key, and what to change; a missing or
unwritable file) end with one line and exit code 2, never a traceback; a run stopped by a
detected fault exits with 3; a fit whose best quasi-static check misses a reachable target
exits with 4 (its outputs written, ``summary.json`` status says which); anything else is a
bug: the traceback, one line asking for a report, exit code 70.
"""
from __future__ import annotations

import argparse
import math
import os
import sys

from .defaults import DEFAULT_CONFIG, DEFAULT_ROCK, DEFAULT_SWEEP  # noqa: F401 (re-exported for scripts)


EXIT_NOT_MET = 4  # the fit ran but a reachable target is outside its tolerance (as `bpmjax ucs`: goal not reached)


def _enable_x64():
    """64-bit JAX, always (the command, not the library, sets it; float32 configs stay float32), and the
    persistent compilation cache (``bpmjax.host.cache``: a resumed or repeated fit reads its programs back)."""
    import jax

    from bpmjax.host import cache

    jax.config.update("jax_enable_x64", True)
    cache.enable()


def targets_arg(text: str):
    """The targets of ``--targets``: KEY=VALUE pairs (``calibrate.targets.targets_from_string``) when the text holds
    '=' and names no file, else a TOML file (``read_targets``)."""
    from . import targets as tg

    if "=" in text and not os.path.exists(text):
        return tg.targets_from_string(text)
    return tg.read_targets(text)


def fit_config(args):
    """The UCS config a fit simulates: ``--config`` (default the shipped one), its ``[loading] strain_measure`` replaced
    by ``--strain-measure`` where given."""
    from bpmjax.scenes.ucs import load_config, replace_config

    cfg = load_config(args.config or DEFAULT_CONFIG)
    if args.strain_measure is not None:
        cfg = replace_config(cfg, {"loading": {"strain_measure": args.strain_measure}})
    return cfg


def _cmd_fit(args) -> int:
    from . import targets as tg
    from .fit import FitOptions, Fitter

    cfg = fit_config(args)
    curves = [tg.read_lab_curve(c) for c in args.curve or ()]
    joint = None
    if len(curves) > 1:  # one rock, several specimens: fitted jointly (their mean curve; their scatter as spread)
        curve, joint = tg.joint_curves(curves)
    else:
        curve = curves[0] if curves else None
    if args.targets:
        targets = targets_arg(args.targets)
    elif args.rock or not curve:
        # the rock's direct tensile strength among them where the table has one: the tension stage fits it, or
        # reports it out of reach with the most the model gives (a bonded-particle model's UCS / T is low)
        targets = tg.rock_targets(args.rock or DEFAULT_ROCK, direct_tension=True)
    else:
        targets = joint or tg.targets_from_curve(curve)
    for w in getattr(curve, "warnings", ()) or ():
        print(f"bpmjax-calibrate: warning: {w}", file=sys.stderr)
    for w in getattr(targets, "warnings", ()) or ():
        print(f"bpmjax-calibrate: note: {w}", file=sys.stderr)
    if curve is None and targets.peak_strain is None and not (targets.ucs_mpa and targets.young_gpa):
        # the fit needs a strain to run the simulated test to: said here with the file's name
        raise tg.TargetError(f"{args.targets or 'targets'}: [targets] needs peak_strain, or both young_gpa and "
                             f"ucs_mpa (they set how far the simulated test is strained), or a lab curve (--curve)")
    from bpmjax.scenes.ucs import load_specimen

    specimen = load_specimen(cfg, args.specimen)
    fit = [k for k in ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio", "weibull_modulus")
           if k in args.fit.split(",")]
    opts = FitOptions(fit=fit, iterations=args.iterations, seeds=args.seeds, threads=args.threads,
                      tension_runs=args.tension_runs, uncertainty=not args.no_uncertainty, method=args.method,
                      feature_runs=args.feature_runs, curve_tolerance=args.curve_tolerance)
    print(f"fitting {', '.join(fit)} on {specimen.n_spheres} spheres to: "
          + ", ".join(f"{k} = {v:g}" for k, v in targets.values().items())
          + f" (axial strain: {cfg['loading']['strain_measure']})")
    fitter = Fitter(targets, curve=curve, config=cfg, specimen=specimen, options=opts)
    summary, params, _ = fitter.run(args.out, resume=args.resume, progress=not args.quiet, overwrite=args.overwrite)
    n_seeds = len(summary["seeds"])
    w = max([12] + [len(k) for k, m in summary["metrics"].items() if m["target"] is not None])
    print(f"{'metric':<{w}} {'target':>10} {'achieved':>10} {'error %':>8} {'seed sd':>9}  (hard-breakage check, "
          f"{'mean of ' + str(n_seeds) + ' seeds' if n_seeds > 1 else 'one seed'})")
    for k, m in summary["metrics"].items():
        if m["target"] is None:
            continue
        err = "" if m["relative_error"] is None else f"{m['relative_error'] * 100:8.2f}"
        achieved = "-" if m["achieved"] is None else f"{m['achieved']:.4g}"
        sd = f"{m['seed_spread']:9.3g}" if m.get("seed_spread") is not None else " " * 9
        print(f"{k:<{w}} {m['target']:>10.4g} {achieved:>10} {err:>8} {sd}  {m.get('status', '')}")
    for k, m in summary["metrics"].items():
        if m.get("seed_noise") is not None:
            print(f"note: {k}: {m['seed_noise']['note']}")
    print(f"{summary['iterations']} iterations, {summary['simulations']} simulations, "
          f"{summary['forward_equivalents']} forward-run equivalents, {summary['wall_seconds']:.0f} s, "
          f"best of {len(summary['checks'])} hard checks: {summary['best_check']}")
    print(f"wrote {args.out}/params.json, summary.json, history.csv, fit.png, calibrated.toml "
          f"(rerun: bpmjax ucs --config {args.out}/calibrated.toml --out DIR)")
    print(f"status: {summary['status']}")
    # a fit that did not meet every reachable target says so in its exit code (outputs are written)
    return 0 if summary["converged"] else EXIT_NOT_MET


def _cmd_sweep(args) -> int:
    import numpy as np

    from bpmjax.io.config import SceneError
    from bpmjax.scenes.ucs import load_config

    from .sweep import read_sweep_file, run_sweep_file, use_cpu_cores

    import os

    if args.cpu_devices is not None and args.cpu_devices < 1:
        raise SceneError(f"--cpu-devices: expected a positive count, got {args.cpu_devices}")
    # before anything starts JAX: on CPU each core its own device, so the members' shares run side by side
    use_cpu_cores(args.cpu_devices)
    if args.resume and not os.path.exists(os.path.join(args.out, "sweep.h5")):
        raise SceneError(f"--resume: nothing to resume in {args.out}: it has no sweep.h5; run without --resume")
    if args.resume and args.overwrite:
        raise SceneError("--resume and --overwrite exclude each other: --resume continues the sweep in --out, "
                         "--overwrite discards it")
    sf = read_sweep_file(args.config)
    cfg = load_config(sf.options["config"] or DEFAULT_CONFIG)  # its errors name the config file
    if any(r.name == "weibull_modulus" for r in sf.ranges) and cfg["beams"]["weibull_modulus"] is None:
        # refused here with both files' names (the Sweeper's own check cannot name them)
        raise SceneError(f"{args.config}: [parameters.weibull_modulus]: the UCS config {cfg.path or 'default'} has "
                         f"no disorder; set [beams] weibull_modulus there, or do not sweep weibull_modulus")
    import jax

    devices = jax.devices()
    if not args.quiet:
        print(f"devices: {len(devices)} x {devices[0].device_kind} ({devices[0].platform}); members are split among them")
    res = run_sweep_file(args.config, args.out, overwrite=args.overwrite, progress=not args.quiet)
    ok = res.status == 0
    print(f"{'metric':<22} {'min':>10} {'median':>10} {'max':>10}   (sound members)")
    for k, unit in (("ucs_mpa", "MPa"), ("young_gpa", "GPa"), ("poisson", "-"), ("peak_strain", "-")):
        v = res.metrics[k][ok]
        if v.size:
            print(f"{k + ' (' + unit + ')':<22} {np.nanmin(v):>10.4g} {np.nanmedian(v):>10.4g} {np.nanmax(v):>10.4g}")
    for i in np.nonzero(res.status > 0)[0]:
        print(f"member {i} failed: {res.messages[i]}  (" + ", ".join(f"{k} = {v[i]:g}" for k, v in res.parameters.items()) + ")")
    n = len(ok)
    rate = n / res.seconds if res.seconds > 0 else float("nan")
    print(f"{n} members, {int(ok.sum())} sound, {n - int(ok.sum())} failed; {res.seconds:.0f} s this session "
          f"({rate:.3g} members/s, batches of {res.batch_size})")
    print(f"wrote {args.out}/sweep.h5 and {args.out}/sweep.png")
    return 0


FITTABLE = ("youngs_modulus", "strain_threshold", "angle_threshold", "diameter_ratio", "weibull_modulus")


def _fit_names(text: str) -> str:
    """--fit: comma-separated names from FITTABLE (an unknown name is refused, not ignored)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in FITTABLE]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"{', '.join(unknown) or 'nothing'} is not a parameter to fit; "
                                         f"choose from {', '.join(FITTABLE)}")
    return ",".join(names)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction between 0 and 1 (0.05 is 5 %), got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bpmjax-calibrate", description="Calibrate bpmjax beam parameters to lab UCS data "
                                     "(exact scalings, then Gauss-Newton on the seed mean).")
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser(
        "fit",
        help="fit beam modulus and strength to a lab curve or to E / Poisson / UCS targets",
        description=(
            "Fit beam modulus, strain and angle thresholds (and the diameter ratio for Poisson's ratio) so that a "
            "simulated UCS test (and, for a bts_mpa target, a Brazilian test; for direct_tension_mpa, a direct tension test of "
            "the same specimen) matches the lab. Inputs: a curve (CSV: "
            "axial_strain or axial_strain_percent, axial_stress_MPa, optional lateral_strain), summary targets (TOML "
            "[targets], or KEY=VALUE pairs: young_gpa, poisson, ucs_mpa, peak_strain, bts_mpa, crack_initiation_ratio, "
            "peak_lateral_strain (extension negative), post_peak_modulus_gpa, direct_tension_mpa; one of bts_mpa and "
            "direct_tension_mpa), "
            "or a shipped rock (--rock). crack_initiation_ratio (sigma_ci / UCS, in (0, 1]) is judged and reported; "
            "only the Gauss-Newton stage fits it (see docs/calibration.md). With no "
            "inputs: Lac du Bonnet granite on the default specimen. Every hard check is the mean over --seeds "
            "disorder seeds (default 8), each target judged on the mean of the seeds' figures. Outputs in DIR: "
            "params.json (values, and +- 1 sd or 'not identifiable' for each fitted parameter), summary.json "
            "(status; target / achieved / error / seed spread of the best quasi-static hard-breakage check; the "
            "sensitivity matrix), history.csv, fit.png, calibrated.toml, specimen.h5, and the fit's records for "
            "--resume (fit_state.npz, fit_runs.json, fit_inputs.json). The default job takes about 3 minutes on 2 "
            "CPU cores."
        ),
        epilog=(
            "Exit codes: 0 every reachable target met; 2 bad input (the message names the file, key or line); 3 a "
            "run stopped by a stability check; 4 a reachable target missed (outputs written, summary.json says "
            "which); 70 a bug; 130 interrupted (Ctrl-C or SIGTERM: within seconds; what finished is kept and the "
            "message gives the command that continues with --resume). Units: E in GPa, UCS in MPa, strains as "
            "fractions in the files (percent in the plots)."
        ),
    )
    f.add_argument("--curve", action="append",
                   help="lab stress-strain curve (CSV, stress in MPa, strain as a fraction or *_percent); give it "
                        "once per specimen (--curve a.csv --curve b.csv ...) to fit them jointly: the targets are the "
                        "means of the curves' E, nu, UCS and peak strain, their standard deviation the lab scatter "
                        "in the parameters' uncertainty, and the curve term the mean curve")
    f.add_argument("--targets", help="summary targets: a TOML file ([targets] young_gpa / poisson / ucs_mpa / peak_strain / "
                   "bts_mpa / crack_initiation_ratio / peak_lateral_strain / post_peak_modulus_gpa / direct_tension_mpa) or KEY=VALUE "
                   "pairs, "
                   "e.g. 'young_gpa=69, ucs_mpa=200, "
                   "crack_initiation_ratio=0.45' (crack_initiation_ratio: sigma_ci / UCS, dimensionless, in (0, 1]; "
                   "fitted by the Gauss-Newton stage only)")
    f.add_argument("--rock", help=f"a shipped rock (default {DEFAULT_ROCK}): its E, Poisson's ratio, UCS and, where "
                   "published, its direct tensile strength (reported unreachable where the model's UCS / T cannot "
                   "match the rock's); list them with 'bpmjax-calibrate rocks'")
    f.add_argument("--specimen", help="specimen HDF5 (default: packed from the config's [specimen])")
    f.add_argument("--config", help="UCS config (TOML) of the simulated test (default: calibrate/data/default.toml)")
    f.add_argument("--strain-measure", choices=("gauge", "platen"), default=None,
                   help="which axial strain the lab's curve and figures (E, nu, peak strain) were measured on: gauge "
                        "(strain gauges or an extensometer on the specimen's central half) or platen (the platens' "
                        "travel over the height: an LVDT between the platens, or the actuator); the simulated test is "
                        "read on the same. Default: the config's [loading] strain_measure (gauge in the shipped one). "
                        "Measured on a small specimen: the beams that break before the peak sit in the end layers, so "
                        "only the platen curve bends before the peak (docs/calibration.md, Recovery)")
    f.add_argument("--fit", type=_fit_names, default="youngs_modulus,strain_threshold,angle_threshold,diameter_ratio",
                   help="comma-separated parameters to fit (youngs_modulus, strain_threshold, angle_threshold, "
                   "diameter_ratio, weibull_modulus)")
    f.add_argument("--iterations", type=_positive_int, default=12,
                   help="stage-3 iterations at most: Gauss-Newton steps or gradient iterations (default 12)")
    f.add_argument("--method", choices=("auto", "gauss-newton", "gradient"), default="auto",
                   help="what fits the targets the scalings leave (peak strain, lateral strain at the peak, post-peak "
                   "modulus, ...): gauss-newton (damped, on the seed mean, central-difference Jacobian with the same "
                   "seeds; a lab curve's points among its residuals), gradient (Adam through the run; its derivative is wrong "
                   "past crack initiation), or auto (default): gauss-newton")
    f.add_argument("--curve-tolerance", type=_fraction, default=0.05,
                   help="a lab curve is met when the RMS difference of the mean simulated stress from the lab's, at 0.2, "
                   "0.3, ..., 1.0 x the lab's peak strain (its rising branch), is at most this fraction of the lab's "
                   "peak stress (default 0.05); judged beside the curve's E, nu, UCS and peak strain")
    f.add_argument("--feature-runs", type=_positive_int, default=24,
                   help="hard checks (each a --seeds ensemble) at most for the Gauss-Newton stage (default 24)")
    f.add_argument("--seeds", type=_positive_int, default=8,
                   help="disorder realisations of every hard check (default 8): the config's [beams] seed and the next "
                   "K-1, the same ones throughout; each metric judged is the mean over them, reported with its spread "
                   "(1: one seed, as before; the cost grows as K / cores)")
    f.add_argument("--threads", type=_positive_int, default=None,
                   help="seeds run at once (default: one per core; the results do not depend on it)")
    f.add_argument("--tension-runs", type=_positive_int, default=6,
                   help="tensile checks at most for a tensile target (bts_mpa: Brazilian checks; direct_tension_mpa: direct "
                        "tension checks; both thresholds, for the tensile strength and UCS together; "
                        "its start, a step in the strain threshold, up to two in the thresholds' ratio, then Newton steps; "
                        "default 6)")
    f.add_argument("--no-uncertainty", action="store_true",
                   help="skip the sensitivity matrix and the parameters' standard deviations at the end (saves two "
                   "hard checks per fitted threshold: the central differences at e^+-0.1)")
    f.add_argument("--out", required=True, help="output directory")
    f.add_argument("--resume", action="store_true",
                   help="continue an interrupted fit in DIR (fit_state.npz, fit_runs.json) with the same inputs: "
                   "its finished simulations are read back, not rerun, so it ends where an uninterrupted fit would")
    f.add_argument("--overwrite", action="store_true", help="replace a fit already in DIR (without it, such a DIR is refused)")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.set_defaults(func=_cmd_fit)
    w = sub.add_parser(
        "sweep",
        help="run the UCS test over a design of parameter sets (batched with vmap, sharded over devices)",
        description=(
            "Run the UCS test for every member of a parameter design (grid, Latin hypercube or Sobol; linear or log "
            "ranges) as one batched program, in chunks that fit memory, sharded over all visible devices. The sweep "
            "file has [sweep] (design, members, seed, batch_size, gradients, strain_end, n_points, config, specimen) "
            "and one [parameters.NAME] table per swept parameter (low, high in SI units, scale, levels). Writes "
            "DIR/sweep.h5 (parameters, curves on a common strain grid, metrics, per-member status, optional "
            "gradients, the sweep file as an attribute) and DIR/sweep.png. Rerunning the same command resumes an "
            "interrupted sweep: finished members are kept, never rerun. Example file: calibrate/data/sweep.toml."
        ),
    )
    w.add_argument("--config", default=DEFAULT_SWEEP, help="sweep file (TOML; default: the shipped calibrate/data/sweep.toml)")
    w.add_argument("--out", required=True, help="output directory (an existing sweep.h5 of the same sweep is resumed)")
    w.add_argument("--overwrite", action="store_true", help="discard an existing sweep.h5 of another sweep file")
    w.add_argument("--resume", action="store_true",
                   help="continue the interrupted sweep in DIR (what rerunning the command does; with --resume a DIR "
                   "without sweep.h5 is refused instead of starting a new sweep)")
    w.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                   help="on CPU, split the host into N JAX devices, each running its share of a chunk's members on its "
                   "own core (default: one per core this process may use; 1: one device, XLA's threads). Ignored when "
                   "JAX_NUM_CPU_DEVICES or XLA_FLAGS' --xla_force_host_platform_device_count is set, and on GPU")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.set_defaults(func=_cmd_sweep)
    r = sub.add_parser("rocks", help="list the shipped rocks and their figures")
    r.set_defaults(func=_cmd_rocks)
    return parser


def _cmd_rocks(args) -> int:
    from .targets import ROCKS

    for rock in ROCKS.values():
        print(rock.line())
    return 0


def main(argv=None) -> int:
    from bpmjax.core.errors import (
        EXIT_INPUT,
        EXIT_INTERRUPTED,
        EXIT_SIMULATION,
        USER_OS_ERRORS,
        InputError,
        SimulationError,
        report_internal_error,
        user_error_text,
    )

    from bpmjax.host.watchdog import Watchdog

    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    hint = _resume_hint(args, argv)
    # Ctrl-C / SIGTERM end the command within seconds, even inside a long XLA computation (the watchdog)
    with Watchdog("bpmjax-calibrate", kept=hint):
        try:
            _enable_x64()
            return int(args.func(args) or 0)
        except (InputError, *USER_OS_ERRORS) as e:  # TargetError, SceneError, SpecimenError, TimeStepError, paths
            print(f"bpmjax-calibrate: error: {user_error_text(e)}", file=sys.stderr)
            return EXIT_INPUT
        except SimulationError as e:
            print(f"bpmjax-calibrate: run stopped: {e}", file=sys.stderr)
            return EXIT_SIMULATION
        except KeyboardInterrupt:
            print(f"bpmjax-calibrate: interrupted; {hint}", file=sys.stderr)
            return EXIT_INTERRUPTED
        except Exception:  # anything else is a bug in bpmjax
            return report_internal_error("bpmjax-calibrate")


def _resume_hint(args, argv) -> str:
    """What an interrupted command keeps and the command line that continues it."""
    import shlex

    line = "bpmjax-calibrate " + " ".join(shlex.quote(a) for a in argv)
    if getattr(args, "command", "") == "fit":
        if not args.resume:
            line = " ".join(shlex.quote(a) for a in ["bpmjax-calibrate", *[a for a in argv if a != "--overwrite"], "--resume"])
        return f"the finished simulations and the fit's state are kept in {args.out}; continue with: {line}"
    if getattr(args, "command", "") == "sweep":
        return f"the finished members are kept in {args.out}/sweep.h5; continue with the same command: {line}"
    return ""


if __name__ == "__main__":
    sys.exit(main())
