"""A hostile corpus: experiment files, CLI arguments, SQL, damaged datasets and signals.

Every case checks the exit code, one line on stderr (or one warning line and the right rows, for a
reader that can go on), no traceback, and that no byte changed outside what the command may write.
Bulk cases call :func:`vbmsweep.cli.main` in-process; signals and the entry point go through a
subprocess.  The time limits (a query's ``--timeout-s``, a signal's exit) are asserted with margins
for a loaded 2-core CI machine."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import vbmsweep
from vbmsweep.cli import main as _cli_main
from vbmsweep.sweep import store
from vbmsweep.sweep.config import ConfigError, canonical_sha256, parse
from vbmsweep.sweep.runner import run_experiment

EXP = """
name = "h"
horizon_s = 60.0
chunk_size = 2
[design]
kind = "grid"
[design.axes]
u_switch_v = [6.0, 10.0, 14.0]
e0_m = [1.0, 2.0]
"""
N_RUNS = 6
ENTRY = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
         "from vbmsweep.cli.console import console; sys.argv[0] = 'vbmsweep'; console()")
"""The installed command's entry point, with the default SIGINT handler first: a suite started in
the background (`cmd &` without job control) ignores SIGINT, and vbmsweep keeps an ignored SIGINT
ignored, as Unix commands do."""


def main(argv) -> int:
    """The CLI in-process; argparse's own errors end in SystemExit, whose code is the exit code."""
    try:
        return _cli_main(argv)
    except SystemExit as exc:
        return exc.code


def _tree(root: Path) -> dict[str, str]:
    """Every file under ``root`` (symbolic links as their target) with the sha256 of its bytes."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "-> " + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _chunks(root: Path) -> dict[str, str]:
    """The chunk files of :func:`_tree` (the manifest also holds the time of its last update)."""
    return {k: v for k, v in _tree(root).items() if k.startswith("chunk-")}


def _one_line(capsys, code: int, got: int) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert got == code, err
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A sound three-chunk dataset, never modified (each test works on a copy)."""
    out = tmp_path_factory.mktemp("hostile") / "clean"
    run_experiment(parse(EXP, output=out), progress=False)
    return out


@pytest.fixture(scope="module")
def other(tmp_path_factory):
    """A dataset of another experiment (another seed is not enough: grids ignore it; another axis)."""
    out = tmp_path_factory.mktemp("hostile") / "other"
    run_experiment(parse(EXP.replace("e0_m = [1.0, 2.0]", "e0_m = [1.5, 2.5]"), output=out), progress=False)
    return out


@pytest.fixture
def ds(clean, tmp_path, monkeypatch):
    """A private copy of the clean dataset; the current folder is an empty sibling folder."""
    d = tmp_path / "d"
    shutil.copytree(clean, d, symlinks=True)
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    return d


# ---------------------------------------------------------------------------------------------
# experiment files

def _deep(n: int, open_: str, close: str, inner: str = "1") -> str:
    return "x = " + open_ * n + inner + close * n + "\n"


