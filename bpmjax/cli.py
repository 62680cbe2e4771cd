"""The ``bpmjax`` command: ``run`` a scene file, ``pack`` a specimen.

Exit codes: 0 done; 2 bad input (``InputError``, a missing or unwritable file: one line,
never a traceback); 3 a run stopped by a detected fault (``SimulationError``); 4 a UCS test
that is not quasi-static; 70 an internal error (a bug: the traceback, then one line asking
for a report); 130 interrupted (SIGINT or SIGTERM: ``run`` and ``ucs`` keep their work in run.h5,
status "interrupted", and print the command that resumes it).
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys
import time

import numpy as np

from bpmjax.io.jsonfile import write_json


def _enable_x64():
    """The command line, not the library, chooses JAX's global settings: 64-bit JAX, always.

    float64 models need it; float32 models are built with precision "float32" and stay
    float32 under it, so one setting serves both and is never flipped back.
    """
    import jax

    from bpmjax.host import cache

    jax.config.update("jax_enable_x64", True)
    cache.enable()  # compiled programs kept on disk: a rerun or a resume does not compile them again


RUN_OUTPUTS = ("run.h5", "run.xdmf", "summary.json")


def run_scene(scene_path: str, out_dir: str, progress: bool = True, *, resume: bool = False, overwrite: bool = False,
              interrupt=None, resume_command: str | None = None, max_call_steps: int | None = None) -> dict:
    """Run a scene file and write DIR/run.h5, DIR/run.xdmf, DIR/summary.json. Returns the summary.

    ``resume``: continue the interrupted run in ``out_dir`` (its inputs must match); ``overwrite``:
    replace a finished one (else refused).  ``interrupt``: ``"signals"`` (SIGINT / SIGTERM stop the run
    and keep its work, as the command does) or ``interrupt(steps_done) -> bool``; an interrupted run
    is closed with status "interrupted" and its checkpoint, then ``runner.Interrupted`` is raised."""
    from bpmjax.io.scene import parse_scene

    _enable_x64()
    from bpmjax.io.output import prepare_out_dir

    prepare_out_dir(out_dir, resume=resume, overwrite=overwrite, outputs=RUN_OUTPUTS)
    scene = parse_scene(scene_path)
    from bpmjax.io.scene import build_scene
    from bpmjax.host import runner
    from bpmjax.core.errors import InputError, SimulationError
    from bpmjax.io.output import RunWriter, digest
    from bpmjax.core.engine import energies
    from bpmjax.core import beams

    saved = None
    if resume:  # what the text says is checked before anything is built
        saved = _saved_run(out_dir)
        _refuse_other_inputs(out_dir, saved, {"scene text": scene.text, "precision": scene.simulation["precision"]},
                             "the scene it was started with")

    t0 = time.perf_counter()
    model, params, state, info = build_scene(scene)
    sim = scene.simulation
    steps = sim["steps"]
    every = sim["output_every"] or max(1, steps // 20)
    topo = model.topology
    inputs = {"scene text": scene.text, "precision": model.spec.precision, "time step": repr(float(info["dt"])),
              "specimen": digest(np.asarray(state.position, np.float32), np.asarray(topo.radius, np.float32),
                                 topo.beam_i, topo.beam_j)}
    checkpoint = None
    names = dict(group_names=info["group_names"], wall_names=info["wall_names"])
    if resume:
        path = os.path.join(out_dir, "run.h5")
        _refuse_other_inputs(out_dir, saved, inputs, "the scene it was started with")
        try:
            checkpoint = runner.Checkpoint.from_arrays(state, saved["state"], saved["attrs"], saved["measures"])
        except ValueError as e:
            raise InputError(f"{path}: cannot resume: {e}; pass --overwrite instead of --resume to start again") from None
        writer = RunWriter.reopen(out_dir, model, **names)
    else:
        writer = RunWriter(out_dir, model, scene.text, **names)

    def on_frame(s, meas):
        e = {k: float(v) for k, v in energies(model, params, s).items()}
        e["contact"] = float(meas.contact_energy[-1]) if meas is not None else 0.0
        writer.append(s, e)

    def on_chunk(s, meas):
        return f"t={float(s.time) * 1e3:.4g} ms broken={int(round(float(meas.broken[-1])))}"

    print(
        f"scene {scene_path}: {model.spec.n_particles} particles, {model.spec.n_beams} beams, "
        f"dt = {info['dt']:.4g} s (critical {info['critical_time_step']['critical']:.4g} s), {steps} steps, "
        f"{model.spec.precision}" + (f"; resuming at step {checkpoint.steps}" if checkpoint is not None else "")
    )
    status = "complete"
    checks = dict(
        energy_tolerance=sim["energy_tolerance"] or None,  # 0: off
        domain=None if sim["domain"] == "off" else sim["domain"],
        critical_time_step=info["critical_time_step"]["critical"],
    )

    def broken_beams(s):
        return int(round(float(beams.broken_count(model.spec, s.damage)))) if model.spec.n_beams else 0

    with runner.interrupt_context(interrupt) as stop:  # open until the outputs are closed
        try:
            result = runner.run(model, params, state, steps, every, on_frame=on_frame, on_chunk=on_chunk,
                                progress=progress, keep_frames=False, interrupt=stop, resume=checkpoint,
                                max_call_steps=max_call_steps, **checks)
        except SimulationError as err:
            # keep what was run: the frames written so far, the per-step measures up to the last sound call
            writer.close(err.result.measures, status=f"failed: {err}", extra_attrs={"dt": info["dt"]})
            write_json(os.path.join(out_dir, "summary.json"),
                       {"n_particles": model.spec.n_particles, "n_beams": model.spec.n_beams, "steps": err.result.steps,
                        "dt_s": info["dt"], "status": f"failed: {err}", "failed_step": err.step,
                        "failed_quantity": err.quantity, "broken_beams": broken_beams(err.result.state)})
            raise
        except BaseException:
            writer.abort()
            raise
        if result.interrupted:
            writer.close(result.measures, status="interrupted", extra_attrs={"dt": info["dt"]},
                         checkpoint=result.checkpoint(), inputs=inputs, resume_command=resume_command)
            write_json(os.path.join(out_dir, "summary.json"),
                       {"n_particles": model.spec.n_particles, "n_beams": model.spec.n_beams, "steps": result.steps,
                        "dt_s": info["dt"], "final_time_s": float(result.state.time),
                        "broken_beams": broken_beams(result.state), "wall_seconds": result.wall_seconds,
                        "status": "interrupted"})
            raise runner.Interrupted(f"interrupted at step {result.steps} of {steps}", writer.path, result.steps, steps,
                                     writer.frames)
        writer.close(result.measures, status=status, extra_attrs={"dt": info["dt"]})
    summary = {
        "n_particles": model.spec.n_particles,
        "n_beams": model.spec.n_beams,
        "steps": result.steps,
        "dt_s": info["dt"],
        "critical_time_step_s": info["critical_time_step"]["critical"],
        "final_time_s": float(result.state.time),
        "broken_beams": broken_beams(result.state),
        "wall_seconds": time.perf_counter() - t0 + (checkpoint.wall_seconds if checkpoint is not None else 0.0),
        "status": status,
    }
    write_json(os.path.join(out_dir, "summary.json"), summary)  # strict JSON: an undefined figure is null
    print(f"wrote {out_dir}/run.h5, run.xdmf, summary.json ({summary['wall_seconds']:.1f} s wall)")
    return summary


def _saved_run(out_dir) -> dict:
    """The checkpoint of the interrupted run in ``out_dir`` (``InputError`` when there is none)."""
    from bpmjax.core.errors import InputError
    from bpmjax.io.output import read_checkpoint

    path = os.path.join(out_dir, "run.h5")
    try:
        return read_checkpoint(path)
    except KeyError:
        raise InputError(f"{path}: nothing to resume: it holds no checkpoint; pass --overwrite to start again") from None


def _refuse_other_inputs(out_dir, saved: dict, now: dict, started_with: str):
    """``InputError`` naming the inputs in ``now`` that differ from those the interrupted run was started with."""
    from bpmjax.core.errors import InputError
    from bpmjax.io.output import differing_inputs

    differ = differing_inputs({k: saved["inputs"].get(k) for k in now}, now)
    if differ:
        raise InputError(f"{os.path.join(out_dir, 'run.h5')}: cannot resume: the {', '.join(differ)} differ from the "
                         f"interrupted run's; rerun with {started_with}, or pass --overwrite instead of --resume to "
                         f"start again")


def resume_command(argv) -> str:
    """The command line that continues an interrupted command: ``argv`` with --resume (and no --overwrite)."""
    args = [a for a in argv if a != "--overwrite"]
    if "--resume" not in args:
        args.append("--resume")
    return shlex.join(["bpmjax", *args])


def _cmd_run(args) -> int:
    run_scene(args.scene, args.out, progress=not args.quiet, resume=args.resume, overwrite=args.overwrite,
              interrupt="signals", resume_command=resume_command(args.argv))
    return 0


UCS_OUTPUTS = ("curve.csv", "summary.json", "curve.png", "cracks.png", "run.h5", "run.xdmf")


def _cmd_ucs(args) -> int:
    import warnings

    from bpmjax.io.output import prepare_out_dir
    from bpmjax.scenes.ucs import PAPER_PRESET, build_ucs, config_inputs, load_config, run_ucs

    prepare_out_dir(args.out, resume=args.resume, overwrite=args.overwrite, outputs=UCS_OUTPUTS)
    overrides = PAPER_PRESET if args.paper else None
    cfg = load_config(args.config, overrides=overrides)
    if args.resume:  # the config is checked before the specimen is packed and built (run_ucs checks the rest)
        _refuse_other_inputs(args.out, _saved_run(args.out), config_inputs(cfg),
                             "the config (and --paper) it was started with")
    with warnings.catch_warnings(record=True) as built:  # e.g. parameters calibrated at another particle size
        warnings.simplefilter("always")
        setup = build_ucs(cfg, specimen_path=args.specimen, progress=not args.quiet)
    for w in built:
        print(f"bpmjax: warning: {w.message}", file=sys.stderr)
    print(
        f"UCS test: {setup.model.spec.n_particles} particles, {setup.n_beams} beams, "
        f"specimen {setup.diameter * 1e3:.1f} mm x {setup.height * 1e3:.1f} mm, platen speed {setup.speed:g} m/s, "
        f"dt = {float(setup.params.dt):.3g} s, {cfg['simulation']['precision']}"
    )
    from bpmjax.scenes.ucs import QuasiStaticError

    failed = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = run_ucs(setup, out_dir=args.out, progress=not args.quiet,
                          quasi_static="warn" if args.allow_dynamic else "raise", resume=args.resume,
                          interrupt="signals", resume_command=resume_command(args.argv))
        except QuasiStaticError as err:
            failed, res = err, err.result
    for w in caught:
        print(f"bpmjax: warning: {w.message}", file=sys.stderr)
    s = res.summary
    print(
        f"UCS = {s['ucs_mpa']:.2f} MPa, E = {s['young_gpa']:.2f} GPa (tangent at 50 %), "
        f"E_secant = {s['young_secant_gpa']:.2f} GPa, Poisson = {s['poisson']:.3f}, peak strain = {s['peak_strain'] * 100:.3f} %, "
        f"broken beams = {s['broken_fraction'] * 100:.1f} %, quasi-static error = {s['quasi_static_error'] * 100:.1f} %, "
        f"{s['steps']} steps in {s['wall_seconds']:.1f} s"
    )
    print(f"wrote {args.out}/curve.csv, summary.json, curve.png, cracks.png, run.h5, run.xdmf")
    if failed is not None:
        print(f"bpmjax: error: {failed} (the outputs are written, status 'not quasi-static'; "
              f"pass --allow-dynamic to accept a dynamic test)", file=sys.stderr)
        return 4
    if not s["peak_reached"] and not args.allow_no_peak and cfg["beams"]["breakage"] != "off":
        # the outputs hold the curve so far; the status names the limit to raise
        print(f"bpmjax: error: {s['status']} (the outputs are written; pass --allow-no-peak to accept a test cut "
              f"short on purpose)", file=sys.stderr)
        return 4
    return 0


def _add_run_options(p):
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the interrupted run in --out (Ctrl-C or SIGTERM keeps its state in run.h5) to the result an "
        "uninterrupted run gives; the scene / config, specimen and precision must be the same",
    )
    p.add_argument("--overwrite", action="store_true",
                   help="replace the finished run in --out (a folder with run.h5 or summary.json is refused otherwise)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpmjax",
        description="Differentiable beam-particle DEM for rock fracture (SI units in scene files: m, kg, s, Pa).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "run",
        help="run a scene file",
        description="Run a scene file (TOML, SI units) and write DIR/run.h5 (open DIR/run.xdmf in ParaView) and DIR/summary.json.",
    )
    p.add_argument("scene", help="scene file (.toml); its keys: docs/scene-files.md")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_run_options(p)
    p.set_defaults(func=_cmd_run)
    u = sub.add_parser(
        "ucs",
        help="uniaxial compression test of a bonded cylinder",
        description=(
            "Uniaxial compression (UCS) test: the specimen between two rigid platens, the top one driven down at "
            "[platens] speed (m/s), run until the stress falls below [loading] stop_fraction x peak or the strain "
            "reaches [loading] strain_limit. Writes DIR/curve.csv (stress in MPa, strains as fractions), "
            "summary.json (UCS in MPa, E in GPa, Poisson's ratio, quasi-static error; E, Poisson's ratio and peak "
            "strain on a gauge over the specimen's central half, as lab strain gauges, unless [loading] "
            "strain_measure = \"platen\"; the platen figures beside them), curve.png, cracks.png, "
            "run.h5 and run.xdmf. With no options: the shipped default (979 spheres, 20 mm x 40 mm, about 2 minutes on 2 CPU cores)."
        ),
    )
    u.add_argument("--config", help="UCS config (TOML); every key optional, see docs/ucs.md")
    u.add_argument("--specimen", help="specimen HDF5 from 'bpmjax pack' (default: packed from [specimen], or the shipped one)")
    u.add_argument("--paper", action="store_true", help="the seed paper's size: 50 mm x 100 mm, about 21,400 spheres (hours)")
    u.add_argument("--out", required=True, help="output directory")
    u.add_argument("--quiet", action="store_true", help="no progress bar")
    u.add_argument(
        "--allow-dynamic",
        action="store_true",
        help="accept a run that fails the quasi-static check (platen stresses differ by more than 5 %% before the peak): "
        "warn instead of exiting with code 4",
    )
    u.add_argument("--allow-no-peak", action="store_true",
                   help="accept a run that reaches [loading] strain_limit or max_steps before softening (a test cut "
                   "short on purpose): its summary still says peak_reached false, but the exit code is 0, not 4; "
                   "runs without breakage ([beams] breakage = \"off\") have no peak and are always accepted")
    _add_run_options(u)
    u.set_defaults(func=_cmd_ucs)
    from bpmjax.packing.cli import add_parser as add_pack

    add_pack(sub)
    # the Brazilian test's options here, its code imported when it runs (``bpmjax --help`` stays fast)
    b = sub.add_parser(
        "brazilian",
        help="Brazilian (splitting) tensile test of a bonded disc",
        description=(
            "Brazilian tensile test: a bonded disc (axis horizontal) between two rigid flat platens, the top one driven "
            "down at [platens] speed (m/s), run until the load falls below [loading] stop_fraction x peak after beams "
            "have broken. BTS = 2 P_max / (pi D t). Writes DIR/curve.csv (travel in mm, forces in kN, stress in MPa), "
            "summary.json (bts_mpa in MPa, peak_force_kn, quasi-static error), curve.png, cracks.png, run.h5 and "
            "run.xdmf. With no options: a 20 mm x 10 mm disc of 244 spheres (about a minute on 2 cores)."
        ),
    )
    b.add_argument("--config", help="Brazilian config (TOML); every key optional, see docs/brazilian.md")
    b.add_argument("--specimen", help="specimen HDF5 from 'bpmjax pack --shape cylinder' (axis along z; the test "
                                      "turns it so that the axis is horizontal); default: packed from [specimen]")
    b.add_argument("--paper", action="store_true", help="a 50 mm x 25 mm disc with the UCS --paper sphere sizes "
                                                        "(5,445 spheres with refilling: hours on 2 cores)")
    b.add_argument("--out", required=True, help="output directory")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--allow-dynamic", action="store_true",
                   help="accept a run that fails the quasi-static check (platen forces differ by more than 5 %% before "
                        "the peak): warn instead of exiting with code 4")
    b.add_argument("--overwrite", action="store_true",
                   help="replace the finished test in --out (a folder with run.h5 or summary.json is refused otherwise)")
    b.set_defaults(func=_cmd_brazilian)
    t = sub.add_parser(
        "direct-tension",
        help="direct (uniaxial) tension test of the UCS specimen, its ends gripped",
        description=(
            "Direct tension test: the UCS config's cylinder (the same file 'bpmjax ucs' reads) with the particles "
            "within two largest radii of each end face gripped, the bottom grip fixed, the top one pulled up at "
            "[platens] speed (m/s) without rotating; no contact law. Run until the stress falls below [loading] "
            "stop_fraction x peak after beams have broken. The strength is the largest of the mean of the two grips' "
            "loads over pi D^2 / 4. Writes DIR/curve.csv (strain = the grips' separation growth / H0, stresses in "
            "MPa), summary.json (direct_tension_mpa in MPa, peak_strain, young_secant_gpa in GPa, quasi-static "
            "error) and curve.png. This is the test that sees the beams' strain threshold (docs/tension.md)."
        ),
    )
    t.add_argument("--config", help="UCS config (TOML), as for 'bpmjax ucs'; [contacts] is not used")
    t.add_argument("--specimen", help="specimen HDF5 from 'bpmjax pack --shape cylinder' (axis along z); default: "
                                      "[specimen] file, or packed from [specimen]")
    t.add_argument("--out", required=True, help="output directory")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--allow-dynamic", action="store_true",
                   help="accept a run that fails the quasi-static check (grip loads differ by more than 5 %% before the "
                        "peak): warn instead of exiting with code 4")
    t.add_argument("--overwrite", action="store_true", help="replace the finished test in --out")
    t.set_defaults(func=_cmd_direct_tension)
    # the blast scene's options here, its code imported when it runs
    bl = sub.add_parser(
        "blast",
        help="blast: a borehole pressure pulse in a layered block, fragments and flyrock",
        description=(
            "Blast in layered ground: a bonded block of [[layers]] with a blind vertical borehole, the pressure pulse "
            "P(t) = 4 P_max (exp(-B t/sqrt 2) - exp(-sqrt 2 B t)) ([pulse] p_max Pa, b 1/s) on the particles exposed "
            "to the charged wall, non-reflecting (or fixed, or free) sides and bottom, a free top, gravity. Writes "
            "DIR/summary.json, fragments.csv (per output time: mass kg, equivalent diameter mm, centroid m, velocity "
            "m/s, layer), broken.csv, section.png, broken.png, flyrock.png (launch and fragment speeds), run.h5 and "
            "run.xdmf; summary.json holds the crater depth and radius (m) and the fly-speed percentiles (m/s). [[layers]] "
            "take their own beam, density and contact properties. With no options: a 0.6 m block "
            "of about 4,800 spheres to 20 ms (about 5 minutes on 2 cores, docs/blast.md)."
        ),
    )
    bl.add_argument("--config", help="blast config (TOML); every key optional, see docs/blast.md")
    bl.add_argument("--specimen", help="specimen HDF5 holding the block (its spheres and beams; layers and the "
                                       "borehole come from the config); default: packed from [specimen]")
    bl.add_argument("--paper", action="store_true", help="the seed paper's size: a 2.0 m x 2.0 m x 1.8 m block of "
                                                         "about 400,000 spheres (a GPU or a long run)")
    bl.add_argument("--out", required=True, help="output directory")
    bl.add_argument("--quiet", action="store_true", help="no progress bar")
    bl.add_argument("--overwrite", action="store_true", help="replace the finished run in --out")
    bl.set_defaults(func=_cmd_blast)
    return parser


def _cmd_blast(args) -> int:
    from bpmjax.scenes.blast import run_command

    return run_command(args)


def _cmd_brazilian(args) -> int:
    from bpmjax.scenes.brazilian import run_command

    return run_command(args)


def _cmd_direct_tension(args) -> int:
    from bpmjax.scenes.direct_tension import run_command

    return run_command(args)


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

    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv
    from bpmjax.host.watchdog import Watchdog

    # a signal during a build or a compilation (no run in progress to stop gracefully) ends the command
    # within seconds too; during a run the runner's own handler stops it at the next call and keeps the work
    with Watchdog("bpmjax", kept="it was building or compiling (no step run since it started): start it again"):
        try:
            _enable_x64()
            return int(args.func(args) or 0)
        except (InputError, *USER_OS_ERRORS) as e:  # the user's input: one line, no traceback
            print(f"bpmjax: error: {user_error_text(e)}", file=sys.stderr)
            return EXIT_INPUT
        except SimulationError as e:
            print(f"bpmjax: run stopped: {e}; the frames written so far are in the output directory (status 'failed')",
                  file=sys.stderr)
            return EXIT_SIMULATION
        except KeyboardInterrupt as e:
            from bpmjax.host.runner import Interrupted

            if isinstance(e, Interrupted):  # SIGINT / SIGTERM during a run: its work is kept
                total = f" of {e.total}" if e.total is not None else ""
                print(f"bpmjax: interrupted at step {e.steps}{total}: kept {e.path} (status 'interrupted': {e.frames} "
                      f"frames, the per-step measures, the state to continue); resume with: {resume_command(args.argv)}",
                      file=sys.stderr)
            else:
                print("bpmjax: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except Exception:  # anything else is a bug in bpmjax
            return report_internal_error("bpmjax")


if __name__ == "__main__":
    sys.exit(main())
