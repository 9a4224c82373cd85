"""Energy model and PID baselines against closed forms and scipy references."""

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from reference import TABLE2, reference_run
from test_engine import CONST_U, _released_closed_form, run_traj

from vbmsweep.engine import integrate
from vbmsweep.engine.controllers import PID, SWITCH
from vbmsweep.engine.params import make_params


def test_zero_energy_when_the_brake_never_releases():
    m, tr = run_traj(e0_m=0.3, a_m=0.5, horizon_s=600.0)  # starts inside the dead band at rest
    assert np.all(tr.u_v == 0)
    assert m["energy_j"] == 0.0 and m["regen_j"] == 0.0 and m["hydraulic_work_j"] == 0.0
    assert m["hydraulic_work_out_j"] == 0.0 and m["hydraulic_work_in_j"] == 0.0
    assert m["on_time_s"] == 0.0 and m["brake_releases"] == 0


def test_constant_voltage_energy_matches_the_motor_model_closed_form():
    # U = 1.6 V held for 200 s (the released mode of test_engine, no stop): the energy is
    # int U (i0 + (kz/ku) Z(t)/R) dt with Z(t) from the matrix exponential, integrated by quad,
    # and R = eta (kz/ku) / (rho g K1 A) by hand (eta = 0.6: 0.5921 ohm)
    horizon = 200.0
    z0 = 49.0
    x0 = [z0, 0.0, TABLE2["psi"] * 9810.0 * z0]
    r, i0 = 0.6 * 0.0331 / (9810.0 * 4.44e-4 * 7.7e-3), 0.5
    assert r == pytest.approx(0.5921, abs=1e-4)

    def power(t):
        z = _released_closed_form(1.6, x0, t)[0]
        return 1.6 * (i0 + TABLE2["kz_ku"] * z / r)

    want = scipy.integrate.quad(power, 0.0, horizon, limit=200, epsabs=1e-10)[0]
    kw = dict(controller=CONST_U, horizon_s=horizon, ts_s=0.1, u_switch_v=5.0, z_ref_m=50.0, e0_m=1.0,
              motor_i0_a=i0, div_error_m=1e4, div_depth_m=1e4)
    m, tr = run_traj(drive_efficiency=0.6, **kw)
    # midpoint depth per 0.1 s period: error O(ts^2 * Z'') on a smooth Z(t), far below 1e-6 relative
    assert m["energy_j"] == pytest.approx(want, rel=1e-6)
    assert m["regen_j"] == 0.0
    # the same drive given by its resistance
    m_r, _ = run_traj(motor_r_ohm=r, **kw)
    assert m_r["energy_j"] == pytest.approx(m["energy_j"], rel=1e-12)
    # hydraulic work: int rho g Z |dV| = int Z |dF/dt| dt, with dF/dt from the same closed form
    def hyd(t):
        z = _released_closed_form(1.6, x0, t)[0]
        return z * abs(9810.0 * 4.44e-4 * 7.7e-3 * (1.6 - TABLE2["kz_ku"] * z))

    want_h = scipy.integrate.quad(hyd, 0.0, horizon, limit=200)[0]
    assert m["hydraulic_work_j"] == pytest.approx(want_h, rel=1e-4)
    # 1.6 V beats the pressure load (1.62 V at 49 m) only until it sinks a little: both directions
    assert m["hydraulic_work_out_j"] + m["hydraulic_work_in_j"] == pytest.approx(m["hydraulic_work_j"], rel=1e-12)
    assert m["energy_j"] >= m["hydraulic_work_out_j"]


def test_regeneration_is_not_counted_in_energy():
    # sinking with a small no-load current: P = |U| (i0 - (kz/ku) Z / R) < 0 -> regen_j, not energy_j
    neg = type(CONST_U)("const-minus", lambda p: (), lambda obs, s, p: (-1.0 + 0.0 * obs.z_m, s))
    m, tr = run_traj(controller=neg, horizon_s=20.0, motor_i0_a=0.1, drive_efficiency=1.0, div_error_m=1e4)
    # R = 0.9869 ohm at eta = 1; at ~49 m: i = -0.1 + 1.62/0.987 = 1.54 A, P ~ -1.54 W: ~31 J over 20 s
    r = 0.0331 / (9810.0 * 4.44e-4 * 7.7e-3)
    assert m["energy_j"] == 0.0
    z_mid = 0.5 * (tr.z_m[1:] + tr.z_m[:-1])
    assert m["regen_j"] == pytest.approx(np.sum(0.1 * 1.0 * (-0.1 + 0.0331 * z_mid / r)), rel=1e-12)
    assert 30.0 < m["regen_j"] < 31.5
    # what comes back never exceeds the hydraulic work the pressure put in (eta = 1 here)
    assert m["regen_j"] <= m["hydraulic_work_in_j"] and m["hydraulic_work_out_j"] == 0.0