EXPERIMENT_FILES = {
    "5000-digit integer": "name = \"e\"\nseed = " + "9" * 5000 + "\n",
    "5000-digit integer in an axis": EXP.replace("[6.0, 10.0, 14.0]", "[" + "7" * 5000 + "]"),
    "arrays nested 50 000 deep": _deep(50_000, "[", "]"),
    "inline tables nested 50 000 deep": "x = " + "{a = " * 50_000 + "1" + "}" * 50_000 + "\n",
    "arrays nested 900 deep": _deep(900, "[", "]"),
    "not TOML": "name = \n",
    "unterminated string": 'name = "h\n',
    "duplicate key": 'name = "a"\nname = "b"\n',
    "binary": b"\x00\x01\x02\xff\xfe",
    "UTF-16": EXP.encode("utf-16"),
    "empty file": "",
    "only comments": "# nothing here\n",
    "unknown top key": EXP + "colour = 3\n",
    "name missing": EXP.replace('name = "h"', ""),
    "name with a slash": EXP.replace('name = "h"', 'name = "../up"'),
    "horizon_s a string": EXP.replace("horizon_s = 60.0", 'horizon_s = "60"'),
    "horizon_s negative": EXP.replace("horizon_s = 60.0", "horizon_s = -60.0"),
    "horizon_s nan": EXP.replace("horizon_s = 60.0", "horizon_s = nan"),
    "horizon_s inf": EXP.replace("horizon_s = 60.0", "horizon_s = inf"),
    "horizon_s zero": EXP.replace("horizon_s = 60.0", "horizon_s = 0.0"),
    "ts_s zero": EXP + "ts_s = 0.0\n",
    "too many periods": EXP.replace("horizon_s = 60.0", "horizon_s = 1e12"),
    "chunk_size zero": EXP.replace("chunk_size = 2", "chunk_size = 0"),
    "chunk_size negative": EXP.replace("chunk_size = 2", "chunk_size = -4"),
    "chunk_size float": EXP.replace("chunk_size = 2", "chunk_size = 2.5"),
    "chunk_size 2^40": EXP.replace("chunk_size = 2", "chunk_size = 1099511627776"),
    "seed a boolean": EXP + "seed = true\n",
    "seed 2^70": EXP + "seed = 1180591620717411303424\n",
    "empty axis": EXP.replace("[6.0, 10.0, 14.0]", "[]"),
    "axis of strings": EXP.replace("[6.0, 10.0, 14.0]", '["six"]'),
    "axis out of range": EXP.replace("[6.0, 10.0, 14.0]", "[1e9]"),
    "axis nan": EXP.replace("[6.0, 10.0, 14.0]", "[nan]"),
    "unknown parameter axis": EXP + "colour_v = [1.0]\n",
    "unknown design kind": EXP.replace('kind = "grid"', 'kind = "magic"'),
    "linspace of 10^9 points": EXP.replace("[6.0, 10.0, 14.0]", "{ linspace = [2.0, 14.0, 1000000000] }"),
    "normal std 1e308": ('name = "s"\n[design]\nkind = "random"\nn = 4\n'
                         "[design.axes]\nu_switch_v = { dist = \"normal\", mean = 10.0, std = 1e308 }\n"),
    "normal std negative": ('name = "s"\n[design]\nkind = "random"\nn = 4\n'
                            "[design.axes]\nu_switch_v = { dist = \"normal\", mean = 10.0, std = -1.0 }\n"),
    "output empty": EXP + 'output = ""\n',
    "output a number": EXP + "output = 3\n",
    "scenarios not a list": EXP + "scenarios = 3\n",
    "scenario without a name": EXP + "[[scenarios]]\nf_dist_n = 0.1\n",
    "base shadowing an axis": EXP + "[base]\nu_switch_v = 11.0\n",
    "use_observer a string": EXP + 'use_observer = "yes"\n',
    "method unknown": EXP + 'method = "euler"\n',
    "dtype unknown": EXP + 'dtype = "float16"\n',
}


@pytest.mark.parametrize("name", sorted(EXPERIMENT_FILES))
def test_a_malformed_experiment_file_is_one_line_and_exit_2(name, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    body = EXPERIMENT_FILES[name]
    f = tmp_path / "bad.toml"
    f.write_bytes(body if isinstance(body, bytes) else body.encode())
    before = _tree(tmp_path)
    got = main(["run", "bad.toml", "--out", "out", "--no-progress", "--no-figure"])
    line = _one_line(capsys, 2, got)
    assert line.startswith("vbmsweep run: error:") and len(line) < 2000
    assert _tree(tmp_path) == before  # no dataset, no partial file


def test_an_oversized_experiment_is_refused_by_its_size_before_it_is_read(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "big.toml"
    f.write_text(EXP + ("# padding\n" * 120_000))  # 1.2 MB of comments: a valid experiment, too large
    line = _one_line(capsys, 2, main(["run", "big.toml", "--out", "out", "--no-progress"]))
    assert "larger than 1,048,576 bytes" in line and not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "directory", "missing", "dev-null"])
