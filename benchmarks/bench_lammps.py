"""bpmjax side by side with LAMMPS (BPM package) on the same bonded specimen.

One bonded cylinder (bpmjax seed-expansion packing + ``bond_pairs``) is run in both codes with the
same particles, beams, dt, steps and loading: the end layers of particles (centres within
``--layer`` x mean radius of each end) are driven towards each other at ``--speed`` m/s each, with
their rotations held; the rest moves freely.  LAMMPS gets the specimen through a data file
(``atom_style bpm/sphere``, every bond listed) and ``bond_style bpm/rotational`` with per-type
stiffnesses mapped from the bpmjax beams (``lammps_export.py``: k_r = EA/L0, k_s = 12EI/L0^3,
k_b = EI/L0, k_t = GJ/L0; bonds binned by rest length into ``--bond-types`` types); contacts are
``pair_style granular`` Hertz/Mindlin (bpmjax: its Hertz-Mindlin pair list).  Breakage is off in
both (bpmjax ``breakage="off"``, LAMMPS ``break no`` and thresholds 1e30): this is the elastic,
cross-code verification.  Damping: mass-proportional viscous drag ``--damping`` (1/s) on the free
particles in both (bpmjax ``damping_viscous``; LAMMPS ``fix viscous`` + ``fix viscous/sphere`` with
per-atom-type scales, atom types = radius bins).

Measured: wall time (median of ``--repeats``, min-max) and us per particle-step of LAMMPS on 1 and 2
MPI ranks (``Loop time``, setup excluded) and of bpmjax in float32 and float64 (XLA on all cores;
compile time excluded, reported separately); the ratio bpmjax/LAMMPS; the elastic modulus of each
code, the slope of stress = (F_top - F_bottom)/(2 A0) against strain = 2 v t / H0 over the window
``--window`` of the run (chosen by step).  A single-bond check (shear, bending, twist, axial) compares the
two codes' force/torque on one bond.  Run:

    python benchmarks/bench_lammps.py                   # ~10,000 spheres, 600 steps (~12 min at load ~10 on 2 cores)
    python benchmarks/bench_lammps.py --tiny --out /tmp/lmp   # smoke run; works without LAMMPS

LAMMPS lives in its own environment (never a bpmjax dependency):

    python3 -m venv benchmarks/.lammps-venv && benchmarks/.lammps-venv/bin/pip install "lammps[mpi]"
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import lammps_export as le  # noqa: E402
from _machine import machine_info, step_costs  # noqa: E402

DEFAULT_LMP = os.path.join(HERE, ".lammps-venv", "bin", "lmp")
INSTALL_HINT = ('python3 -m venv benchmarks/.lammps-venv && benchmarks/.lammps-venv/bin/pip install "lammps[mpi]"')


# ---------------------------------------------------------------- specimen and settings
def make_specimen(diameter, height, r_min, r_max, seed, gap_tolerance):
    from bpmjax.packing.specimen import pack

    return pack("cylinder", diameter=diameter, height=height, r_min=r_min, r_max=r_max, seed=seed,
                refill=False, gap_tolerance=gap_tolerance)


def material():
    """Beam, contact and damping numbers: the UCS scene's defaults (bpmjax.ucs), breakage off."""
    from bpmjax.scenes.ucs import contact_modulus, load_config

    cfg = load_config()
    b, c = cfg["beams"], cfg["contacts"]
    return {
        "beam_youngs_modulus": float(b["youngs_modulus"]),
        "beam_poisson": float(b["poisson"]),
        "diameter_ratio": float(b["diameter_ratio"]),
        "density": 2650.0,
        "contact": {"youngs_modulus": contact_modulus(cfg), "poisson": float(c["poisson"]),
                    "restitution": float(c["restitution"]), "friction": float(c["friction"])},
        "contact_max_speed": float(c["max_speed"]),
        "contact_steps_per_contact": float(c["steps_per_contact"]),
    }