def test_brake_release_energy_is_added_per_release():
    kw = dict(u_switch_v=14.0, z_ref_m=50.0, e0_m=3.0, horizon_s=600.0)
    m0, _ = run_traj(**kw)
    m1, _ = run_traj(brake_release_j=2.5, **kw)
    assert m0["brake_releases"] > 5
    assert m1["energy_j"] - m0["energy_j"] == pytest.approx(2.5 * m0["brake_releases"], rel=1e-12)
    assert m1["brake_releases"] == m0["brake_releases"]


@pytest.mark.slow
def test_surfacing_run_keeps_work_and_regeneration_non_negative():
    # an upward load step carries the vehicle above the surface within one long period: the gauge
    # pressure there is 0, so no work term (and no regeneration) may turn negative (review finding)
    for ts in (0.1, 1.0, 5.0):
        m, _ = run_traj(z_ref_m=0.6, e0_m=0.599, step0_time_s=0.01, step0_n=100.0, ts_s=ts, horizon_s=60.0)
        assert m["diverged"]
        assert min(m["regen_j"], m["hydraulic_work_in_j"], m["hydraulic_work_out_j"]) >= 0.0
        assert m["regen_j"] <= m["hydraulic_work_in_j"] and m["energy_j"] >= m["hydraulic_work_out_j"]


def test_no_energy_is_drawn_with_the_brake_on():
    # brake on for the whole run (a huge dead band): F frozen, U = 0, no energy, no work
    m, tr = run_traj(a_m=50.0, e0_m=10.0, z_ref_m=50.0, horizon_s=300.0, brake_release_j=3.0)
    assert np.all(tr.u_v == 0) and m["energy_j"] == 0.0 and m["hydraulic_work_j"] == 0.0


@pytest.mark.parametrize("r, ok", [(0.98, True), (0.9869, True), (0.99, False), (2.0, False)])
def test_winding_resistance_above_the_efficiency_limit_is_refused(r, ok):
    from vbmsweep.engine.params import ParameterError

    if ok:
        make_params(motor_r_ohm=r)
        return
    with pytest.raises(ParameterError, match=r"motor_r_ohm.*\(0, 0\.9869\] ohm"):
        make_params(motor_r_ohm=r)


def test_cli_names_the_efficiency_limit(capsys):
    from vbmsweep.cli import main

    assert main(["simulate", "--set", "motor_r_ohm=2", "--json"]) == 2
    err = capsys.readouterr().err
    assert "motor_r_ohm" in err and "0.9869" in err and len(err.strip().splitlines()) == 1


def test_experiment_file_with_a_winding_resistance_above_the_limit_is_refused(tmp_path):
    from vbmsweep.sweep.config import ConfigError, parse
    from vbmsweep.sweep.runner import run_experiment

    text = 'name = "r"\nhorizon_s = 60.0\n[base]\nmotor_r_ohm = 2.0\n[design]\nkind = "grid"\n' \
           '[design.axes]\nu_switch_v = [10.0, 14.0]\n'
    with pytest.raises((ConfigError, ValueError), match=r"motor_r_ohm.*0\.9869\] ohm"):
        run_experiment(parse(text, output=tmp_path / "o"), progress=False)
    assert not (tmp_path / "o").exists()


def _energy_batch(values, horizon=600.0):
    p, _ = make_params({**values, "horizon_s": horizon})
    return integrate.simulate(p, n_periods=int(round(horizon / np.min(np.asarray(p.ts_s)))), chunk_size=1024)


