"""Classification, confusion tables, maps, the compare report and boundary refinement."""

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import vbmsweep
from vbmsweep.analysis.classify import (
    Thresholds,
    classify,
    contracting,
    contracting_band,
    list_matrix,
)
from vbmsweep.analysis.compare import confusion, evaluate
from vbmsweep.analysis.refine import critical_u_switch
from vbmsweep.cli import main
from vbmsweep.sweep.config import parse
from vbmsweep.sweep.runner import run_experiment

REPO = Path(__file__).resolve().parents[1]
NAN = np.nan


def synthetic():
    """Six runs with known classes (a = 0.5 m, band 1 m, tol 0.01 m, max amplitude 5 m); the
    3(a) growth and the region-2 exits (``alpha_errors_m``) tell the same story here."""
    alpha = [
        [3.0, 2.0, 1.2, 0.6, 0.62, 0.6, NAN, NAN],   # contracting, then fluctuates inside the band
        [3.0, 3.5, 2.0, NAN, NAN, NAN, NAN, NAN],    # grows outside the band: not contracting
        [3.0, 3.005, 2.0, NAN, NAN, NAN, NAN, NAN],  # grows by less than tol: contracting
        [NAN] * 8,                                  # no alpha point: vacuously contracting
        [2.0, 1.0, NAN, NAN, NAN, NAN, NAN, NAN],    # contracting but amplitude too large
        [2.0, 1.0, NAN, NAN, NAN, NAN, NAN, NAN],    # diverged
    ]
    return pd.DataFrame({
        "run_id": range(6), "a_m": 0.5, "diverged": [False, False, False, False, False, True],
        "cycle_amplitude_m": [0.9, 3.0, 1.0, 0.0, 6.0, 40.0], "alpha_errors_m": alpha,
        "u_switch_v": [14.0, 14.0, 12.0, 12.0, 6.0, 2.0], "e0_m": [3.0, 3.0, 3.0, 0.2, 2.0, 2.0],
        "b_n": 0.035, "z_ref_m": 50.0,
        "growth_3a_m": [-0.1, 0.5, 0.005, NAN, -1.0, -1.0],
        "alpha_e_m": [3.0, 3.0, 3.0, NAN, 2.0, 2.0], "z_deepest_m": [50.5, 50.5, 50.5, 49.8, 50.5, 120.0],
    })


def test_classification_of_synthetic_runs():
    c = classify(synthetic(), Thresholds(max_amplitude_m=5.0, band_factor=2.0, contract_tol_m=0.01))
    assert list(c["bounded"]) == [True, True, True, True, False, False]
    assert list(c["contracting"]) == [True, False, True, True, True, True]
    assert list(c["contracting_band"]) == [True, False, True, True, True, True]
    assert list(c["stable"]) == [True, False, True, True, False, False]
    assert list(classify(synthetic(), Thresholds(contract_tol_m=0.0))["contracting"]) == [True, False, False, True, True, True]
    assert list(contracting([0.02, 0.0, NAN], 0.01)) == [False, True, True]


def test_contracting_band_is_relative_to_a():
    al = np.array([[1.2, 1.3, NAN]])
    assert not contracting_band(al, np.array([0.5]), band_factor=2.0)[0]   # 1.2 > 1.0: checked
    assert contracting_band(al, np.array([0.7]), band_factor=2.0)[0]       # 1.2 < 1.4: inside the band


