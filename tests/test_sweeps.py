"""Experiment files, design expansion, datasets, resume after SIGKILL, metadata and queries."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import vbmsweep
from vbmsweep.cli import main
from vbmsweep.engine.metrics import LIST_METRICS
from vbmsweep.sweep import runner, store
from vbmsweep.sweep.config import ConfigError, load, parse
from vbmsweep.sweep.runner import RunError, run_experiment


def assert_same_rows(a, b):
    """Two datasets hold the same rows to the last bit (list columns element by element)."""
    lists = [c for c in LIST_METRICS if c in a]
    pd.testing.assert_frame_equal(a.drop(columns=lists), b.drop(columns=lists), check_exact=True)
    for c in lists:
        assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a[c], b[c])), c

REPO = Path(__file__).resolve().parents[1]

SMALL = """
name = "small"
seed = 7
horizon_s = 120.0
ts_s = 0.1
chunk_size = 8
[design.axes]
u_switch_v = { linspace = [2.0, 14.0, 4] }
e0_m = [-2.0, 2.0]
[monte_carlo]
replicates = 2
relative_std = { K2 = 0.05 }
[[scenarios]]
name = "calm"
[[scenarios]]
name = "load step"
step0_time_s = 30.0
step0_n = 0.02
"""


def test_grid_design_counts_order_and_lookup():
    exp = parse(SMALL)
    assert len(exp) == 4 * 2 * 2 * 2
    rows = exp.design.rows(0, len(exp))
    assert list(rows["run_id"]) == list(range(32))
    # point-major, then scenario, then replicate
    assert list(rows["scenario"][:4]) == ["calm", "calm", "load step", "load step"]
    assert list(rows["replicate"][:4]) == [0, 1, 0, 1]
    assert sorted(set(zip(rows["u_switch_v"], rows["e0_m"]))) == sorted(
        (u, e) for u in np.linspace(2, 14, 4) for e in (-2.0, 2.0))
    # lookup by index range equals the slice of the whole
    part = exp.design.rows(9, 21)
    for k, v in part.items():
        assert np.array_equal(np.asarray(v), np.asarray(rows[k])[9:21]), k
    # replicate 0 is the nominal plant, the others are perturbed by about 5 %
    assert np.all(rows["K2"][rows["replicate"] == 0] == 7.9355e3)
    pert = rows["K2"][rows["replicate"] == 1] / 7.9355e3 - 1
    assert np.all(pert != 0) and np.all(np.abs(pert) < 0.05 * 5)


@pytest.mark.parametrize("kind", ["random", "lhs", "sobol"])
def test_random_designs_are_deterministic_and_in_range(kind):
    text = f"""
