"""Export a bpmjax bonded specimen to LAMMPS (BPM package): data file, bond coefficients, input script.

SI units throughout (LAMMPS ``units si``).

Stiffness mapping (small strain).  A bpmjax beam of rest length L0, modulus E, Poisson nu and
diameter d = beta L0 (A = pi d^2/4, I = pi d^4/64, J = 2 I, G = E/(2(1+nu))) stores

    U = 1/2 (E A/L0) dL^2 + (2 E I/L0)(th_i^2 + th_i.th_j + th_j^2) + 1/2 (G J/L0) phi^2,

th_k the rotation of end k relative to the chord.  Writing th_i = s - b/2, th_j = s + b/2 (s: the
mean end rotation relative to the chord, i.e. the shear mode; b: the relative rotation of the two
particles, the bending mode) gives 2EI/L0 (3 s^2 + b^2/4) = 1/2 (12 E I/L0^3) (L0 s)^2 + 1/2 (E I/L0) b^2.
LAMMPS ``bond_style bpm/rotational`` (Wang 2009 construction, ``normalize no``) stores
1/2 k_r dr^2 + 1/2 k_s (r gamma)^2 + 1/2 k_b theta^2 + 1/2 k_t psi^2, with gamma the angle between the
chord and the mean orientation of the two particles (r gamma: the shear displacement), theta the
relative bending rotation and psi the relative twist.  Term by term:

    k_r = E A / L0   (N/m)        k_s = 12 E I / L0^3   (N/m)
    k_b = E I / L0   (N m/rad)    k_t = G J / L0        (N m/rad)

which reproduces the Euler-Bernoulli beam (axial, shear/bending coupling, bending, torsion) at small
strain.  ``bond_coeff`` is per bond type, so bonds are binned by rest length (log-uniform bins) and
each type takes the stiffness of its bin's geometric-mean length; :func:`bin_bonds` reports the
largest relative stiffness error this makes (k_r, k_s scale as L0, k_b, k_t as L0^3).
"""
from __future__ import annotations

import numpy as np


# ---------------------------------------------------------------- stiffness mapping
def beam_stiffness(length0, youngs_modulus, poisson, diameter_ratio=1.0 / 6.0) -> dict:
    """LAMMPS bpm/rotational stiffnesses (k_r, k_s in N/m; k_b, k_t in N m/rad) of bpmjax beams."""
    L = np.asarray(length0, np.float64)
    E = float(youngs_modulus)
    G = E / (2.0 * (1.0 + float(poisson)))
    d = float(diameter_ratio) * L
    area = np.pi * d**2 / 4.0
    inertia = np.pi * d**4 / 64.0
    polar = 2.0 * inertia
    return {
        "kr": E * area / L,
        "ks": 12.0 * E * inertia / L**3,
        "kb": E * inertia / L,
        "kt": G * polar / L,
    }


def bin_bonds(length0, n_types: int):
    """Bin rest lengths into ``n_types`` log-uniform bins (only occupied bins become types).

    Returns (type (B,) int 1..T, representative length (T,) m, max relative error of the L0^3
    stiffnesses k_b, k_t, max relative error of the L0 stiffnesses k_r, k_s).
    """
    L = np.asarray(length0, np.float64)
    if len(L) == 0:
        return np.zeros(0, np.int64), np.zeros(0), 0.0, 0.0
    lo, hi = float(L.min()), float(L.max())
    if hi <= lo * (1.0 + 1e-12) or n_types <= 1:
        rep = np.array([np.exp(np.mean(np.log([lo, hi])))])
        t = np.ones(len(L), np.int64)
    else:
        edges = np.exp(np.linspace(np.log(lo), np.log(hi), n_types + 1))
        k = np.clip(np.searchsorted(edges, L, side="right") - 1, 0, n_types - 1)
        used = np.unique(k)
        remap = np.full(n_types, -1, np.int64)
        remap[used] = np.arange(len(used))
        t = remap[k] + 1
        rep = np.sqrt(edges[used] * edges[used + 1])
    ratio = rep[t - 1] / L
    err3 = float(np.max(np.abs(ratio**3 - 1.0)))
    err1 = float(np.max(np.abs(ratio - 1.0)))
    return t.astype(np.int64), rep, err3, err1