def test_an_experiment_that_is_not_a_regular_file_is_refused_without_reading(kind, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    path = {"dev-zero": "/dev/zero", "dev-null": "/dev/null"}.get(kind, str(tmp_path / "x.toml"))
    if kind == "fifo":
        os.mkfifo(path)  # no writer: a plain open() would block forever
    elif kind == "directory":
        os.mkdir(path)
    t0 = time.monotonic()
    line = _one_line(capsys, 2, main(["run", path, "--out", "out", "--no-progress"]))
    assert time.monotonic() - t0 < 10
    assert ("not a regular file" in line or "cannot read" in line) and path in line
    assert not (tmp_path / "out").exists()


def test_numbers_compare_by_value_in_the_experiments_identity():
    a = parse(EXP, output="x")
    b = parse(EXP.replace("horizon_s = 60.0", "horizon_s = 60").replace("[6.0, 10.0, 14.0]", "[6, 10, 14]"),
              output="x")
    c = parse(EXP.replace("horizon_s = 60.0", "horizon_s = 60.5"), output="x")
    assert a.sha256 == b.sha256 != c.sha256
    assert canonical_sha256({"h": 600}) == canonical_sha256({"h": 600.0}) != canonical_sha256({"h": 600.5})
    with pytest.raises(ConfigError, match="nested too deep"):
        parse(_deep(50_000, "[", "]"))


# ---------------------------------------------------------------------------------------------
# CLI arguments: each refused with exit 2 before any work, writing nothing

CLI_CASES = [
    (["nosuchcommand"], "invalid choice"),
    (["run", "exp.toml", "--scheduler"], "expected one argument"),
    (["run", "exp.toml", "--devices", "two"], "--devices"),
    (["run", "exp.toml", "--out", ""], "--out"),
    (["run", "exp.toml", "--out", "/proc/vbmsweep-out"], "/proc"),
    (["run", "exp.toml", "--out", "afile"], "is a file"),
    (["run", "exp.toml", "--bogus-flag"], "--bogus-flag"),
    (["simulate", "--plot", "/proc/x.png"], "/proc"),
    (["simulate", "--csv", "/proc/x.csv"], "/proc"),
    (["simulate", "--set", "u_switch_v"], "name=value"),
    (["simulate", "--set", "u_switch_v=abc"], "u_switch_v"),
    (["simulate", "--set", "u_switch_v=nan"], "u_switch_v"),
    (["simulate", "--set", "u_switch_v=1e999"], "u_switch_v"),
    (["audit", "--md", "/proc/audit.md"], "/proc"),
    (["falsify", "--out", "/proc/f"], "/proc"),
    (["query", "D", "SELECT 1", "--timeout-s", "0"], "--timeout-s"),
    (["query", "D", "SELECT 1", "--timeout-s", "-1"], "--timeout-s"),
    (["query", "D", "SELECT 1", "--timeout-s", "nan"], "--timeout-s"),
    (["query", "D", "SELECT 1", "--timeout-s", "1e9"], "--timeout-s"),
    (["query", "D", "SELECT 1", "--memory-limit", "lots"], "--memory-limit"),
    (["query", "D", "SELECT 1", "--memory-limit", "1KB"], "--memory-limit"),
    (["query", "D", "SELECT 1", "--memory-limit", "400%"], "--memory-limit"),
    (["query", "D", "SELECT 1", "--csv", "--json"], "not allowed with"),
    (["query", "nodata", "SELECT 1"], "not a dataset folder"),
    (["query", "afile", "SELECT 1"], "not a dataset folder"),
    (["map", "nodata", "--x", "u_switch_v", "--y", "e0_m", "--out", "m.png"], "not a dataset folder"),
    (["map", "D", "--x", "u_switch_v", "--y", "e0_m", "--out", "/proc/m.png"], "/proc"),
    (["map", "D", "--x", "nosuchcolumn", "--y", "e0_m", "--out", "m.png"], "nosuchcolumn"),
    (["compare", "nodata"], "not a dataset folder"),
    (["compare", "plain"], "not a dataset folder"),
    (["compare", "D", "--out-dir", "/proc/c"], "/proc"),
    (["energy-report", "nodata"], "not a dataset folder"),
    (["energy-report", "plain"], "not a dataset folder"),
    (["report", "nodata"], "not a dataset folder"),
    (["report", "plain"], "not a dataset folder"),
    (["bounds", "--b-n", "-1", "--e-alpha-m", "1"], "--b-n"),
    (["bench", "--runs", "0"], "--runs"),
]


@pytest.mark.parametrize("args, text", CLI_CASES, ids=[" ".join(a[:4]) for a, _ in CLI_CASES])
def test_bad_arguments_are_one_line_exit_2_and_write_nothing(args, text, ds, capsys):
    cwd = Path.cwd()
    (cwd / "exp.toml").write_text(EXP)
    (cwd / "afile").write_text("x")
    (cwd / "plain").mkdir()
    before = _tree(cwd), _tree(ds)
    t0 = time.monotonic()
    line = _one_line(capsys, 2, main([str(ds) if a == "D" else a for a in args]))
    assert text in line, line
    assert time.monotonic() - t0 < 30  # refused before any simulation
    assert (_tree(cwd), _tree(ds)) == before


# ---------------------------------------------------------------------------------------------
# SQL: nothing but one SELECT over `runs`; nothing written anywhere

HOSTILE_SQL = [
    "EXPLAIN ANALYZE COPY (SELECT 42 AS x) TO '{d}/runs/chunk-000001.parquet' (FORMAT parquet, USE_TMP_FILE false)",
    "EXPLAIN ANALYZE CREATE TABLE t AS SELECT 1",
    "EXPLAIN SELECT 1",
    "EXPLAIN ANALYZE SELECT 1",
    "COPY runs TO '{d}/runs/chunk-000099.parquet' (FORMAT parquet)",
    "COPY (SELECT * FROM runs) TO 'stolen.csv'",
    "COPY runs FROM '{d}/runs/chunk-000000.parquet'",
    "DROP VIEW runs",
    "DROP TABLE runs",
    "CREATE TABLE t AS SELECT * FROM runs",
    "CREATE VIEW v AS SELECT 1",
    "CREATE MACRO m(x) AS x",
    "CREATE SECRET s (TYPE s3, KEY_ID 'k', SECRET 's')",
    "INSERT INTO runs VALUES (1)",
    "UPDATE runs SET run_id = 0",
    "DELETE FROM runs",
    "ALTER VIEW runs RENAME TO r",
    "ATTACH '{d}/x.db' AS x",
    "ATTACH ':memory:' AS m",
    "DETACH memory",
    "USE memory",
    "INSTALL httpfs",
    "LOAD httpfs",
    "UPDATE EXTENSIONS",
    "SET enable_external_access = true",
    "SET lock_configuration = false",
    "RESET memory_limit",
    "PRAGMA enable_profiling",
    "CALL pragma_version()",
    "CHECKPOINT",
    "VACUUM",
    "BEGIN TRANSACTION",
    "EXPORT DATABASE '{d}/export'",
    "IMPORT DATABASE '{d}'",
    "PIVOT runs ON scenario USING count(*)",
    "SELECT * FROM (PIVOT runs ON scenario USING count(*))",
    "SELECT 1; SELECT 2",
    "SELECT 1; COPY runs TO 'x.csv'",
    "SELECT * FROM read_text('/etc/passwd')",
    "SELECT * FROM read_blob('{d}/manifest.json')",
    "SELECT * FROM read_csv('/etc/passwd', sep = ':')",
    "SELECT * FROM read_json_auto('{d}/manifest.json')",
    "SELECT * FROM read_parquet('{d}/runs/chunk-000000.parquet')",
    "FROM '{d}/runs/chunk-000000.parquet'",
    "SELECT * FROM parquet_metadata('{d}/runs/chunk-000000.parquet')",
    "SELECT * FROM glob('*')",
    "SELECT * FROM sniff_csv('/etc/passwd')",
    "SELECT * FROM query('COPY runs TO ''x.csv''')",
    "SELECT * FROM duckdb_extensions()",
    "SELECT getenv('HOME')",
    "   ",
    "-- only a comment",
    "SELECT",
]


@pytest.mark.parametrize("sql", HOSTILE_SQL)
def test_sql_other_than_one_select_is_refused_and_writes_nothing(sql, ds, capsys):
    cwd = Path.cwd()
    before = _tree(ds), _tree(cwd), _tree(ds.parent)
    line = _one_line(capsys, 2, main(["query", str(ds), sql.format(d=ds)]))
    assert line.startswith("vbmsweep query: error:")
    assert (_tree(ds), _tree(cwd), _tree(ds.parent)) == before  # every chunk byte-identical, nothing new
    assert main(["query", str(ds), "SELECT count(*) AS n, count(DISTINCT run_id) AS k FROM runs", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"n": N_RUNS, "k": N_RUNS}]


@pytest.mark.parametrize("sql", [
    "SELECT count(*) FROM runs",
    "WITH a AS (SELECT u_switch_v FROM runs) SELECT max(u_switch_v) FROM a",
    "FROM runs SELECT run_id LIMIT 1",
    "DESCRIBE runs",
    "SUMMARIZE runs",
    "SHOW TABLES",
    "SELECT current_setting('enable_external_access') AS ext",
    "SELECT 1 -- ; COPY runs TO 'x.csv'",
    "PIVOT runs ON scenario IN ('nominal') USING count(*)",
    "SELECT * FROM (PIVOT runs ON e0_m IN (1.0, 2.0) USING count(*))",
])
def test_reads_answer_and_write_nothing(sql, ds, capsys):
    cwd = Path.cwd()
    before = _tree(ds), _tree(cwd)
    assert main(["query", str(ds), sql]) == 0, capsys.readouterr().err
    out = capsys.readouterr()
    assert "Traceback" not in out.err and out.out.strip()
    if "enable_external_access" in sql:
        assert "false" in out.out.lower()
    assert (_tree(ds), _tree(cwd)) == before


def test_the_forged_chunk_attack_leaves_the_chunks_and_a_resume_detects_a_hand_made_forgery(ds, capsys):
    man = store.read_manifest(ds)
    sha = man["sha256"]
    victim = store.chunk_path(ds, 1)
    forge = (f"EXPLAIN ANALYZE COPY (SELECT * REPLACE (-0.683 AS final_error_m) FROM runs WHERE run_id BETWEEN 2 AND 3) "
             f"TO '{victim}' (FORMAT parquet, USE_TMP_FILE false, "
             f"KV_METADATA {{'vbmsweep.experiment_sha256': '{sha}'}})")
    before = _tree(ds)
    _one_line(capsys, 2, main(["query", str(ds), forge]))
    assert _tree(ds) == before
    # the same forgery by hand (what the query could not do): same rows but one value, same metadata
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    table = pq.read_table(victim)
    col = table.column_names.index("final_error_m")
    forged = table.set_column(col, "final_error_m", pc.negate(table.column("final_error_m")))
    pq.write_table(forged.replace_schema_metadata(table.schema.metadata), victim)
    assert pq.read_metadata(victim).metadata[b"vbmsweep.experiment_sha256"] == sha.encode()
    _one_line(capsys, 2, main(["query", str(ds), "SELECT count(*) FROM runs"]))
    with pytest.raises(store.DatasetError, match="chunk-000001.parquet"):
        vbmsweep.load(ds)
    exp = parse(EXP, output=ds)
    run_experiment(exp, progress=False)
    err = capsys.readouterr().err
    assert "recomputing chunk-000001.parquet" in err and "damaged or replaced" in err
    assert _chunks(ds) == {k: v for k, v in before.items() if k.startswith("chunk-")}  # the forgery is gone


def _data_page_offset(path: Path, column: str) -> tuple[int, int]:
    import pyarrow.parquet as pq

    md = pq.ParquetFile(path).metadata
    rg = md.row_group(0)
    for j in range(rg.num_columns):
        c = rg.column(j)
        if c.path_in_schema == column:
            return c.data_page_offset, c.total_compressed_size
    raise KeyError(column)


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x40
    path.write_bytes(bytes(data))


def test_a_flipped_byte_in_a_data_page_is_found_by_load_query_and_resume(ds, capsys):
    victim = store.chunk_path(ds, 2)
    start, size = _data_page_offset(victim, "final_error_m")
    clean_chunks = _chunks(ds)
    _flip(victim, start + size - 3)  # inside the page's values, past its header
    with pytest.raises(store.DatasetError, match="chunk-000002.parquet"):
        vbmsweep.load(ds)
    assert "chunk-000002.parquet" in _one_line(capsys, 2, main(["query", str(ds), "SELECT * FROM runs"]))
    run_experiment(parse(EXP, output=ds), progress=False)
    assert "recomputing chunk-000002.parquet" in capsys.readouterr().err
    assert _chunks(ds) == clean_chunks


def test_page_checksums_catch_a_flip_even_where_the_manifest_was_rewritten_to_match(ds, capsys):
    # the second layer: a flip whose file hash was re-recorded is still caught by the page's CRC
    victim = store.chunk_path(ds, 0)
    start, size = _data_page_offset(victim, "final_error_m")
    _flip(victim, start + size - 3)
    man = store.read_manifest(ds)
    man["chunks"]["0"]["sha256"] = store.file_sha256(victim)
    store.write_manifest(ds, man)
    with pytest.raises(store.DatasetError, match="chunk-000000.parquet"):
        vbmsweep.load(ds)
    assert "chunk-000000.parquet" in _one_line(capsys, 2, main(["query", str(ds), "SELECT * FROM runs"]))


@pytest.mark.parametrize("sql, limit", [
    ("WITH RECURSIVE r(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM r) SELECT max(i) FROM r", "time"),
    ("SELECT count(*) FROM range(100000000000) a", "time"),
    ("SELECT a.range, b.range FROM range(100000) a, range(100000) b ORDER BY random() LIMIT 1", "either"),
])
def test_a_runaway_query_stops_at_its_limits_in_one_line(sql, limit, ds, capsys):
    t0 = time.monotonic()
    got = main(["query", str(ds), sql, "--timeout-s", "2", "--memory-limit", "64MiB"])
    elapsed = time.monotonic() - t0
    line = _one_line(capsys, 1, got)
    assert elapsed < 15, elapsed
    if limit == "time":
        assert "time limit of 2 s (--timeout-s)" in line
    else:
        assert "--timeout-s" in line or "--memory-limit" in line
    assert not list(Path.cwd().iterdir())


@pytest.mark.slow
def test_an_expression_duckdb_cannot_interrupt_still_ends_the_command_near_its_timeout(ds, tmp_path):
    # a huge regexp_replace does not check for interrupts: the command gives up waiting for it a
    # second after the limit and exits, which ends the query with the process
    sql = "SELECT length(regexp_replace(repeat('ab', 250000000), 'a', 'c', 'g'))"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", ENTRY, "query", str(ds), sql, "--timeout-s", "1"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "time limit of 1 s (--timeout-s)" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and time.monotonic() - t0 < 8


def test_query_creates_no_cache_folder_and_writes_list_cells_of_any_type(ds, tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XDG_", "JAX_COMPILATION_CACHE"))}
    r = subprocess.run([sys.executable, "-c", ENTRY, "query", str(ds), "SELECT ['a', 'b'] AS s, [1.5, 'nan'::DOUBLE] AS f",
                        "--csv"], cwd=tmp_path, capture_output=True, text=True, timeout=120, env={**env, "HOME": str(home)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["s,f", '"[""a"", ""b""]","[1.5, null]"']
    assert not any(home.iterdir())  # query compiles nothing: no ~/.cache/vbmsweep/xla


# ---------------------------------------------------------------------------------------------
# damaged datasets: readers read what the manifest lists, verified

def _damage(kind: str, ds: Path, other: Path) -> str:
    """Damage the dataset copy; returns the file a reader must name."""
    c1 = store.chunk_path(ds, 1)
    if kind == "garbage":
        c1.write_bytes(os.urandom(c1.stat().st_size))
    elif kind == "truncated":
        with open(c1, "r+b") as fh:
            fh.truncate(c1.stat().st_size // 2)
    elif kind == "zero-byte":
        c1.write_bytes(b"")
    elif kind == "foreign replacing":
        shutil.copyfile(store.chunk_path(other, 1), c1)
    elif kind == "wrong schema":
        import pandas as pd

        pd.DataFrame({"x": [1, 2]}).to_parquet(c1)
    elif kind == "symlink":
        real = ds.parent / "elsewhere.parquet"
        shutil.copyfile(c1, real)
        c1.unlink()
        c1.symlink_to(real)
    elif kind == "symlink to a system file":
        c1.unlink()
        c1.symlink_to("/etc/passwd")
    elif kind == "missing":
        c1.unlink()
    elif kind == "a directory":
        c1.unlink()
        c1.mkdir()
    elif kind == "unreadable":
        if os.geteuid() == 0:
            pytest.skip("root reads any file")
        c1.chmod(0)
    return c1.name


DAMAGES = ["garbage", "truncated", "zero-byte", "foreign replacing", "wrong schema", "symlink",
           "symlink to a system file", "missing", "a directory"]


@pytest.mark.parametrize("kind", DAMAGES)
def test_readers_refuse_a_damaged_listed_chunk_naming_it(kind, ds, other, capsys):
    name = _damage(kind, ds, other)
    before = _tree(ds), _tree(Path.cwd())
    for argv in (["query", str(ds), "SELECT count(*) FROM runs"],
                 ["map", str(ds), "--x", "u_switch_v", "--y", "e0_m", "--out", "m.png"],
                 ["compare", str(ds), "--no-confirm"],
                 ["report", str(ds)],
                 ["energy-report", str(ds)]):
        line = _one_line(capsys, 2, main(argv))
        assert name in line, (argv[0], line)
    with pytest.raises(store.DatasetError, match=name):
        vbmsweep.load(ds)
    assert (_tree(ds), _tree(Path.cwd())) == before  # nothing written, the damage left for run to repair


@pytest.mark.parametrize("kind", DAMAGES)
def test_a_resume_recomputes_a_damaged_chunk_and_only_it(kind, ds, other, clean, capsys):
    name = _damage(kind, ds, other)
    if kind == "a directory":  # not vbmsweep's to delete: one line, nothing touched
        before = _tree(ds)
        f = Path.cwd() / "exp.toml"
        f.write_text(EXP)
        line = _one_line(capsys, 2, main(["run", str(f), "--out", str(ds), "--no-progress", "--no-figure"]))
        assert name in line and "folder" in line and _tree(ds) == before
        return
    run_experiment(parse(EXP, output=ds), progress=False)
    err = capsys.readouterr().err
    assert name in err or kind == "missing", err
    assert not (ds / name).is_symlink()
    assert _chunks(ds) == _chunks(clean)  # byte for byte what a clean run wrote
    assert store.recorded_chunks(store.read_manifest(ds)) == store.recorded_chunks(store.read_manifest(clean))


@pytest.mark.parametrize("kind", ["copy as chunk-000099", "foreign as chunk-000003", "stray temporary"])
def test_an_unlisted_chunk_is_left_out_with_one_warning(kind, ds, other, capsys):
    if kind == "copy as chunk-000099":
        extra = store.chunk_path(ds, 99)
        shutil.copyfile(store.chunk_path(ds, 0), extra)
    elif kind == "foreign as chunk-000003":
        extra = store.chunk_path(ds, 3)
        shutil.copyfile(store.chunk_path(other, 0), extra)
    else:
        extra = ds / (store.chunk_name(1) + ".tmp-123-4")
        shutil.copyfile(store.chunk_path(ds, 1), extra)
    before = _tree(ds)
    assert main(["query", str(ds), "SELECT count(*) AS n, count(DISTINCT run_id) AS k FROM runs", "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out) == [{"n": N_RUNS, "k": N_RUNS}]
    if kind != "stray temporary":
        lines = out.err.strip().splitlines()
        assert len(lines) == 1 and extra.name in lines[0] and "Traceback" not in out.err
    df = vbmsweep.load(ds)
    assert sorted(df["run_id"]) == list(range(N_RUNS))
    assert _tree(ds) == before


@pytest.mark.parametrize("manifest", [b"", b"{", b"[1, 2]", b'{"name": "not ours"}', b"\xff\xfe",
                                      b'{"format": "vbmsweep-dataset/2"}', "legacy"])
def test_a_missing_foreign_or_legacy_manifest_is_one_line_for_readers(manifest, ds, capsys):
    m = ds / "manifest.json"
    if manifest == "legacy":  # what an older vbmsweep wrote: no chunk records to verify against
        doc = json.loads(m.read_text())
        doc.pop("chunks")
        doc.pop("format", None)
        m.write_text(json.dumps(doc))
    else:
        m.write_bytes(manifest)
    before = _tree(ds)
    for argv in (["query", str(ds), "SELECT 1"], ["report", str(ds)], ["compare", str(ds), "--no-confirm"]):
        line = _one_line(capsys, 2, main(argv))
        assert "manifest" in line, line
    assert _tree(ds) == before


@pytest.mark.parametrize("manifest", [b"{", b'{"name": "not ours"}', b"[]"])
def test_force_never_replaces_a_manifest_that_is_not_vbmsweeps(manifest, ds, capsys):
    (ds / "manifest.json").write_bytes(manifest)
    before = _tree(ds)
    f = Path.cwd() / "exp.toml"
    f.write_text(EXP)
    line = _one_line(capsys, 2, main(["run", str(f), "--out", str(ds), "--force", "--no-progress", "--no-figure"]))
    assert "manifest" in line
    assert _tree(ds) == before


# ---------------------------------------------------------------------------------------------
# signals and the writer lock (subprocess)

SLOW = EXP.replace("horizon_s = 60.0", "horizon_s = 200000.0")  # ~55 h per run: seconds per chunk


def _start(args, cwd):
    return subprocess.Popen([sys.executable, "-c", ENTRY, *args], cwd=cwd, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})


@pytest.mark.parametrize("after_s", [0.1, 0.3, 0.5, 0.8, 1.5])
def test_ctrl_c_early_in_run_exits_130_in_one_line(after_s, tmp_path):
    (tmp_path / "slow.toml").write_text(SLOW)
    p = _start(["run", "slow.toml", "--out", "d", "--no-progress", "--no-figure", "--no-leap"], tmp_path)
    time.sleep(after_s)
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=60)[1]
    lines = err.strip().splitlines()
    assert p.returncode == 130, err
    assert len(lines) == 1 and "Traceback" not in err and "interrupted" in lines[0], err
    assert not list(tmp_path.rglob("*.tmp*"))  # no partial file


def test_ctrl_c_stops_a_running_query_with_130(ds):
    p = _start(["query", str(ds), "WITH RECURSIVE r(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM r) SELECT max(i) FROM r",
                "--timeout-s", "120"], Path.cwd())
    time.sleep(4.0)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=60)[1]
    assert p.returncode == 130 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "query" in lines[0] and "--out" not in lines[0], err
    assert time.monotonic() - t0 < 10


def test_deleting_the_lock_file_does_not_let_a_second_writer_in(tmp_path):
    (tmp_path / "slow.toml").write_text(SLOW.replace("chunk_size = 2", "chunk_size = 1"))
    first = _start(["run", "slow.toml", "--out", "d", "--no-progress", "--no-figure", "--no-leap"], tmp_path)
    try:
        for _ in range(1200):
            if (tmp_path / "d" / ".lock").exists():
                break
            time.sleep(0.05)
        (tmp_path / "d" / ".lock").unlink()
        r = subprocess.run([sys.executable, "-c", ENTRY, "run", "slow.toml", "--out", "d", "--no-progress",
                            "--no-figure", "--no-leap"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                           env={**os.environ, "JAX_PLATFORMS": "cpu"})
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        assert "another vbmsweep" in lines[0] or "in use" in lines[0] or "lock" in lines[0], lines[0]
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