def geometry(x, r, layer):
    """End layers, initial height and area (the UCS scene's definitions)."""
    z = x[:, 2]
    z_bot, z_top = float(np.min(z - r)), float(np.max(z + r))
    h = layer * float(np.mean(r))
    bot = np.nonzero(z < z.min() + h)[0]
    top = np.nonzero(z > z.max() - h)[0]
    center = 0.5 * (x[:, :2].min(0) + x[:, :2].max(0))
    rho = np.linalg.norm(x[:, :2] - center, axis=1)
    diameter = 2.0 * float(np.max(rho + r))
    return bot, top, z_top - z_bot, np.pi * diameter**2 / 4.0, diameter


def build_bpmjax(x, r, pairs, bot, top, mat, speed, damping, precision, dt=None):
    import jax.numpy as jnp

    from bpmjax.core import engine
    from bpmjax.core.build import Group, build_model, make_params
    from bpmjax.contacts.stage import make_contact_params

    groups = [Group("bottom", bot, velocity=[0.0, 0.0, speed], angular_velocity=[0.0, 0.0, 0.0]),
              Group("top", top, velocity=[0.0, 0.0, -speed], angular_velocity=[0.0, 0.0, 0.0])]
    model = build_model(x, r, pairs, groups=groups, breakage="off", precision=precision, contacts=True,
                        viscous_damping=damping > 0, max_speed=mat["contact_max_speed"],
                        steps_per_contact=mat["contact_steps_per_contact"])
    c = mat["contact"]
    params = make_params(model.spec, groups, beam_youngs_modulus=mat["beam_youngs_modulus"],
                         beam_poisson=mat["beam_poisson"], diameter_ratio=mat["diameter_ratio"],
                         density=mat["density"], damping_viscous=damping, dt=1.0 if dt is None else dt,
                         contact=make_contact_params(model.spec, c["youngs_modulus"], c["poisson"],
                                                     c["restitution"], c["friction"]))
    state = engine.init(model, params, x)
    if dt is None:
        from bpmjax.core.timestep import critical_time_step

        crit = critical_time_step(model, params, state)
        return model, params, state, crit
    return model, params._replace(dt=jnp.asarray(dt, model.spec.dtype)), state, None


