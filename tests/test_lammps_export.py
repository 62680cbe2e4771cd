"""The LAMMPS export of the side-by-side benchmark (benchmarks/lammps_export.py, bench_lammps.py).

Checks: the data file round-trips (counts, positions, radii, bonds); the stiffness mapping agrees with
the closed form and with bpmjax's own beam energy for the four modes of one beam; the bond binning
reports its error honestly; a tiny benchmark run goes through (LAMMPS part skipped when lmp is absent).
"""
import os
import sys

import jax.numpy as jnp
import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(os.path.dirname(HERE), "benchmarks")
sys.path.insert(0, BENCH)
import lammps_export as le  # noqa: E402

LMP = os.path.join(BENCH, ".lammps-venv", "bin", "lmp")
HAVE_LMP = os.path.exists(LMP)


def _block(n=4, spacing=2.4e-3, seed=0):
    from bpmjax.packing.bonding import bond_pairs

    rng = np.random.default_rng(seed)
    g = np.arange(n) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + rng.uniform(-0.05, 0.05, x.shape) * spacing
    r = rng.uniform(1.0e-3, 1.2e-3, len(x))
    return x, r, bond_pairs(x, r, gap_tolerance=0.3)


def test_data_file_round_trip(tmp_path):
    x, r, pairs = _block()
    L0 = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1)
    btype, rep, _, _ = le.bin_bonds(L0, 7)
    atype, _ = le.bin_radii(r, 3)
    mol = np.zeros(len(x), np.int64)
    mol[:5] = 1
    path = tmp_path / "s.data"
    le.write_data(path, x, r, 2650.0, pairs, btype, atom_types=atype, molecule=mol, n_bond_types=len(rep))
    d = le.read_data(path)
    assert d["header"]["atoms"] == len(x) and d["header"]["bonds"] == len(pairs)
    assert d["header"]["bond types"] == len(rep) and d["header"]["atom types"] == atype.max()
    assert d["header"]["extra bond per atom"] == np.bincount(pairs.ravel()).max()
    np.testing.assert_array_equal(d["id"], np.arange(1, len(x) + 1))
    np.testing.assert_allclose(d["positions"], x, rtol=1e-15, atol=0)
    np.testing.assert_allclose(d["radii"], r, rtol=1e-15)
    np.testing.assert_array_equal(d["pairs"], pairs)
    np.testing.assert_array_equal(d["bond_type"], btype)
    np.testing.assert_array_equal(d["molecule"], mol)
    np.testing.assert_array_equal(d["atom_type"], atype)
    assert np.all(d["density"] == 2650.0)
    lo = np.array([d["header"][k][0] for k in ("xlo", "ylo", "zlo")])
    hi = np.array([d["header"][k][1] for k in ("xlo", "ylo", "zlo")])
    assert np.all(x > lo) and np.all(x < hi)


def test_stiffness_closed_form_one_beam():
    L, E, nu, beta = 2.4e-3, 1.0e10, 0.25, 1.0 / 6.0
    d = beta * L
    A, I = np.pi * d**2 / 4, np.pi * d**4 / 64
    G = E / (2 * (1 + nu))
    k = le.beam_stiffness([L], E, nu, beta)
    np.testing.assert_allclose(k["kr"], E * A / L, rtol=1e-14)
    np.testing.assert_allclose(k["ks"], 12 * E * I / L**3, rtol=1e-14)
    np.testing.assert_allclose(k["kb"], E * I / L, rtol=1e-14)
    np.testing.assert_allclose(k["kt"], G * 2 * I / L, rtol=1e-14)


