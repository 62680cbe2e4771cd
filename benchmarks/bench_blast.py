"""The blast scene's cost and its speed against error (issue #17).

    python benchmarks/bench_blast.py [--part cost|scaling|error|all] [--tiny] [--steps N] [--sizes ...] [--out DIR]

Three parts, each can run alone (``--part``; default ``all``):

* ``cost`` (``<out>/blast.json``): the default block (``bpmjax.scenes.blast``; ``--tiny``: a 0.2 m block of a few
  hundred spheres), one warm-up call (compilation), then ``--steps`` steps in the run's own calls of
  ``blast.CALL_STEPS`` steps from t = 0 (during the pulse: the costly part, with the contact list rebuilt as the
  crushed zone moves): microseconds per particle-step and per beam-step, steps per second.
* ``scaling`` (``<out>/blast_scaling.json``): the same measurement at several block sizes (``--sizes``: edge lengths
  in m of cubes with the default radii, layers and a borehole scaled with the block, and ``paper``, the ``--paper``
  preset), each size's packing, shares (ray casting), build (critical step by Lanczos, first state) and first
  call (compilation) timed too.  The paper run's time to 0.8 ms and 20 ms is extrapolated from the measured chunk
  at the paper size's own dt (marked as extrapolation; the chunk is from t = 0, the cost may change later).
* ``error`` (``<out>/blast_speed_error.json`` and ``.png``): a reduced block (0.35 m, about 950 spheres) run to
  2 ms at float64 and dt_safety 0.1 (the reference) and at float32 / float64 with dt_safety 0.25, 0.5, 0.8: wall
  time against the error in the broken fraction (absolute, in all and per layer), in x50 and in the fragment count.

Every JSON holds the machine (``_machine.machine_info``) and the load average (1, 5, 15 min) before and after each
part and each row: the machine is shared, and a figure taken at a load above its cores is a busy machine's.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _machine import machine_info, rss_mib, write_json  # noqa: E402

PAPER_SPHERES = 405_672  # the seed paper's blast specimen
ERROR_TIMES = (0.8e-3, 2.0e-3)  # s, the error part's output times
ERROR_VARIANTS = (("float32", 0.25), ("float32", 0.5), ("float32", 0.8),
                  ("float64", 0.25), ("float64", 0.5), ("float64", 0.8))
REFERENCE = ("float64", 0.1)


def beam_kernel() -> str:
    """Which beam-load kernel the step uses: the native CPU kernel (bpmjax.native) or the pure-JAX closed form."""
    try:
        from bpmjax import native
    except ImportError:
        return "pure JAX (no bpmjax.native)"
    try:
        return "native" if native.available() else f"pure JAX ({native.unavailable_reason()})"
    except Exception as e:  # noqa: BLE001 (a report, not a decision)
        return f"unknown ({e})"


def load_avg() -> list:
    """(1, 5, 15 min) load average now."""
    return [round(v, 2) for v in os.getloadavg()]


def cube_config(blast, edge: float, radii=None, precision: str | None = None, dt_safety: float | None = None,
                times=None):
    """A cube of ``edge`` m: the default layers each edge / 3 thick, the default borehole (radius 40 mm) with its
    stemming and charge scaled by edge / 0.6 m; radii (r_min, r_max) m (default the scene's)."""
    s = edge / 0.6
    over = {"specimen": {"size": [edge, edge, edge]},
            "borehole": {"radius": min(0.04, 0.1 * edge), "charge_length": 0.25 * s, "stemming": 0.15 * s}}
    if radii is not None:
        over["specimen"].update(r_min=radii[0], r_max=radii[1])
    sim = {}
    if precision is not None:
        sim["precision"] = precision
    if dt_safety is not None:
        sim["dt_safety"] = dt_safety
    if sim:
        over["simulation"] = sim
    if times is not None:
        over["output"] = {"times": list(times)}
    layers = [dict(layer, thickness=edge / len(blast.DEFAULT_LAYERS)) for layer in blast.DEFAULT_LAYERS]
    return blast.load_config(overrides=over, layers=layers)


def tiny_config(blast, edge: float = 0.2, **kw):
    """The smoke test's block (edge 0.2 m: a few hundred spheres) of two layers."""
    over = {"specimen": {"size": [edge] * 3, "r_min": 0.014, "r_max": 0.019},
            "borehole": {"radius": 0.025, "charge_length": 0.07, "stemming": 0.06}}
    for sec, vals in kw.items():
        over.setdefault(sec, {}).update(vals)
    return blast.load_config(overrides=over, layers=[{"thickness": 0.5 * edge}, {"thickness": 0.5 * edge}])


def time_steps(jax, engine, blast, setup, steps: int) -> dict:
    """One warm-up call (compilation), then ``steps`` steps (whole calls of CALL_STEPS) from t = 0, timed."""
    calls = max(1, steps // blast.CALL_STEPS)
    state = setup.state
    t0 = time.perf_counter()
    state, _ = engine.advance(setup.model, setup.params, state, blast.CALL_STEPS)
    jax.block_until_ready(state.position)
    compile_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(calls):
        state, _ = engine.advance(setup.model, setup.params, state, blast.CALL_STEPS)
    jax.block_until_ready(state.position)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n_steps = calls * blast.CALL_STEPS
    n, b = setup.model.spec.n_particles, setup.model.spec.n_beams
    per_step = wall / n_steps
    return {
        "particles": n, "beams": b, "precision": setup.model.spec.precision, "dt_s": setup.dt,
        "timed_steps": n_steps, "simulated_from_s": blast.CALL_STEPS * setup.dt, "wall_seconds": wall,
        "first_call_seconds_with_compilation": compile_s, "seconds_per_step": per_step,
        "cpu_seconds": cpu, "cpu_us_per_particle_step": cpu / n_steps / n * 1e6,
        "cpu_note": "process CPU time (all threads, up to 2x the wall time when both cores are free): less "
                    "sensitive than the wall time to other jobs on the machine",
        "steps_per_second": 1.0 / per_step,
        "us_per_particle_step": per_step / n * 1e6, "us_per_beam_step": per_step / max(b, 1) * 1e6,
        "contact_capacity": setup.model.spec.contacts.neighbours.capacity,
        "broken_beams_at_end": int((state.damage >= 0.5).sum()),
        "overflowed": bool(int(state.error) != 0),
        "rss_mib_after": rss_mib(),
    }


# ---------------------------------------------------------------- cost
def part_cost(args, jax, engine, blast) -> dict:
    cfg = tiny_config(blast) if args.tiny else blast.load_config()
    steps = args.steps or (256 if args.tiny else 1024)
    load0 = load_avg()
    t0 = time.perf_counter()
    setup = blast.build_blast(cfg)
    build_s = time.perf_counter() - t0
    row = time_steps(jax, engine, blast, setup, steps)
    row["build_seconds"] = build_s
    per_step = row["seconds_per_step"]
    steps_20ms = 20e-3 / setup.dt
    row["estimated_seconds_to_20ms"] = per_step * steps_20ms
    paper = {
        "particles": PAPER_SPHERES,
        "estimated_seconds_to_0_8ms_extrapolated": per_step / row["particles"] * PAPER_SPHERES * 0.8e-3 / setup.dt,
        "estimated_seconds_to_20ms_extrapolated": per_step / row["particles"] * PAPER_SPHERES * steps_20ms,
        "note": "extrapolated, not measured: the cost per particle-step of this block times the paper's spheres, at "
                "this block's dt; the scaling part (blast_scaling.json) measures larger blocks, and the paper size itself "
                "with --sizes ...,paper",
    }
    payload = {"benchmark": "blast", "tiny": bool(args.tiny), "machine": machine_info(), "beam_kernel": beam_kernel(), "load_before": load0,
               "load_after": load_avg(), "row": row, "paper": paper,
               "units": "seconds s, us microseconds, dt_s s, load averages (1, 5, 15 min)"}
    path = write_json("blast", payload, args.out)
    print(f"cost: {row['particles']} particles, {row['beams']} beams, {row['timed_steps']} steps in "
          f"{row['wall_seconds']:.2f} s: {row['us_per_particle_step']:.3f} us per particle-step, "
          f"{row['us_per_beam_step']:.3f} us per beam-step, {row['steps_per_second']:.1f} steps/s (load {load0} -> "
          f"{payload['load_after']}); wrote {path}")
    return payload


# ---------------------------------------------------------------- scaling
def scaling_exponent(payload: dict) -> None:
    """The least-squares slope of log(time per step) on log(particles) over the rows so far (wall and CPU)."""
    rows = payload["rows"]
    if len(rows) < 2:
        return
    import numpy as np

    n = np.log([r["particles"] for r in rows])
    for key, col in (("time_per_step_exponent", "seconds_per_step"), ("cpu_time_per_step_exponent", "cpu_seconds")):
        t = np.log([r[col] / (r["timed_steps"] if col == "cpu_seconds" else 1) for r in rows])
        payload[key] = float(np.polyfit(n, t, 1)[0])
    payload["exponent_note"] = "least-squares slope of log(time per step) on log(particles) over the rows"


def part_scaling(args, jax, engine, blast) -> dict:
    if args.tiny:
        sizes = ["0.2"]
    else:
        sizes = args.sizes.split(",")
    rows = []
    payload = {"benchmark": "blast_scaling", "tiny": bool(args.tiny), "machine": machine_info(), "beam_kernel": beam_kernel(),
               "load_before": load_avg(), "rows": rows,
               "units": "seconds s, us microseconds, dt_s s, rss MiB, load averages (1, 5, 15 min)"}
    for size in sizes:
        load0 = load_avg()
        if size == "paper":
            cfg = blast.load_config(overrides=blast.PAPER_PRESET, layers=blast.PAPER_LAYERS)
            steps = args.steps or 64
        elif args.tiny:
            cfg = tiny_config(blast, float(size))
            steps = args.steps or 32
        else:
            cfg = cube_config(blast, float(size))
            steps = args.steps or (256 if float(size) <= 0.9 else 128)
        t0 = time.perf_counter()
        spec = blast.load_specimen(cfg)
        pack_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        blast.blast_plan(cfg, spec)  # the shares (ray casting) alone, timed; build_blast does them again
        shares_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        setup = blast.build_blast(cfg, specimen=spec)
        build_s = time.perf_counter() - t0
        row = time_steps(jax, engine, blast, setup, steps)
        row.update(size=size, block_m=cfg["specimen"]["size"], radii_m=[cfg["specimen"]["r_min"], cfg["specimen"]["r_max"]],
                   pack_seconds=pack_s, shares_seconds=shares_s, build_blast_seconds=build_s,
                   build_note="build_blast_seconds: the shares again, the plan's build (the critical step by Lanczos, "
                              "the first state, compiled) and the dashpot matrices",
                   critical_time_step_s=setup.critical_time_step, load_before=load0)
        per_step = row["seconds_per_step"]
        row["extrapolated_seconds_to_0_8ms"] = per_step * 0.8e-3 / setup.dt
        row["extrapolated_seconds_to_20ms"] = per_step * 20e-3 / setup.dt
        row["load_after"] = load_avg()
        rows.append(row)
        del setup, spec
        scaling_exponent(payload)
        payload["load_after"] = load_avg()
        path = write_json("blast_scaling", payload, args.out)  # after every size: a later size may not fit
        print(f"scaling {size}: {row['particles']} particles, {row['beams']} beams: pack {pack_s:.1f} s, shares "
              f"{shares_s:.1f} s, build {build_s:.1f} s, first call {row['first_call_seconds_with_compilation']:.1f} s, "
              f"{row['us_per_particle_step']:.3f} us/particle-step (CPU {row['cpu_us_per_particle_step']:.3f}), "
              f"{row['us_per_beam_step']:.3f} us/beam-step, {row['steps_per_second']:.2f} steps/s, dt {row['dt_s']:.3g} s; "
              f"0.8 ms ~{row['extrapolated_seconds_to_0_8ms']:.0f} s, 20 ms ~{row['extrapolated_seconds_to_20ms']:.0f} s "
              f"(extrapolated); rss {row['rss_mib_after']:.0f} MiB; load {load0} -> {row['load_after']}; wrote {path}",
              flush=True)
    payload["load_after"] = load_avg()
    write_json("blast_scaling", payload, args.out)
    return payload


# ---------------------------------------------------------------- speed against error
def error_metrics(summary: dict) -> dict:
    return {"broken_fraction": summary["broken_fraction"],
            "broken_fraction_per_layer": summary["broken_fraction_per_layer"],
            "fragments_at": [{k: f[k] for k in ("time_ms", "fragments", "fragments_of_2_or_more_particles", "x50_mm",
                                                "rosin_rammler_x50_mm")} for f in summary["fragments_at"]],
            "flyrock_particles": summary["flyrock_particles"]}


def part_error(args, jax, engine, blast) -> dict:
    if args.tiny:
        times = (3e-5, 6e-5)
        make = lambda prec, ds: tiny_config(blast, simulation={"precision": prec, "dt_safety": ds},  # noqa: E731
                                            output={"times": list(times)})
        variants = (("float32", 0.5),)
        reference = ("float32", 0.25)  # the path only (one compiled model): no float64 reference in the smoke run
    else:
        times = ERROR_TIMES
        make = lambda prec, ds: cube_config(blast, args.error_edge, precision=prec, dt_safety=ds, times=times)  # noqa: E731
        variants = ERROR_VARIANTS
        reference = REFERENCE
    spec = blast.load_specimen(make(*reference))
    rows = []
    payload = {"benchmark": "blast_speed_error", "tiny": bool(args.tiny), "machine": machine_info(), "beam_kernel": beam_kernel(),
               "load_before": load_avg(), "times_s": list(times), "reference": {"precision": reference[0],
                                                                               "dt_safety": reference[1]},
               "rows": rows, "units": "wall_seconds s (the run, not the build), dt_s s, x50 mm, broken fractions "
                                      "dimensionless (broken beams / beams), errors: variant - reference"}
    for prec, ds in (reference,) + tuple(variants):
        load0 = load_avg()
        setup = blast.build_blast(make(prec, ds), specimen=spec)
        warm, _ = engine.advance(setup.model, setup.params, setup.state, blast.CALL_STEPS)  # compile outside the timing
        jax.block_until_ready(warm.position)
        res = blast.run_blast(setup, write_h5=False)
        sm = res.summary
        row = {"precision": prec, "dt_safety": ds, "dt_s": setup.dt, "steps": sm["steps"], "wall_seconds": sm["wall_seconds"],
               "particles": sm["particles"], "beams": sm["beams"], **error_metrics(sm), "load_before": load0,
               "load_after": load_avg()}
        rows.append(row)
        print(f"error {prec} dt_safety {ds}: {sm['steps']} steps in {sm['wall_seconds']:.1f} s, broken "
              f"{sm['broken_fraction'] * 100:.3f} %, fragments {sm['fragment_count']}, x50 {sm['x50_mm']:.1f} mm "
              f"(load {load0} -> {row['load_after']})", flush=True)
    ref = rows[0]
    for row in rows:
        row["error_broken_fraction"] = row["broken_fraction"] - ref["broken_fraction"]
        row["error_broken_fraction_per_layer"] = {k: v - ref["broken_fraction_per_layer"][k]
                                                  for k, v in row["broken_fraction_per_layer"].items()}
        row["error_at"] = [{"time_ms": f["time_ms"], "fragments": f["fragments"] - g["fragments"],
                            "x50_relative": f["x50_mm"] / g["x50_mm"] - 1.0,
                            "rosin_rammler_x50_relative": f["rosin_rammler_x50_mm"] / g["rosin_rammler_x50_mm"] - 1.0}
                           for f, g in zip(row["fragments_at"], ref["fragments_at"])]
        row["speedup_vs_reference"] = ref["wall_seconds"] / row["wall_seconds"]
    payload["load_after"] = load_avg()
    path = write_json("blast_speed_error", payload, args.out)
    try:
        plot_error(payload, path[: -len(".json")] + ".png")
    except ImportError:
        print("(matplotlib missing: no plot)")
    for row in rows:
        e = row["error_at"][-1]
        print(f"  {row['precision']} {row['dt_safety']}: {row['wall_seconds']:.1f} s ({row['speedup_vs_reference']:.2f}x), "
              f"d broken {row['error_broken_fraction'] * 100:+.3f} points, d fragments {e['fragments']:+d}, "
              f"d x50 {e['x50_relative'] * 100:+.2f} %")
    print(f"wrote {path}")
    return payload


def plot_error(payload: dict, png: str) -> None:
    from bpmjax.io.plots import save_figure, subplots

    rows = payload["rows"]
    fig, ax = subplots(1, 3, figsize=(13.5, 4.2))
    load = max(max(r["load_before"][0], r["load_after"][0]) for r in rows)
    for row in rows:
        marker = "o" if row["precision"] == "float32" else "s"
        colour = "C0" if row["precision"] == "float32" else "C1"
        if row is rows[0]:
            colour, marker = "k", "*"
        e = row["error_at"][-1]
        label = f"{row['precision']} {row['dt_safety']:g}" + (" (ref.)" if row is rows[0] else "")
        for a, y in zip(ax, (abs(row["error_broken_fraction"]) * 100, abs(e["x50_relative"]) * 100, abs(e["fragments"]))):
            a.scatter(row["wall_seconds"], y, marker=marker, color=colour)
            a.annotate(label, (row["wall_seconds"], y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    t_end = payload["times_s"][-1] * 1e3
    for a, lab in zip(ax, ("|error in broken fraction| (percentage points)", f"|error in x50 at {t_end:g} ms| (%)",
                           f"|error in fragment count at {t_end:g} ms|")):
        a.set_xlabel("wall time of the run (s)")
        a.set_ylabel(lab)
        a.set_xscale("log")
    n = rows[0]["particles"]
    fig.suptitle(f"blast speed against error: {n} spheres to {t_end:g} ms, against float64 dt_safety "
                 f"{payload['reference']['dt_safety']:g}; 2-core CPU, 1-min load up to {load:.1f}"
                 + (" (busy machine)" if load > 2.0 else ""), fontsize=10)
    save_figure(fig, png)
    print("written:", png)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("cost", "scaling", "error", "all"), default="all")
    ap.add_argument("--tiny", action="store_true", help="0.2 m blocks, a few steps (seconds), for the smoke test")
    ap.add_argument("--steps", type=int, default=None,
                    help="timed steps (cost: default 1024, tiny 256; scaling: 256 up to 0.9 m, 128 above, 64 paper)")
    ap.add_argument("--sizes", default="0.6,0.9,1.2,paper",
                    help="scaling: cube edges in m and/or 'paper', comma-separated (default 0.6,0.9,1.2,paper)")
    ap.add_argument("--error-edge", type=float, default=0.35, help="error part: the block's edge (m, default 0.35)")
    ap.add_argument("--out", default=None, help="folder of the JSON files (default benchmarks/results)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from bpmjax.core import engine
    from bpmjax.scenes import blast

    parts = ("cost", "scaling", "error") if args.part == "all" else (args.part,)
    for part in parts:
        {"cost": part_cost, "scaling": part_scaling, "error": part_error}[part](args, jax, engine, blast)
    return 0


if __name__ == "__main__":
    sys.exit(main())