def run_bpmjax(model, params, state0, n_steps, chunk):
    """Timed run of n_steps from state0 (compiled beforehand): (seconds, per-step F_z of the 2 groups, error)."""
    import jax

    from bpmjax.core import engine

    s = state0
    forces, zs = [], []
    t0 = time.perf_counter()
    for _ in range(n_steps // chunk):
        s, meas = engine.advance(model, params, s, chunk)
        forces.append(meas.group_force[:, :, 2])
        zs.append(meas.group_position[:, :, 2])
    jax.block_until_ready(s.position)
    wall = time.perf_counter() - t0
    f = np.concatenate([np.asarray(a, np.float64) for a in forces])
    z = np.concatenate([np.asarray(a, np.float64) for a in zs])
    return wall, f, z, int(s.error)


def compile_bpmjax(model, params, state0, chunk):
    """Seconds of the first chunk minus one steady chunk (= compile time)."""
    import jax

    from bpmjax.core import engine

    t0 = time.perf_counter()
    s, _ = engine.advance(model, params, state0, chunk)
    jax.block_until_ready(s.position)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    s, _ = engine.advance(model, params, state0, chunk)
    jax.block_until_ready(s.position)
    return first - (time.perf_counter() - t0)


# ---------------------------------------------------------------- LAMMPS
def run_lammps(lmp, workdir, ranks, input_name="in.bpm", log_name=None):
    log_name = log_name or f"log.np{ranks}"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    mpiexec = os.path.join(os.path.dirname(lmp), "mpiexec")
    if not os.path.exists(mpiexec):
        mpiexec = shutil.which("mpiexec") or "mpiexec"
    cmd = [mpiexec, "-np", str(ranks), lmp, "-in", input_name, "-log", log_name, "-screen", "none"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True)
    total = time.perf_counter() - t0
    if p.returncode != 0:
        tail = ""
        if os.path.exists(os.path.join(workdir, log_name)):
            tail = "".join(open(os.path.join(workdir, log_name)).readlines()[-8:])
        raise RuntimeError(f"LAMMPS failed ({' '.join(cmd)}, rc {p.returncode}):\n{p.stderr[-2000:]}\n{tail}")
    out = le.parse_log(os.path.join(workdir, log_name))
    out["process_seconds"] = total
    return out


SINGLE_BOND_CASES = {  # name: (LAMMPS command on atom 2, displacement of atom 2 (m), rotation vector of atom 2 (rad))
    "axial": ("displace_atoms two move 1e-6 0 0 units box", [1e-6, 0, 0], [0, 0, 0]),
    "shear": ("displace_atoms two move 0 1e-6 0 units box", [0, 1e-6, 0], [0, 0, 0]),
    "bend": ("set atom 2 quat 0 0 1 0.01", [0, 0, 0], [0, 0, np.deg2rad(0.01)]),
    "twist": ("set atom 2 quat 1 0 0 0.01", [0, 0, 0], [np.deg2rad(0.01), 0, 0]),
}


def single_bond_check(lmp, workdir, mat, length=2.4e-3, radius=1.2e-3):
    """Force and torque on one bond, LAMMPS vs bpmjax, for four small deformations (max relative difference)."""
    import jax.numpy as jnp

    from bpmjax.core import beams
    from bpmjax.core.build import build_model, make_params

    os.makedirs(workdir, exist_ok=True)
    x = np.array([[0.0, 0.0, 0.0], [length, 0.0, 0.0]])
    r = np.full(2, radius)
    E, nu, beta = mat["beam_youngs_modulus"], mat["beam_poisson"], mat["diameter_ratio"]
    le.write_data(os.path.join(workdir, "bond.data"), x, r, mat["density"], [[0, 1]], [1], margin=5 * radius)
    le.write_bond_coeffs(os.path.join(workdir, "bond.coeff"), [length], E, nu, beta)
    model = build_model(x, r, [[0, 1]], breakage="off", precision="float64")
    params = make_params(model.spec, beam_youngs_modulus=E, beam_poisson=nu, diameter_ratio=beta)
    out = {}
    for name, (cmd, dx, rv) in SINGLE_BOND_CASES.items():
        text = "\n".join([
            "units si", "atom_style bpm/sphere", "boundary f f f", "newton on off", "comm_modify vel yes",
            "special_bonds lj 0.0 1.0 1.0 coul 1.0 1.0 1.0", "read_data bond.data",
            "bond_style bpm/rotational break no smooth no", "include bond.coeff", "pair_style zero 0.01",
            "pair_coeff * *", "group two id 2", "timestep 1e-12", "run 0", cmd, "run 0",
            f"write_dump all custom bond_{name}.txt id fx fy fz tqx tqy tqz modify sort id format float %.12g", ""])
        with open(os.path.join(workdir, f"in.bond_{name}"), "w") as fh:
            fh.write(text)
        run_lammps(lmp, workdir, 1, f"in.bond_{name}", f"log.bond_{name}")
        rows = np.loadtxt(os.path.join(workdir, f"bond_{name}.txt"), skiprows=9)
        lmp_ft = rows[:, 1:7]
        ang = float(np.linalg.norm(rv))
        axis = np.asarray(rv) / ang if ang > 0 else np.array([1.0, 0, 0])
        q2 = np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis])
        q = jnp.asarray([[1.0, 0, 0, 0], q2])
        f, t, _, _ = beams.loads(model.spec, params, model.topology, jnp.asarray(x + np.array([[0, 0, 0], dx])), q,
                                 jnp.zeros(1))
        bj_ft = np.concatenate([np.asarray(f), np.asarray(t)], axis=1)
        # forces against max(|F|, |T|/L), torques against max(|T|, |F| L): a load that is zero
        # in one code (round-off) is judged on the case's own scale
        f_max, t_max = np.abs(bj_ft[:, :3]).max(), np.abs(bj_ft[:, 3:]).max()
        scale_f, scale_t = max(f_max, t_max / length), max(t_max, f_max * length)
        rel = max(np.abs(lmp_ft[:, :3] - bj_ft[:, :3]).max() / scale_f, np.abs(lmp_ft[:, 3:] - bj_ft[:, 3:]).max() / scale_t)
        out[name] = {"lammps": lmp_ft.tolist(), "bpmjax": bj_ft.tolist(), "max_rel_diff": float(rel)}
    return out