def test_drive_never_makes_energy_on_a_random_sweep_of_the_parameter_table():
    # every run of a random sweep over the whole parameter table (VSC and PID, both drive knobs,
    # missions, plants): the battery supplies at least the hydraulic work pumped out
    rng = np.random.default_rng(11)
    n = 512
    values = dict(
        controller_id=rng.integers(0, 2, n).astype(float), u_switch_v=rng.uniform(0.5, 14.8, n),
        a_m=rng.uniform(0.05, 3.0, n), b_n=rng.uniform(0.005, 0.3, n), z_ref_m=rng.uniform(0.0, 140.0, n),
        e0_m=rng.uniform(-10.0, 10.0, n), drive_efficiency=rng.uniform(0.01, 1.0, n),
        motor_i0_a=rng.uniform(0.0, 10.0, n), brake_release_j=rng.uniform(0.0, 20.0, n),
        K1=4.44e-4 * rng.uniform(0.5, 1.5, n), kz_ku=3.31e-2 * rng.uniform(0.0, 2.0, n),
        psi=3.4e-7 * rng.uniform(0.0, 2.0, n), pid_kp=rng.uniform(0, 50, n), pid_kd=rng.uniform(0, 500, n),
        pid_kf=rng.uniform(0, 300, n), pid_u_min_v=rng.uniform(0, 6, n), ts_s=rng.choice([0.05, 0.1, 0.5], n),
    )
    values["e0_m"] = np.minimum(values["e0_m"], values["z_ref_m"])  # start at or below the surface
    p, _ = make_params({**values, "horizon_s": 600.0})
    m = integrate.simulate(p, n_periods=12_000, chunk_size=1024, controller=SWITCH)
    assert np.all(m["energy_j"] >= m["hydraulic_work_out_j"] - 1e-9)
    assert np.all(m["regen_j"] <= m["hydraulic_work_in_j"] + 1e-9)
    assert np.all(m["energy_j"] >= m["brake_releases"] * values["brake_release_j"] - 1e-9)
    assert np.mean(m["hydraulic_work_out_j"] > 0) > 0.3  # the check is not vacuous


@pytest.mark.slow
@pytest.mark.parametrize("name", ["drive_efficiency", "motor_i0_a", "u_switch_v", "z_ref_m", "kz_ku", "K1", "A_m2"])
def test_drive_never_makes_energy_at_the_extremes_of_each_range(name):
    from vbmsweep.engine.params import PARAMETERS

    spec = PARAMETERS[name]
    lo = spec.lo * (1 + 1e-9) + 1e-9 if spec.lo_open else spec.lo
    hi = {"z_ref_m": 140.0, "K1": 1e-3, "A_m2": 0.02, "kz_ku": 1.0}.get(name, spec.hi)  # the plant's own limits
    vals = np.array([lo, hi])
    base = dict(u_switch_v=14.8, e0_m=-3.0, z_ref_m=60.0, drive_efficiency=1.0, motor_i0_a=0.0)
    m = _energy_batch({**base, name: vals}, horizon=300.0)
    assert np.all(m["energy_j"] >= m["hydraulic_work_out_j"] - 1e-9), (name, m["energy_j"], m["hydraulic_work_out_j"])


def _ref_pid(kp, ki, kd, kf, u_min, a=0.5, battery=14.8, ts=0.1):
    """The PID law written again from its docstring, for the scipy reference loop."""
    state = {"i": 0.0}

    def law(t, x, e, f_net):
        raw = -(kp * e + ki * state["i"] + kd * (-x[1]) + kf * f_net)
        u = min(max(raw, -battery), battery)
        sat_same = (raw != u) and np.sign(raw) == -np.sign(e)
        band = abs(e) < a
        if not (sat_same or band):
            state["i"] += e * ts
        return 0.0 if (abs(u) < u_min or band) else u

    return law


@pytest.mark.parametrize("gains", [dict(kp=3.0, ki=0.0, kd=100.0, kf=50.0, u_min=1.0),
                                   dict(kp=2.0, ki=0.005, kd=50.0, kf=30.0, u_min=0.5)])
def test_pid_closed_loop_matches_scipy(gains):
    vals = dict(controller_id=1, pid_kp=gains["kp"], pid_ki=gains["ki"], pid_kd=gains["kd"], pid_kf=gains["kf"],
                pid_u_min_v=gains["u_min"], e0_m=5.0, horizon_s=600.0)
    p, _ = make_params(vals)
    m, tr = integrate.simulate_trajectory(p, n_periods=6000, controller=PID)
    us, zs, _ = reference_run(e0=5.0, horizon=600.0, controller=_ref_pid(**gains))
    assert not m["diverged"]
    # a continuous-valued law: differences stay at rounding level through the 600 s loop
    assert np.array_equal(tr.u_v[:-1] != 0, us != 0)
    assert np.max(np.abs(tr.u_v[:-1] - us)) < 1e-6
    assert np.max(np.abs(tr.z_m - zs)) < 1e-7
    assert m["on_time_s"] > 10