def bin_radii(radii, n_types: int):
    """Atom types by radius (log-uniform bins) for per-type damping scales: (type (N,), representative radius (T,))."""
    r = np.asarray(radii, np.float64)
    lo, hi = float(r.min()), float(r.max())
    if hi <= lo * (1.0 + 1e-12) or n_types <= 1:
        return np.ones(len(r), np.int64), np.array([np.sqrt(lo * hi)])
    edges = np.exp(np.linspace(np.log(lo), np.log(hi), n_types + 1))
    k = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, n_types - 1)
    used = np.unique(k)
    remap = np.full(n_types, -1, np.int64)
    remap[used] = np.arange(len(used))
    return (remap[k] + 1).astype(np.int64), np.sqrt(edges[used] * edges[used + 1])


# ---------------------------------------------------------------- data file
def write_data(path, positions, radii, density, pairs, bond_types, atom_types=None, molecule=None,
               n_bond_types=None, n_atom_types=None, margin=None) -> None:
    """A LAMMPS data file for ``atom_style bpm/sphere`` with every bond listed (IDs from 1).

    Atoms line: ``id molecule type diameter density x y z``; Bonds line: ``id type atom1 atom2``.
    ``molecule`` (N,) int tags the end layers (the input script groups by it).
    """
    x = np.asarray(positions, np.float64)
    r = np.asarray(radii, np.float64)
    p = np.asarray(pairs, np.int64).reshape(-1, 2)
    n, b = len(x), len(p)
    at = np.ones(n, np.int64) if atom_types is None else np.asarray(atom_types, np.int64)
    mol = np.zeros(n, np.int64) if molecule is None else np.asarray(molecule, np.int64)
    bt = np.asarray(bond_types, np.int64)
    nat = int(at.max()) if n_atom_types is None else int(n_atom_types)
    nbt = (int(bt.max()) if b else 1) if n_bond_types is None else int(n_bond_types)
    pad = 2.0 * float(r.max()) if margin is None else float(margin)
    lo = x.min(0) - pad
    hi = x.max(0) + pad
    per_atom = np.bincount(p.ravel(), minlength=n) if b else np.zeros(n, np.int64)
    with open(path, "w") as fh:
        fh.write("LAMMPS data file: bonded specimen exported from bpmjax (SI units)\n\n")
        fh.write(f"{n} atoms\n{b} bonds\n{nat} atom types\n{nbt} bond types\n")
        fh.write(f"{int(per_atom.max()) if n else 0} extra bond per atom\n\n")
        for k, name in enumerate("xyz"):
            fh.write(f"{lo[k]:.17g} {hi[k]:.17g} {name}lo {name}hi\n")
        fh.write("\nAtoms # bpm/sphere\n\n")
        for i in range(n):
            fh.write(f"{i + 1} {mol[i]} {at[i]} {2.0 * r[i]:.17g} {float(density):.17g} "
                     f"{x[i, 0]:.17g} {x[i, 1]:.17g} {x[i, 2]:.17g}\n")
        if b:
            fh.write("\nBonds\n\n")
            for k in range(b):
                fh.write(f"{k + 1} {bt[k]} {p[k, 0] + 1} {p[k, 1] + 1}\n")


def read_data(path) -> dict:
    """Parse a data file written by :func:`write_data` back (0-based pairs, radii from diameters)."""
    header, sections, current = {}, {}, None
    with open(path) as fh:
        lines = fh.read().splitlines()[1:]
    for line in lines:
        s = line.split("#")[0].strip()
        if not s:
            continue
        words = s.split()
        if words[0] in ("Atoms", "Bonds", "Velocities", "Masses", "Bond"):
            current = words[0]
            sections[current] = []
            continue
        if current is None:
            if s.endswith("xlo xhi") or s.endswith("ylo yhi") or s.endswith("zlo zhi"):
                header[words[2]] = (float(words[0]), float(words[1]))
            else:
                header[" ".join(words[1:])] = int(words[0])
        else:
            sections[current].append(words)
    atoms = np.array(sections.get("Atoms", []), dtype=np.float64).reshape(-1, 8)
    atoms = atoms[np.argsort(atoms[:, 0])]
    bonds = np.array(sections.get("Bonds", []), dtype=np.int64).reshape(-1, 4)
    bonds = bonds[np.argsort(bonds[:, 0])]
    return {
        "header": header,
        "id": atoms[:, 0].astype(np.int64),
        "molecule": atoms[:, 1].astype(np.int64),
        "atom_type": atoms[:, 2].astype(np.int64),
        "radii": 0.5 * atoms[:, 3],
        "density": atoms[:, 4],
        "positions": atoms[:, 5:8],
        "bond_type": bonds[:, 1],
        "pairs": bonds[:, 2:4] - 1,
    }


