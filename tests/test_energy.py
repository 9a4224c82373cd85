"""Energy model and PID baselines against closed forms and scipy references."""

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from reference import TABLE2, reference_run
from test_engine import CONST_U, _released_closed_form, run_traj
from vbmsweep import integrate
from vbmsweep.controllers import PID, SWITCH
from vbmsweep.params import make_params


def test_zero_energy_when_the_brake_never_releases():
    m, tr = run_traj(e0_m=0.3, a_m=0.5, horizon_s=600.0)  # starts inside the dead band at rest
    assert np.all(tr.u_v == 0)
    assert m["energy_j"] == 0.0 and m["regen_j"] == 0.0 and m["hydraulic_work_j"] == 0.0
    assert m["on_time_s"] == 0.0 and m["brake_releases"] == 0


def test_constant_voltage_energy_matches_the_motor_model_closed_form():
    # U = 1.6 V held for 200 s (the released mode of test_engine, no stop): the energy is
    # int U (i0 + (kz/ku) Z(t)/R) dt with Z(t) from the matrix exponential, integrated by quad.
    horizon = 200.0
    z0 = 49.0
    x0 = [z0, 0.0, TABLE2["psi"] * 9810.0 * z0]
    r, i0 = 2.0, 0.5

    def power(t):
        z = _released_closed_form(1.6, x0, t)[0]
        return 1.6 * (i0 + TABLE2["kz_ku"] * z / r)

    want = scipy.integrate.quad(power, 0.0, horizon, limit=200, epsabs=1e-10)[0]
    m, tr = run_traj(controller=CONST_U, horizon_s=horizon, ts_s=0.1, u_switch_v=5.0, z_ref_m=50.0, e0_m=1.0,
                     motor_r_ohm=r, motor_i0_a=i0, div_error_m=1e4, div_depth_m=1e4)
    # midpoint depth per 0.1 s period: error O(ts^2 * Z'') on a smooth Z(t), far below 1e-6 relative
    assert m["energy_j"] == pytest.approx(want, rel=1e-6)
    assert m["regen_j"] == 0.0
    # hydraulic work: int rho g Z |dV| = int Z |dF/dt| dt, with dF/dt from the same closed form
    def hyd(t):
        z = _released_closed_form(1.6, x0, t)[0]
        return z * abs(9810.0 * 4.44e-4 * 7.7e-3 * (1.6 - TABLE2["kz_ku"] * z))

    want_h = scipy.integrate.quad(hyd, 0.0, horizon, limit=200)[0]
    assert m["hydraulic_work_j"] == pytest.approx(want_h, rel=1e-4)


def test_regeneration_is_not_counted_in_energy():
    # sinking with a small no-load current: P = |U| (i0 - (kz/ku) Z / R) < 0 -> regen_j, not energy_j
    neg = type(CONST_U)("const-minus", lambda p: (), lambda obs, s, p: (-1.0 + 0.0 * obs.z_m, s))
    m, tr = run_traj(controller=neg, horizon_s=20.0, motor_i0_a=0.1, motor_r_ohm=2.0, div_error_m=1e4)
    # at ~49 m: i = -0.1 + 1.62/2 = 0.71 A, so P ~ -0.71 W: about 14.2 J over 20 s
    assert m["energy_j"] == 0.0
    z_mid = 0.5 * (tr.z_m[1:] + tr.z_m[:-1])
    assert m["regen_j"] == pytest.approx(np.sum(0.1 * 1.0 * (-0.1 + 0.0331 * z_mid / 2.0)), rel=1e-12)
    assert 14.0 < m["regen_j"] < 14.6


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
    from vbmsweep.energy import pareto_front

    rms = np.array([1.0, 0.5, 0.8, 2.0, 0.5, 3.0])
    en = np.array([10.0, 50.0, 20.0, 5.0, 60.0, 6.0])
    assert list(pareto_front(rms, en)) == [1, 2, 0, 3]


def test_energy_report_tunes_the_pid_per_condition(tmp_path):
    import pandas as pd

    from vbmsweep import store
    from vbmsweep.energy import compare_conditions, report

    def row(cond, cid, rms, energy, kf=0.0, u=14.0, div=False):
        return dict(scenario=cond, controller_id=float(cid), u_switch_v=u, a_m=0.5, b_n=0.035, pid_kp=1.0,
                    pid_ki=0.0, pid_kd=50.0, pid_kf=kf, pid_u_min_v=1.0, diverged=div, rms_error_m=rms,
                    energy_j=energy, on_time_s=1.0, volt_seconds=1.0, brake_releases=1)

    rows = [row("A", 0, 0.8, 100.0), row("A", 0, 0.7, 300.0, u=10.0),
            row("A", 1, 0.9, 10.0),             # tracks worse than the VSC: infeasible
            row("A", 1, 0.7, 125.0),            # feasible plain PID
            row("A", 1, 0.8, 80.0, kf=30.0),    # feasible, lowest: the tuned PID
            row("A", 1, 0.1, 1.0, div=True),    # diverged: excluded
            row("B", 0, 0.5, 50.0), row("B", 1, 0.4, 200.0)]
    df = pd.DataFrame(rows)
    t = compare_conditions(df).set_index("condition")
    assert t.loc["A", "pid_energy_j"] == 80.0 and t.loc["A", "pid_feasible"] == 2
    assert t.loc["A", "ratio_vsc_over_pid"] == pytest.approx(100.0 / 80.0)
    assert t.loc["A", "plain_pid_energy_j"] == 125.0
    assert t.loc["B", "ratio_vsc_over_pid"] == pytest.approx(0.25)
    cols = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    cols["run_id"] = np.arange(len(rows))
    store.write_chunk(tmp_path, 0, cols, {})
    md = report(tmp_path).read_text()
    assert "mean VSC/PID energy ratio over the 2 conditions with a feasible PID: 0.75" in md  # (1.25 + 0.25)/2
    assert "saves at least 22 % against the tuned PID: B" in md


def test_energy_vs_pid_experiment_end_to_end_reduced(tmp_path):
    import re
    from pathlib import Path

    from vbmsweep.cli import main
    from vbmsweep.config import parse
    from vbmsweep.runner import run_experiment

    text = (Path(__file__).resolve().parents[1] / "experiments" / "energy-vs-pid.toml").read_text()
    text = text.replace("horizon_s = 3600.0", "horizon_s = 300.0")
    for name, value in (("pid_kp", "[1.0, 4.0]"), ("pid_kd", "[50.0]"), ("pid_kf", "[0.0, 300.0]"),
                        ("pid_u_min_v", "[2.0]"), ("pid_ki", "[0.0]"), ("a_m", "[0.5]"), ("b_n", "[0.035]"),
                        ("u_switch_v", "[14.0]")):
        text = re.sub(rf"^{name} = \[.*\]$", f"{name} = {value}", text, flags=re.M)
    exp = parse(text, output=tmp_path / "e")
    assert len(exp) == (1 + 4) * 8
    out = run_experiment(exp, progress=False)
    assert main(["energy-report", str(out)]) == 0
    md = (out / "energy" / "energy.md").read_text()
    assert "mean VSC/PID energy ratio" in md and (out / "energy" / "pareto.png").stat().st_size > 10_000
