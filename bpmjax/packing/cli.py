"""The ``bpmjax pack`` subcommand: pack, bond and write a specimen file.

Wired into the ``bpmjax`` console script by :func:`add_parser`; runnable alone as
``python -m bpmjax.packing.cli pack ...``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bpmjax.core.errors import EXIT_INPUT, EXIT_INTERRUPTED, USER_OS_ERRORS, InputError, report_internal_error, user_error_text
from bpmjax.packing.sdf import SHAPES
from bpmjax.packing.specimen import DEFAULT_R_MAX, DEFAULT_R_MIN, pack, write_specimen


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive length in metres, got {text}")
    return value


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register the ``pack`` subcommand on an argparse ``subparsers`` object (func=run_pack)."""
    parser = subparsers.add_parser(
        "pack", help="pack a specimen by seed expansion and write it to HDF5",
        description="Pack spheres inside a boundary by the seed expansion method, bond "
                    "neighbours with beams and write the specimen to an HDF5 file. "
                    "All lengths are in metres.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--shape", choices=SHAPES, default="cylinder",
                        help="boundary: cylinder (axis z, base z=0), box, layers (a box cut "
                             "by --layers), borehole (a box with a vertical hole)")
    parser.add_argument("--diameter", type=_positive, default=0.05, help="cylinder diameter, m")
    parser.add_argument("--height", type=_positive, default=0.1, help="cylinder height, m")
    parser.add_argument("--size", type=_positive, nargs=3, default=[0.1, 0.1, 0.1],
                        metavar=("LX", "LY", "LZ"), help="box edge lengths, m (base at z=0)")
    parser.add_argument("--layers", type=float, nargs="+", metavar="Z",
                        help="layer interface heights, m, increasing (any shape)")
    parser.add_argument("--borehole-radius", type=_positive, help="borehole radius, m")
    parser.add_argument("--borehole-center", type=float, nargs=2, default=[0.0, 0.0],
                        metavar=("X", "Y"), help="borehole axis position, m")
    parser.add_argument("--r-min", type=_positive, default=DEFAULT_R_MIN,
                        help="smallest drawn sphere radius, m")
    parser.add_argument("--r-max", type=_positive, default=DEFAULT_R_MAX,
                        help="largest drawn sphere radius, m")
    parser.add_argument("--r-fill-min", type=_positive,
                        help="smallest refilling radius, m; unset means r-min / 2")
    parser.add_argument("--refill-levels", type=int, default=3,
                        help="refilling rounds from r-min down to r-fill-min")
    parser.add_argument("--no-refill", action="store_true", help="skip the refilling pass")
    parser.add_argument("--gap-tolerance", type=float, default=0.05,
                        help="bond pairs whose surface gap is below this fraction of the mean "
                             "radius sum (dimensionless)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same file)")
    parser.add_argument("--out", required=True, help="output HDF5 specimen file")
    parser.set_defaults(func=run_pack)
    return parser


def run_pack(args: argparse.Namespace) -> int:
    """Run ``bpmjax pack``: returns 0 on success, 2 on bad arguments (message on stderr)."""
    start = time.perf_counter()
    out_dir = Path(args.out).resolve().parent
    if not out_dir.is_dir():
        print(f"bpmjax pack: error: the output directory {out_dir} does not exist; create it or "
              f"choose another --out", file=sys.stderr)
        return 2
    try:
        spec = pack(args.shape, diameter=args.diameter, height=args.height, size=args.size,
                    layers=args.layers, borehole_radius=args.borehole_radius,
                    borehole_center=args.borehole_center, r_min=args.r_min, r_max=args.r_max,
                    seed=args.seed, refill=not args.no_refill, r_fill_min=args.r_fill_min,
                    refill_levels=args.refill_levels, gap_tolerance=args.gap_tolerance,
                    progress=True)
        write_specimen(args.out, spec)
    except (InputError, *USER_OS_ERRORS) as err:  # the user's input; anything else is a bug (bpmjax.cli.main)
        print(f"bpmjax pack: error: {user_error_text(err)}", file=sys.stderr)
        return EXIT_INPUT
    a = spec.attrs
    n_refill = spec.n_spheres - a["n_front"]
    print(f"spheres:            {spec.n_spheres} ({a['n_front']} front, {n_refill} refill)")
    print(f"volume fraction:    {a['volume_fraction']:.4f} "
          f"(front only {a['volume_fraction_front']:.4f})")
    print(f"mean coordination:  {spec.coordination:.2f} beams per sphere "
          f"({len(spec.beam_pairs)} beams)")
    print(f"time taken:         {time.perf_counter() - start:.1f} s")
    print(f"written:            {args.out}")
    return 0


def main(argv=None) -> int:
    """Stand-alone entry: ``python -m bpmjax.packing.cli pack ...`` (exit codes as ``bpmjax``)."""
    parser = argparse.ArgumentParser(prog="bpmjax")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("bpmjax pack: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception:  # run_pack reports the user's errors itself: anything else is a bug
        return report_internal_error("bpmjax pack")


if __name__ == "__main__":
    sys.exit(main())
