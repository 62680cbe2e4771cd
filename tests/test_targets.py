"""Calibration-target input: lab-curve CSV, summary TOML, the shipped rock table, curves as targets."""
from __future__ import annotations

import os
import re

import numpy as np
import pytest

from bpmjax.scenes.metrics import ucs_metrics
from calibrate.targets import (
    DEFAULT_TOLERANCE,
    MIN_POINTS,
    ROCKS,
    LabCurve,
    SummaryTargets,
    TargetError,
    common_strain_grid,
    list_rocks,
    read_lab_curve,
    read_targets,
    resample,
    rock_targets,
    summary_from_metrics,
    targets_from_curve,
    targets_from_string,
)
from calibrate.targets import crack_initiation_ratio_of

E0 = 50e3  # MPa (50 GPa)
NU0 = 0.22
EPS_PEAK = 0.004  # peak strain; UCS = E0 * EPS_PEAK = 200 MPa


def synthetic(n_pre: int = 41, n_post: int = 10, lateral: bool = True):
    """Linear with slope E0 up to the peak at EPS_PEAK, then a linear drop to 30 % of the peak."""
    eps_pre = np.linspace(0.0, EPS_PEAK, n_pre)
    sig_pre = E0 * eps_pre
    eps_post = EPS_PEAK + np.linspace(0.0, 0.001, n_post + 1)[1:]
    ucs = E0 * EPS_PEAK
    sig_post = ucs - (eps_post - EPS_PEAK) / 0.001 * 0.7 * ucs
    eps = np.concatenate([eps_pre, eps_post])
    sig = np.concatenate([sig_pre, sig_post])
    lat = -NU0 * eps if lateral else None
    return eps, sig, lat


def write_csv(path, columns: dict, comments=(), header=None, sep=","):
    names = list(columns) if header is None else header
    rows = zip(*[[repr(float(v)) for v in col] for col in columns.values()])
    with open(path, "w") as fh:
        for c in comments:
            fh.write(f"# {c}\n")
        fh.write(sep.join(names) + "\n")
        for r in rows:
            fh.write(sep.join(r) + "\n")
    return str(path)


def good_csv(tmp_path, name="curve.csv", lateral=True):
    eps, sig, lat = synthetic(lateral=lateral)
    cols = {"axial_strain": eps, "axial_stress_MPa": sig}
    if lateral:
        cols["lateral_strain"] = lat
    return write_csv(tmp_path / name, cols, comments=["synthetic curve", "units: fraction, MPa"])


def lines_of(path):
    with open(path) as fh:
        return fh.read().splitlines()


def put_lines(path, lines):
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def raises(path_or_call, *words, line=None):
    """The TargetError of reading a CSV path (or of calling a function); checks file name, line, words."""
    with pytest.raises(TargetError) as e:
        if callable(path_or_call):
            path_or_call()
        else:
            read_lab_curve(path_or_call)
    msg = str(e.value)
    if not callable(path_or_call):
        assert os.path.basename(path_or_call) in msg, msg
    if line is not None:
        assert re.search(rf"\bline {line}\b", msg), msg
    for w in words:
        assert w in msg, msg
    return msg


# ---------------------------------------------------------------------------------------- good curves


def test_good_curve_reads(tmp_path):
    p = good_csv(tmp_path)
    c = read_lab_curve(p)
    eps, sig, lat = synthetic()
    np.testing.assert_array_equal(c.axial_strain, eps)
    np.testing.assert_array_equal(c.axial_stress_mpa, sig)
    np.testing.assert_array_equal(c.lateral_strain, lat)
    assert c.source == p and c.warnings == () and c.reached_peak and len(c) == len(eps)


def test_fraction_and_percent_read_the_same(tmp_path):
    eps, sig, lat = synthetic()
    a = read_lab_curve(write_csv(tmp_path / "f.csv", {"axial_strain": eps, "axial_stress_MPa": sig,
                                                       "lateral_strain": lat}))
    b = read_lab_curve(write_csv(tmp_path / "p.csv", {"axial_strain_percent": 100 * eps, "axial_stress_MPa": sig,
                                                       "lateral_strain_percent": 100 * lat}))
    np.testing.assert_allclose(b.axial_strain, a.axial_strain, rtol=1e-13, atol=0)
    np.testing.assert_allclose(b.lateral_strain, a.lateral_strain, rtol=1e-13, atol=0)
    np.testing.assert_array_equal(b.axial_stress_mpa, a.axial_stress_mpa)


def test_extra_columns_ignored_and_semicolons(tmp_path):
    eps, sig, lat = synthetic()
    # the simulator's curve.csv layout reads as a lab curve
    p = write_csv(tmp_path / "sim.csv", {"axial_strain": eps, "axial_stress_MPa": sig, "lateral_strain": lat,
                                          "stress_top_MPa": sig, "stress_bottom_MPa": sig, "broken_beams": eps * 0})
    np.testing.assert_array_equal(read_lab_curve(p).axial_stress_mpa, sig)
    q = write_csv(tmp_path / "semi.csv", {"axial_strain": eps, "axial_stress_MPa": sig}, sep=";")
    np.testing.assert_array_equal(read_lab_curve(q).axial_strain, eps)
    assert read_lab_curve(q).lateral_strain is None