def write_bond_coeffs(path, rep_length, youngs_modulus, poisson, diameter_ratio, big=1e30) -> None:
    """``bond_coeff`` lines (one per type): stiffnesses of the type's length, no breakage, no bond damping."""
    k = beam_stiffness(rep_length, youngs_modulus, poisson, diameter_ratio)
    with open(path, "w") as fh:
        for t in range(len(rep_length)):
            fh.write(f"bond_coeff {t + 1} {k['kr'][t]:.12g} {k['ks'][t]:.12g} {k['kt'][t]:.12g} {k['kb'][t]:.12g} "
                     f"{big:g} {big:g} {big:g} {big:g} 0 0 0 0\n")


# ---------------------------------------------------------------- input script
def input_script(*, data_file, coeff_file, dt, n_steps, thermo, speed, contact, skin, comm_cutoff,
                 damping=0.0, type_mass=None, type_inertia=None) -> str:
    """The LAMMPS input: read the specimen, drive end layers (molecule 1 bottom +v, 2 top -v).

    contact: dict(youngs_modulus, poisson, restitution, friction) for ``pair_style granular``
    (Hertz with material E and nu, Mindlin tangential from the same material, restitution damping).
    ``damping`` (1/s): mass-proportional viscous drag c m v (and c I w) on the mobile particles,
    ``fix viscous`` / ``fix viscous/sphere`` with per-type scales from the type's mass / inertia.
    """
    c = contact
    lines = [
        "units si",
        "dimension 3",
        "boundary m m m",
        "atom_style bpm/sphere",
        "newton on off",
        f"comm_modify vel yes cutoff {comm_cutoff:.9g}",
        "special_bonds lj 0.0 1.0 1.0 coul 1.0 1.0 1.0",
        f"read_data {data_file}",
        "bond_style bpm/rotational break no smooth no",  # after read_data: it creates a fix
        f"include {coeff_file}",
        "group bot molecule 1",
        "group top molecule 2",
        "group plat union bot top",
        "group mobile subtract all plat",
        "pair_style granular",
        f"pair_coeff * * hertz/material {c['youngs_modulus']:.9g} {c['restitution']:.9g} {c['poisson']:.9g} "
        f"tangential mindlin NULL 1.0 {c['friction']:.9g} damping coeff_restitution",
        f"neighbor {skin:.9g} bin",
        "neigh_modify every 1 delay 0 check yes",
        "compute ftop top reduce sum fz",
        "compute fbot bot reduce sum fz",
        "variable ztop equal xcm(top,z)",
        "variable zbot equal xcm(bot,z)",
        "fix int mobile nve/bpm/sphere",
        f"fix mvb bot move linear 0.0 0.0 {speed:.9g} units box",
        f"fix mvt top move linear 0.0 0.0 {-speed:.9g} units box",
    ]
    if damping > 0:
        m_ref = float(np.max(type_mass))
        i_ref = float(np.max(type_inertia))
        sc_m = " ".join(f"scale {t + 1} {m / m_ref:.9g}" for t, m in enumerate(type_mass))
        sc_i = " ".join(f"scale {t + 1} {m / i_ref:.9g}" for t, m in enumerate(type_inertia))
        lines.append(f"fix visc mobile viscous {damping * m_ref:.9g} {sc_m}")
        lines.append(f"fix viscr mobile viscous/sphere {damping * i_ref:.9g} {sc_i}")
    lines += [
        f"timestep {dt:.12g}",
        "thermo_style custom step c_ftop c_fbot v_ztop v_zbot",
        "thermo_modify norm no format float %.12g",
        f"thermo {thermo}",
        f"run {n_steps}",
    ]
    return "\n".join(lines) + "\n"


def parse_log(path) -> dict:
    """Thermo columns of the (single) run in a LAMMPS log, keyed by header name, and its loop time."""
    rows, loop, names, reading = [], None, [], False
    with open(path) as fh:
        for line in fh:
            w = line.split()
            if not w:
                continue
            if w[0] == "Step":
                names, reading = w, True
                continue
            if w[0] == "Loop" and w[1] == "time":
                reading = False
                loop = {"seconds": float(w[3]), "procs": int(w[5]), "steps": int(w[8]), "atoms": int(w[11])}
                continue
            if reading:
                try:
                    rows.append([float(v) for v in w[: len(names)]])
                except ValueError:
                    reading = False
    a = np.array(rows).reshape(-1, max(len(names), 1))
    out = {name: a[:, k] for k, name in enumerate(names)}
    out["step"] = out.pop("Step", np.zeros(0)).astype(np.int64)
    out["loop"] = loop
    return out