def test_stiffness_matches_bpmjax_beam_energy():
    """Each LAMMPS term 1/2 k q^2 equals bpmjax's beam energy for the matching small deformation."""
    from bpmjax.core import beams
    from bpmjax.core.build import build_model, make_params

    L, E, nu, beta = 2.4e-3, 7.3e12, 0.25, 1.0 / 6.0
    x = np.array([[0.0, 0.0, 0.0], [L, 0.0, 0.0]])
    model = build_model(x, np.full(2, 1.2e-3), [[0, 1]], breakage="off")
    params = make_params(model.spec, beam_youngs_modulus=E, beam_poisson=nu, diameter_ratio=beta)
    k = {key: float(v[0]) for key, v in le.beam_stiffness([L], E, nu, beta).items()}

    def quat(rv):
        a = np.linalg.norm(rv)
        return np.concatenate([[np.cos(a / 2)], np.sin(a / 2) * np.asarray(rv) / a]) if a else np.array([1.0, 0, 0, 0])

    def energy(dx, rot_i, rot_j):
        pos = jnp.asarray(x + np.array([[0, 0, 0], dx]))
        q = jnp.asarray([quat(rot_i), quat(rot_j)])
        sec = beams.section(params, model.topology)
        return float(beams.energies(sec, model.topology, beams.kinematics(model.topology, pos, q))[0])

    h, b = 1e-7, 1e-5
    cases = {
        "kr": (energy([h, 0, 0], [0, 0, 0], [0, 0, 0]), h),  # axial stretch dL
        "ks": (energy([0, h, 0], [0, 0, 0], [0, 0, 0]), h),  # lateral offset: shear displacement r gamma
        "kb": (energy([0, 0, 0], [0, 0, -b / 2], [0, 0, b / 2]), b),  # relative bending rotation, no shear mode
        "kt": (energy([0, 0, 0], [0, 0, 0], [b, 0, 0]), b),  # relative twist
    }
    for key, (u, q) in cases.items():
        assert u == pytest.approx(0.5 * k[key] * q**2, rel=1e-4), key


def test_bond_binning_error_is_the_worst_case():
    L = np.random.default_rng(1).uniform(2.0e-3, 3.2e-3, 5000)
    t, rep, err3, err1 = le.bin_bonds(L, 50)
    assert t.min() == 1 and t.max() == len(rep) <= 50
    ratio = rep[t - 1] / L
    assert err3 == pytest.approx(np.max(np.abs(ratio**3 - 1)))
    assert err1 == pytest.approx(np.max(np.abs(ratio - 1)))
    # log-uniform bins: the half width of a bin bounds the L0 error
    assert err1 <= np.exp(0.5 * np.log(3.2 / 2.0) / 50) - 1 + 1e-12


def test_parse_log(tmp_path):
    log = tmp_path / "log.lammps"
    log.write_text("LAMMPS (22 Jul 2025)\n  Step   c_ftop   c_fbot   v_ztop   v_zbot\n"
                   "   0   0   0   1.0   0.0\n  10   2.5   -2.5   0.99   0.01\n"
                   "Loop time of 0.5 on 2 procs for 10 steps with 100 atoms\n")
    d = le.parse_log(log)
    np.testing.assert_array_equal(d["step"], [0, 10])
    np.testing.assert_array_equal(d["c_ftop"], [0, 2.5])
    assert d["loop"] == {"seconds": 0.5, "procs": 2, "steps": 10, "atoms": 100}


@pytest.mark.skipif(not HAVE_LMP, reason="LAMMPS not installed (benchmarks/.lammps-venv)")
def test_single_bond_lammps_matches_bpmjax(tmp_path):
    import bench_lammps

    res = bench_lammps.single_bond_check(LMP, str(tmp_path), bench_lammps.material())
    for name, case in res.items():
        assert case["max_rel_diff"] < 1e-5, (name, case)


@pytest.mark.slow  # 43 s (a benchmark smoke run: bpmjax side only when LAMMPS is absent); benchmarks/validation.py runs it
def test_tiny_benchmark_runs(tmp_path):
    """The --tiny smoke run, cut to one precision and given dt; LAMMPS part only if installed."""
    import bench_lammps

    args = ["--tiny", "--out", str(tmp_path), "--precisions", "float64", "--steps", "40", "--chunk", "20",
            "--dt", "5e-8", "--ranks", "1", "--skip-bond-check", "--lammps", LMP if HAVE_LMP else str(tmp_path / "no-lmp")]
    out = bench_lammps.main(args)
    assert os.path.exists(tmp_path / "lammps.json")
    codes = [r["code"] for r in out["rows"]]
    assert "bpmjax float64" in codes
    assert out["settings"]["lammps_skipped"] == (not HAVE_LMP)
    if HAVE_LMP:
        assert "LAMMPS 1 rank" in codes
        e = {r["code"]: r["youngs_modulus_gpa"] for r in out["rows"]}
        assert e["bpmjax float64"] == pytest.approx(e["LAMMPS 1 rank"], rel=0.02)