# ---------------------------------------------------------------- analysis
def modulus(step, strain, stress, window, n_steps):
    """Least-squares slope (Pa) of stress on strain over the samples with step in window x n_steps.

    The window is chosen by step, not by strain, so that both codes fit exactly the same samples
    (a strain threshold let round-off move the sample at the window's edge in or out: measured,
    one sample of the oscillating dynamic curve moved the slope by 0.5 %).
    """
    step = np.asarray(step)
    sel = (step >= window[0] * n_steps - 0.5) & (step <= window[1] * n_steps + 0.5)
    a, b = np.polyfit(strain[sel], stress[sel], 1)
    return float(a)


def stats(seconds, n_particles, n_steps, n_beams):
    s = np.asarray(seconds, np.float64)
    return {"wall_seconds_median": float(np.median(s)), "wall_seconds_min": float(s.min()),
            "wall_seconds_max": float(s.max()), **step_costs(s, n_steps, n_particles, n_beams),
            "wall_seconds_all": s.tolist()}


def plot(path, curves, rows, settings):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, (eps, sig, E) in curves.items():
        ax[0].plot(eps * 100, sig / 1e6, lw=1.0, label=f"{name}: E = {E / 1e9:.2f} GPa")
    w = settings["window"]
    ax[0].axvspan(w[0] * settings["final_strain"] * 100, w[1] * settings["final_strain"] * 100, color="0.9", zorder=0,
                  label="fit window")
    ax[0].set_xlabel("axial strain (%)")
    ax[0].set_ylabel("end-layer stress (MPa)")
    ax[0].legend(fontsize=8)
    ax[0].set_title(f"{settings['particles']} spheres, {settings['beams']} bonds, {settings['steps']} steps")
    names = [r["code"] for r in rows]
    med = [r["us_per_particle_step_median"] for r in rows]
    lo = [r["us_per_particle_step_median"] - r["us_per_particle_step_min"] for r in rows]
    hi = [r["us_per_particle_step_max"] - r["us_per_particle_step_median"] for r in rows]
    ax[1].bar(range(len(rows)), med, yerr=[lo, hi], color=["C0" if "LAMMPS" in n else "C1" for n in names], capsize=4)
    ax[1].set_xticks(range(len(rows)))
    ax[1].set_xticklabels(names, rotation=15, fontsize=8)
    ax[1].set_ylabel("us per particle-step (median, min-max)")
    ax[1].set_title(f"same machine, load avg {settings['load_avg_start']:.1f}-{settings['load_avg_end']:.1f}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lammps", default=DEFAULT_LMP, help="path to the lmp executable (default: %(default)s)")
    ap.add_argument("--tiny", action="store_true", help="smoke run: a few hundred spheres, few steps")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="directory for lammps.json / lammps.png")
    ap.add_argument("--workdir", default=None, help="LAMMPS files (data, input, logs); default: a fresh temporary directory")
    ap.add_argument("--diameter", type=float, default=None, help="cylinder diameter, m (0.043; tiny 0.012)")
    ap.add_argument("--height", type=float, default=None, help="cylinder height, m (0.086; tiny 0.024)")
    ap.add_argument("--r-min", type=float, default=1.0e-3)
    ap.add_argument("--r-max", type=float, default=1.4e-3)
    ap.add_argument("--gap-tolerance", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=None, help="steps per run (600; tiny 200)")
    ap.add_argument("--chunk", type=int, default=None, help="bpmjax steps per jitted chunk (100; tiny 50)")
    ap.add_argument("--thermo", type=int, default=None, help="output interval of both curves, steps (20; tiny 10)")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats of every code (3; tiny 1)")
    ap.add_argument("--ranks", default="1,2", help="LAMMPS MPI rank counts")
    ap.add_argument("--speed", type=float, default=0.25, help="end-layer speed, m/s (each end)")
    ap.add_argument("--layer", type=float, default=2.5, help="end-layer thickness / mean radius")
    ap.add_argument("--damping", type=float, default=8.0e4, help="viscous damping, 1/s (UCS default)")
    ap.add_argument("--dt-safety", type=float, default=0.5)
    ap.add_argument("--bond-types", type=int, default=100)
    ap.add_argument("--atom-types", type=int, default=40, help="radius bins (damping scales)")
    ap.add_argument("--window", type=float, nargs=2, default=[0.5, 1.0], help="fit window, fractions of the run (by step)")
    ap.add_argument("--skip-bond-check", action="store_true", help="skip the single-bond LAMMPS/bpmjax check")
    ap.add_argument("--precisions", default="float32,float64", help="bpmjax precisions to run")
    ap.add_argument("--dt", type=float, default=None, help="time step, s (default: dt-safety x the bpmjax critical step)")
    args = ap.parse_args(argv)
    sizes = dict(diameter=(0.043, 0.012), height=(0.086, 0.024), steps=(600, 200), chunk=(100, 50),
                 thermo=(20, 10), repeats=(3, 1))
    for key, (full, tiny) in sizes.items():
        if getattr(args, key) is None:
            setattr(args, key, tiny if args.tiny else full)
    if args.steps % args.chunk:
        ap.error(f"--steps ({args.steps}) must be a multiple of --chunk ({args.chunk})")
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 rows need it; float32 models stay float32
    os.makedirs(args.out, exist_ok=True)
    workdir = args.workdir or tempfile.mkdtemp(prefix="bench_lammps_")
    os.makedirs(workdir, exist_ok=True)
    load0 = os.getloadavg()[0]
    t_start = time.perf_counter()

    lmp = args.lammps
    have_lammps = os.path.exists(lmp) and os.access(lmp, os.X_OK)
    if not have_lammps:
        print(f"LAMMPS not found at {lmp}: the LAMMPS side is skipped. Install it with\n    {INSTALL_HINT}")

    mat = material()
    t0 = time.perf_counter()
    spec = make_specimen(args.diameter, args.height, args.r_min, args.r_max, args.seed, args.gap_tolerance)
    x, r, pairs = np.asarray(spec.positions), np.asarray(spec.radii), np.asarray(spec.beam_pairs)
    pack_seconds = time.perf_counter() - t0
    bot, top, height, area, diameter = geometry(x, r, args.layer)
    n, nb = len(x), len(pairs)
    print(f"specimen: {n} spheres, {nb} bonds, D {diameter * 1e3:.2f} mm, H {height * 1e3:.2f} mm "
          f"({len(bot)} + {len(top)} end-layer spheres), packed in {pack_seconds:.1f} s")

    # time step: the bpmjax stability limit of this model (float64), x safety; used by both codes
    if args.dt is None:
        _, _, _, crit = build_bpmjax(x, r, pairs, bot, top, mat, args.speed, args.damping, "float64")
        dt = args.dt_safety * crit["critical"]
    else:
        dt, crit = float(args.dt), {"critical": float("nan")}
    final_strain = 2.0 * args.speed * args.steps * dt / height
    print(f"dt = {dt:.4g} s ({args.dt_safety} x critical {crit['critical']:.4g} s), {args.steps} steps, "
          f"final strain {final_strain * 100:.4f} %")

    # ---------------- export
    length0 = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1)
    btype, rep_len, err3, err1 = le.bin_bonds(length0, args.bond_types)
    atype, rep_r = le.bin_radii(r, args.atom_types if args.damping > 0 else 1)
    type_mass = mat["density"] * 4.0 / 3.0 * np.pi * rep_r**3
    type_inertia = 0.4 * type_mass * rep_r**2
    mass = mat["density"] * 4.0 / 3.0 * np.pi * r**3
    mass_err = float(np.max(np.abs(type_mass[atype - 1] / mass - 1.0)))
    inertia_err = float(np.max(np.abs(type_inertia[atype - 1] / (0.4 * mass * r**2) - 1.0)))
    molecule = np.zeros(n, np.int64)
    molecule[bot], molecule[top] = 1, 2
    data_file = os.path.join(workdir, "specimen.data")
    le.write_data(data_file, x, r, mat["density"], pairs, btype, atom_types=atype, molecule=molecule,
                  n_bond_types=len(rep_len), n_atom_types=len(rep_r))
    le.write_bond_coeffs(os.path.join(workdir, "bonds.coeff"), rep_len, mat["beam_youngs_modulus"],
                         mat["beam_poisson"], mat["diameter_ratio"])
    skin = 0.2 * float(np.mean(r))  # bpmjax's default neighbour skin
    text = le.input_script(data_file="specimen.data", coeff_file="bonds.coeff", dt=dt, n_steps=args.steps,
                           thermo=args.thermo, speed=args.speed, contact=mat["contact"], skin=skin,
                           comm_cutoff=1.5 * float(length0.max()) + skin, damping=args.damping,
                           type_mass=type_mass, type_inertia=type_inertia)
    with open(os.path.join(workdir, "in.bpm"), "w") as fh:
        fh.write(text)
    print(f"exported: {len(rep_len)} bond types (max stiffness error {err3 * 100:.2f} % for k_b, k_t; "
          f"{err1 * 100:.2f} % for k_r, k_s), {len(rep_r)} atom types (damping mass error {mass_err * 100:.2f} %)")

    bond_check = None
    if have_lammps and not args.skip_bond_check:
        bond_check = single_bond_check(lmp, os.path.join(workdir, "single_bond"), mat)
        print("single-bond check, max relative difference LAMMPS vs bpmjax: "
              + ", ".join(f"{k} {v['max_rel_diff']:.1e}" for k, v in bond_check.items()))

    # ---------------- bpmjax models (compiled before timing)
    bj = {}
    for prec in [p.strip() for p in args.precisions.split(",") if p.strip()]:
        model, params, state, _ = build_bpmjax(x, r, pairs, bot, top, mat, args.speed, args.damping, prec, dt=dt)
        comp = compile_bpmjax(model, params, state, args.chunk)
        bj[prec] = {"model": model, "params": params, "state": state, "compile_seconds": comp, "times": []}
        print(f"bpmjax {prec}: compiled in {comp:.1f} s")

    ranks = [int(k) for k in args.ranks.split(",") if k.strip()] if have_lammps else []
    lm = {k: {"times": [], "process": []} for k in ranks}
    # interleaved repeats: the machine's load drifts; each repeat runs every code once
    for rep in range(args.repeats):
        for k in ranks:
            res = run_lammps(lmp, workdir, k)
            lm[k]["times"].append(res["loop"]["seconds"])
            lm[k]["process"].append(res["process_seconds"])
            lm[k]["log"] = res
            print(f"  repeat {rep + 1}: LAMMPS {k} rank(s) {res['loop']['seconds']:.2f} s")
        for prec, d in bj.items():
            wall, f, z, err = run_bpmjax(d["model"], d["params"], d["state"], args.steps, args.chunk)
            if err:
                raise RuntimeError(f"bpmjax {prec} run ended with error code {err}")
            d["times"].append(wall)
            d["forces"], d["z"] = f, z
            print(f"  repeat {rep + 1}: bpmjax {prec} {wall:.2f} s")

    # ---------------- results
    rows, curves = [], {}
    for k in ranks:
        row = {"code": f"LAMMPS {k} rank{'s' if k > 1 else ''}", "ranks": k, "precision": "float64",
               **stats(lm[k]["times"], n, args.steps, nb), "process_seconds_all": lm[k]["process"]}
        log = lm[k]["log"]
        # strain from the end layers' centroids (as bpmjax below), nominal 2 v t / H0 kept for comparison
        eps = ((log["v_ztop"][0] - log["v_ztop"]) - (log["v_zbot"][0] - log["v_zbot"])) / height
        row["end_travel_over_nominal"] = float(eps[-1] / (2.0 * args.speed * log["step"][-1] * dt / height))
        sig = (log["c_ftop"] - log["c_fbot"]) / (2.0 * area)
        row["youngs_modulus_gpa"] = modulus(log["step"], eps, sig, args.window, args.steps) / 1e9
        row["curve"] = {"step": log["step"].tolist(), "strain": eps.tolist(), "stress_pa": sig.tolist()}
        curves[row["code"]] = (eps, sig, row["youngs_modulus_gpa"] * 1e9)
        rows.append(row)
    for prec, d in bj.items():
        row = {"code": f"bpmjax {prec}", "precision": prec, **stats(d["times"], n, args.steps, nb),
               "compile_seconds": d["compile_seconds"]}
        # sampled at the LAMMPS output steps (every --thermo steps), so both fits see the same points
        steps = np.arange(args.thermo, args.steps + 1, args.thermo)
        f = d["forces"][steps - 1]  # (samples, 2): bottom, top; row k is the state after step k + 1
        zc = d["z"][steps - 1]
        z0 = np.array([x[bot, 2].mean(), x[top, 2].mean()])
        # strain from the end layers' centroids: in float32 the prescribed drift x += v dt rounds each
        # increment to the position's grid, so the layers do not travel exactly v t (measured here)
        eps = ((z0[1] - zc[:, 1]) - (z0[0] - zc[:, 0])) / height
        row["end_travel_over_nominal"] = float(eps[-1] / (2.0 * args.speed * steps[-1] * dt / height))
        sig = (f[:, 1] - f[:, 0]) / (2.0 * area)
        row["youngs_modulus_gpa"] = modulus(steps, eps, sig, args.window, args.steps) / 1e9
        row["curve"] = {"step": steps.tolist(), "strain": eps.tolist(), "stress_pa": sig.tolist()}
        curves[row["code"]] = (eps, sig, row["youngs_modulus_gpa"] * 1e9)
        rows.append(row)
    by = {r_["code"]: r_ for r_ in rows}
    ratios, moduli = {}, {}
    for prec in bj:
        for k in ranks:
            name = f"LAMMPS {k} rank{'s' if k > 1 else ''}"
            ratios[f"bpmjax {prec} / {name}"] = (by[f"bpmjax {prec}"]["us_per_particle_step_median"]
                                                 / by[name]["us_per_particle_step_median"])
    if ranks:
        ref = by[f"LAMMPS {ranks[0]} rank{'s' if ranks[0] > 1 else ''}"]
        for prec in bj:
            e_b = by[f"bpmjax {prec}"]["youngs_modulus_gpa"]
            moduli[f"bpmjax {prec} vs {ref['code']}"] = (e_b - ref["youngs_modulus_gpa"]) / ref["youngs_modulus_gpa"]
        # the whole curve: RMS difference of the stress at the LAMMPS output steps
        log = lm[ranks[0]]["log"]
        for prec in bj:
            f = bj[prec]["forces"]
            s_b = (f[log["step"][1:] - 1, 1] - f[log["step"][1:] - 1, 0]) / (2.0 * area)
            s_l = (log["c_ftop"][1:] - log["c_fbot"][1:]) / (2.0 * area)
            moduli[f"stress_curve_rms_diff_over_max bpmjax {prec}"] = float(
                np.sqrt(np.mean((s_b - s_l) ** 2)) / np.max(np.abs(s_l)))

    load1 = os.getloadavg()[0]
    settings = {
        "particles": n, "beams": nb, "steps": args.steps, "dt_s": dt, "critical_dt_s": crit["critical"],
        "dt_safety": args.dt_safety, "speed_m_s_each_end": args.speed, "height_m": height, "diameter_m": diameter,
        "area_m2": area, "final_strain": final_strain, "window": args.window, "end_layer_thickness_m": args.layer * float(np.mean(r)),
        "end_layer_particles": [len(bot), len(top)], "damping_viscous_1_s": args.damping, "repeats": args.repeats,
        "chunk": args.chunk, "thermo": args.thermo, "bond_types": len(rep_len),
        "bond_stiffness_max_rel_error_kb_kt": err3, "bond_stiffness_max_rel_error_kr_ks": err1,
        "atom_types": len(rep_r), "damping_mass_max_rel_error": mass_err, "damping_inertia_max_rel_error": inertia_err,
        "breakage": "off in both (bpmjax breakage='off'; LAMMPS break no, thresholds 1e30, smooth no)",
        "specimen": {"diameter": args.diameter, "height": args.height, "r_min": args.r_min, "r_max": args.r_max,
                     "seed": args.seed, "gap_tolerance": args.gap_tolerance, "refill": False},
        "material": mat, "skin_m": skin, "lammps": lmp if have_lammps else None,
        "lammps_skipped": not have_lammps, "load_avg_start": load0, "load_avg_end": load1,
        "omp_num_threads_lammps": 1, "lammps_workdir": workdir, "lammps_input": text, "tiny": args.tiny, "total_seconds": time.perf_counter() - t_start,
    }
    payload = {"machine": machine_info(), "settings": settings, "rows": rows, "time_ratio": ratios,
               "modulus_rel_diff": moduli, "single_bond_check": bond_check}

    print(f"\n{'code':>18} {'wall s (median [min-max])':>28} {'us/particle-step':>24} {'ns/beam-step':>12} "
          f"{'compile s':>9} {'E GPa':>8}")
    for r_ in rows:
        print(f"{r_['code']:>18} {r_['wall_seconds_median']:>10.2f} [{r_['wall_seconds_min']:.2f}-{r_['wall_seconds_max']:.2f}]"
              f"{'':>5} {r_['us_per_particle_step_median']:>8.3f} [{r_['us_per_particle_step_min']:.3f}-"
              f"{r_['us_per_particle_step_max']:.3f}] {r_['ns_per_beam_step_median']:>12.1f} "
              f"{r_.get('compile_seconds', float('nan')):>9.2f} "
              f"{r_['youngs_modulus_gpa']:>8.3f}")
    for k, v in ratios.items():
        print(f"time ratio {k}: {v:.2f}")
    for k, v in moduli.items():
        print(f"modulus {k}: {v * 100:+.3f} %" if " vs " in k else f"{k}: {v * 100:.4f} %")
    if not have_lammps:
        print("LAMMPS skipped (not installed): only the export and the bpmjax side ran.")
    path = os.path.join(args.out, "lammps.json")
    with open(path, "w") as fh:
        json.dump(payload, fh, indent=2)
    try:
        plot(os.path.join(args.out, "lammps.png"), curves, rows, settings)
    except ImportError:
        pass
    print("written:", path)
    return payload


if __name__ == "__main__":
    main()
