import json

import pytest

from vbmsweep.cli import main
from vbmsweep.metrics import METRIC_NAMES


def test_simulate_json_has_exactly_the_metric_names(capsys, tmp_path):
    png, csv = tmp_path / "run.png", tmp_path / "run.csv"
    rc = main(["simulate", "--set", "horizon_s=300", "--set", "u_switch_v=12", "--json",
               "--plot", str(png), "--csv", str(csv)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == list(METRIC_NAMES)
    assert out["diverged"] is False and out["diverged_at_s"] is None
    assert len(out["alpha_errors_m"]) == 8
    assert png.stat().st_size > 10_000
    header = csv.read_text().splitlines()[0]
    assert header == "t_s,z_m,v_mps,f_vbm_n,f_dist_n,f_net_n,u_v,e_m"
    assert len(csv.read_text().splitlines()) == 3002


@pytest.mark.parametrize("arg, words", [
    ("nope=1", ["unknown parameter 'nope'"]),
    ("u_switch_v=15", ["'u_switch_v'", "(0, 14.8] V"]),
    ("a_m=0", ["'a_m'", "(0, 100] m"]),
    ("substeps=0.5", ["'substeps'", "integer in [1, 1000]"]),
    ("ts_s=abc", ["'ts_s'", "(0, 60] s"]),
    ("e0_m=80", ["'e0_m'", "Z(0)"]),
    ("u_switch_v", ["name=value"]),
])
def test_simulate_bad_input_is_one_line_and_exit_2(capsys, arg, words):
    rc = main(["simulate", "--set", arg])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1
    for w in words:
        assert w in err


def test_bench_json_keys(capsys):
    rc = main(["bench", "--runs", "64", "--horizon-s", "60", "--ts-s", "0.1", "--dtype", "float64", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("runs", "steps", "seconds", "steps_per_s", "compile_s"):
        assert k in out
    assert out["runs"] == 64 and out["steps"] == 64 * 600
    assert out["steps_per_s"] == pytest.approx(out["steps"] / out["seconds"])
