"""Bad input and a hostile environment through the installed CLI (subprocess): each case exits
with its code, prints a single line on stderr, no traceback, and writes or loses nothing."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

EXE = str(Path(sys.executable).with_name("vbmsweep"))
OK = 'name = "c"\nhorizon_s = 30.0\nchunk_size = 2\n[design.axes]\nu_switch_v = [10.0, 14.0, 12.0]\n'


def _tree(root: Path):
    return sorted((str(p.relative_to(root)), p.stat().st_size) for p in root.rglob("*") if p.is_file())


def _cli(args, cwd, timeout=300):
    return subprocess.run([EXE, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})


def _one_line(r, code):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == code, (r.returncode, r.stderr)
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


CASES = [
    (["run", "ok.toml", "--out", "afile"], 2, "is a file"),
    (["run", "ok.toml", "--out", "afile/sub"], 2, "afile is a file"),
    (["run", "bin.toml"], 2, "not a UTF-8 text file"),
    (["run", "ok.toml", "--out", "d", "--devices", "0"], 2, "--devices = 0"),
    (["run", "ok.toml", "--out", "d", "--devices", "-1"], 2, "--devices = -1"),
    (["run", "ok.toml", "--out", "d", "--devices", "4096"], 2, "--devices = 4096"),
    (["simulate", "--set", "ts_s=1e-9"], 2, "at most 2147418112 control periods"),
    (["simulate", "--plot", "nowhere/x.png"], 2, "does not exist"),
    (["simulate", "--csv", "nowhere/x.csv"], 2, "does not exist"),
    (["report", "data", "--confirm", "--max-confirm", "-1"], 2, "--max-confirm = -1 must be >= 0"),
    (["compare", "data", "--max-confirm-fine", "-2"], 2, "--max-confirm-fine = -2 must be >= 0"),
    (["simulate", "--set", "horizon_s=1e6", "--set", "ts_s=0.01", "--csv", "t.csv"], 2, "at most 20000000"),
    (["bench", "--chunk-size", "0"], 2, "--chunk-size"),
    (["query", "data", ""], 2, "the SQL is empty"),
    (["query", "data", "SELECT 1", "--max-rows", "-1"], 2, "--max-rows"),
    (["refine", "ok.toml", "--out", "afile"], 2, "is a file"),
    (["simulate", "--set", "motor_r_ohm=2"], 2, "0.9869] ohm"),
    (["run", "empty_out.toml"], 2, "an empty path"),
    (["run", "shadow.toml"], 2, "also set in [base]"),
    (["simulate", "--set", "u_switch_v=1e-40", "--dtype", "float32"], 2, "'u_switch_v' = 1e-40 is outside"),
    (["simulate", "--set", "a_m=1e-320"], 2, "float64 holds it only from 2.22507e-308 m up"),
]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("errors")
    (d / "ok.toml").write_text(OK)
    (d / "bin.toml").write_bytes(b"\x00\x01\x02\xff")
    (d / "afile").write_text("x")
    (d / "shadow.toml").write_text(OK + "[base]\nu_switch_v = 11.0\n")
    (d / "empty_out.toml").write_text(OK.replace('name = "c"', 'name = "c"\noutput = ""'))
    assert _cli(["run", "ok.toml", "--out", "data", "--no-progress", "--no-figure"], d).returncode == 0
    return d


@pytest.mark.parametrize("args, code, text", CASES, ids=[" ".join(c[0][:3]) for c in CASES])
def test_one_line_errors(workdir, args, code, text):
    before = _tree(workdir)
    line = _one_line(_cli(args, workdir), code)
    assert text in line
    assert _tree(workdir) == before  # nothing written, nothing lost


@pytest.mark.slow
def test_unreachable_scheduler_is_refused_before_anything_is_written(workdir):
    r = _cli(["run", "ok.toml", "--out", "sched", "--scheduler", "tcp://127.0.0.1:9", "--no-progress"], workdir)
    assert "cannot reach a Dask scheduler" in _one_line(r, 2)
    assert not (workdir / "sched" / "manifest.json").exists()


@pytest.mark.parametrize("damage", [b"{\"experiment\": ", b"[1, 2, 3]", b"", b'{"name": "not ours"}'])
def test_a_manifest_that_is_not_vbmsweeps_is_never_replaced(workdir, damage):
    out = workdir / "data"
    before = (out / "manifest.json").read_bytes()
    try:
        (out / "manifest.json").write_bytes(damage)
        tree = _tree(workdir)
        for extra in ([], ["--force"]):
            r = _cli(["run", "ok.toml", "--out", "data", "--no-progress", "--no-figure", *extra], workdir)
            assert "not a vbmsweep manifest" in _one_line(r, 2)
            assert _tree(workdir) == tree and (out / "manifest.json").read_bytes() == damage
    finally:
        (out / "manifest.json").write_bytes(before)


@pytest.mark.slow
def test_a_lost_manifest_means_the_chunks_are_recomputed(tmp_path):
    import vbmsweep

    (tmp_path / "ok.toml").write_text(OK)
    assert _cli(["run", "ok.toml", "--out", "data", "--no-progress", "--no-figure"], tmp_path).returncode == 0
    rows = vbmsweep.load(tmp_path / "data")
    (tmp_path / "data" / "manifest.json").unlink()
    r = _cli(["run", "ok.toml", "--out", "data", "--no-progress", "--no-figure"], tmp_path)
    assert r.returncode == 0 and "no manifest vouches for the chunk files" in r.stderr and "Traceback" not in r.stderr
    assert "(3 runs: 3 computed" in r.stdout
    assert vbmsweep.load(tmp_path / "data").equals(rows)


def test_ctrl_c_exits_130_with_one_line(tmp_path):
    # slow on purpose (~55 h per run, per-period engine, 3 chunks; the test takes 16-19 s): the signal comes once the
    # first chunk is on disk, so the run is still simulating the second
    (tmp_path / "slow.toml").write_text(OK.replace("horizon_s = 30.0", "horizon_s = 200000.0")
                                        .replace("[10.0, 14.0, 12.0]", "[10.0, 14.0, 12.0, 11.0, 13.0, 9.0]"))
    # the installed command's entry point, with the default SIGINT handler first: a suite started in the
    # background (`cmd &` without job control) ignores SIGINT, and its children would inherit that
    entry = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
             "from vbmsweep.cli.console import console; sys.argv[0] = 'vbmsweep'; console()")
    p = subprocess.Popen([sys.executable, "-c", entry, "run", "slow.toml", "--out", "d", "--no-progress", "--no-figure",
                          "--no-leap"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    for _ in range(3000):
        if list((tmp_path / "d" / "runs").glob("chunk-*.parquet")):
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=300)[1]
    assert p.returncode == 130 and "Traceback" not in err
    assert err.strip().splitlines()[-1].endswith("interrupted; re-run to resume (finished chunks are kept)")
    assert not list((tmp_path / "d" / "runs").glob("chunk-*.tmp*"))
    assert 1 <= len(list((tmp_path / "d" / "runs").glob("chunk-*.parquet"))) < 3  # interrupted mid-way


def _full_disk(*args, **kwargs):
    raise OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")


@pytest.mark.slow
def test_a_full_disk_is_one_line_naming_the_chunk_and_leaves_no_partial_file(tmp_path, monkeypatch, capsys):
    # the real thing (a 60 kB tmpfs, as root) printed the same line; pyarrow's error carries no errno
    # attribute and no file name, only the text
    import pyarrow.parquet as pq

    from vbmsweep.cli import main

    (tmp_path / "ok.toml").write_text(OK)
    monkeypatch.setattr(pq, "write_table", _full_disk)
    assert main(["run", str(tmp_path / "ok.toml"), "--out", str(tmp_path / "d"), "--no-progress", "--no-figure"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert "chunk-000000.parquet: No space left on device; free space there" in err[0]
    assert not [p for p in (tmp_path / "d").iterdir() if ".tmp-" in p.name]  # the partial temporary is gone


def test_a_figure_on_a_full_disk_names_its_file(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from vbmsweep.viz.plots import save_figure

    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **k: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    with pytest.raises(OSError) as exc:
        save_figure(Figure(), tmp_path / "x.png")
    assert exc.value.filename == str(tmp_path / "x.png") and exc.value.errno == 28


def test_an_atomic_text_write_on_a_full_disk_names_the_file_and_leaves_nothing(tmp_path, monkeypatch):
    from vbmsweep.sweep import store

    def full(self, *a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(OSError) as exc:
        store.write_text_atomic(tmp_path / "experiment.toml", "x")
    assert exc.value.filename == str(tmp_path / "experiment.toml") and exc.value.errno == 28
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary
