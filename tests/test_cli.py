import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vbmsweep.cli import main
from vbmsweep.engine.metrics import METRIC_NAMES


@pytest.mark.slow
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
    assert header == "t_s,z_m,v_mps,f_vbm_n,f_dist_n,f_net_n,u_v,e_m,z_meas_m,f_dist_hat_n,f_net_hat_n"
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


@pytest.mark.slow
def test_bench_json_keys(capsys):
    rc = main(["bench", "--runs", "64", "--horizon-s", "60", "--ts-s", "0.1", "--dtype", "float64", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("runs", "steps", "seconds", "steps_per_s", "compile_s"):
        assert k in out
    assert out["runs"] == 64 and out["steps"] == 64 * 600
    assert out["steps_per_s"] == pytest.approx(out["steps"] / out["seconds"])


def test_bounds_json_eta(capsys):
    assert main(["bounds", "--b-n", "0.035", "--e-alpha-m", "1", "--eta", "0.3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["lower_v", "upper_95_v", "upper_107_v"]
    # by hand (test_bounds): 29.8165*0.3 + 3.3132, 56.1742*0.3, 56.1742*0.3 - 3.31
    assert out["lower_v"] == pytest.approx(29.8165 * 0.3 + 3.3132, rel=1e-5)
    assert out["upper_95_v"] == pytest.approx(56.1742 * 0.3, rel=1e-5)
    assert out["upper_95_v"] - out["upper_107_v"] == pytest.approx(3.31, rel=1e-12)


def test_bounds_json_admissible_both_variants(capsys):
    assert main(["bounds", "--b-n", "0.035", "--e-alpha-m", "1", "--u-switch-v", "14", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["admissible"] is True and out["eta_min"] < out["eta_max"]
    assert main(["bounds", "--b-n", "0.035", "--e-alpha-m", "1", "--u-switch-v", "14", "--json",
                 "--variant", "consistent", "--z-max-m", "50"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == {"admissible": False, "eta_min": None, "eta_max": None}


@pytest.mark.parametrize("argv, words", [
    (["--e-alpha-m", "1", "--eta", "0.3"], ["--b-n is required", "(0, 3.5] N"]),
    (["--b-n", "0.035", "--e-alpha-m", "-1", "--eta", "0.3"], ["--e-alpha-m", "(0, 1000] m"]),
    (["--b-n", "0.035", "--e-alpha-m", "1", "--u-switch-v", "20"], ["--u-switch-v", "(0, 14.8] V"]),
    (["--b-n", "0.035", "--e-alpha-m", "1"], ["exactly one of --eta"]),
    (["--b-n", "0.035", "--e-alpha-m", "1", "--eta", "0.3", "--z-max-m", "0"], ["--z-max-m"]),
])
def test_bounds_bad_input(capsys, argv, words):
    assert main(["bounds", *argv]) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err


def test_figures_paper_writes_six_pngs(tmp_path, capsys):
    assert main(["figures", "paper", "--out-dir", str(tmp_path)]) == 0
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == sorted(f"fig{n}_{v}.png" for n in (8, 9, 10) for v in ("paper", "consistent"))
    assert all((tmp_path / n).stat().st_size > 20_000 for n in names)


def test_every_command_and_option_has_help_and_the_top_level_lists_every_command(capsys):
    import argparse

    from vbmsweep.cli import build_parser

    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    listed = {c.dest: c.help for c in sub._choices_actions}
    assert set(listed) == set(sub.choices) and all(h and h.strip() for h in listed.values())
    missing = [(name, a.option_strings or a.dest) for name, p in sub.choices.items() for a in p._actions
               if not isinstance(a, argparse._HelpAction) and not (a.help and a.help.strip())]
    assert not missing, missing
    with pytest.raises(SystemExit):
        main(["--help"])
    top = capsys.readouterr().out
    assert all(name in top for name in sub.choices)
    with pytest.raises(SystemExit):
        main(["bounds", "--help"])
    assert "required" in capsys.readouterr().out


@pytest.mark.slow
def test_compiled_programs_are_kept_between_runs(tmp_path):
    """The installed command keeps its compiled programs in ~/.cache/vbmsweep/xla (here under
    XDG_CACHE_HOME): a second run loads every program instead of compiling it, with the same rows
    bit for bit; VBMSWEEP_COMPILE_CACHE=off keeps nothing, not even in a JAX_COMPILATION_CACHE_DIR."""
    from vbmsweep import load

    exe = str(Path(sys.executable).with_name("vbmsweep"))
    (tmp_path / "c.toml").write_text('name = "c"\nhorizon_s = 60.0\nchunk_size = 4\n[design.axes]\n'
                                     'u_switch_v = [6.0, 10.0, 14.0]\n')
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE"))}
    env.update(JAX_PLATFORMS="cpu", XDG_CACHE_HOME=str(tmp_path / "xdg"))

    def run(out, **extra):
        r = subprocess.run([exe, "run", "c.toml", "--out", out, "--no-progress", "--no-figure"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300, env={**env, **extra})
        assert r.returncode == 0, r.stderr
        return r.stderr

    folder = tmp_path / "xdg" / "vbmsweep" / "xla"
    run("a")
    entries = sorted(p.name for p in folder.iterdir())
    assert entries  # the cold run stored its programs
    run("b")
    assert sorted(p.name for p in folder.iterdir()) == entries  # the warm run compiled nothing new
    a, b = load(tmp_path / "a"), load(tmp_path / "b")
    assert len(a) == 3 and a.equals(b)
    run("c", VBMSWEEP_COMPILE_CACHE="off", XDG_CACHE_HOME=str(tmp_path / "xdg2"))
    assert not (tmp_path / "xdg2").exists()
    mine = tmp_path / "jax-cache"  # off overrides JAX's own variable too
    mine.mkdir()
    run("d", VBMSWEEP_COMPILE_CACHE="off", JAX_COMPILATION_CACHE_DIR=str(mine))
    assert not any(mine.iterdir())
    run("e", JAX_COMPILATION_CACHE_DIR=str(mine))  # and without off, that folder is the cache
    assert any(mine.iterdir())


def test_a_compile_cache_switch_that_is_neither_on_nor_off_is_refused(monkeypatch, capsys):
    monkeypatch.setenv("VBMSWEEP_COMPILE_CACHE", "/tmp/somewhere")
    assert main(["bounds", "--b-n", "0.035", "--e-alpha-m", "1", "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "VBMSWEEP_COMPILE_CACHE = '/tmp/somewhere' must be on or off" in err[0], err