def test_list_matrix_pads_each_row_with_nan_in_order():
    nan = np.nan
    as_loaded = pd.Series([np.array([1.0, 2.0]), np.array([], float), np.array([3.0])])  # pyarrow's to_pandas
    want = np.array([[1.0, 2.0], [nan, nan], [3.0, nan]])
    for column in (as_loaded, [[1, 2], [], [3]], [(1.0, 2.0), np.array([]), [3.0]]):
        np.testing.assert_array_equal(list_matrix(column), want)
    # rows that are not 1-D sequences are flattened row by row (the slow path), in the same layout
    np.testing.assert_array_equal(list_matrix([np.array([[1.0, 2.0], [3.0, 4.0]]), 5.0]),
                                  [[1.0, 2.0, 3.0, 4.0], [5.0, nan, nan, nan]])
    assert list_matrix([]).shape == (0, 0) and list_matrix([[], []]).shape == (2, 0)
    # other containers of rows: a generator, a pyarrow array; complex entries are refused, not cut
    import pyarrow as pa

    np.testing.assert_array_equal(list_matrix(r for r in ([1.0, 2.0], [], [3.0])), want)
    np.testing.assert_array_equal(list_matrix(pa.array([[1.0, 2.0], [], [3.0]])), want)
    with pytest.raises(TypeError):
        list_matrix([[1 + 2j], [3.0]])
    # a 10^5-row column of random lengths, against a row-by-row fill
    rng = np.random.default_rng(3)
    rows = [rng.normal(size=rng.integers(0, 12)) for _ in range(100_000)]
    slow = np.full((len(rows), max(map(len, rows))), nan)
    for i, r in enumerate(rows):
        slow[i, :len(r)] = r
    np.testing.assert_array_equal(list_matrix(pd.Series(rows)), slow)


def test_lowest_bounded_reads_only_its_columns_and_takes_na_as_no_alpha():
    from vbmsweep.analysis.compare import lowest_bounded

    ev = pd.DataFrame({"e0_m": [1.0] * 4, "u_switch_v": [2.0, 4.0, 6.0, 8.0],
                       "has_alpha": pd.array([True, True, pd.NA, True], dtype="boolean"),
                       "bounded": [False, True, False, True], "admissible_paper": [0.0, 0.0, 1.0, 1.0],
                       "peak_errors_m": [np.zeros(2)] * 4})
    low = lowest_bounded(ev)  # the NA row (6 V, unbounded) has no point alpha and does not count
    assert low["lowest_bounded_u_v"].tolist() == [4.0] and low["lowest_admissible_paper_v"].tolist() == [8.0]
    assert lowest_bounded(pd.DataFrame({"has_alpha": [False], "u_switch_v": [1.0]})).empty


def test_verdict_classes_say_not_re_simulated_unless_the_confirmation_ran():
    from vbmsweep.analysis import theorem
    from vbmsweep.analysis.compare import VERDICT_CLASSES, verdict_classes

    # runs: no alpha; not covered (bounded, diverged); covered and holding; covered and broken x 3
    ev = pd.DataFrame({"run_id": np.arange(7), "has_alpha": [False] + [True] * 6,
                       "broken_bounded": [False, False, True, False, False, False, False],
                       "covered_paper": [False, False, False, True, True, True, True]})
    for c in theorem.CONCLUSIONS:
        ev[f"counterexample_{c}_paper"] = [False, False, False, False, c == "3a", c == "3a", c == "3a"]
    label = {name: i for i, (name, _) in enumerate(VERDICT_CLASSES)}
    head = [label["no point α (dead-band start, or region 2 never left)"], label["not covered, bounded"],
            label["not covered, diverged"], label["covered, conclusions hold"]]
    cex = pd.DataFrame({"run_id": [4, 5, 6]})  # a report without --confirm: nothing was re-simulated
    not_resim = label["covered, broken, not re-simulated"]
    assert verdict_classes(ev, cex).tolist() == head + [not_resim] * 3
    confirmed = cex.assign(confirmed=[0.0, 1.0, np.nan], **{f"confirmed_{c}_paper": [0.0, 1.0, np.nan]
                                                              for c in theorem.CONCLUSIONS})
    assert verdict_classes(ev, confirmed).tolist() == head + [label["covered, broken at ts only (sampled)"],
                                                              label["covered, confirmed counter-example"], not_resim]


def test_confusion_counts_and_rates():
    an = np.array([1, 1, 1, 0, 0, 0, 0], bool)
    em = np.array([1, 1, 0, 1, 1, 1, 0], bool)
    c = confusion(an, em)
    assert (c["covered & holds"], c["covered & broken"], c["not covered & holds"],
            c["not covered & broken"]) == (2, 1, 3, 1)
    assert c["violation rate"] == pytest.approx(1 / 3)
    assert c["covered fraction of holding"] == pytest.approx(2 / 5)


def test_evaluate_uses_each_runs_own_point():
    ev = evaluate(synthetic())
    assert not ev["has_alpha"].iloc[3]  # |E0| <= a: no alpha point, no verdict
    # Z_max = the deepest point reached, 50.5 m, so (kz/ku) Z_max = 1.67 V; by hand (slopes from
    # test_bounds, E_alpha = 2 m: lower ~ 29.8 eta + 1.67, upper_107 ~ 56.2 eta - 1.67) the lowest
    # admissible U_switch is ~ 1.67 + 29.8 * 3.34 / 26.4 = 5.4 V: 14, 12 and 6 V admissible; 2 V
    # is not, and its deepest point (120 m) puts the pressure load alone at 4 V
    assert list(ev["admissible_paper"].iloc[[0, 1, 2, 4, 5]]) == [1.0, 1.0, 1.0, 1.0, 0.0]
    from vbmsweep.analysis import bounds

    assert 5.2 < float(bounds.min_admissible_u_switch_v(2.0, 0.035, 0.5, 50.5)) < 5.6


def reduced(name: str, horizon: float = 600.0) -> str:
    text = (REPO / "experiments" / f"{name}.toml").read_text()
    text = re.sub(r"u_switch_v = \{ linspace = \[0.5, 14.8, 144\] \}", "u_switch_v = { linspace = [1.0, 14.0, 6] }", text)
    text = re.sub(r"e0_m = \{ linspace = \[-5.0, 5.0, 41\] \}", "e0_m = [-3.0, 2.0]", text)
    text = re.sub(r"z_ref_m = \{ linspace = \[10.0, 100.0, 10\] \}", "z_ref_m = [20.0, 95.0]", text)
    text = text.replace("horizon_s = 3600.0", f"horizon_s = {horizon}")
    assert "144" not in text.split("\n", 3)[-1]
    return text


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-fig8", "paper-fig9", "paper-fig10"])
def test_paper_fig_experiments_end_to_end_reduced(tmp_path, name, capsys):
    exp = parse(reduced(name), output=tmp_path / name)
    assert len(exp) == 6 * 2 * 2
    out = run_experiment(exp, progress=False)
    assert main(["compare", str(out)]) == 0
    md = (out / "compare" / "compare.md").read_text()
    assert "## Variant `paper`" in md and "## Variant `consistent`" in md and "## Conservatism" in md
    assert (out / "compare" / "return_map.png").stat().st_size > 10_000
    png = tmp_path / "map.png"
    assert main(["map", str(out), "--x", "u_switch_v", "--y", "e0_m", "--facet", "z_ref_m", "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    df = evaluate(vbmsweep.load(out))
    # the 1 V runs at 95 m cannot beat the pressure load (3.1 V): diverged, and neither admissible
    # nor covered
    low = df[(df["u_switch_v"] == 1.0) & (df["z_ref_m"] == 95.0)]
    assert low["diverged"].all() and (low["admissible_paper"] != 1).all() and not low["covered_paper"].any()


def test_map_cli_errors(tmp_path, capsys):
    exp = parse(reduced("paper-fig9"), output=tmp_path / "d")
    out = run_experiment(exp, progress=False)
    assert main(["map", str(out), "--x", "nope", "--y", "e0_m", "--out", str(tmp_path / "m.png")]) == 2
    assert "'nope' is not a column" in capsys.readouterr().err
    assert main(["map", str(out), "--x", "u_switch_v", "--y", "e0_m", "--where", "z_ref_m=7",
                 "--out", str(tmp_path / "m.png")]) == 2
    err = capsys.readouterr().err
    assert "--where z_ref_m=7: no run has this value; z_ref_m takes 20, 95" in err  # names the values present
    # paper-fig9 is at one b: an axis of one value would stretch one cell over an invented range
    assert main(["map", str(out), "--x", "b_n", "--y", "e0_m", "--out", str(tmp_path / "m.png")]) == 2
    err = capsys.readouterr().err
    assert "--x b_n: one value (0.035)" in err and len(err.strip().splitlines()) == 1


def _scan(settings, i, grid, criterion):
    from vbmsweep.engine.integrate import simulate
    from vbmsweep.engine.params import make_params

    p, _ = make_params(u_switch_v=grid, z_ref_m=settings["z_ref_m"][i], e0_m=settings["e0_m"][i], b_n=0.035,
                       horizon_s=600.0)
    m = simulate(p, n_periods=6000, chunk_size=1024)
    ok = ~m["diverged"] & (m["cycle_amplitude_m"] <= 5.0)
    if criterion == "stable":
        ok &= contracting(m["growth_3a_m"], 0.01)
    return ok


# (the "stable" criterion, 3(a) on the sampled turning points, is not monotone in U_switch at
# ts = 0.1 s: the sampled limit cycle wanders by ~0.2 m; bisection is only meaningful for "bounded")
@pytest.mark.parametrize("criterion, z_ref, e0", [("bounded", 50.0, 3.0), ("bounded", 95.0, -3.0),
                                                  ("bounded", 20.0, -3.0)])
@pytest.mark.slow
def test_refinement_matches_a_brute_force_scan(criterion, z_ref, e0):
    exp = parse('name = "r"\nhorizon_s = 600.0\nts_s = 0.1\nchunk_size = 1024\n')
    settings = {"z_ref_m": np.array([z_ref]), "e0_m": np.array([e0]), "b_n": np.array([0.035]),
                "horizon_s": np.array([600.0])}
    res = critical_u_switch(settings, exp, lo_v=0.5, hi_v=14.8, tol_v=0.01, criterion=criterion)
    assert list(res["status"]) == ["bracketed"]
    grid = np.round(np.arange(0.5, 6.0 + 1e-9, 0.01), 2)
    ok = _scan(settings, 0, grid, criterion)
    above = np.flip(np.cumprod(np.flip(ok))).astype(bool)
    assert np.array_equal(ok, above), "the scanned verdict must be monotone for this comparison"
    brute = grid[above][0]  # lowest scanned U_switch from which every higher one passes
    assert abs(res["critical_u_switch_v"][0] - brute) <= 0.01 + 1e-9  # same boundary within 0.01 V
    # the divergence boundary sits just above the pressure load (kz/ku) * Z at the deepest point
    if criterion == "bounded":
        assert 0.0331 * z_ref < brute < 0.0331 * (z_ref + 6.0)


@pytest.mark.slow
def test_refine_runs_the_experiments_own_observer_and_sensor(monkeypatch):
    import vbmsweep.analysis.refine as rf

    seen = {}
    real = rf.simulate

    def spy(params, **kw):
        seen.update(kw)
        return real(params, **kw)

    monkeypatch.setattr(rf, "simulate", spy)
    exp = parse('name = "r"\nhorizon_s = 60.0\nts_s = 0.1\nuse_observer = true\n[base]\ndepth_noise_m = 0.002\n')
    rf.critical_u_switch({"z_ref_m": np.array([50.0]), "e0_m": np.array([2.0])}, exp, tol_v=1.0)
    assert seen["observer"] is True and seen["sensor"] == (True, False)


@pytest.mark.parametrize("metric", ["alpha_errors_m", "peak_errors_m", "exit_f_net_n"])
def test_map_refuses_a_list_metric_and_names_scalar_ones(metric, tmp_path, capsys):
    from vbmsweep.cli import main
    from vbmsweep.engine.metrics import LIST_METRICS
    from vbmsweep.viz.maps import SCALAR_ALTERNATIVES

    assert set(SCALAR_ALTERNATIVES) == set(LIST_METRICS)
    from vbmsweep.sweep import store

    store.write_dataset(tmp_path, {"run_id": np.arange(2), "u_switch_v": np.array([6.0, 8.0]),
                                   "e0_m": np.array([1.0, 2.0])}, {}, "by-hand")
    assert main(["map", str(tmp_path), "--x", "u_switch_v", "--y", "e0_m", "--metric", metric,
                 "--out", str(tmp_path / "m.png")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and metric in err[0] and SCALAR_ALTERNATIVES[metric] in err[0]


FIVE_UNIFORM_AXES = """
[design.axes]
u_switch_v = { low = 1.0, high = 14.8 }
z_ref_m = { low = 10.0, high = 95.0 }
e0_m = { low = -10.0, high = 10.0 }
b_n = { low = 0.01, high = 0.1 }
a_m = { low = 0.2, high = 1.0 }
"""
DESIGNS = {
    "grid-100-facets": """
[design.axes]
u_switch_v = { linspace = [2.0, 14.8, 3] }
e0_m = [-3.0, 3.0]
z_ref_m = { linspace = [10.0, 95.0, 100] }
""",
    "random-5-axes-40": '[design]\nkind = "random"\nn = 40\n' + FIVE_UNIFORM_AXES,
    "lhs-5-axes-3000": '[design]\nkind = "lhs"\nn = 3000\n' + FIVE_UNIFORM_AXES,
    "sobol-256": """
[design]
kind = "sobol"
n = 256
[design.axes]
u_switch_v = { low = 1.0, high = 14.8 }
e0_m = { low = -10.0, high = 10.0 }
""",
    "monte-carlo": """
[design.axes]
u_switch_v = { linspace = [2.0, 14.8, 4] }
e0_m = [-3.0, 3.0]
[monte_carlo]
replicates = 8
relative_std = { K1 = 0.1, psi = 0.1 }
""",
}


@pytest.mark.slow
@pytest.mark.parametrize("kind", sorted(DESIGNS))
def test_overview_figure_fits_every_design_kind(kind, tmp_path):
    # the cases: 100 facet values made a 42 120 px wide image; a 40-run random design
    # crashed; 3 000 runs took minutes and gigabytes.  Budget: bounded size, seconds, < 1 GB.
    import resource
    import time

    from PIL import Image

    from vbmsweep.analysis.compare import run_table
    from vbmsweep.viz.maps import MAX_FACETS, map_figure, overview_figure
    from vbmsweep.viz.plots import save_figure

    exp = parse(f'name = "{kind}"\nseed = 3\nhorizon_s = 120.0\nts_s = 0.5\nchunk_size = 4096\n' + DESIGNS[kind],
                output=tmp_path / kind)
    out = run_experiment(exp, progress=False)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    fig = tmp_path / "overview.png"
    save_figure(overview_figure(run_table(vbmsweep.load(out))), fig)
    assert time.perf_counter() - t0 < 60
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0 < 1_000_000  # kB
    w, h = Image.open(fig).size
    assert w <= 1800 and h <= 1200, (w, h)
    assert MAX_FACETS <= 12
    # the map command on the same design, faceted over Z_ref: capped panels, bounded size, seconds
    t0 = time.perf_counter()
    m = tmp_path / "map.png"
    save_figure(map_figure(run_table(vbmsweep.load(out)), "u_switch_v", "e0_m", facet="z_ref_m",
                           metric="cycle_amplitude_m"), m)
    assert time.perf_counter() - t0 < 60
    w, h = Image.open(m).size
    assert w <= 1900 and h <= 1300, (w, h)


@pytest.mark.slow
def test_the_maps_bound_is_compares_bound_run_for_run(tmp_path):
    # compare decides admissibility per run at its own |E(alpha)| and deepest point; the maps draw the
    # 0.5 contour of the cell mean of the run table's admitted_<variant>, which must be the same
    # per-run verdict
    from vbmsweep.analysis.compare import evaluate, run_table

    exp = parse('name = "bnd"\nhorizon_s = 300.0\nts_s = 0.1\n[design.axes]\nu_switch_v = { linspace = [1.0, 14.8, 12] }\n'
                'e0_m = [-4.0, -2.0, 0.2, 2.0, 4.0]\nz_ref_m = [10.0, 60.0]\nb_n = [0.0175, 0.07]\n', output=tmp_path / "bnd")
    df = vbmsweep.load(run_experiment(exp, progress=False))
    ev = evaluate(df)
    for v in ("paper", "consistent"):
        mine = run_table(df)[f"admitted_{v}"].to_numpy()
        theirs = ev[f"admissible_{v}"].fillna(0.0).to_numpy()
        np.testing.assert_array_equal(mine, theirs, err_msg=v)
        assert 0 < theirs.sum() < len(theirs) or v == "consistent"  # the paper's bound cuts through the grid
    # an explicit Z_max replaces each run's deepest point (the map's --z-max-m)
    deeper = run_table(df, z_max_m=500.0)["admitted_paper"]
    assert deeper.sum() < run_table(df)["admitted_paper"].sum()


def test_overview_facets_are_capped_and_chosen_evenly():
    from vbmsweep.viz.maps import _facet_groups

    z = np.repeat(np.linspace(10.0, 95.0, 100), 5)  # a grid axis: every value repeats
    groups = _facet_groups(z, 12, "z_ref_m")
    assert len(groups) == 12
    chosen = [float(t.split("= ")[1].split(" m")[0]) for t, _ in groups]
    assert chosen[0] == 10.0 and chosen[-1] == 95.0
    assert all(m.sum() == 5 for _, m in groups)
    cont = np.random.default_rng(0).uniform(0.0, 1.0, 300)  # continuous: quantile bins covering every row
    groups = _facet_groups(cont, 4, "b_n")
    assert len(groups) == 4 and sum(m.sum() for _, m in groups) == 300
    assert all(60 <= m.sum() <= 90 for _, m in groups)


def test_report_links_existing_images_and_names_the_sweep(tmp_path, capsys, monkeypatch):
    exp = parse('name = "rep"\nhorizon_s = 600.0\nts_s = 0.1\n[design.axes]\nu_switch_v = { linspace = [1.0, 14.8, 8] }\n'
                'e0_m = [-3.0, 3.0]\nz_ref_m = [20.0, 80.0]\n', output=tmp_path / "rep")
    out = run_experiment(exp, progress=False)
    assert main(["report", str(out)]) == 0
    path = Path(out) / "report.md"
    said = capsys.readouterr()
    assert str(path) in said.out
    assert "report" in said.err and "steps" in said.err  # its progress bar, on stderr
    text = path.read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text) + re.findall(r"\]\(([^)]+\.md)\)", text)
    assert links and all((Path(out) / l).exists() for l in links), links
    assert "| u_switch_v | 8 | 1 | 14.8 |" in text and "| z_ref_m | 2 | 20 | 80 |" in text
    for v in ("paper", "consistent"):
        assert f"| {v} |" in text
    assert "--max-confirm" not in text  # a few counter-examples: confirm them all
    import shlex

    from vbmsweep.cli import build_parser
    from vbmsweep.viz import report

    monkeypatch.setattr(report, "CONFIRM_SAMPLE_HINT", 1)  # as if there were tens of thousands
    assert main(["report", str(out)]) == 0
    hint = re.search(r"`(vbmsweep compare [^`]*--max-confirm[^`]*)`", (Path(out) / "report.md").read_text())
    args = build_parser().parse_args(shlex.split(hint.group(1))[1:])
    assert (args.dataset, args.max_confirm) == (str(out), 5000)
    capsys.readouterr()
    assert main(["report", str(out), "--no-progress"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["compare", str(out)]) == 0  # the continuous-time re-check's bar
    assert "continuous time" in capsys.readouterr().err
    ver = pd.read_parquet(Path(out) / "compare" / "verdicts.parquet")
    assert {"run_id", "variant", "growth_3a_ct_m", "growth_3b_ct_n", "growth_3a_ct_unc_m", "growth_3b_ct_unc_n",
            "tol_3a_m", "tol_3b_n", "verdict_3a", "verdict_3b", "verdict_bounded"} <= set(ver.columns)
    assert set(ver["variant"]) <= {"paper", "consistent", "repaired"} and len(ver)
    assert set(ver[["verdict_3a", "verdict_3b", "verdict_bounded"]].stack()) <= {"confirmed", "cleared", "unresolved"}
    assert np.allclose(ver["tol_3a_m"], 0.02 * 0.5) and (ver["growth_3a_ct_unc_m"] < 1e-6).all()
    assert main(["compare", str(out), "--json", "--no-progress"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert {"paper", "consistent", "repaired"} <= set(js)
    assert set(js["repaired"]) >= set(js["paper"]) - {"confirmed_3a_estimate"}
    for v in ("paper", "repaired"):
        assert set(js[v]["verdicts"]) == {"3a", "3b", "bounded"}
        assert set(js[v]["verdicts"]["3a"]) == {"confirmed", "cleared", "unresolved", "unchecked"}
    # a report after compare quotes its verdicts (stored, keyed by the tolerances), and compare
    # again reuses them instead of re-simulating
    assert main(["report", str(out), "--no-progress"]) == 0
    text = (Path(out) / "report.md").read_text()
    assert "in continuous time **" in text and "not re-simulated" not in text
    assert main(["compare", str(out)]) == 0
    assert "continuous time" not in capsys.readouterr().err
    assert main(["compare", str(out), "--tol-3a-frac", "0.04"]) == 0  # other tolerances: re-checked
    assert "continuous time" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nothing")]) == 2
    assert "not a dataset folder" in capsys.readouterr().err
