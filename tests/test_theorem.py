"""The theorem's verdicts: coverage, conclusions, confirmation, exact intervals, compare --json."""

import json
import shlex

import numpy as np
import pandas as pd
import pytest
from scipy.stats import beta

from vbmsweep import bounds, theorem
from vbmsweep.cli import main
from vbmsweep.config import parse
from vbmsweep.runner import run_experiment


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
    assert rep["paper"]["covered"] == 4
    cex = {c["run_id"]: c for c in rep["counterexamples"]}
    # E0 = 0.6 m: below the ~0.79 m limit cycle, grows at ts, ts/10 and ts/100: confirmed
    small = [c for c in cex.values() if c["e0_m"] == 0.6]
    assert len(small) == 2 and all(c["confirmed"] == 1.0 and c["growth_3a_m"] > 0.1 for c in small)
    assert all({"u_switch_v", "b_n", "a_m", "z_ref_m", "e0_m", "ts_s", "e_alpha_m"} <= set(c) for c in small)
    assert rep["paper"]["confirmed_3a"] == 2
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
    assert main(["audit", "--e0-m", "0.6", "--horizon-s", "300", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    # the small-E_alpha start grows (3(a) broken), while the paper's eq. 95 predicts a positive margin
    assert row["outcome_3a_m"] > 0.1 and row["margin_i_eq95_paper_m"] > 0 > row["margin_i_measured_m"]