@pytest.mark.slow
def test_controller_is_a_sweep_axis():
    vals = dict(controller_id=np.array([0.0, 1.0]), e0_m=3.0, horizon_s=300.0, pid_kp=3.0, pid_kd=100.0, pid_kf=50.0)
    p, _ = make_params(vals)
    both = integrate.simulate(p, n_periods=3000, controller=SWITCH)
    for i, cid in enumerate((0, 1)):
        single, _ = run_traj(controller_id=cid, e0_m=3.0, horizon_s=300.0, pid_kp=3.0, pid_kd=100.0, pid_kf=50.0,
                             controller=PID if cid else None)
        assert both["energy_j"][i] == pytest.approx(single["energy_j"], rel=1e-12)
        assert both["switch_count"][i] == single["switch_count"]


def test_pareto_front():
    from vbmsweep.analysis.energy import pareto_front

    rms = np.array([1.0, 0.5, 0.8, 2.0, 0.5, 3.0])
    en = np.array([10.0, 50.0, 20.0, 5.0, 60.0, 6.0])
    assert list(pareto_front(rms, en)) == [1, 2, 0, 3]


def test_energy_report_tunes_the_pid_per_condition(tmp_path):
    import pandas as pd

    from vbmsweep.analysis.energy import compare_conditions
    from vbmsweep.sweep import store
    from vbmsweep.viz.energy_report import report

    def row(cond, cid, rms, energy, kf=0.0, u=14.0, div=False):
        return dict(scenario=cond, controller_id=float(cid), u_switch_v=u, a_m=0.5, b_n=0.035, pid_kp=1.0,
                    pid_ki=0.0, pid_kd=50.0, pid_kf=kf, pid_u_min_v=1.0, diverged=div, rms_error_m=rms,
                    energy_j=energy, on_time_s=1.0, volt_seconds=1.0, brake_releases=1, drive_efficiency=0.6,
                    brake_release_j=0.0, horizon_s=300.0)

    rows = [row("A", 0, 0.8, 100.0), row("A", 0, 0.7, 300.0, u=10.0),
            row("A", 1, 0.9, 10.0),             # tracks worse than the VSC: infeasible
            row("A", 1, 0.7, 125.0),            # feasible plain PID
            row("A", 1, 0.8, 80.0, kf=30.0),    # feasible, lowest: the tuned PID
            row("A", 1, 0.1, 1.0, div=True),    # diverged: excluded
            row("B", 0, 0.5, 50.0), row("B", 1, 0.4, 200.0)]
    df = pd.DataFrame(rows)
    t = compare_conditions(df).set_index("condition")
    assert t.loc["A", "pid_energy_j"] == 80.0 and t.loc["A", "pid_feasible"]
    assert t.loc["A", "ratio_vsc_over_pid"] == pytest.approx(100.0 / 80.0)
    assert t.loc["A", "plain_pid_energy_j"] == 125.0
    assert t.loc["B", "ratio_vsc_over_pid"] == pytest.approx(0.25)
    cols = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    cols["run_id"] = np.arange(len(rows))
    store.write_dataset(tmp_path, cols, {}, "by-hand")
    md = report(tmp_path, tune="grid").read_text()
    # per drive assumption: geometric mean of 1.25 and 0.25 = 0.559, a 44 % saving: exceeded
    assert "| 0.6 | 0 | 0.56 | exceeded |" in md
    from vbmsweep.analysis.energy import verdict_22

    assert [verdict_22(x) for x in (0.5, 0.78, 0.7, 0.95, 3.0, np.nan)] == [
        "exceeded", "reproduced", "reproduced", "contradicted", "contradicted", "no feasible PID"]


