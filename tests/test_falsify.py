"""The falsifier finds a planted violation, and its output is a dataset with a reproduce line."""

import json

import numpy as np
import pytest

from vbmsweep.analysis import bounds, theorem
from vbmsweep.analysis.falsify import Search, falsify, score
from vbmsweep.cli import main


def loosened(u_switch_v, e_alpha_m, b_n, a_m=None, z_max_m=100.0, p=None, variant="paper"):
    """A deliberately wrong bound: admits every U_switch at any eta (condition 2 always met)."""
    u = np.asarray(u_switch_v, float)
    return bounds.Admissibility(np.ones_like(u, bool), np.full_like(u, -np.inf), np.full_like(u, np.inf))


SEARCH = Search(box={"u_switch_v": (0.5, 4.0), "z_ref_m": (60.0, 95.0)},
                base={"a_m": 0.5, "b_n": 0.035, "e0_m": 3.0, "ts_s": 0.1, "horizon_s": 300.0})


@pytest.mark.slow
def test_falsify_finds_a_planted_violation_the_true_bound_excludes(monkeypatch):
    # below the pressure load (kz/ku) Z the vehicle sinks away: with the loosened bound such runs
    # are "covered", and the falsifier must find one; the true bound excludes it
    with monkeypatch.context() as m:
        m.setattr(bounds, "admissible", loosened)
        ev, worst = falsify(SEARCH, budget=96, conclusions=("bounded",), confirm_top=2)
    w = worst["bounded"]
    assert w is not None and w["diverged"] and w["confirmed"]
    assert w["u_switch_v"] < 0.0331 * (w["z_ref_m"] + 6)
    true = bounds.admissible(w["u_switch_v"], w["e_alpha_m"], 0.035, 0.5, w["z_ref_m"] + 3.0)
    assert not true.admissible
    # with the true bound the same search finds no covered unbounded run
    ev2, worst2 = falsify(SEARCH, budget=96, conclusions=("bounded",), confirm_top=2)
    assert worst2["bounded"] is None
    assert not (ev2["covered_paper"] & ev2["diverged"]).any()


def test_score_penalises_uncovered_runs():
    import pandas as pd

    df = pd.DataFrame({"u_switch_v": [14.0, 3.0], "a_m": 0.5, "b_n": 0.035, "alpha_e_m": 2.0, "z_deepest_m": 50.6,
                       "eta_measured_n_per_s": 0.41, "growth_3a_m": [0.2, 0.9], "growth_3b_n": np.nan,
                       "diverged": False, "cycle_amplitude_m": 1.0})
    s = score(df, "3a", "paper", theorem.Tolerances())
    assert s[0] == 0.2 and s[1] < -1e5


def test_falsify_cli_writes_a_dataset(tmp_path, capsys):
    exp = tmp_path / "box.toml"
    exp.write_text('name = "box"\nhorizon_s = 300.0\nts_s = 0.1\n[base]\nb_n = 0.035\nz_ref_m = 50.0\n'
                   '[design]\nkind = "sobol"\nn = 16\n[design.axes]\n'
                   'u_switch_v = { low = 10.0, high = 14.8 }\ne0_m = { low = 0.55, high = 0.7 }\n')
    assert main(["falsify", str(exp), "--budget", "96", "--out", str(tmp_path / "f"), "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res["box"]) == {"u_switch_v", "e0_m"}
    w = res["worst"]["3a"]
    # starts below the limit cycle grow: the counter-example region, confirmed
    assert w["confirmed"] and w["growth_3a_m_ct"] > 0.1 and w["reproduce"].startswith("vbmsweep simulate")
    assert w["verdict"] == "confirmed" and w["growth_3a_ct_unc_m"] < 1e-6

    import pandas as pd

    ev = pd.read_parquet(tmp_path / "f" / "evaluated.parquet")
    assert len(ev) == res["evaluated"] and {"conclusion_searched", "violation", "growth_3a_m"} <= set(ev.columns)
