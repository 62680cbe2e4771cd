"""The UCS scene end to end on a small specimen (a few hundred spheres, float32)."""
import warnings
import csv
import json

import numpy as np
import pytest

from bpmjax.packing.specimen import pack, read_specimen
from bpmjax.scenes.ucs import DEFAULT_SPECIMEN, build_ucs, load_config, load_specimen, run_ucs

FAST = {
    "platens": {"speed": 0.4},
    "simulation": {"precision": "float32", "curve_every": 20, "output_every": 2000},
    "loading": {"strain_limit": 0.012, "stop_fraction": 0.6},
}


def merge(*dicts):
    out = {}
    for d in dicts:
        for k, v in d.items():
            out.setdefault(k, {}).update(v)
    return out


@pytest.fixture(scope="module")
def specimen():
    return pack("cylinder", diameter=0.012, height=0.024, r_min=0.8e-3, r_max=1.1e-3, seed=3, gap_tolerance=0.2, refill=False)


def run(specimen, **overrides):
    cfg = load_config(overrides=merge(FAST, overrides))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the fast test loading trips the quasi-static warning by design
        return run_ucs(build_ucs(cfg, specimen=specimen))


@pytest.fixture(scope="module")
def base(specimen):
    return run(specimen)


def test_small_specimen_goes_through_peak_to_softening(specimen, base):
    c, s = base.curve, base.summary
    assert 200 <= specimen.n_spheres <= 600
    k = int(np.argmax(c["axial_stress_MPa"]))
    assert 0 < k < len(c["axial_stress_MPa"]) - 1
    assert s["ucs_mpa"] > 0
    # a drop: the run stopped after the stress fell below 60 % of the peak
    assert c["axial_stress_MPa"][-1] < 0.6 * s["ucs_mpa"] + 1e-9
    # linear start: the first 30 % of the pre-peak curve is a straight line
    pre = c["axial_stress_MPa"][: k + 1] < 0.3 * s["ucs_mpa"]
    x, y = c["axial_strain"][: k + 1][pre], c["axial_stress_MPa"][: k + 1][pre]
    fit = np.polyfit(x, y, 1)
    r2 = 1 - np.sum((y - np.polyval(fit, x)) ** 2) / np.sum((y - y.mean()) ** 2)
    assert r2 > 0.99
    # E within the order of magnitude of the affine estimate (docs/physics.md)
    cfg = base.setup.config
    eb, beta = cfg["beams"]["youngs_modulus"], cfg["beams"]["diameter_ratio"]
    x0 = np.asarray(specimen.positions)
    bp = np.asarray(specimen.beam_pairs)
    L0 = np.linalg.norm(x0[bp[:, 1]] - x0[bp[:, 0]], axis=1)
    kn = np.mean(eb * np.pi * (beta * L0) ** 2 / 4 / L0)
    a = 0.75 * beta**2
    R = float(np.mean(specimen.radii))
    phi = float(np.sum(4 / 3 * np.pi * np.asarray(specimen.radii) ** 3) / (np.pi * 0.006**2 * 0.024))
    e_affine = specimen.coordination * phi * kn * (2 + 3 * a) / (2 * np.pi * R * (4 + a)) / 1e9
    assert e_affine / 10 < s["young_gpa"] < 10 * e_affine, (s["young_gpa"], e_affine)


@pytest.mark.slow  # 30 s; similarity is also checked in the default run (tests/test_calibrate.py, to 1e-9); benchmarks/validation.py runs it
def test_modulus_and_strength_scale_with_beam_modulus(specimen, base):
    # Doubling every stiffness with the loading speed and the viscous damping scaled by sqrt(2)
    # is an exact similarity of the equations of motion (time runs sqrt(2) faster), so the test
    # checks the quasi-static scaling without paying for a slower (more quasi-static) loading.
    cfg = base.setup.config
    eb = cfg["beams"]["youngs_modulus"]
    r2 = np.sqrt(2.0)
    double = run(
        specimen,
        beams={"youngs_modulus": 2 * eb},
        platens={"speed": r2 * cfg["platens"]["speed"]},
        damping={"viscous": r2 * cfg["damping"]["viscous"]},
    )
    assert double.summary["young_gpa"] / base.summary["young_gpa"] == pytest.approx(2.0, rel=0.05)
    assert double.summary["ucs_mpa"] / base.summary["ucs_mpa"] == pytest.approx(2.0, rel=0.10)


