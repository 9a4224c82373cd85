"""The Python API (vbmsweep.run / open / Dataset) gives what the command line gives."""

import json
import subprocess
import sys

import numpy as np
import pytest

import vbmsweep
from vbmsweep.cli import main
from vbmsweep.sweep.config import ConfigError
from vbmsweep.sweep.store import DatasetError

pytestmark = pytest.mark.slow  # end-to-end through a real sweep: the full suite, not the fast tier

SMALL = {"name": "api", "seed": 1, "horizon_s": 300.0, "chunk_size": 64,
         "base": {"a_m": 0.5},
         "design": {"axes": {"u_switch_v": {"linspace": [1.0, 14.0, 8]}, "e0_m": [-3.0, 3.0],
                             "z_ref_m": [20.0, 80.0]}}}


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return vbmsweep.run(SMALL, out=tmp_path_factory.mktemp("api") / "d", progress=False, b_n=0.05)


def test_run_takes_a_dict_with_overrides_and_stores_it_as_toml(ds):
    assert isinstance(ds, vbmsweep.Dataset) and ds.complete and len(ds) == 8 * 2 * 2
    df = ds.to_pandas()
    assert list(df["run_id"]) == list(range(32))
    assert set(df["b_n"]) == {0.05} and set(df["a_m"]) == {0.5}  # the override went to [base]
    again = vbmsweep.open(ds.path)
    assert again.to_pandas().equals(df)
    text = (ds.path / "experiment.toml").read_text()
    assert "b_n = 0.05" in text and "linspace = [1.0, 14.0, 8]" in text


def test_sql_and_to_pandas_agree(ds):
    df = ds.to_pandas(columns=["z_ref_m", "u_switch_v", "diverged"])
    got = ds.sql("SELECT z_ref_m, count(*) AS n, sum(CAST(diverged AS INTEGER)) AS d FROM runs GROUP BY 1 ORDER BY 1")
    want = df.groupby("z_ref_m")["diverged"].agg(["count", "sum"]).reset_index()
    assert got["n"].tolist() == want["count"].tolist() and got["d"].tolist() == want["sum"].tolist()
    with pytest.raises(ValueError, match="SELECT"):
        ds.sql("COPY (SELECT 1) TO 'x.csv'")


def test_compare_matches_the_command_line(ds, capsys):
    result = ds.compare()
    capsys.readouterr()
    assert main(["compare", str(ds.path), "--json", "--no-confirm"]) == 0
    cli = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for v in ("paper", "consistent"):
        for k in ("covered", "counterexamples_3a", "counterexamples_3b", "unbounded"):
            assert result.summary[v][k] == cli[v][k] == result.table.loc[v, k], (v, k)
    assert len(result.verdicts) == len(ds) and "covered_paper" in result.verdicts


def test_map_is_a_figure_and_no_backend_is_set(ds, tmp_path):
    # in a fresh process: building the figure imports no pyplot and chooses no backend
    code = (f"import sys, vbmsweep; fig = vbmsweep.open({str(ds.path)!r}).map('u_switch_v', 'e0_m', facet='z_ref_m'); "
            f"print(type(fig).__module__, type(fig).__name__, 'matplotlib.pyplot' in sys.modules); "
            f"fig.savefig({str(tmp_path / 'm.png')!r})")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["matplotlib.figure", "Figure", "False"]
    assert (tmp_path / "m.png").stat().st_size > 10_000


def test_report_writes_the_report_opening_with_its_verdict(ds):
    path = ds.report()
    text = path.read_text()
    assert path == ds.path / "report.md" and "stability and energy" in text
    assert text.index("## Verdict") < text.index("## What was swept")
    summary = ds.compare().summary
    for v in ("paper", "consistent"):
        n = summary[v]["covered"]
        assert (f"**{v} variant**: {n:,} runs covered".replace(",", "\u202f") in text if n else
                f"**{v} variant**: no run is covered" in text), v
    assert "sampled only, not re-simulated" in text  # report without --confirm says so where it counts


def test_a_rerun_of_a_finished_dataset_keeps_its_figure_and_report(ds, capsys):
    ds.report()
    stamps = {p: p.stat().st_mtime_ns for p in (ds.path / "report.md", ds.path / "stability.png")}
    assert main(["run", str(ds.path / "experiment.toml"), "--out", str(ds.path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "0 computed" in out and "unchanged" in out
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_bad_input_is_one_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="nosuchkey: not an experiment key"):
        vbmsweep.run(SMALL, out=tmp_path / "x", progress=False, nosuchkey=1)
    with pytest.raises(ConfigError, match="b_n"):
        vbmsweep.run(SMALL, out=tmp_path / "x", progress=False, b_n=-1.0)
    with pytest.raises(DatasetError, match="not a dataset folder"):
        vbmsweep.open(tmp_path)
    assert not (tmp_path / "x").exists()


def test_the_toml_writer_round_trips_every_shipped_experiment():
    import tomllib
    from pathlib import Path

    from vbmsweep.api import to_toml

    for f in sorted(Path(__file__).resolve().parents[1].glob("experiments/*.toml")):
        doc = tomllib.loads(f.read_text())
        assert tomllib.loads(to_toml(doc)) == doc, f.name
    assert np.isnan(tomllib.loads(to_toml({"x": float("nan")}))["x"])


def test_any_parquet_reader_opens_dataset_runs(ds):
    # after report: figures, compare/ and counterexamples.parquet sit beside runs/, never in it
    import duckdb
    import pandas as pd
    import pyarrow.dataset as pads

    ds.report()  # its figures, compare/ and counterexamples.parquet: beside runs/
    want = ds.to_pandas()
    got = {"pandas": pd.read_parquet(ds.path / "runs"),
           "pyarrow": pads.dataset(ds.path / "runs").to_table().to_pandas(),
           "duckdb": duckdb.sql(f"SELECT * FROM read_parquet('{ds.path}/runs/*.parquet')").df()}
    for reader, df in got.items():
        df = df.sort_values("run_id").reset_index(drop=True)
        assert len(df) == len(want) and df["run_id"].tolist() == want["run_id"].tolist(), reader
        assert np.array_equal(df["final_error_m"].to_numpy(), want["final_error_m"].to_numpy()), reader
    assert sorted(p.name for p in (ds.path / "runs").iterdir()) == [f"chunk-{i:06d}.parquet" for i in range(1)]


def test_a_dataset_of_the_layout_before_runs_opens_and_a_resume_moves_it(tmp_path, capsys):
    import shutil

    from vbmsweep.sweep import store

    exp = dict(SMALL, chunk_size=16)
    ds = vbmsweep.run(exp, out=tmp_path / "old", progress=False)
    want = ds.to_pandas()
    man = store.read_manifest(ds.path)
    for i, rec in man["chunks"].items():  # as an earlier vbmsweep wrote it: chunks beside the manifest
        shutil.move(ds.path / rec["file"], ds.path / store.chunk_name(int(i)))
        rec["file"] = store.chunk_name(int(i))
    store.write_manifest(ds.path, man)
    (ds.path / "runs").rmdir()
    assert vbmsweep.open(ds.path).to_pandas().equals(want)  # read where the manifest says
    capsys.readouterr()
    again = vbmsweep.run(exp, out=tmp_path / "old", progress=False)  # the resume moves them into runs/
    assert "recomputing" not in capsys.readouterr().err
    assert again.to_pandas().equals(want)
    assert len(store.chunk_files(ds.path)) == 2 and not store.legacy_chunk_files(ds.path)
    assert all(r["file"].startswith("runs/") for r in store.read_manifest(ds.path)["chunks"].values())