@pytest.mark.slow
def test_energy_vs_pid_experiment_end_to_end_reduced(tmp_path):
    import re
    from pathlib import Path

    from vbmsweep.cli import main
    from vbmsweep.sweep.config import parse
    from vbmsweep.sweep.runner import run_experiment

    text = (Path(__file__).resolve().parents[1] / "experiments" / "energy-vs-pid.toml").read_text()
    text = text.replace("horizon_s = 3600.0", "horizon_s = 300.0")
    for name, value in (("pid_kp", "[1.0, 4.0]"), ("pid_kd", "[50.0]"), ("pid_kf", "[0.0, 300.0]"),
                        ("pid_u_min_v", "[2.0]"), ("pid_ki", "[0.0]"), ("a_m", "[0.5]"), ("b_n", "[0.035]"),
                        ("u_switch_v", "[14.0]"), ("drive_efficiency", "[0.6]"), ("brake_release_j", "[0.0, 5.0]")):
        text = re.sub(rf"^{name} = \[.*\]$", f"{name} = {value}", text, flags=re.M)
    exp = parse(text, output=tmp_path / "e")
    assert len(exp) == (1 + 4) * 2 * 8
    out = run_experiment(exp, progress=False)
    assert main(["energy-report", str(out), "--budget", "32"]) == 0
    md = (out / "energy" / "energy.md").read_text()
    assert "differential evolution" in md and (out / "energy" / "pareto.png").stat().st_size > 10_000
    import pandas as pd

    runs = pd.read_parquet(out / "energy" / "pid_runs.parquet")
    assert set(runs["pid_family"]) == {"pid", "plain_pid"} and (runs.loc[runs["pid_family"] == "plain_pid", "pid_kf"] == 0).all()


@pytest.mark.slow
def test_de_tuner_improves_on_the_grid_optimum():
    # started from the grid's best, the bounded optimiser over a box that contains the grid ends at
    # least as low, and it does search: it evaluates points off the grid
    import pandas as pd

    from vbmsweep.analysis.tune import tune_pid
    from vbmsweep.sweep.runner import simulate_table

    cond = dict(z_ref_m=50.0, e0_m=5.0, a_m=0.5, horizon_s=600.0, drive_efficiency=0.6)
    ref = simulate_table(pd.DataFrame([{**cond, "u_switch_v": 14.0, "b_n": 0.035}])).iloc[0]
    grid = [dict(pid_kp=kp, pid_ki=0.0, pid_kd=kd, pid_kf=kf, pid_u_min_v=um) for kp in (1.0, 4.0) for kd in (50.0, 200.0)
            for kf in (0.0, 300.0) for um in (0.5, 4.0)]
    g = simulate_table(pd.DataFrame([{**cond, **x, "controller_id": 1.0} for x in grid]))
    ok = g[~g["diverged"] & (g["rms_error_m"] <= ref["rms_error_m"])]
    g_best = ok.loc[ok["energy_j"].idxmin()]
    best, runs = tune_pid(cond, float(ref["rms_error_m"]), budget=256, seed=1,
                          x0={k: g_best[k] for k in ("pid_kp", "pid_ki", "pid_kd", "pid_kf", "pid_u_min_v")})
    assert best["feasible"] and best["rms_error_m"] <= ref["rms_error_m"] and len(runs) == best["evaluated"]
    assert len(ok) and best["energy_j"] <= g_best["energy_j"] + 1e-9
    assert runs["pid_kp"].nunique() > 100


@pytest.mark.slow
def test_a_padded_table_gives_the_same_rows():
    # the tuner pads each population to one batch shape and passes every gain per run, so that all
    # its batches share one program; the rows must be those of the table simulated as it is
    import pandas as pd

    from vbmsweep.engine.metrics import METRIC_NAMES
    from vbmsweep.sweep.runner import simulate_table

    rows = pd.DataFrame({"pid_kp": [1.0, 4.0, 2.0], "pid_kd": [50.0, 25.0, 100.0], "pid_kf": [0.0, 0.0, 0.0],
                         "controller_id": [1.0, 1.0, 1.0], "z_ref_m": [50.0] * 3, "e0_m": [5.0, -3.0, 2.0],
                         "horizon_s": [300.0] * 3}, index=[7, 3, 5])
    plain = simulate_table(rows)
    padded = simulate_table(rows, pad_to=8, vary=("pid_kp", "pid_kd", "pid_kf", "pid_u_min_v"))
    assert list(padded.index) == [7, 3, 5] and list(padded.columns) == list(plain.columns)
    for k in METRIC_NAMES:
        x, y = np.asarray(plain[k].tolist(), float), np.asarray(padded[k].tolist(), float)
        np.testing.assert_allclose(y, x, rtol=1e-9, atol=1e-12, err_msg=k)