name = "r"
[design]
kind = "{kind}"
n = 64
[design.axes]
u_switch_v = {{ low = 2.0, high = 14.0 }}
b_n = {{ low = 0.01, high = 0.1, dist = "loguniform" }}
"""
    a, b = parse(text), parse(text)
    ra, rb = a.design.rows(0, 64), b.design.rows(0, 64)
    assert np.array_equal(ra["u_switch_v"], rb["u_switch_v"])
    assert np.all((ra["u_switch_v"] >= 2) & (ra["u_switch_v"] <= 14))
    assert np.all((ra["b_n"] >= 0.01) & (ra["b_n"] <= 0.1))
    if kind == "lhs":  # one point in each of the 64 strata of each axis
        assert sorted(np.floor((ra["u_switch_v"] - 2) / 12 * 64).astype(int)) == list(range(64))
    c = parse(text.replace('name = "r"', 'name = "r"\nseed = 1'))
    assert not np.array_equal(ra["u_switch_v"], c.design.rows(0, 64)["u_switch_v"])


def test_normal_axis_statistics():
    exp = parse('name="n"\n[design]\nkind="random"\nn=4000\n[design.axes]\nz_ref_m={dist="normal", mean=50.0, std=5.0}')
    z = exp.design.rows(0, 4000)["z_ref_m"]
    assert abs(z.mean() - 50) < 0.5 and abs(z.std() - 5) < 0.3


BAD = [
    ('name="x"\nfoo=1', "unknown key 'foo'"),
    ('name="x"\n[design.axes]\nu_switch_v=[20.0]', "(0, 14.8] V"),
    ('name="x"\n[base]\na_m=0.0', "(0, 100] m"),
    ('name="x"\n[base]\nb_n=-1.0', "'b_n'"),
    ('name="x"\nts_s=0.0', "(0, 60] s"),
    ('name="x"\nsubsteps=0', "substeps = 0 is outside its allowed range [1, 1000]"),
    ('name="x"\n[design.axes]\ne0_m=[]', "design would be empty"),
    ('name="x"\n[design]\nkind="random"\n[design.axes]\ne0_m={low=0.0, high=1.0}', "design.n: required"),
    ('name="x"\nchunk_size=4000000', "chunk_size = 4000000 needs"),
    ('name="x"\nhorizon_s="long"', "expected a number"),
    ('name="x"\n[base]\nwhat=1.0', "unknown parameter 'what'"),
    ('name="x"\n[design.axes]\nsubsteps=[1, 2]', "cannot be swept"),
    ('name="x"\n[design.axes]\ne0_m=[60.0]', "Z(0)"),
    ('name="x"\n[design]\nkind="sobol"\nn=100\n[design.axes]\ne0_m={low=0.0, high=1.0}', "power of 2"),
    ('[base]\na_m=1.0', "name: required"),
    ('name="x"\n[monte_carlo]\nreplicates=3\nrelative_std={K1=0.9}', "(0, 0.5]"),
    ('name="x"\nmethod="euler"', "method = 'euler' is not one of exact, rk4"),
    ('name="x"\nstart="level"', "start = 'level' is not one of trimmed, neutral"),
    ('name="x"\n[[scenarios]]\nname="a"\n[[scenarios]]\nname="a"', "unique"),
]


@pytest.mark.parametrize("text, words", BAD, ids=[w for _, w in BAD])
def test_validation_names_the_key_and_range(text, words):
    with pytest.raises(ConfigError) as info:
        parse(text)
    assert words in str(info.value)
    assert "\n" not in str(info.value)


def test_cli_bad_experiment_exits_2_and_writes_nothing(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text('name="bad"\n[design.axes]\nu_switch_v=[20.0]\n')
    out = tmp_path / "out"
    assert main(["run", str(f), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "u_switch_v" in err and "(0, 14.8] V" in err
    assert not out.exists()


def _run(text, out, **kw):
    exp = parse(text, output=out)
    return run_experiment(exp, progress=False, **kw), exp


@pytest.mark.slow
def test_dataset_rows_metadata_and_reproducibility(tmp_path):
    out, exp = _run(SMALL, tmp_path / "a")
    df = vbmsweep.load(out)
    assert list(df["run_id"]) == list(range(len(exp)))
    assert len(store.chunk_files(out)) == 4
    for k in ("u_switch_v", "e0_m", "K2", "step0_n", "scenario", "diverged", "alpha_errors_m", "on_time_s"):
        assert k in df
    assert len(df["alpha_errors_m"].iloc[0]) == 8 and len(df["peak_errors_m"].iloc[0]) == 16
    # each row equals a single simulation with the same inputs
    from vbmsweep.engine.integrate import simulate_trajectory
    from vbmsweep.engine.params import make_params, n_periods

    r = df.iloc[13]
    p, _ = make_params(u_switch_v=r.u_switch_v, e0_m=r.e0_m, K2=r.K2, step0_time_s=r.step0_time_s,
                       step0_n=r.step0_n, horizon_s=120.0)
    m, _ = simulate_trajectory(p, n_periods=n_periods(120.0, 0.1))
    assert m["final_error_m"] == pytest.approx(r.final_error_m, rel=1e-12, abs=1e-12)
    assert m["switch_count"] == r.switch_count
    meta = store.read_metadata(out)
    assert "experiment" not in meta  # the text once, in experiment.toml; each chunk carries its hash
    assert (out / "experiment.toml").read_text() == SMALL
    assert meta["experiment_sha256"] == exp.sha256
    assert meta["version"] == vbmsweep.__version__
    assert meta["git_revision"] and meta["jax_version"] and meta["jax_device"].startswith("cpu")
    assert meta["xla_loop_kernels"] == "on"  # the suite imports vbmsweep before JAX starts (conftest)
    man = store.read_manifest(out)
    assert man["complete"] and man["n_runs"] == 32
    # same experiment and seed => identical rows, whatever the chunk size
    out2, _ = _run(SMALL.replace("chunk_size = 8", "chunk_size = 5"), tmp_path / "b")
    df2 = vbmsweep.load(out2)
    assert_same_rows(df, df2)


@pytest.mark.slow
def test_changed_experiment_is_refused_unless_forced(tmp_path):
    out, _ = _run(SMALL, tmp_path / "a")
    changed = SMALL.replace("seed = 7", "seed = 8")
    with pytest.raises(RunError, match="--force"):
        _run(changed, out)
    _run(changed, out, force=True)
    assert (out / "experiment.toml").read_text() == changed
    assert store.read_metadata(out)["experiment_sha256"] == parse(changed).sha256


def test_rerun_skips_finished_chunks(tmp_path):
    out, _ = _run(SMALL, tmp_path / "a")
    stamps = {p.name: p.stat().st_mtime_ns for p in store.chunk_files(out)}
    (store.chunk_path(out, 2)).unlink()
    _run(SMALL, out)
    after = {p.name: p.stat().st_mtime_ns for p in store.chunk_files(out)}
    assert set(after) == set(stamps)
    assert all(after[k] == stamps[k] for k in stamps if k != store.chunk_name(2))


KILL = """
name = "kill"
horizon_s = 1800.0
ts_s = 0.1
chunk_size = 16
[design.axes]
u_switch_v = { linspace = [2.0, 14.0, 16] }
e0_m = { linspace = [-3.0, 3.0, 12] }
"""


@pytest.mark.slow
def test_sigkill_then_resume_gives_the_uninterrupted_rows(tmp_path):
    exp_file = tmp_path / "kill.toml"
    exp_file.write_text(KILL)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "vbmsweep.cli", "run", str(exp_file), "--out", str(out), "--no-progress", "--no-figure"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(store.chunk_files(out)) < 3:
        time.sleep(0.002)  # a chunk takes tens of milliseconds: poll well inside one
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = len(store.chunk_files(out))
    assert 3 <= n_before < 12, "the run should have been killed mid-way"
    assert not store.read_manifest(out)["complete"]
    # a reader sees only complete chunk files (no partial file under a chunk name)
    partial = vbmsweep.load(out)
    assert len(partial) == 16 * n_before
    subprocess.run(cmd, cwd=REPO, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    resumed = vbmsweep.load(out)
    ref_out, _ = _run(KILL, tmp_path / "clean")
    clean = vbmsweep.load(ref_out)
    assert list(resumed["run_id"]) == list(range(192))
    # sharded (CLI: one device per core) and unsharded (in-process) runs agree to the last bit
    assert_same_rows(resumed, clean)
    assert store.read_manifest(out)["complete"]
    assert not list(out.glob(".chunk-*"))


def test_an_interrupt_lands_the_chunk_being_written_and_resume_completes(tmp_path, monkeypatch):
    # chunk files are written by a second thread while the next chunk computes: an interruption
    # during chunk 2's computation must still leave chunks 0 and 1 complete on disk
    from vbmsweep.sweep import runner

    real = runner.simulate_chunk

    def interrupted_at_2(exp, i, *a, **k):
        if i == 2:
            raise KeyboardInterrupt
        return real(exp, i, *a, **k)

    monkeypatch.setattr(runner, "simulate_chunk", interrupted_at_2)
    exp_file = tmp_path / "kill.toml"
    exp_file.write_text(KILL)
    exp = load(exp_file, output=tmp_path / "cut")
    with pytest.raises(KeyboardInterrupt):
        runner.run_experiment(exp, progress=False)
    man = store.read_manifest(exp.output)
    assert sorted(store.recorded_chunks(man)) == [0, 1]
    assert not man["complete"]
    monkeypatch.setattr(runner, "simulate_chunk", real)
    runner.run_experiment(exp, progress=False)
    ref_out, _ = _run(KILL, tmp_path / "clean")
    assert_same_rows(vbmsweep.load(exp.output), vbmsweep.load(ref_out))


def test_query_equals_pandas(tmp_path, capsys):
    out, _ = _run(SMALL, tmp_path / "a")
    df = vbmsweep.load(out)
    sql = ("SELECT scenario, count(*) AS n, avg(on_time_s) AS on_time, sum(CAST(diverged AS INT)) AS n_div "
           "FROM runs GROUP BY scenario ORDER BY scenario")
    from vbmsweep.sweep.query import query

    got = query(out, sql)
    want = df.groupby("scenario").agg(n=("run_id", "size"), on_time=("on_time_s", "mean"),
                                      n_div=("diverged", "sum")).reset_index()
    assert list(got["scenario"]) == list(want["scenario"])
    assert np.array_equal(got["n"], want["n"]) and np.array_equal(got["n_div"], want["n_div"])
    assert np.allclose(got["on_time"], want["on_time"], rtol=1e-12)
    assert main(["query", str(out), "SELECT count(*) AS n FROM runs WHERE u_switch_v > 10", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"n": int((df["u_switch_v"] > 10).sum())}]
    assert main(["query", str(out), "SELECT run_id FROM runs ORDER BY run_id LIMIT 2", "--csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["run_id", "0", "1"]
    assert main(["query", str(out), "SELECT nope FROM runs"]) == 2


def test_load_filters_and_columns(tmp_path):
    out, _ = _run(SMALL, tmp_path / "a")
    df = vbmsweep.load(out, filters=[("u_switch_v", ">", 10.0)], columns=["u_switch_v", "diverged"])
    assert list(df.columns) == ["u_switch_v", "diverged"]
    assert len(df) == 8 and np.all(df["u_switch_v"] > 10)


def test_every_disturbance_scenario_differs_from_calm():
    # the shipped disturbances.toml, each scenario on the same points (a short horizon and a few
    # points keep it quick): no scenario may give calm's rows, the constant offset included
    import tomllib

    from vbmsweep.api import experiment_of

    doc = tomllib.loads((REPO / "experiments" / "disturbances.toml").read_text())
    doc["horizon_s"] = 2400.0  # past the load steps (600 s, 1800 s) and into the ramp (900-2100 s)
    doc["design"]["axes"] = {"u_switch_v": [6.0, 14.8], "z_ref_m": [50.0], "e0_m": [-3.0, 3.0]}
    doc["chunk_size"] = 64
    exp = experiment_of(doc)
    assert exp.start == "neutral"
    cols = pd.DataFrame({k: v for k, v in runner.simulate_chunk(exp, 0).items() if np.ndim(v) == 1})
    metrics = ["energy_j", "final_error_m", "switch_count", "rms_error_m", "max_abs_error_m"]
    calm = cols[cols["scenario"] == "calm"].set_index("point")[metrics]
    assert len(calm) == 4
    for name, g in cols.groupby("scenario"):
        if name != "calm":
            assert not np.allclose(g.set_index("point")[metrics].to_numpy(float), calm.to_numpy(float),
                                   rtol=1e-6, atol=1e-9), f"scenario {name!r} gives calm's rows"
    assert runner.absorbed_disturbance(exp) is None
    assert "f_dist_n" in runner.absorbed_disturbance(experiment_of({**doc, "start": "trimmed"}))


def test_run_warns_once_when_the_trimmed_start_absorbs_a_constant_disturbance(tmp_path, capsys):
    text = ('name = "fd"\nhorizon_s = 60.0\nchunk_size = 8\n[design.axes]\nf_dist_n = [-0.1, 0.0, 0.1]\n')
    f = tmp_path / "fd.toml"
    f.write_text(text)
    assert main(["run", str(f), "--out", str(tmp_path / "a"), "--no-progress", "--no-figure"]) == 0
    warn = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning")]
    assert len(warn) == 1 and "f_dist_n" in warn[0] and 'start = "neutral"' in warn[0]
    trimmed = vbmsweep.open(tmp_path / "a").to_pandas()
    assert trimmed["final_error_m"].nunique() == 1 and "start" not in trimmed  # absorbed: the same run thrice
    f.write_text(text.replace("chunk_size = 8", 'chunk_size = 8\nstart = "neutral"'))
    assert main(["run", str(f), "--out", str(tmp_path / "b"), "--no-progress", "--no-figure"]) == 0
    assert not [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning")]
    neutral = vbmsweep.open(tmp_path / "b").to_pandas()
    assert neutral["final_error_m"].nunique() == 3 and set(neutral["start"]) == {"neutral"}
    # the calm run is the same under both starts
    calm = neutral.f_dist_n == 0
    assert neutral.loc[calm, "final_error_m"].item() == trimmed.loc[trimmed.f_dist_n == 0, "final_error_m"].item()
    # a re-simulation (compare's confirmation, refine) keeps the dataset's start
    again = runner.simulate_table(neutral[["f_dist_n", "horizon_s", "start"]])
    np.testing.assert_array_equal(again["final_error_m"].to_numpy(), neutral["final_error_m"].to_numpy())


def test_shipped_experiments_validate():
    files = sorted((REPO / "experiments").glob("*.toml"))
    names = {f.stem for f in files}
    assert {"quickstart", "paper-fig8", "paper-fig9", "paper-fig10", "disturbances", "sample-time",
            "uncertainty"} <= names
    for f in files:
        text = f.read_text()
        assert text.lstrip().startswith("#"), f"{f.name} needs a comment saying what it answers"
        exp = parse(text, str(f))
        assert len(exp) > 0


@pytest.mark.slow
def test_dask_local_cluster_gives_identical_rows_and_resumes(tmp_path):
    pytest.importorskip("dask.distributed")
    from vbmsweep.sweep.distributed import dask_executor

    clean, _ = _run(SMALL, tmp_path / "local")
    exp = parse(SMALL, output=tmp_path / "dask")
    out = run_experiment(exp, progress=False, executor=dask_executor(n_workers=2))
    a, b = vbmsweep.load(clean), vbmsweep.load(out)
    assert_same_rows(a, b)
    man = store.read_manifest(out)
    assert man["complete"]
    # provenance names the workers: each chunk the worker that computed it, the manifest all of them
    workers = {(m["worker_host"], m["worker_name"]) for m in map(store.read_metadata, store.chunk_files(out))}
    assert workers and {w for _, w in workers} <= {"0", "1"}
    assert len(man["workers"]) == len(workers) and all("cpu" in w for w in man["workers"])
    cores = [set(w.split("(cores ")[1].rstrip(")").split(",")) for w in man["workers"]]
    assert len(cores) < 2 or not cores[0] & cores[1]  # pinned to disjoint cores
    # resume through Dask: only the missing chunk is recomputed
    stamps = {p.name: p.stat().st_mtime_ns for p in store.chunk_files(out)}
    (store.chunk_path(out, 1)).unlink()
    run_experiment(exp, progress=False, executor=dask_executor(n_workers=2))
    assert set(store.read_manifest(out)["workers"]) >= set(man["workers"])  # a resume keeps who computed the rest
    after = {p.name: p.stat().st_mtime_ns for p in store.chunk_files(out)}
    assert set(after) == set(stamps)
    assert all(after[k] == stamps[k] for k in stamps if k != store.chunk_name(1))
    assert_same_rows(vbmsweep.load(out), a)


def test_a_worker_parses_the_experiment_once_and_writes_what_a_local_run_writes(tmp_path):
    from vbmsweep.sweep import distributed

    clean, exp = _run(SMALL, tmp_path / "local")
    out = tmp_path / "tasks"
    out.mkdir()
    distributed._experiment.cache_clear()
    for i in range(runner.n_chunks(exp)):  # as a worker runs its tasks, one after the other
        done = distributed.run_chunk_task(exp.text, str(out), i, {"engine": "leap", "experiment_sha256": exp.sha256})
        assert done["index"] == i and done["seconds"] > 0
        rec = done["record"]
        assert rec == store.chunk_record(store.chunk_path(out, i), i, rec["first_run"], rec["n_rows"])
    assert runner.n_chunks(exp) > 1
    assert distributed._experiment.cache_info().misses == 1  # validated once, not once per task
    # the driver, not the worker, writes the manifest: read the worker's chunk files as they are
    tasks = store.parquet_dataset(store.chunk_files(out)).to_table().to_pandas()
    assert_same_rows(vbmsweep.load(clean), tasks)


def test_compile_share_compiles_every_distinct_program_once_across_the_shares():
    from vbmsweep.engine.integrate import compile_share

    class Lowered:  # stands in for jax.stages.Lowered
        compiled: list = []

        def __init__(self, text):
            self.text = text

        def as_text(self):
            return self.text

        def compile(self):
            Lowered.compiled.append(self.text)

    texts = ["a" * 90, "b" * 40, "c" * 50, "d" * 10, "a" * 90, "e" * 45]  # one program twice
    for count in (1, 2, 3, 7):
        Lowered.compiled = []
        shares = [compile_share([Lowered(t) for t in texts], rank, count) for rank in range(count)]
        assert sorted(Lowered.compiled) == sorted(set(texts))  # each distinct program exactly once
        assert sum(shares) == len(set(texts))
    Lowered.compiled = []
    compile_share([Lowered(t) for t in texts], 0, 2)  # longest first, onto the least loaded share
    assert Lowered.compiled == ["a" * 90, "b" * 40]  # 130 characters; the other share c, e, d: 105


HORIZONS = """
name = "horizons"
ts_s = 0.1
chunk_size = 1
[design.axes]
horizon_s = [30.0, 60.0, 90.0]
"""  # one per-period program per chunk: the middle one is neither the first nor the last chunk's


@pytest.mark.parametrize("leap, text", [(True, SMALL), (False, SMALL), (False, HORIZONS)],
                         ids=["leap", "per-period", "per-period-horizon-axis"])
@pytest.mark.slow
def test_programs_lowered_for_a_shared_compile_are_the_ones_the_chunks_run(tmp_path, leap, text):
    """A chunk run after compile_chunks adds nothing to the store of executables or the compilation
    cache: the programs compiled from abstract shapes have the keys a real run looks up (else every
    Dask worker would compile them again).  In a fresh process, on one device, as a worker.  On two
    devices the lowering is refused (abstract shapes lack the sharded intermediates' shardings)."""
    exp_file = tmp_path / "e.toml"
    exp_file.write_text(("" if leap else "leap = false\n") + text)
    code = f"""
import sys
from pathlib import Path
from vbmsweep.sweep import distributed, runner
from vbmsweep import use_cpu_devices
from vbmsweep.sweep.config import load
cache = Path(sys.argv[1])
distributed._use_compile_cache(str(cache))
use_cpu_devices(1)
exp = load(sys.argv[2], output=sys.argv[3])
assert exp.leap == {leap}
n = runner.compile_chunks(exp)
stored = lambda: sorted(p.name for p in (cache / "vbmsweep-executables").iterdir())
entries = lambda: sorted(p.name for p in cache.iterdir() if p.name.endswith("-cache"))
before, before_stored = entries(), stored()
assert n >= 1 and len(before_stored) == n, (n, before_stored)
for i in range(runner.n_chunks(exp)):
    runner.simulate_chunk(exp, i)
assert stored() == before_stored, set(stored()) - set(before_stored)
assert entries() == before, set(entries()) - set(before)
print(n, len(before_stored))
"""
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "cache"), str(exp_file), str(tmp_path / "o")],
                          capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = code.replace("use_cpu_devices(1)", "use_cpu_devices(2)")
    proc = subprocess.run([sys.executable, "-c", two, str(tmp_path / "cache2"), str(exp_file), str(tmp_path / "o2")],
                          capture_output=True, text=True, cwd=REPO)
    assert proc.returncode != 0 and "lowers the programs of one device" in proc.stderr