@pytest.mark.slow  # 95 s beside another test file (a second UCS run to softening); benchmarks/validation.py runs it
def test_raising_the_strain_threshold_raises_strength(specimen, base):
    cfg = base.setup.config["beams"]
    stronger = run(specimen, beams={"strain_threshold": 1.5 * cfg["strain_threshold"], "angle_threshold": 1.5 * cfg["angle_threshold"]})
    assert stronger.summary["ucs_mpa"] > 1.2 * base.summary["ucs_mpa"]


@pytest.mark.slow  # 232 s on 2 cores (two 6000-step relaxations): benchmarks/validation.py runs it
def test_elastic_modulus_equals_a_static_solve(specimen):
    """No breakage: E from the loading curve equals the slope between two damped relaxations, on the gauge
    (the summary's E) and on the platen travel (its platen_strain_metrics)."""
    import jax.numpy as jnp

    from bpmjax.core import engine
    from bpmjax.scenes.ucs import gauge_strain, platen_stresses

    over = merge(FAST, {"beams": {"breakage": "off"}, "loading": {"strain_limit": 0.003}, "platens": {"speed": 0.1}})
    cfg = load_config(overrides=over)
    setup = build_ucs(cfg, specimen=specimen)
    res = run_ucs(setup)
    e_dyn = res.summary["young_gpa"]
    # static: load to strain e, stop the platen, damp to rest, read the force
    dt = float(setup.params.dt)
    stresses, strains, gauges = [], [], []
    still = setup.params.walls._replace(velocity=setup.params.walls.velocity * 0)
    relax = setup.params._replace(walls=still, damping_viscous=jnp.asarray(4e5, setup.model.spec.dtype))
    s = setup.state
    done = 0
    for e in (0.4 * 0.003, 0.6 * 0.003):
        n = int(round(e * setup.height / (setup.speed * dt))) - done
        s, _ = engine.advance(setup.model, setup.params, s, n)
        done += n
        r, meas = engine.advance(setup.model, relax, s, 6000)
        top, bot = platen_stresses(setup, np.asarray(meas.wall_force[-200:]))
        assert abs(top.mean() - bot.mean()) < 0.01 * top.mean()  # at rest: both platens agree
        stresses.append(0.5 * (top.mean() + bot.mean()))
        strains.append(done * setup.speed * dt / setup.height)
        gauges.append(gauge_strain(setup, np.asarray(r.position, np.float64)))
    e_static = (stresses[1] - stresses[0]) / (gauges[1] - gauges[0]) / 1e9
    assert e_dyn == pytest.approx(e_static, rel=0.02)
    e_platen = (stresses[1] - stresses[0]) / (strains[1] - strains[0]) / 1e9
    assert res.summary["platen_strain_metrics"]["young_gpa"] == pytest.approx(e_platen, rel=0.02)


def _independent_metrics(path, strain="gauge_axial_strain"):
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    col = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    eps, sig = col[strain], col["axial_stress_MPa"]
    k = sig.argmax()
    ucs = sig[k]
    pre_e, pre_s = eps[: k + 1], sig[: k + 1]
    win = (pre_s >= 0.4 * ucs) & (pre_s <= 0.6 * ucs)
    e_t = np.linalg.lstsq(np.stack([pre_e[win], np.ones(win.sum())], 1), pre_s[win], rcond=None)[0][0]
    nu = -np.linalg.lstsq(np.stack([pre_e[win], np.ones(win.sum())], 1), col["lateral_strain"][: k + 1][win], rcond=None)[0][0]
    e50 = np.interp(0.5 * ucs, pre_s[pre_s <= ucs], pre_e[pre_s <= ucs]) if np.all(np.diff(pre_s[: np.argmax(pre_s >= 0.5 * ucs) + 1]) > 0) else None
    return col, {"ucs_mpa": ucs, "peak_strain": eps[k], "young_gpa": e_t / 1e3, "poisson": nu, "e50": e50}