def test_no_peak_is_a_warning(tmp_path):
    eps, sig, _ = synthetic()
    k = int(np.argmax(sig)) + 1
    p = write_csv(tmp_path / "rising.csv", {"axial_strain": eps[:k], "axial_stress_MPa": sig[:k]})
    c = read_lab_curve(p)
    assert not c.reached_peak
    assert len(c.warnings) == 1 and "still rising" in c.warnings[0] and f"line {k + 1}" in c.warnings[0]


# ---------------------------------------------------------------------------------------- bad curves


def test_missing_file(tmp_path):
    raises(str(tmp_path / "nowhere.csv"), "no such file", "check the path")


def test_empty_file(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text("")
    raises(str(p), "empty", "header", "axial_strain")
    q = tmp_path / "comments.csv"
    q.write_text("# only a comment\n\n")
    raises(str(q), "only comments")


def test_no_header(tmp_path):
    p = good_csv(tmp_path, "nohead.csv")
    put_lines(p, [ln for ln in lines_of(p) if not ln.startswith("axial")])
    raises(p, "no header row", "axial_strain", line=3)


@pytest.mark.parametrize(
    "header, words",
    [
        (["strain", "axial_stress_MPa"], ["no column 'axial_strain'", "rename column 'strain' to 'axial_strain'"]),
        (["Axial_Strain", "axial_stress_MPa"], ["rename column 'Axial_Strain' to 'axial_strain'"]),
        (["axial_strain", "axial_stress"], ["no column 'axial_stress_MPa'", "rename column 'axial_stress'"]),
        (["axial_strain", "stress_MPa"], ["no column 'axial_stress_MPa'", "rename column 'stress_MPa'"]),
        (["axial_strain", "axial_stress_MPa", "lateral_stain"], ["'lateral_stain'", "did you mean 'lateral_strain'"]),
        (["axial_strain", "axial_strain_percent"], ["both 'axial_strain' and 'axial_strain_percent'"]),
        (["axial_strain", "axial_stress_MPa", "axial_stress_MPa"], ["appears twice"]),
    ],
)
def test_bad_columns(tmp_path, header, words):
    eps, sig, lat = synthetic()
    cols = dict(zip(["a", "b", "c"][: len(header)], [eps, sig, lat][: len(header)]))
    p = write_csv(tmp_path / "cols.csv", cols, header=header, comments=["one comment"])
    raises(p, *words, line=2)


def test_non_numeric_cell(tmp_path):
    p = good_csv(tmp_path, "text.csv")
    ls = lines_of(p)
    cells = ls[10].split(",")
    cells[1] = "abc"
    ls[10] = ",".join(cells)
    put_lines(p, ls)
    raises(p, "'abc' is not a number", "axial_stress_MPa", line=11)


def test_decimal_comma_hint(tmp_path):
    p = good_csv(tmp_path, "comma.csv", lateral=False)
    ls = [ln.replace(",", ";") for ln in lines_of(p)]
    ls[6] = "0,0002;10,0"
    put_lines(p, ls)
    raises(p, "decimal point", "axial_strain", line=7)


def test_nan_cell(tmp_path):
    p = good_csv(tmp_path, "nan.csv")
    ls = lines_of(p)
    cells = ls[8].split(",")
    cells[2] = "nan"
    ls[8] = ",".join(cells)
    put_lines(p, ls)
    raises(p, "lateral_strain", "not a finite number", "remove the row", line=9)


def test_empty_cell_and_empty_row(tmp_path):
    p = good_csv(tmp_path, "hole.csv")
    ls = lines_of(p)
    ls[12] = "0.0004,,-0.0001"
    put_lines(p, ls)
    raises(p, "axial_stress_MPa", "empty", line=13)
    ls[12] = ",,"
    put_lines(p, ls)
    raises(p, "empty row", line=13)
    ls[12] = ""
    put_lines(p, ls)
    raises(p, "empty row", line=13)
    # trailing blank lines are harmless
    ok = good_csv(tmp_path, "trailing.csv")
    put_lines(ok, lines_of(ok) + ["", "  "])
    assert len(read_lab_curve(ok)) == len(synthetic()[0])


def test_percent_in_fraction_column(tmp_path):
    eps, sig, lat = synthetic()
    p = write_csv(tmp_path / "pct.csv", {"axial_strain": 100 * eps, "axial_stress_MPa": sig})
    raises(p, "looks like percent", "rename the column axial_strain_percent or divide by 100")
    q = write_csv(tmp_path / "latpct.csv", {"axial_strain": eps, "axial_stress_MPa": sig, "lateral_strain": 100 * lat})
    raises(q, "looks like percent", "lateral_strain_percent or divide by 100")
    r = write_csv(tmp_path / "pctpct.csv", {"axial_strain_percent": 1e4 * eps, "axial_stress_MPa": sig})
    raises(r, "axial_strain_percent", "check the unit")


def test_pa_in_mpa_column(tmp_path):
    eps, sig, _ = synthetic()
    p = write_csv(tmp_path / "pa.csv", {"axial_strain": eps, "axial_stress_MPa": 1e6 * sig})
    raises(p, "looks like Pa", "divide by 1e6")


def test_non_monotonic_strain(tmp_path):
    p = good_csv(tmp_path, "back.csv")
    ls = lines_of(p)
    ls[20], ls[21] = ls[21], ls[20]  # file lines 21 and 22 swapped: line 22 goes backwards
    put_lines(p, ls)
    raises(p, "does not increase", "strain must increase", "line 21", line=22)
    eps, sig, _ = synthetic()
    q = write_csv(tmp_path / "neg.csv", {"axial_strain": -eps, "axial_stress_MPa": sig})
    raises(q, "negate", line=2)


def test_compression_positive(tmp_path):
    eps, sig, lat = synthetic()
    p = write_csv(tmp_path / "tension.csv", {"axial_strain": eps, "axial_stress_MPa": -sig})
    raises(p, "never positive", "compression must be positive")
    q = write_csv(tmp_path / "latsign.csv", {"axial_strain": eps, "axial_stress_MPa": sig, "lateral_strain": -lat})
    raises(q, "lateral_strain", "extension negative", "negate the column")


def test_too_few_points(tmp_path):
    eps, sig, _ = synthetic()
    idx = np.linspace(0, len(eps) - 1, MIN_POINTS - 1).astype(int)
    p = write_csv(tmp_path / "few.csv", {"axial_strain": eps[idx], "axial_stress_MPa": sig[idx]})
    raises(p, f"{MIN_POINTS - 1} data rows", f"at least {MIN_POINTS}")
    q = write_csv(tmp_path / "header_only.csv", {"axial_strain": [], "axial_stress_MPa": []})
    raises(q, "0 data rows")


def test_binary_and_directory(tmp_path):
    p = tmp_path / "book.xlsx"
    p.write_bytes(b"PK\x03\x04rest")
    raises(str(p), "binary", "export")
    raises(str(tmp_path), "directory")


# ---------------------------------------------------------------------------------------- curves as targets


def test_targets_from_synthetic_curve():
    eps, sig, lat = synthetic()
    t = targets_from_curve(LabCurve(eps, sig, lat, "synthetic"))
    assert t.young_gpa == pytest.approx(E0 / 1e3, rel=1e-12)
    assert t.ucs_mpa == pytest.approx(E0 * EPS_PEAK, rel=1e-14)
    assert t.peak_strain == pytest.approx(EPS_PEAK, rel=1e-14)
    assert t.poisson == pytest.approx(NU0, rel=1e-12)
    assert t.young_kind == "tangent" and "ucs_metrics" in t.source
    assert t.tolerance == dict.fromkeys(["young_gpa", "poisson", "ucs_mpa", "peak_strain"], DEFAULT_TOLERANCE)
    s = targets_from_curve(LabCurve(eps, sig, None, "x"), young_kind="secant")
    assert s.poisson is None and s.young_gpa == pytest.approx(E0 / 1e3, rel=1e-12)


def test_targets_from_curve_same_code_as_simulation(tmp_path):
    c = read_lab_curve(good_csv(tmp_path))
    m = ucs_metrics(c.axial_strain, c.axial_stress_mpa, c.lateral_strain)
    t = targets_from_curve(c)
    assert t.values() == pytest.approx(summary_from_metrics(m))
    # a simulated summary equal to the curve's own matches within tolerance
    assert all(t.matched(summary_from_metrics(m)).values())
    off = dict(summary_from_metrics(m), ucs_mpa=1.1 * t.ucs_mpa)
    assert t.relative_errors(off)["ucs_mpa"] == pytest.approx(0.1) and not t.matched(off)["ucs_mpa"]


def test_targets_from_unpeaked_curve():
    eps, sig, lat = synthetic()
    k = int(np.argmax(sig)) + 1
    c = LabCurve(eps[:k], sig[:k], lat[:k], "rising.csv")
    raises(lambda: targets_from_curve(c), "rising.csv", "still rises", "allow_no_peak")
    t = targets_from_curve(c, allow_no_peak=True)
    assert t.ucs_mpa is None and t.peak_strain is None and t.young_gpa == pytest.approx(E0 / 1e3, rel=1e-12)
    assert any("no peak" in w for w in t.warnings)


def test_grid_and_resample():
    eps, sig, lat = synthetic()
    c = LabCurve(eps, sig, lat, "synthetic")
    g = common_strain_grid(c)
    assert len(g) == 50 and g[0] == 0.0 and g[-1] == pytest.approx(min(1.3 * EPS_PEAK, eps[-1]))
    assert common_strain_grid(c, n=20, past_peak=1.1)[-1] == pytest.approx(1.1 * EPS_PEAK)
    r = resample(c, g)
    pre = g <= EPS_PEAK
    np.testing.assert_allclose(r.axial_stress_mpa[pre], E0 * g[pre], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(r.lateral_strain, -NU0 * g, rtol=1e-12, atol=1e-18)
    raises(lambda: resample(c, np.linspace(0, 2 * eps[-1], 5)), "beyond", "outside='nan'")
    n = resample(c, np.linspace(0, 2 * eps[-1], 5), outside="nan")
    assert np.isnan(n.axial_stress_mpa[-1]) and np.isfinite(n.axial_stress_mpa[0])
    raises(lambda: resample(c, [0.002, 0.001]), "increasing")
    raises(lambda: common_strain_grid(c, n=1), "n must be")


# ---------------------------------------------------------------------------------------- rocks

# the values of /work/shared/REFERENCE-DATA.md (name: ucs, ucs±, E, E±, nu, nu±, source)
REFERENCE = {
    "lac_du_bonnet": (200, 22, 69, 5.8, 0.26, 0.04,
                      "Martin & Chandler 1994, IJRMMS 31:643; tabulated in Potyondy & Cundall 2004, IJRMMS 41:1329"),
    "seeberger_sandstone": (52.0, 2.0, 13.8, 0.8, 0.37, 0.06,
                            "Rae et al. 2021 (Univ. Freiburg data, Zenodo 10.5281/zenodo.3987223 family)"),
    "savonnieres_limestone": (17.5, 2.5, 11.5, 2.3, 0.20, None, "Rae et al. 2021"),
}


def test_rock_table_values():
    assert list_rocks() == list(REFERENCE)
    for name, (ucs, ds, e, de, nu, dnu, src) in REFERENCE.items():
        r = ROCKS[name]
        assert (r.ucs_mpa, r.ucs_spread_mpa, r.young_gpa, r.young_spread_gpa, r.poisson, r.poisson_spread) == (
            ucs, ds, e, de, nu, dnu)
        assert r.source == src and r.specimen and r.strain_rate
    assert ROCKS["seeberger_sandstone"].specimens == 3 and ROCKS["savonnieres_limestone"].specimens == 6
    assert "0.25" in " ".join(ROCKS["seeberger_sandstone"].notes)


def _num(s):
    return float(re.sub(r"[^0-9.eE+-]", "", s))


REFERENCE_MD = "/work/shared/REFERENCE-DATA.md"


@pytest.mark.skipif(not os.path.exists(REFERENCE_MD), reason="REFERENCE-DATA.md not available here")
def test_rock_table_matches_reference_markdown():
    rows = {}
    with open(REFERENCE_MD) as fh:
        for ln in fh:
            cells = [c.strip() for c in ln.strip().strip("|").split("|")]
            if len(cells) == 6 and "±" in cells[1]:
                rows[cells[0]] = cells
    key = {"Lac du Bonnet": "lac_du_bonnet", "Seeberger": "seeberger_sandstone", "Savonni": "savonnieres_limestone"}
    assert len(rows) == 3
    for title, cells in rows.items():
        r = ROCKS[next(v for k, v in key.items() if title.startswith(k))]
        ucs, ds = cells[1].split("±")
        e, de = cells[2].split("±")
        assert (r.ucs_mpa, r.ucs_spread_mpa, r.young_gpa, r.young_spread_gpa) == (_num(ucs), _num(ds), _num(e), _num(de))
        if "±" in cells[3]:
            nu, dnu = cells[3].split("±")
            assert (r.poisson, r.poisson_spread) == (_num(nu), _num(dnu))
        else:
            assert r.poisson == _num(cells[3]) and r.poisson_spread is None
        assert r.source == cells[5]
        assert r.strain_rate in cells[4] and cells[4].startswith(r.specimen)


def test_rock_targets():
    t = rock_targets("lac_du_bonnet")
    assert (t.ucs_mpa, t.young_gpa, t.poisson, t.peak_strain) == (200.0, 69.0, 0.26, None)
    assert t.tolerance == dict.fromkeys(["young_gpa", "poisson", "ucs_mpa"], DEFAULT_TOLERANCE)
    assert REFERENCE["lac_du_bonnet"][-1] in t.source and t.spread["ucs_mpa"] == 22.0
    s = rock_targets("savonnieres_limestone", tolerance="spread")
    assert s.tolerance["ucs_mpa"] == pytest.approx(2.5 / 17.5) and s.tolerance["poisson"] == DEFAULT_TOLERANCE
    msg = raises(lambda: rock_targets("lac_du_bonet"), "unknown rock", "did you mean 'lac_du_bonnet'")
    assert all(n in msg for n in list_rocks())


# ---------------------------------------------------------------------------------------- summary TOML


def write(tmp_path, text, name="targets.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_read_targets_example(tmp_path):
    p = write(tmp_path, """
[targets]
young_gpa = { value = 69.0, tolerance = 0.03, weight = 1.0 }
ucs_mpa = 200.0            # plain number: default tolerance 0.03, weight 1
poisson = { value = 0.26, tolerance = 0.1 }
""")
    t = read_targets(p)
    assert (t.young_gpa, t.ucs_mpa, t.poisson, t.peak_strain) == (69.0, 200.0, 0.26, None)
    assert t.tolerance == {"young_gpa": 0.03, "poisson": 0.1, "ucs_mpa": 0.03}
    assert t.weight == {"young_gpa": 1.0, "poisson": 1.0, "ucs_mpa": 1.0}
    assert t.source == p


def test_targets_round_trip(tmp_path):
    for t in (rock_targets("seeberger_sandstone", tolerance="spread"),
              SummaryTargets(young_gpa=12.5, peak_strain=0.0031, weight={"peak_strain": 0.5},
                             tolerance={"young_gpa": 0.05}, source='lab "B7", 2024', young_kind="secant")):
        back = read_targets(write(tmp_path, t.to_toml()))
        assert back == t


@pytest.mark.parametrize(
    "body, words",
    [
        ("[targets]\nucs = 200.0\n", ["[targets] ucs", "unknown metric", "did you mean 'ucs_mpa'"]),
        ("[targets]\nyoung_modulus = 69.0\n", ["young_modulus", "unknown metric", "young_gpa"]),
        ("[targets]\nucs_mpa = -5.0\n", ["ucs_mpa", "must be positive"]),
        ("[targets]\nyoung_gpa = 0\n", ["young_gpa", "must be positive"]),
        ("[targets]\npoisson = 0.6\n", ["poisson", "outside (0, 0.5)"]),
        ("[targets]\npoisson = { value = 0.0 }\n", ["poisson.value", "positive"]),
        ("[targets]\nucs_mpa = \"200\"\n", ["ucs_mpa", "must be a number", "str"]),
        ("[targets]\nucs_mpa = true\n", ["ucs_mpa", "must be a number", "bool"]),
        ("[targets]\nucs_mpa = { value = \"x\" }\n", ["ucs_mpa.value", "must be a number"]),
        ("[targets]\nucs_mpa = { tolerance = 0.1 }\n", ["ucs_mpa", "no 'value'"]),
        ("[targets]\nucs_mpa = { value = 200.0, tol = 0.1 }\n", ["ucs_mpa", "unknown key 'tol'", "tolerance"]),
        ("[targets]\nucs_mpa = { value = 200.0, tolerance = 3 }\n", ["ucs_mpa.tolerance", "relative", "0.03"]),
        ("[targets]\nucs_mpa = { value = 200.0, tolerance = -0.1 }\n", ["ucs_mpa.tolerance", "positive"]),
        ("[targets]\nucs_mpa = { value = 200.0, weight = -1 }\n", ["ucs_mpa.weight", "positive"]),
        ("[targets]\nucs_mpa = { value = 200.0, weight = 0 }\n", ["every weight is zero"]),
        ("[targets]\nyoung_gpa = { value = 69.0, kind = \"chord\" }\n", ["young_gpa.kind", "tangent"]),
        ("[targets]\nucs_mpa = 2e8\n", ["ucs_mpa", "looks like Pa", "1e6"]),
        ("[targets]\nyoung_gpa = 69000.0\n", ["young_gpa", "looks like MPa", "1000"]),
        ("[targets]\npeak_strain = 0.4\n", ["peak_strain", "looks like percent"]),
        ("[targets]\n", ["no metric"]),
        ("ucs_mpa = 200.0\n", ["unknown top-level key", "[targets]"]),
        ("[target]\nucs_mpa = 200.0\n", ["target", "did you mean 'targets'"]),
        ("source = 3\n[targets]\nucs_mpa = 200.0\n", ["source", "string"]),
        ("[targets]\nucs_mpa = = 200\n", ["not valid TOML", "line 2"]),
        ("[targets]\ncrack_initiation_ratio = 1.2\n", ["crack_initiation_ratio", "outside (0, 1]", "sigma_ci / UCS"]),
        ("[targets]\ncrack_initiation_ratio = 0.0\n", ["crack_initiation_ratio", "outside (0, 1]"]),
        ("[targets]\ncrack_initiation_ratio = -0.4\n", ["crack_initiation_ratio", "outside (0, 1]"]),
        ("[targets]\ncrack_initiation_ratio = 45\n", ["crack_initiation_ratio", "outside (0, 1]", "percent", "0.45"]),
        ("[targets]\ncrack_initiation_ratio = { value = 1.5 }\n", ["crack_initiation_ratio.value", "outside (0, 1]"]),
        ("[targets]\ncrack_initiation_ratio = \"0.45\"\n", ["crack_initiation_ratio", "must be a number", "str"]),
        ("[targets]\ncrack_initiation = 0.45\n", ["unknown metric", "did you mean 'crack_initiation_ratio'"]),
        ("[targets]\ncrack_initiation_ratio = { value = 0.45, kind = \"x\" }\n",
         ["crack_initiation_ratio", "unknown key 'kind'"]),
    ],
)
def test_read_targets_errors(tmp_path, body, words):
    p = write(tmp_path, body, name="bad_targets.toml")
    with pytest.raises(TargetError) as e:
        read_targets(p)
    msg = str(e.value)
    assert "bad_targets.toml" in msg, msg
    for w in words:
        assert w in msg, msg


def test_read_targets_missing_file(tmp_path):
    with pytest.raises(TargetError, match="no such file") as e:
        read_targets(str(tmp_path / "none.toml"))
    assert "none.toml" in str(e.value)


def test_summary_targets_checks():
    with pytest.raises(TargetError, match="no target given"):
        SummaryTargets(source="x")
    with pytest.raises(TargetError, match="did you mean 'ucs_mpa'"):
        SummaryTargets(ucs_mpa=100.0, weight={"ucs": 1.0})
    with pytest.raises(TargetError, match="has no value"):
        SummaryTargets(ucs_mpa=100.0, tolerance={"poisson": 0.1})


# ---------------------------------------------------------------------------------------- crack initiation ratio


def test_crack_initiation_ratio_target(tmp_path):
    """sigma_ci / UCS as a target: TOML (number or table), the library, a round trip; (0, 1] accepted, ends included
    at 1; the older positional order of SummaryTargets unchanged (the new field is the last)."""
    p = write(tmp_path, "[targets]\nucs_mpa = 200.0\ncrack_initiation_ratio = { value = 0.45, tolerance = 0.1, "
                        "spread = 0.05 }\n")
    t = read_targets(p)
    assert t.crack_initiation_ratio == 0.45 and t.values() == {"ucs_mpa": 200.0, "crack_initiation_ratio": 0.45}
    assert t.tolerance["crack_initiation_ratio"] == 0.1 and t.weight["crack_initiation_ratio"] == 1.0
    assert t.spread == {"crack_initiation_ratio": 0.05}
    assert read_targets(write(tmp_path, t.to_toml(), name="back.toml")) == t
    assert read_targets(write(tmp_path, "[targets]\ncrack_initiation_ratio = 0.4\n", name="plain.toml")).tolerance == {
        "crack_initiation_ratio": DEFAULT_TOLERANCE}
    assert SummaryTargets(crack_initiation_ratio=1.0).crack_initiation_ratio == 1.0  # sigma_ci at the peak: allowed
    old = SummaryTargets(69.0, 0.26, 200.0)  # positional: young_gpa, poisson, ucs_mpa as before
    assert (old.young_gpa, old.poisson, old.ucs_mpa, old.crack_initiation_ratio) == (69.0, 0.26, 200.0, None)
    for bad in (0.0, -0.1, 1.0 + 1e-9, float("nan")):
        with pytest.raises(TargetError, match="crack_initiation_ratio") as e:
            SummaryTargets(ucs_mpa=200.0, crack_initiation_ratio=bad, source="lab")
        assert "\n" not in str(e.value) and str(e.value).startswith("lab: crack_initiation_ratio")
    with pytest.raises(TargetError, match="has no value"):
        SummaryTargets(ucs_mpa=100.0, tolerance={"crack_initiation_ratio": 0.1})
    # judged on a UCS summary.json, which has crack_initiation_mpa and ucs_mpa, not the ratio itself
    t = SummaryTargets(ucs_mpa=100.0, crack_initiation_ratio=0.4, tolerance={"crack_initiation_ratio": 0.05})
    ucs_summary = {"ucs_mpa": 100.0, "crack_initiation_mpa": 42.0}
    assert t.relative_errors(ucs_summary)["crack_initiation_ratio"] == pytest.approx(42.0 / 100.0 / 0.4 - 1.0)
    assert t.matched(ucs_summary)["crack_initiation_ratio"] and not t.matched({"ucs_mpa": 100.0, "crack_initiation_mpa": 43.0})["crack_initiation_ratio"]
    assert np.isnan(t.relative_errors({"ucs_mpa": 100.0})["crack_initiation_ratio"])
    # a seed ensemble's summary: the mean of the seeds' ratios (0.4 here), not the ratio of their means (0.4067)
    seeds = {"ucs_mpa": 100.0, "crack_initiation_mpa": 122.0 / 3,
             "seed_metrics": {"ucs_mpa": [90.0, 100.0, 110.0], "crack_initiation_mpa": [27.0, 40.0, 55.0]}}
    assert crack_initiation_ratio_of(seeds) == pytest.approx((0.3 + 0.4 + 0.5) / 3, rel=1e-12)
    assert crack_initiation_ratio_of(ucs_summary) == pytest.approx(0.42, rel=1e-12)
    assert np.isnan(crack_initiation_ratio_of({"ucs_mpa": 0.0, "crack_initiation_mpa": 1.0}))


def test_targets_from_a_command_line_string():
    """--targets KEY=VALUE pairs: numbers or inline tables, the same checks and messages as a [targets] table,
    one line each, naming --targets and the key."""
    t = targets_from_string("young_gpa=69, ucs_mpa=200, crack_initiation_ratio=0.45")
    assert t.values() == {"young_gpa": 69.0, "ucs_mpa": 200.0, "crack_initiation_ratio": 0.45}
    assert t.tolerance == dict.fromkeys(t.values(), DEFAULT_TOLERANCE) and "--targets" in t.source
    t = targets_from_string("crack_initiation_ratio = { value = 0.4, tolerance = 0.1 },ucs_mpa=150")
    assert t.crack_initiation_ratio == 0.4 and t.tolerance["crack_initiation_ratio"] == 0.1 and t.ucs_mpa == 150.0
    for text, words in (
        ("crack_initiation_ratio=1.5", ["--targets: crack_initiation_ratio", "outside (0, 1]"]),
        ("crack_initiation_ratio=0", ["--targets: crack_initiation_ratio", "outside (0, 1]"]),
        ("crack_initiation_ratio=45", ["crack_initiation_ratio", "percent", "0.45"]),
        ("crack_initiaton_ratio=0.4", ["unknown metric", "did you mean 'crack_initiation_ratio'"]),
        ("ucs_mpa=200,,", ["not KEY=VALUE pairs", "ucs_mpa=200, crack_initiation_ratio=0.45"]),
        ("ucs_mpa=200}, x={a=1", ["not KEY=VALUE pairs"]),
        ("ucs_mpa=200\ncrack_initiation_ratio=0.4", ["one line"]),
        ("ucs_mpa", ["not KEY=VALUE pairs", "TOML file"]),
    ):
        with pytest.raises(TargetError) as e:
            targets_from_string(text)
        msg = str(e.value)
        assert msg.startswith("--targets") and "\n" not in msg, msg
        for w in words:
            assert w in msg, (text, msg)


def test_the_targets_option_reads_a_string_or_a_file(tmp_path):
    """bpmjax-calibrate fit --targets: KEY=VALUE pairs, or a TOML file (also one whose name holds '='); --help names
    the new key."""
    from calibrate.cli import build_parser, targets_arg

    assert targets_arg("ucs_mpa=200,crack_initiation_ratio=0.45").crack_initiation_ratio == 0.45
    p = write(tmp_path, "[targets]\nucs_mpa = 150.0\ncrack_initiation_ratio = 0.3\n", name="a=b.toml")
    t = targets_arg(p)
    assert (t.ucs_mpa, t.crack_initiation_ratio, t.source) == (150.0, 0.3, p)
    with pytest.raises(TargetError, match="no such file"):
        targets_arg(str(tmp_path / "none.toml"))
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["fit"]
    text = " ".join(sub.format_help().split())
    assert "crack_initiation_ratio" in next(a.help for a in sub._actions if a.dest == "targets")
    assert "crack_initiation_ratio=0.45" in text.replace(" ", "")


def test_the_main_job_fits_the_rocks_direct_tension(monkeypatch, tmp_path):
    """bpmjax-calibrate fit without --targets or --curve (the main job) fits Lac du Bonnet's E, nu, UCS and its direct
    tensile strength (6.9 MPa, from the rock table); a rock without one keeps E, nu, UCS.  The fit itself is stood in
    for (it is the tension stage's, tested in test_calibrate)."""
    import calibrate.fit
    from calibrate.cli import main

    seen = []

    class Stop(Exception):
        pass

    def stand_in(targets, **kw):
        seen.append(targets)
        raise Stop

    monkeypatch.setattr(calibrate.fit, "Fitter", stand_in)
    for args in ([], ["--rock", "seeberger_sandstone"]):
        try:
            main(["fit", "--out", str(tmp_path / f"o{len(seen)}"), *args])
        except Stop:
            pass
    assert [t.direct_tension_mpa for t in seen] == [6.9, None]
    assert (seen[0].young_gpa, seen[0].poisson, seen[0].ucs_mpa, seen[0].bts_mpa) == (69.0, 0.26, 200.0, None)


def test_joint_curves_give_the_means_their_scatter_and_the_mean_curve():
    """Two specimens: the synthetic curve (E 50 GPa, UCS 200 MPa, nu 0.22) and the same at 1.2x the stress with
    nu 0.26: targets are the means (55 GPa, 220 MPa, 0.24, peak strain 0.004), spread their sd over the two (ddof 1:
    |a - b| / sqrt 2), and the mean curve 1.1x the first on the shared strains, its stress sd 0.2 / sqrt 2 x the first."""
    from calibrate.targets import joint_curves

    eps, sig, lat = synthetic()
    a = LabCurve(eps, sig, lat, "a.csv")
    b = LabCurve(eps, 1.2 * sig, -0.26 * eps, "b.csv")
    mean, t = joint_curves([a, b])
    assert t.young_gpa == pytest.approx(1.1 * E0 / 1e3, rel=1e-12)
    assert t.ucs_mpa == pytest.approx(1.1 * E0 * EPS_PEAK, rel=1e-12)
    assert t.poisson == pytest.approx(0.5 * (NU0 + 0.26), rel=1e-12)
    assert t.peak_strain == pytest.approx(EPS_PEAK, rel=1e-12)
    assert t.spread["young_gpa"] == pytest.approx(0.2 * E0 / 1e3 / np.sqrt(2.0), rel=1e-12)
    assert t.spread["ucs_mpa"] == pytest.approx(0.2 * E0 * EPS_PEAK / np.sqrt(2.0), rel=1e-12)
    assert t.spread["poisson"] == pytest.approx((0.26 - NU0) / np.sqrt(2.0), rel=1e-12)
    assert t.spread["peak_strain"] == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_allclose(mean.axial_stress_mpa, 1.1 * np.interp(mean.axial_strain, eps, sig), rtol=1e-12)
    np.testing.assert_allclose(mean.stress_sd_mpa, 0.2 / np.sqrt(2.0) * np.interp(mean.axial_strain, eps, sig), rtol=1e-12)
    np.testing.assert_allclose(mean.lateral_strain, -0.5 * (NU0 + 0.26) * mean.axial_strain, rtol=1e-12, atol=1e-18)
    assert mean.axial_strain[0] == 0.0 and mean.axial_strain[-1] == pytest.approx(eps[-1])
    assert "a.csv" in mean.source and "b.csv" in mean.source
    # without lateral strain on one specimen, nu is no target; one curve alone is not a joint fit
    _, t2 = joint_curves([a, LabCurve(eps, 1.2 * sig, None, "b.csv")])
    assert t2.poisson is None and "poisson" not in t2.spread
    with pytest.raises(TargetError, match="at least two"):
        joint_curves([a])


def test_the_fit_command_takes_several_curves():
    from calibrate.cli import build_parser

    args = build_parser().parse_args(["fit", "--curve", "a.csv", "--curve", "b.csv", "--out", "x"])
    assert args.curve == ["a.csv", "b.csv"]
    assert "jointly" in build_parser()._subparsers._group_actions[0].choices["fit"].format_help()


def test_the_fit_command_reads_the_strain_measure_the_lab_used():
    """--strain-measure replaces the config's [loading] strain_measure (the fit's E, nu, peak strain and curve are read
    on it); without it the config's own (gauge in the shipped one) stays; another word is refused."""
    from calibrate.cli import build_parser, fit_config

    parse = build_parser().parse_args
    assert fit_config(parse(["fit", "--strain-measure", "platen", "--out", "x"]))["loading"]["strain_measure"] == "platen"
    assert fit_config(parse(["fit", "--out", "x"]))["loading"]["strain_measure"] == "gauge"
    with pytest.raises(SystemExit):
        parse(["fit", "--strain-measure", "lvdt", "--out", "x"])


def test_the_lateral_strain_at_the_peak_is_extension_negative():
    """peak_lateral_strain keeps the lab CSV's sign (a bulging specimen's is negative): a positive value, or one that
    looks like percent, is refused with what to change; the post-peak modulus is a positive GPa figure."""
    from calibrate.targets import SummaryTargets, TargetError

    t = SummaryTargets(ucs_mpa=200.0, peak_lateral_strain=-1.2e-3, post_peak_modulus_gpa=80.0)
    assert t.relative_errors({"ucs_mpa": 200.0, "peak_lateral_strain": -1.32e-3, "post_peak_modulus_gpa": 60.0}) == \
        pytest.approx({"ucs_mpa": 0.0, "peak_lateral_strain": 0.1, "post_peak_modulus_gpa": -0.25})
    with pytest.raises(TargetError, match="extension negative.*negate it"):
        SummaryTargets(ucs_mpa=200.0, peak_lateral_strain=1.2e-3)
    with pytest.raises(TargetError, match="percent"):
        SummaryTargets(ucs_mpa=200.0, peak_lateral_strain=-0.5)
    with pytest.raises(TargetError, match="looks like MPa"):
        SummaryTargets(ucs_mpa=200.0, post_peak_modulus_gpa=8e4)
