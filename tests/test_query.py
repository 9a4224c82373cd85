"""`vbmsweep query` is read-only by construction: one read statement over the dataset's own files."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vbmsweep.cli import main
from vbmsweep.sweep.config import parse
from vbmsweep.sweep.runner import run_experiment

EXP = """
name = "q"
horizon_s = 60.0
chunk_size = 4
[design]
kind = "grid"
[design.axes]
u_switch_v = [6.0, 10.0, 14.0]
e0_m = [1.0, 2.0]
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("q") / "d"
    return run_experiment(parse(EXP, output=out), progress=False)


def _files(root: Path):
    return sorted(p.relative_to(root) for p in root.rglob("*"))


@pytest.mark.parametrize("sql", [
    "COPY runs TO '{d}/chunk-999999.parquet'",
    "COPY (SELECT * FROM runs) TO 'stolen.csv'",
    "ATTACH '{d}/x.db' AS x",
    "INSTALL httpfs",
    "SELECT * FROM read_csv('/etc/passwd', sep = ':')",
    "SELECT * FROM read_parquet('{outside}')",
    "SELECT 1; SELECT 2",
    "CREATE TABLE t AS SELECT * FROM runs",
    "SET enable_external_access = true",
    "   ",
])
def test_query_refuses_anything_but_one_read(dataset, tmp_path, capsys, sql, monkeypatch):
    outside = tmp_path / "other.parquet"
    import pandas as pd

    pd.DataFrame({"a": [1]}).to_parquet(outside)
    monkeypatch.chdir(tmp_path)
    before = _files(dataset), _files(tmp_path)
    assert main(["query", str(dataset), sql.format(d=dataset, outside=outside)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vbmsweep query: error:")
    assert (_files(dataset), _files(tmp_path)) == before  # nothing written, nothing lost
    assert main(["query", str(dataset), "SELECT count(*) AS n FROM runs", "--json"]) == 0
    assert '"n":6' in capsys.readouterr().out  # the dataset still holds its 6 rows, once each


def test_read_statements_and_max_rows(dataset, capsys):
    assert main(["query", str(dataset), "WITH a AS (SELECT u_switch_v FROM runs) SELECT * FROM a ORDER BY 1",
                 "--max-rows", "2"]) == 0
    cap = capsys.readouterr()
    assert len(cap.out.strip().splitlines()) == 3 and "showing 2 of 6 rows" in cap.err
    assert main(["query", str(dataset), "SELECT 1", "--max-rows", "0"]) == 2


def test_refusal_through_the_installed_cli_has_no_traceback(dataset):
    exe = Path(sys.executable).with_name("vbmsweep")
    r = subprocess.run([str(exe), "query", str(dataset), "COPY runs TO 'x.csv'"], capture_output=True, text=True,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_csv_writes_list_columns_as_json_arrays_and_load_takes_one_name(dataset, capsys):
    import csv
    import io
    import json

    import numpy as np

    from vbmsweep.sweep.store import load

    assert main(["query", str(dataset), "SELECT run_id, alpha_errors_m FROM runs ORDER BY run_id", "--csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    ref = load(dataset, columns="alpha_errors_m")  # one name, not a list of its letters
    assert list(ref.columns) == ["alpha_errors_m"] and len(rows) == len(ref) == 6
    for row, want in zip(rows, ref["alpha_errors_m"]):
        got = json.loads(row["alpha_errors_m"])  # one JSON array per cell, on one line
        want = np.asarray(want, dtype=float)
        assert len(got) == len(want)
        np.testing.assert_array_equal(np.array([np.nan if v is None else v for v in got], float), want)
