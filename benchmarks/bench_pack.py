"""Packing benchmark: the seed paper's UCS cylinder (~21,432 spheres) and a ~400,000-sphere block.

    python benchmarks/bench_pack.py          # the real sizes, writes benchmarks/results/pack.json
    python benchmarks/bench_pack.py --tiny   # smoke run with small sizes, writes pack-tiny.json

Each case is packed once with refilling; the front-only volume fraction is that of the spheres
placed before refilling (refilling only appends, so it equals a run with ``refill=False``).
Seconds cover packing and bonding (:func:`bpmjax.packing.pack`).
"""
from __future__ import annotations

import argparse
import sys
import time

import scipy
from _machine import machine_info, write_json

from bpmjax.packing import pack
from bpmjax.packing.specimen import DEFAULT_R_MAX, DEFAULT_R_MIN

# the blasting block: three layers and a central borehole; its size gives ~400,000 spheres
BLOCK = dict(shape="borehole", size=(0.2, 0.2, 0.094), layers=[0.03, 0.06], borehole_radius=0.004)
CASES = {
    "full": [
        ("paper cylinder 50 x 100 mm", dict(shape="cylinder"), DEFAULT_R_MIN, DEFAULT_R_MAX),
        ("layered block with borehole", BLOCK, DEFAULT_R_MIN, DEFAULT_R_MAX),
    ],
    "tiny": [
        ("cylinder 50 x 100 mm, coarse", dict(shape="cylinder"), 2.0e-3, 2.8e-3),
        ("layered block with borehole, small",
         dict(BLOCK, size=(0.05, 0.05, 0.094)), 2.0e-3, 2.8e-3),
    ],
}


def run_case(name: str, shape: dict, r_min: float, r_max: float, seed: int) -> dict:
    start = time.perf_counter()
    spec = pack(r_min=r_min, r_max=r_max, seed=seed, progress=True, **shape)
    seconds = time.perf_counter() - start
    a = spec.attrs
    return dict(case=name, parameters=a["parameters"], seed=seed, spheres=spec.n_spheres,
                spheres_front=a["n_front"], volume_fraction_front=a["volume_fraction_front"],
                volume_fraction_refill=a["volume_fraction"], coordination=spec.coordination,
                beams=len(spec.beam_pairs), seconds=seconds)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="small sizes (smoke run)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="output directory (default benchmarks/results)")
    args = parser.parse_args(argv)
    rows = [run_case(*case, seed=args.seed) for case in CASES["tiny" if args.tiny else "full"]]
    header = (f"{'case':36s} {'spheres':>8s} {'phi front':>9s} {'phi refill':>10s} "
              f"{'coord':>6s} {'seconds':>8s}")
    print(header)
    for row in rows:
        print(f"{row['case']:36s} {row['spheres']:8d} {row['volume_fraction_front']:9.4f} "
              f"{row['volume_fraction_refill']:10.4f} {row['coordination']:6.2f} "
              f"{row['seconds']:8.1f}")
    info = dict(machine_info(), scipy=scipy.__version__)
    out = write_json("pack-tiny" if args.tiny else "pack", dict(machine=info, cases=rows), args.out)
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