def test_worker_cores_are_disjoint_shares_of_the_machine():
    from vbmsweep.sweep.distributed import worker_cores

    assert [worker_cores(i, 2, [0, 1, 2, 3]) for i in range(2)] == [[0, 1], [2, 3]]
    assert [worker_cores(i, 3, [4, 5, 6, 7]) for i in range(3)] == [[4], [5], [6]]  # one core left idle
    assert [worker_cores(i, 3, [0, 1]) for i in range(3)] == [[0], [1], [0]]  # more workers than cores


def test_run_cli_rejects_bad_dask_arguments(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(SMALL)
    assert main(["run", str(f), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert "--workers must be an integer >= 1" in capsys.readouterr().err
    assert main(["run", str(f), "--out", str(tmp_path / "o"), "--scheduler", "localhost:8786"]) == 2
    assert "tcp://HOST:PORT" in capsys.readouterr().err


def test_truncated_chunk_is_verified_and_recomputed_on_resume(tmp_path, capsys):
    out, exp = _run(SMALL, tmp_path / "a")
    clean = vbmsweep.load(out)
    victim = store.chunk_path(out, 2)
    with open(victim, "r+b") as fh:
        fh.truncate(2000)
    with pytest.raises(ValueError, match="damaged"):
        vbmsweep.load(out)
    stamps = {p.name: p.stat().st_mtime_ns for p in store.chunk_files(out)}
    capsys.readouterr()
    run_experiment(exp, progress=False)
    err = capsys.readouterr().err
    assert "recomputing chunk-000002.parquet: 2000 bytes where the manifest records" in err
    after = {p.name: p.stat().st_mtime_ns for p in store.chunk_files(out)}
    assert all(after[k] == stamps[k] for k in stamps if k != victim.name)  # the sound chunks were kept
    assert_same_rows(vbmsweep.load(out), clean)


def test_a_chunk_of_another_experiment_or_size_is_recomputed(tmp_path, capsys):
    out, exp = _run(SMALL, tmp_path / "a")
    other, _ = _run(SMALL.replace("seed = 7", "seed = 8"), tmp_path / "b")
    (store.chunk_path(out, 1)).write_bytes((store.chunk_path(other, 1)).read_bytes())
    capsys.readouterr()
    run_experiment(exp, progress=False)
    assert "recomputing chunk-000001.parquet:" in capsys.readouterr().err
    assert list(vbmsweep.load(out)["run_id"]) == list(range(len(exp)))


def test_load_warns_on_an_incomplete_dataset(tmp_path, capsys):
    out, exp = _run(SMALL, tmp_path / "a")
    man = store.read_manifest(out)
    store.write_manifest(out, {**man, "complete": False})
    (store.chunk_path(out, 3)).unlink()
    capsys.readouterr()
    vbmsweep.load(out)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "incomplete (3 of 4 chunks)" in err[0]


@pytest.mark.slow
def test_a_second_writer_is_refused_with_the_holders_pid(tmp_path):
    slow = SMALL.replace("horizon_s = 120.0", "horizon_s = 3000.0").replace("chunk_size = 8", "chunk_size = 2")
    f = tmp_path / "slow.toml"
    f.write_text(slow)
    out = tmp_path / "d"
    exe = str(Path(sys.executable).with_name("vbmsweep"))
    first = subprocess.Popen([exe, "run", str(f), "--out", str(out), "--no-progress", "--no-figure"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):  # wait until the first writer holds the lock (its PID is in the file)
            if (out / ".lock").exists() and (out / ".lock").read_text().strip() == str(first.pid):
                break
            time.sleep(0.1)
        second = subprocess.run([exe, "run", str(f), "--out", str(out), "--no-progress", "--no-figure"],
                                capture_output=True, text=True, timeout=300)
        assert second.returncode == 2
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and f"PID {first.pid}" in lines[0] and "Traceback" not in second.stderr
        assert first.wait(timeout=600) == 0, first.stderr.read()
    finally:
        if first.poll() is None:
            first.kill()
    df = vbmsweep.load(out)
    assert list(df["run_id"]) == list(range(32)) and store.read_manifest(out)["complete"]


def test_comments_and_formatting_do_not_change_the_experiment(tmp_path):
    out, exp = _run(SMALL, tmp_path / "a")
    stamps = {p.name: p.stat().st_mtime_ns for p in store.chunk_files(out)}
    edited = "# a new comment\n" + SMALL.replace("seed = 7", "seed   =   7   # same value")
    again = parse(edited, output=out)
    assert again.sha256 == exp.sha256
    run_experiment(again, progress=False)  # nothing to recompute
    assert {p.name: p.stat().st_mtime_ns for p in store.chunk_files(out)} == stamps
    assert parse(SMALL.replace("seed = 7", "seed = 8")).sha256 != exp.sha256


def test_grids_are_indexed_by_arithmetic_never_materialised():
    from vbmsweep.sweep import design as dz

    big = ('name = "big"\nhorizon_s = 60.0\n[design.axes]\nu_switch_v = { linspace = [1.0, 14.0, 10000] }\n'
           'e0_m = { linspace = [-2.0, 2.0, 1000] }\n')
    exp = parse(big)  # 10^7 runs: sized from the axis lengths, checked at the grid's corners
    assert len(exp) == 10_000_000 and exp.design._points is None
    rows = exp.design.rows(9_999_998, 10_000_000)
    assert list(rows["u_switch_v"]) == [14.0, 14.0] and list(rows["e0_m"]) == pytest.approx([2.0 - 4.0 / 999, 2.0])
    with pytest.raises(ConfigError, match="at most 100000000 per experiment"):
        parse(big.replace("10000]", "1000000]").replace("1000]", "1000000]"))
    # the decoded points equal itertools.product's, for grids and unions of grids
    for name in ("paper-fig9", "energy-vs-pid", "disturbances", "uncertainty"):
        d = parse((REPO / "experiments" / f"{name}.toml").read_text()).design
        ref = dz._points(d)
        assert set(ref) == set(d.points)
        assert all(np.array_equal(np.asarray(ref[k], float), d.points[k], equal_nan=True) for k in ref), name


def test_a_bad_combination_is_found_at_the_grid_corners():
    # z_ref = 5 m with e0 = 10 m starts above the surface; only that corner is bad
    text = ('name = "c"\nhorizon_s = 60.0\n[design.axes]\nz_ref_m = { linspace = [5.0, 50.0, 400] }\n'
            'e0_m = { linspace = [-3.0, 10.0, 300] }\n')
    with pytest.raises(ConfigError, match="corner of the grid.*e0_m"):
        parse(text)
    parse(text.replace("10.0, 300", "4.0, 300"))


def test_a_chunk_of_another_versions_columns_is_recomputed_on_resume(tmp_path, capsys):
    # a dataset written before a metric existed: its chunk verifies (the manifest vouches for its
    # bytes), but a resume must not mix two schemas in one dataset
    import pyarrow.parquet as pq

    text = 'name = "old"\nhorizon_s = 60.0\nchunk_size = 4\n[design.axes]\nu_switch_v = [4.0, 6.0, 8.0, 10.0, 12.0, 14.0]\n'
    out, _ = _run(text, tmp_path / "d")
    f = Path(out) / "runs" / "chunk-000000.parquet"
    pq.write_table(pq.read_table(f).drop(["energy_per_hour_j"]), f)
    man = json.loads((Path(out) / "manifest.json").read_text())
    man["chunks"]["0"].update(bytes=f.stat().st_size, sha256=store.file_sha256(f))
    (Path(out) / "manifest.json").write_text(json.dumps(man))
    capsys.readouterr()
    _run(text, tmp_path / "d")
    assert "chunk-000000.parquet: written by another version" in capsys.readouterr().err
    df = vbmsweep.load(out)
    assert len(df) == 6 and df["energy_per_hour_j"].notna().all()
    assert set(store.chunk_columns(f)) == set(runner.expected_columns(parse(text)))


def test_chunk_tables_built_from_buffers_write_the_bytes_pa_array_writes():
    # store.to_table builds its columns from their buffers (pa.array would import pandas): every
    # dtype a chunk holds, NaN, booleans, unicode strings and list columns included, must give the
    # Parquet bytes the pa.array construction gives
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(3)
    x = rng.standard_normal(7)
    x[[1, 4]] = np.nan
    cols = {"f64": x, "f32": x.astype(np.float32), "i64": np.arange(7, dtype=np.int64) - 3,
            "i32": np.arange(7, dtype=np.int32), "flag": x > 0, "name": np.array(["a", "", "Ωmega", "b c", "a", "d", "e"], object),
            "lists": np.where(rng.random((7, 3)) > 0.5, np.nan, rng.random((7, 3))), "u8": np.arange(7, dtype=np.uint8)}
    new = store.to_table(cols, {"k": "v"})
    old = []
    for v in cols.values():
        a = np.asarray(v)
        if a.ndim == 2:
            old.append(pa.FixedSizeListArray.from_arrays(pa.array(a.ravel(), type=pa.float64()), a.shape[1]))
        elif a.dtype == object:
            old.append(pa.array(a.tolist(), type=pa.string()))
        else:
            old.append(pa.array(a))
    old = pa.Table.from_arrays(old, names=list(cols)).replace_schema_metadata(new.schema.metadata)

    def written(t):
        sink = pa.BufferOutputStream()
        pq.write_table(t, sink, write_page_checksum=True)
        return sink.getvalue().to_pybytes()

    assert written(new) == written(old)


def test_writing_a_chunk_does_not_import_pandas(tmp_path):
    code = ("import sys, numpy as np\nfrom vbmsweep.sweep import store\n"
            "store.write_chunk(sys.argv[1], 0, {'run_id': np.arange(3), 'x': np.ones(3), 's': np.array(['a'] * 3, object),"
            " 'l': np.zeros((3, 2)), 'b': np.ones(3, bool)}, {'k': 'v'}, 0)\n"
            "assert 'pandas' not in sys.modules, 'pandas was imported'\n")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "d")], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-2000:]
