"""The theorem's verdicts: coverage, conclusions, confirmation, exact intervals, compare --json."""

import json
import shlex
from itertools import pairwise

import numpy as np
import pandas as pd
import pytest
from scipy.stats import beta

from vbmsweep.analysis import bounds, theorem
from vbmsweep.cli import main
from vbmsweep.sweep.config import parse
from vbmsweep.sweep.runner import run_experiment


@pytest.mark.parametrize("k, n", [(0, 51_840), (3, 40), (17, 17), (5, 1000)])
def test_clopper_pearson_equals_the_beta_quantiles(k, n):
    cp = theorem.clopper_pearson(k, n)
    lo = beta.ppf(0.025, k, n - k + 1) if k > 0 else 0.0
    hi = beta.ppf(0.975, k + 1, n - k) if k < n else 1.0
    up = beta.ppf(0.95, k + 1, n - k) if k < n else 1.0
    assert cp["ci_low"] == pytest.approx(lo, rel=1e-9, abs=1e-15)
    assert cp["ci_high"] == pytest.approx(hi, rel=1e-9)
    assert cp["upper"] == pytest.approx(up, rel=1e-9)
    if k == 0:  # the example: 0 of 51 840 => rate < 5.8e-5 (one-sided 95 %)
        assert round(cp["upper"], 6) == 5.8e-5


def _row(**kw):
    base = dict(run_id=0, controller_id=0.0, u_switch_v=14.0, a_m=0.5, b_n=0.035, z_ref_m=50.0, e0_m=2.0,
                ts_s=0.1, horizon_s=600.0, alpha_e_m=2.0, z_deepest_m=50.6, eta_measured_n_per_s=0.41,
                growth_3a_m=-1.0, growth_3b_n=-0.001, diverged=False, cycle_amplitude_m=0.9)
    return {**base, **kw}


def test_coverage_follows_the_definition():
    df = pd.DataFrame([
        _row(),                                   # covered
        _row(eta_measured_n_per_s=0.1),           # condition 2 only below every admissible eta
        _row(alpha_e_m=np.nan),                   # no alpha point
        _row(u_switch_v=3.0),                     # not admissible at this point
        _row(sine_amp_n=0.02),                    # time-varying disturbance: outside the proof
        _row(use_observer=1.0),                   # estimated F_net
    ])
    adm = bounds.admissible(14.0, 2.0, 0.035, 0.5, 50.6)
    assert adm.admissible and adm.eta_min < 0.41 and adm.eta_min > 0.1  # the hand-made rows mean what they say
    cov = theorem.coverage(df, "paper")
    assert list(cov["covered"]) == [True, False, False, False, False, False]
    assert list(theorem.in_scope(df)) == [True, True, True, True, False, False]
    assert list(theorem.vsc_rows(pd.DataFrame([_row(controller_id=1.0), _row()]))) == [False, True]


def test_conclusions_and_counterexamples():
    df = pd.DataFrame([_row(growth_3a_m=0.02), _row(growth_3a_m=0.005, growth_3b_n=0.01), _row(diverged=True),
                       _row(growth_3a_m=np.nan, growth_3b_n=np.nan), _row(growth_3a_m=0.5, u_switch_v=3.0)])
    v = theorem.verdicts(df)
    assert list(v["broken_3a"]) == [True, False, False, False, True]
    assert list(v["broken_3b"]) == [False, True, False, False, False]
    assert list(v["broken_bounded"]) == [False, False, True, False, False]
    assert list(v["counterexample_3a_paper"]) == [True, False, False, False, False]  # the last is not covered
    assert not v["covered_consistent"].any()  # the consistent variant admits no U_switch below 24 V here


SMALL = """
name = "cex"
horizon_s = 300.0
ts_s = 0.1
chunk_size = 8
[base]
a_m = 0.5
b_n = 0.035
z_ref_m = 50.0
[design]
kind = "grid"
[design.axes]
u_switch_v = [11.0, 14.0]
e0_m = [0.6, 4.0]
"""