def test_energy_per_hour_is_the_settled_windows_energy_per_hour():
    # energy_per_hour_j: energy over the periods ending in [0.75 H, H], per hour. Checked against
    # two runs of the same setting: energy_j(H) - energy_j(0.75 H - ts) is that window's energy.
    from vbmsweep.engine.integrate import simulate
    from vbmsweep.engine.params import make_params

    n, h = 4, 1200.0
    common = dict(u_switch_v=np.linspace(5.0, 14.0, n), e0_m=np.full(n, 3.0), brake_release_j=np.full(n, 0.5))
    out = {}
    for hz in (h, 0.75 * h - 0.1):
        p, _ = make_params(horizon_s=np.full(n, hz), **common)
        out[hz] = simulate(p, n_periods=int(round(hz / 0.1)))
    window_s = 0.25 * h + 0.1
    np.testing.assert_allclose(out[h]["energy_per_hour_j"] * window_s / 3600.0,
                               out[h]["energy_j"] - out[0.75 * h - 0.1]["energy_j"], rtol=1e-9)
    assert np.all(out[h]["energy_per_hour_j"] > 0)
    # a run that diverges has no settled cost
    p, _ = make_params(u_switch_v=2.0, z_ref_m=90.0, e0_m=3.0, horizon_s=600.0, div_depth_m=95.0)
    from vbmsweep.engine.params import RunParams

    m = simulate(RunParams(*(np.asarray(x)[None] for x in p)), n_periods=6000)
    assert m["diverged"][0] and np.isnan(m["energy_per_hour_j"][0])


def test_the_mechanism_counts_what_the_metrics_count():
    # energy.mechanism reads the per-period trajectory; its release count and energy must be the
    # engine's own brake_releases and energy_j for the same run, and its stroke and share outside
    # the band must follow from the trajectory's definition
    from vbmsweep.analysis.energy import mechanism
    from vbmsweep.engine.integrate import simulate
    from vbmsweep.engine.params import RunParams, make_params

    for inputs in (dict(u_switch_v=14.0, e0_m=2.0, horizon_s=900.0),
                   dict(controller_id=1.0, pid_kp=4.0, pid_kd=50.0, pid_kf=300.0, pid_u_min_v=2.0, e0_m=2.0,
                        horizon_s=900.0)):
        m = mechanism(inputs)
        p, _ = make_params(inputs)
        from vbmsweep.engine.controllers import for_batch

        ref = simulate(RunParams(*(np.asarray(x)[None] for x in p)), n_periods=9000,
                       controller=for_batch([inputs.get("controller_id", 0.0)]), engine="per-period")
        assert m["releases_per_h"] * 900.0 / 3600.0 == pytest.approx(float(ref["brake_releases"][0]))
        assert m["energy_j"] == pytest.approx(float(ref["energy_j"][0]), rel=1e-12)
        assert 0 < m["share_outside_band"] < 1 and m["stroke_cm3_per_h"] > 0 and m["pulse_median_s"] >= 0.1


def test_start_energy_sensitivity_by_hand():
    # E(x) = E(0) + x * starts per controller: ratios, the limit and the break-even by hand
    import pandas as pd

    from vbmsweep.analysis.energy import start_energy_sensitivity

    mech = pd.DataFrame([dict(condition="A", controller="VSC", energy_j=300.0, motor_starts_per_h=40.0),
                         dict(condition="A", controller="tuned PID", energy_j=20.0, motor_starts_per_h=10.0),
                         dict(condition="B", controller="VSC", energy_j=100.0, motor_starts_per_h=10.0),
                         dict(condition="B", controller="tuned PID", energy_j=50.0, motor_starts_per_h=20.0)])
    s = start_energy_sensitivity(mech, per_start_j=(0.0, 5.0)).set_index("condition")
    assert s.loc["A", "ratio_at_0_j"] == pytest.approx(15.0)
    assert s.loc["A", "ratio_at_5_j"] == pytest.approx(500.0 / 70.0)
    assert s.loc["A", "ratio_limit"] == pytest.approx(4.0) and np.isnan(s.loc["A", "break_even_j"])
    # B: 100 + 10 x = 50 + 20 x at x = 5 J
    assert s.loc["B", "break_even_j"] == pytest.approx(5.0) and s.loc["B", "ratio_at_5_j"] == pytest.approx(1.0)