def test_cli_outputs_and_summary_recomputed_from_curve(tmp_path, specimen):
    from bpmjax.cli import main
    from bpmjax.packing.specimen import write_specimen

    spec_path = tmp_path / "spec.h5"
    write_specimen(spec_path, specimen)
    cfg = tmp_path / "ucs.toml"
    cfg.write_text(
        "[platens]\nspeed = 0.4\n[simulation]\nprecision = \"float32\"\noutput_every = 2000\n"
        "[loading]\nstrain_limit = 0.012\nstop_fraction = 0.6\n"
    )
    out = tmp_path / "out"
    assert main(["ucs", "--config", str(cfg), "--specimen", str(spec_path), "--out", str(out), "--quiet"]) == 0
    for name in ("curve.csv", "summary.json", "curve.png", "cracks.png", "run.h5", "run.xdmf"):
        assert (out / name).exists(), name
    with open(out / "curve.csv") as fh:
        header = fh.readline().strip().split(",")
    assert header == ["axial_strain", "axial_stress_MPa", "lateral_strain", "stress_top_MPa", "stress_bottom_MPa", "broken_beams",
                      "gauge_axial_strain"]
    summary = json.loads((out / "summary.json").read_text())
    for key in ("ucs_mpa", "young_gpa", "young_secant_gpa", "poisson", "peak_strain", "n_particles", "n_beams",
                "broken_fraction", "steps", "wall_seconds", "quasi_static_error", "parameters"):
        assert key in summary, key
    col, ind = _independent_metrics(out / "curve.csv")
    assert summary["ucs_mpa"] == pytest.approx(ind["ucs_mpa"], rel=1e-6)
    assert summary["peak_strain"] == pytest.approx(ind["peak_strain"], rel=1e-6)
    assert summary["young_gpa"] == pytest.approx(ind["young_gpa"], rel=1e-4)
    assert summary["poisson"] == pytest.approx(ind["poisson"], rel=1e-4, abs=1e-6)
    if ind["e50"] is not None:
        assert summary["young_secant_gpa"] == pytest.approx(0.5 * ind["ucs_mpa"] / ind["e50"] / 1e3, rel=1e-4)
    assert summary["broken_fraction"] == pytest.approx(col["broken_beams"][-1] / summary["n_beams"], rel=1e-6)
    assert summary["n_particles"] == specimen.n_spheres
    # the platen measure's figures, from the platen travel column
    _, ind = _independent_metrics(out / "curve.csv", "axial_strain")
    platen = summary["platen_strain_metrics"]
    assert platen["peak_strain"] == pytest.approx(ind["peak_strain"], rel=1e-6)
    assert platen["young_gpa"] == pytest.approx(ind["young_gpa"], rel=1e-4)
    assert platen["poisson"] == pytest.approx(ind["poisson"], rel=1e-4, abs=1e-6)
    assert summary["peak_reached"] is True
    # the same test cut at 0.2 % strain, before its peak: written, flagged, and exit code 4 (goal not reached)
    cfg.write_text(cfg.read_text().replace("strain_limit = 0.012", "strain_limit = 0.002"))
    cut = tmp_path / "cut"
    # (--allow-dynamic: at 0.4 m/s the short run is not quasi-static either, which alone exits 4)
    assert main(["ucs", "--config", str(cfg), "--specimen", str(spec_path), "--out", str(cut), "--quiet", "--allow-dynamic"]) == 4
    short = json.loads((cut / "summary.json").read_text())
    assert short["peak_reached"] is False and short["status"].startswith("no peak")
    assert "strain_limit = 0.002" in short["status"] and "raise [loading] strain_limit" in short["status"]
    # its "UCS" is the last stress, below the whole run's peak: a lower bound, as the status says
    with open(cut / "curve.csv") as fh:
        stress = [float(r["axial_stress_MPa"]) for r in csv.DictReader(fh)]
    assert short["ucs_mpa"] == pytest.approx(max(stress), rel=1e-6) and short["ucs_mpa"] < summary["ucs_mpa"]
    # cut short on purpose: accepted with --allow-no-peak, still flagged in its summary
    assert main(["ucs", "--config", str(cfg), "--specimen", str(spec_path), "--out", str(tmp_path / "cut2"), "--quiet",
                 "--allow-dynamic", "--allow-no-peak"]) == 0
    assert json.loads((tmp_path / "cut2" / "summary.json").read_text())["peak_reached"] is False


def test_gauge_and_lateral_strains_of_an_affine_deformation(specimen):
    """Positions shortened by a factor (1 - e) along the axis about any height and widened by (1 + l) about the
    axis: the gauge reads e and the lateral strain -l, to round-off (both are affine fits of their bands)."""
    from bpmjax.scenes.ucs import gauge_strain, lateral_strain

    setup = build_ucs(load_config(overrides=FAST), specimen=specimen)
    x = np.asarray(specimen.positions, np.float64)  # the plan's (the state holds them in float32)
    e, lat = 2e-3, 7e-4
    y = x.copy()
    y[:, 2] = 0.013 + (x[:, 2] - 0.013) * (1 - e)
    y[:, :2] = setup.center + (x[:, :2] - setup.center) * (1 + lat)
    assert gauge_strain(setup, y) == pytest.approx(e, rel=1e-9)
    assert lateral_strain(setup, y) == pytest.approx(-lat, rel=1e-9)
    assert gauge_strain(setup, x) == pytest.approx(0.0, abs=1e-15)