def test_compare_json_confirms_the_small_e_alpha_counterexample(tmp_path, capsys):
    out = run_experiment(parse(SMALL, output=tmp_path / "d"), progress=False)
    capsys.readouterr()
    assert main(["compare", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for v in ("paper", "consistent"):
        assert {"covered", "counterexamples_3a", "confirmed_3a", "counterexamples_3b", "unbounded",
                "rate_upper95"} <= set(rep[v])
    # covered, derived from the bounds alone (hand-checked in test_bounds) and the runs' own alpha and
    # deepest point: each run's U_switch above the paper's lowest admissible value there, and its
    # measured F_net rate above the admissible eta interval's lower end
    import vbmsweep

    df = vbmsweep.load(out)
    expected = 0
    for _, r in df.iterrows():
        if np.isfinite(r["alpha_e_m"]):
            adm = bounds.admissible(r["u_switch_v"], abs(r["alpha_e_m"]), 0.035, 0.5, r["z_deepest_m"])
            expected += bool(adm.admissible and adm.eta_min < r["eta_measured_n_per_s"])
    assert expected == len(df) and rep["paper"]["covered"] == expected
    cex = {c["run_id"]: c for c in rep["counterexamples"]}
    # E0 = 0.6 m: below the ~0.79 m limit cycle, grows at ts, ts/10 and ts/100: confirmed
    small = [c for c in cex.values() if c["e0_m"] == 0.6]
    assert len(small) == 2 and all(c["confirmed"] == 1.0 and c["growth_3a_m"] > 0.1 for c in small)
    assert all({"u_switch_v", "b_n", "a_m", "z_ref_m", "e0_m", "ts_s", "e_alpha_m"} <= set(c) for c in small)
    assert rep["paper"]["confirmed_3a"] == len(small)  # the E0 = 0.6 m runs, one per U_switch
    # E0 = 4 m contracts onto the limit cycle once ts is fine enough: never a confirmed 3(a) case
    assert all(c["confirmed"] != 1.0 for c in cex.values() if c["e0_m"] == 4.0)
    assert (out / "counterexamples.parquet").exists()
    # the reproduce line re-runs the row
    line = small[0]["reproduce"]
    capsys.readouterr()
    assert main(shlex.split(line)[1:]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["growth_3a_m"] == pytest.approx(small[0]["growth_3a_m"], abs=1e-12)


def test_audit_cli_prints_both_tables(capsys):
    assert main(["audit", "--e0-m", "0.6", "--horizon-s", "300"]) == 0
    out = capsys.readouterr().out
    assert "eq.94 paper [s]" in out and "(i) margin meas [m]" in out
    assert "continuous-time trajectory" in out
    assert main(["audit", "--e0-m", "0.6", "--horizon-s", "300", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    # the small-E_alpha start grows (3(a) broken), while the paper's eq. 95 predicts a positive margin
    assert row["outcome_3a_m"] > 0.1 and row["margin_i_eq95_paper_m"] > 0 > row["margin_i_measured_m"]
    # in continuous time the crossing takes the consistent eq. 94's time exactly, and eq. 50 gives
    # E(gamma2) exactly; the run sampled at 0.01 s takes a sample longer
    assert row["measured"] == "continuous time"
    assert row["t_cross_measured_s"] == pytest.approx(row["t_cross_consistent_s"], rel=1e-9)
    assert row["e_gamma2_measured_m"] == pytest.approx(row["e_gamma2_eq50_m"], abs=1e-9)
    assert row["t_cross_measured_s_sampled"] - row["t_cross_measured_s"] > 0.005
    assert main(["audit", "--e0-m", "0.6", "--horizon-s", "300", "--ts-s", "0.1"]) == 0
    assert "sampled at ts = 0.1 s" in capsys.readouterr().out


def test_reproduce_lines_name_every_non_default_input_with_its_exact_value():
    from vbmsweep.cli.common import parse_sets as _parse_sets
    from vbmsweep.engine.params import PARAMETERS

    rng = np.random.default_rng(3)
    n = 50
    df = pd.DataFrame({"run_id": np.arange(n), "u_switch_v": rng.uniform(1, 14.8, n),
                       "a_m": np.linspace(0.2, 1.5, n), "b_n": np.full(n, 0.035), "z_ref_m": rng.uniform(10, 95, n),
                       "e0_m": np.where(np.arange(n) % 5 == 0, -0.0, rng.uniform(-10, 10, n)),
                       "ts_s": np.where(np.arange(n) % 2 == 0, 0.1, 0.3), "horizon_s": np.full(n, 600.0),
                       "K2": np.where(np.arange(n) % 3 == 0, PARAMETERS["K2"].default, 8100.0 + np.arange(n) / 7),
                       "motor_r_ohm": np.full(n, 3.0)})  # an energy input: never in the line
    for factor in (1, 10):
        lines = theorem.reproduce_lines(df, ts_factor=factor)
        assert len(lines) == n
        for (_, row), line in zip(df.iterrows(), lines):
            words = shlex.split(line)
            assert words[:2] == ["vbmsweep", "simulate"] and words[-1] == "--json"
            sets, start = _parse_sets([w for prev, w in pairwise(words) if prev == "--set"])
            assert start == "trimmed"
            want = {k: row[k] / (factor if k == "ts_s" else 1) for k in
                    ("u_switch_v", "a_m", "b_n", "z_ref_m", "e0_m", "ts_s", "horizon_s")}
            if row["K2"] != PARAMETERS["K2"].default:
                want["K2"] = row["K2"]
            assert sets.keys() == want.keys()
            for k, v in want.items():  # the same float64, sign of zero included
                assert np.float64(sets[k]).tobytes() == np.float64(v).tobytes(), (k, sets[k], v)
        assert theorem.reproduce_line(df.iloc[7], ts_factor=factor) == lines[7]
    # a neutral-start dataset's run is reproduced with its start
    neutral = theorem.reproduce_lines(df.assign(start="neutral").head(2))
    assert all(_parse_sets([w for prev, w in pairwise(shlex.split(x)) if prev == "--set"])[1] == "neutral"
               for x in neutral)


def test_same_side_pairs_pair_successive_turning_points_on_each_side():
    from vbmsweep.analysis.compare import same_side_pairs

    rng = np.random.default_rng(5)
    peaks = []
    for n in rng.integers(0, 9, 300):  # ragged, NaN- and inf-padded, zeros on neither side
        r = rng.normal(size=n)
        r[rng.random(n) < 0.2] = np.nan
        r[rng.random(n) < 0.05] = np.inf
        r[rng.random(n) < 0.05] = 0.0
        peaks.append(np.r_[r, np.full(rng.integers(0, 3), np.nan)])
    want = []
    for r in peaks:  # one run at a time: the finite points of each side, in order
        r = r[np.isfinite(r)]
        for side in (r[r > 0], -r[r < 0]):
            want += list(zip(side[:-1], side[1:]))
    x, y = same_side_pairs(peaks)
    assert sorted(zip(x, y)) == sorted(want) and len(want) > 100
    assert [len(v) for v in same_side_pairs([])] == [0, 0]


def test_lowest_bounded_is_the_bottom_of_each_groups_all_bounded_top():
    from vbmsweep.analysis.compare import lowest_bounded

    rng = np.random.default_rng(9)
    n = 2000
    ev = pd.DataFrame({"e0_m": rng.choice([-2.0, 0.6, 4.0], n), "z_ref_m": rng.choice([20.0, 50.0, 90.0], n),
                       "b_n": rng.choice([0.0175, 0.035], n), "a_m": np.full(n, 0.5),
                       "u_switch_v": rng.choice(np.linspace(1, 14.8, 60), n), "has_alpha": rng.random(n) < 0.9,
                       "bounded": rng.random(n) < 0.85, "admissible_paper": rng.choice([0.0, 1.0, np.nan], n),
                       "kz_ku": np.full(n, 0.0331)})
    ev.loc[(ev.e0_m == 4.0) & (ev.z_ref_m == 90.0) & (ev.b_n == 0.035), "bounded"] = True  # a group bounded throughout
    got = lowest_bounded(ev).set_index(["e0_m", "z_ref_m", "b_n", "a_m"])
    want = {}
    for key, g in ev[ev.has_alpha].groupby(["e0_m", "z_ref_m", "b_n", "a_m"]):  # the definition, run by run
        g = g.sort_values("u_switch_v")
        u, ok = g.u_switch_v.to_numpy(), g.bounded.to_numpy()
        tops = [u[i] for i in range(len(u)) if ok[u >= u[i]].all()]  # ties in U_switch: all of them
        adm = u[g.admissible_paper.to_numpy() == 1.0]
        want[key] = (tops[0] if tops else np.nan, adm[0] if len(adm) else np.nan, 0.0331 * key[1])
    assert len(got) == len(want) == 18
    for key, (lo, la, load) in want.items():
        r = got.loc[key]
        np.testing.assert_equal([r.lowest_bounded_u_v, r.lowest_admissible_paper_v], [lo, la])
        assert r.pressure_load_v == pytest.approx(load)
    assert got["lowest_bounded_u_v"].isna().any() and got["lowest_bounded_u_v"].notna().any()
    assert lowest_bounded(ev.assign(has_alpha=False)).empty
    # the review's case: one run at 2 V is unbounded, whichever row it is
    for ok in ([True, False, True], [True, True, False]):
        one = pd.DataFrame({"e0_m": 1.0, "z_ref_m": 50.0, "b_n": 0.035, "a_m": 0.5, "u_switch_v": [1.0, 2.0, 2.0],
                            "has_alpha": True, "bounded": ok, "admissible_paper": 1.0})
        assert np.isnan(lowest_bounded(one)["lowest_bounded_u_v"].iloc[0])
    one["bounded"] = [False, True, True]
    assert lowest_bounded(one)["lowest_bounded_u_v"].iloc[0] == 2.0