def test_motor_starts_are_brake_releases_for_the_vsc_and_price_exactly():
    # the VSC passes through the brake between opposite motor directions, so each motor start is a
    # brake release; the engine's own energy at x J per release must be E(0) + x * starts
    import pandas as pd

    from vbmsweep.analysis.energy import mechanism
    from vbmsweep.sweep.runner import simulate_table

    inputs = dict(u_switch_v=14.0, e0_m=3.0, horizon_s=900.0)
    m = mechanism(inputs)
    assert m["motor_starts_per_h"] == m["releases_per_h"] > 0
    priced = simulate_table(pd.DataFrame([{**inputs, "brake_release_j": 5.0}])).iloc[0]
    starts = m["motor_starts_per_h"] * 900.0 / 3600.0
    assert float(priced["energy_j"]) == pytest.approx(m["energy_j"] + 5.0 * starts, rel=1e-12)
    # a PID without a brake threshold or dead band reverses the motor without braking: a motor start
    # that is not a release
    pid = mechanism(dict(controller_id=1.0, pid_kp=4.0, pid_kd=50.0, pid_u_min_v=0.0, a_m=0.001, e0_m=3.0, horizon_s=900.0))
    assert pid["motor_starts_per_h"] > pid["releases_per_h"]


def test_off_trim_start_is_not_an_equilibrium():
    # the fairness variant's start: with the trimmed start a PID that never releases its brake sits
    # still at E0 and spends nothing; with OFF_TRIM_N acting from t = 0 (neutral start) it drifts
    import pandas as pd

    from vbmsweep.analysis.energy import OFF_TRIM_N
    from vbmsweep.sweep.runner import simulate_table

    idle = dict(controller_id=1.0, pid_kp=0.1, pid_u_min_v=14.8, e0_m=1.0, z_ref_m=90.0, horizon_s=120.0)
    trimmed = simulate_table(pd.DataFrame([idle])).iloc[0]
    off = simulate_table(pd.DataFrame([{**idle, "f_dist_n": OFF_TRIM_N, "start": "neutral"}])).iloc[0]
    assert trimmed["energy_j"] == 0.0 and trimmed["final_error_m"] == pytest.approx(1.0, abs=1e-12)
    # F_net = +0.1 N (upward, eq. 1): it rises towards -K2 F_net / (rho g) = 0.081 m/s with the
    # time constant T2 = 36.3 s, so in 120 s by 0.081 (120 - 36.3 (1 - exp(-120/36.3))) = 6.9 m
    # (a little more: the psi rho g Z term adds buoyancy as it rises), with the brake on throughout
    assert off["energy_j"] == 0.0 and 1.0 + 6.0 < off["final_error_m"] < 1.0 + 7.5


@pytest.mark.slow
def test_vsc_tuner_meets_the_tolerance_and_its_rows_reproduce():
    # the VSC family tuned by the PID's optimiser: feasible, at least as good as its start (the
    # reference), and the setting it returns gives the same energy when simulated on its own
    import pandas as pd

    from vbmsweep.analysis.energy import REFERENCE
    from vbmsweep.analysis.tune import VSC_BOX, tune_vsc
    from vbmsweep.sweep.runner import simulate_table

    cond = dict(z_ref_m=50.0, e0_m=5.0, horizon_s=600.0, drive_efficiency=0.6)
    ref = simulate_table(pd.DataFrame([{**cond, **REFERENCE}])).iloc[0]
    best, runs = tune_vsc(cond, float(ref["rms_error_m"]), budget=128, seed=0, x0=REFERENCE)
    assert best["feasible"] and best["rms_error_m"] <= ref["rms_error_m"] and best["energy_j"] <= ref["energy_j"] + 1e-9
    assert (runs["controller_id"] == 0).all() and runs["u_switch_v"].nunique() > 50
    assert all(VSC_BOX[k][0] <= best[k] <= VSC_BOX[k][1] for k in VSC_BOX)
    again = simulate_table(pd.DataFrame([{**cond, **{k: best[k] for k in VSC_BOX}}])).iloc[0]
    assert float(again["energy_j"]) == pytest.approx(best["energy_j"], rel=1e-9)