def test_shipped_default_specimen_is_the_default_packing():
    """The shipped file was packed with the default [specimen] settings, and packing them again gives
    the same specimen statistically. Not bit for bit: the packer's output depends on the platform's
    floating point (numpy 2.4.6 here packs 983 spheres where the file, packed in another environment,
    has 979), which is why the default UCS run reads the shipped file instead of re-packing."""
    shipped = read_specimen(DEFAULT_SPECIMEN)
    cfg = load_config(overrides={"specimen": {"seed": 0}})  # same settings, forces a fresh pack below
    sp = cfg["specimen"]
    made = shipped.attrs["parameters"]
    assert made["boundary"]["diameter"] == pytest.approx(sp["diameter"]) and made["boundary"]["height"] == pytest.approx(sp["height"])
    assert (made["r_min"], made["r_max"], made["refill"]) == (sp["r_min"], sp["r_max"], sp["refill"])
    assert made["gap_tolerance"] == sp["gap_tolerance"] and shipped.attrs["seed"] == sp["seed"]
    fresh = pack("cylinder", diameter=sp["diameter"], height=sp["height"], r_min=sp["r_min"], r_max=sp["r_max"],
                 seed=sp["seed"], refill=sp["refill"], gap_tolerance=sp["gap_tolerance"])
    assert fresh.n_spheres == pytest.approx(shipped.n_spheres, rel=0.02)
    assert fresh.attrs["volume_fraction"] == pytest.approx(shipped.attrs["volume_fraction"], abs=0.01)
    assert fresh.coordination == pytest.approx(shipped.coordination, rel=0.05)
    assert load_specimen(load_config()).n_spheres == shipped.n_spheres


def test_sweep_member_agrees_with_the_single_run_in_float32(base):
    """Two roads in float32: a sweep member with the single run's own parameters against that run
    (the batched, traced record vs the host loop): UCS, peak strain and E within 0.3 %, or within twice the
    round-off sensitivity of the figure where that is larger. The sensitivity is measured on the same road:
    two more members with the platen speed one float32 ulp above and below (it enters every step's platen
    position, so every step rounds differently). A hard-breakage run is chaotic once beams break, so two
    roads that round differently can only agree to that."""
    from calibrate.sweep import Sweeper, run_members

    setup = base.setup
    speed = np.float32(setup.config["platens"]["speed"])  # the model is float32: the speed as it rounds there
    ulps = np.array([speed, np.nextafter(speed, np.float32(np.inf)), np.nextafter(speed, np.float32(0))], np.float64)
    # the member runs as far as the single run went (it stopped at softening), not to the strain limit
    sweeper = Sweeper(setup, ["platen_speed"], float(base.curve["axial_strain"][-1]), n_points=20)
    res = run_members(sweeper, {"platen_speed": ulps}, np.arange(3), 3)
    assert np.all(res.status == 0), res.messages
    for key in ("ucs_mpa", "peak_strain", "young_gpa"):
        member = res.metrics[key]
        roundoff = float(np.max(np.abs(member[1:] / member[0] - 1.0)))
        assert roundoff < 0.05, (key, roundoff)  # one ulp moves a figure by less than 5 %: the comparison means something
        assert member[0] == pytest.approx(base.summary[key], rel=max(3e-3, 2 * roundoff)), (key, roundoff)


def test_a_candidates_critical_steps_follow_its_time_step(base):
    """A candidate at 4x the beam modulus (similarity: every stiffness x 4, masses the same) has half the base's
    critical steps, as its dt is half the base's: the runner's messages quote dt against its own steps."""
    from bpmjax.scenes.ucs import candidate_params

    setup = base.setup
    e = float(np.asarray(setup.params.beam_youngs_modulus)[0])
    cand = setup.with_params(candidate_params(setup, {"youngs_modulus": 4.0 * e}))
    assert float(cand.params.dt) == pytest.approx(0.5 * float(setup.params.dt), rel=1e-12)
    assert set(cand.critical_time_step) == set(setup.critical_time_step)
    for k, v in setup.critical_time_step.items():
        assert cand.critical_time_step[k] == pytest.approx(0.5 * v, rel=1e-12), k
