"""Cost of the contact kernels per particle-step: neighbour update + Hertz-Mindlin pairs.

A random dense packing of N touching spheres (radii 0.9-1.1 mm, relaxed from a
random overlapping start by overlap-removal steps) is built once.  Timed, in
float32 and float64, each as the median of several repeats (spread: min-max):

- ``step``: one jitted call of ``update`` (no rebuild due) + ``contact_forces``,
- ``rebuild``: one jitted ``build`` from scratch.

Run ``python benchmarks/bench_contacts.py`` (N = 10,000) or ``--tiny`` for a
smoke run.  Prints a table and writes JSON with the machine info.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: float64 needs it

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bpmjax.contacts import hertz, neighbours as nb  # noqa: E402

RHO = 2650.0  # kg/m^3
PARAMS = dict(youngs_modulus=50e9, poisson=0.25, restitution=0.5, friction=0.5)


def dense_packing(n: int, seed: int = 0, volume_fraction: float = 0.64, iterations: int = 300):
    """(positions (n, 3) m, radii (n,) m): random start at ``volume_fraction``, overlaps relaxed.

    Each iteration moves every sphere by half its summed harmonic overlap push
    (and keeps it in the box); the result is a disordered packing in which most
    spheres touch several neighbours with overlaps of a few per cent of R.
    """
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.9e-3, 1.1e-3, n)
    side = (np.sum(4.0 / 3.0 * np.pi * radii**3) / volume_fraction) ** (1.0 / 3.0)
    x = rng.uniform(0.0, side, (n, 3))
    skin = 0.2e-3
    spec = nb.allocate(x, radii, skin, capacity_factor=2.0)
    r = jnp.asarray(radii)
    lo, hi = r[:, None], side - r[:, None]

    def push(x, pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        ic, jc = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
        d = x[jc] - x[ic]
        dist = jnp.linalg.norm(d, axis=-1)
        overlap = jnp.where(i < n, jnp.maximum(r[ic] + r[jc] - dist, 0.0), 0.0)
        shift = 0.5 * (overlap / jnp.maximum(dist, 1e-12))[:, None] * d
        move = jax.ops.segment_sum(jnp.concatenate([-shift, shift]), jnp.concatenate([i, j]),
                                   num_segments=n + 1)[:n]
        return jnp.clip(x + 0.5 * move, lo, hi)

    @jax.jit
    def relax(x):
        def body(_, carry):
            nl, x = carry
            nl = nb.update(spec, nl, x, r)
            return nl, push(x, nl.pairs)
        nl, x = jax.lax.fori_loop(0, iterations, body, (nb.build(spec, x, r), x))
        return x, nl.overflow

    x, overflow = relax(jnp.asarray(x))
    if int(overflow):
        raise RuntimeError("packing neighbour list overflowed: " + nb.overflow_message(overflow))
    return np.asarray(x), radii


def timed(fn, args, repeats: int, inner: int):
    """Median and (min, max) seconds of one call over ``repeats`` samples of ``inner`` calls."""
    jax.block_until_ready(fn(*args))  # compile and warm up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            out = fn(*args)
        jax.block_until_ready(out)
        samples.append((time.perf_counter() - start) / inner)
    return statistics.median(samples), min(samples), max(samples)


def bench(positions, radii, dtype, repeats: int, inner: int):
    n = len(radii)
    skin = 0.1 * float(np.mean(radii))
    spec = nb.allocate(positions, radii, skin, capacity_factor=1.5)
    x = jnp.asarray(positions, dtype)
    r = jnp.asarray(radii, dtype)
    mass = jnp.asarray(RHO * 4.0 / 3.0 * np.pi * radii**3, dtype)
    rng = np.random.default_rng(1)
    v = jnp.asarray(rng.normal(scale=0.01, size=(n, 3)), dtype)
    w = jnp.asarray(rng.normal(scale=10.0, size=(n, 3)), dtype)
    params = hertz.ContactParams(**{k: jnp.asarray(p, dtype) for k, p in PARAMS.items()})
    dt = jnp.asarray(1e-7, dtype)

    build = jax.jit(nb.build)
    nl = build(spec, x, r)
    if int(nl.overflow):
        raise RuntimeError(nb.overflow_message(nl.overflow))
    history = jnp.zeros((spec.capacity, 3), dtype)

    @jax.jit
    def step(nl, x, history):
        nl = nb.update(spec, nl, x, r)
        active = nl.pairs[:, 0] < n
        return hertz.contact_forces(nl.pairs, active, x, v, w, r, mass, history, params, dt), nl

    if int(step(nl, x, history)[1].rebuilds):
        raise RuntimeError("the timed step must not rebuild")
    step_t = timed(step, (nl, x, history), repeats, inner)
    build_t = timed(build, (spec, x, r), repeats, inner)
    d = positions[np.minimum(np.asarray(nl.pairs), n - 1)]
    real = np.asarray(nl.pairs)[:, 0] < n
    gap = (np.linalg.norm(d[:, 1] - d[:, 0], axis=-1)
           - radii[np.minimum(np.asarray(nl.pairs), n - 1)].sum(axis=-1))[real]
    return {
        "dtype": np.dtype(dtype).name,
        "n_particles": n,
        "pairs_in_list": int(nl.n_pairs),
        "contacts_per_particle": 2.0 * float(np.sum(gap < 0)) / n,
        "capacity": spec.capacity,
        "cell_capacity": spec.cell_capacity,
        "grid": list(spec.grid),
        "skin_m": skin,
        "step_s": step_t[0], "step_min_s": step_t[1], "step_max_s": step_t[2],
        "rebuild_s": build_t[0], "rebuild_min_s": build_t[1], "rebuild_max_s": build_t[2],
        "step_ns_per_particle": 1e9 * step_t[0] / n,
        "rebuild_ns_per_particle": 1e9 * build_t[0] / n,
    }


def machine_info():
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu_model": cpu,
        "cpu_cores": os.cpu_count(),
        "jax_version": jax.__version__,
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="smoke run: 500 particles, 2 repeats")
    parser.add_argument("--n", type=int, default=10_000, help="particles (default 10000)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory, or a .json path (default benchmarks/results/contacts_kernels[_tiny].json)")
    args = parser.parse_args()
    n, repeats, inner = (500, 2, 2) if args.tiny else (args.n, args.repeats, 5)
    name = "contacts_kernels_tiny.json" if args.tiny else "contacts_kernels.json"
    out = args.out or (Path(__file__).parent / "results" / name)
    if out.suffix != ".json":  # a directory
        out = out / name

    load_start = os.getloadavg()[0]  # other jobs on the machine skew the numbers
    positions, radii = dense_packing(n)
    rows = [bench(positions, radii, dtype, repeats, inner) for dtype in (np.float32, np.float64)]

    print(f"{'dtype':8} {'N':>7} {'pairs':>8} {'Z':>5} {'step ms':>18} {'ns/particle':>11}"
          f" {'rebuild ms':>18} {'ns/particle':>11}")
    def ms(row, key):
        return (f"{1e3 * row[key + '_s']:7.2f} "
                f"[{1e3 * row[key + '_min_s']:.2f}-{1e3 * row[key + '_max_s']:.2f}]")

    for row in rows:
        print(f"{row['dtype']:8} {row['n_particles']:7d} {row['pairs_in_list']:8d}"
              f" {row['contacts_per_particle']:5.2f} {ms(row, 'step'):>18}"
              f" {row['step_ns_per_particle']:11.0f} {ms(row, 'rebuild'):>18}"
              f" {row['rebuild_ns_per_particle']:11.0f}")
    result = {"benchmark": "contacts_kernels", "tiny": args.tiny, "repeats": repeats,
              "calls_per_repeat": inner, "machine": machine_info(),
              "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
              "results": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
