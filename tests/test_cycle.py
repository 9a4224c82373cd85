"""The per-cycle metrics (alpha, turning points, conditions 2/3(a)/3(b)) against an independent
numpy reading of recorded trajectories (tests/cycle_reference.py)."""

import numpy as np
import pytest
from cycle_reference import cycle_metrics, from_trajectory
from test_engine import run_traj

from vbmsweep.engine import integrate
from vbmsweep.engine.params import make_params

CYCLE_KEYS = ("alpha_e_m", "alpha_f_net_n", "peak_errors_m", "growth_3a_m", "exit_f_net_n", "growth_3b_n",
              "eta_measured_n_per_s", "z_deepest_m", "limit_cycle_m")

CASES = {
    # the counter-example: admissible (paper variant), grows 0.6 -> ~0.8 m
    "grows": dict(u_switch_v=14.0, a_m=0.5, b_n=0.035, z_ref_m=50.0, e0_m=0.6, horizon_s=900.0, ts_s=0.01),
    # at ts = 0.01 s a start above the ~0.79 m limit cycle contracts onto it (at 0.1 s the sampled
    # limit cycle wanders by ~0.2 m from cycle to cycle)
    "contracts": dict(u_switch_v=14.0, a_m=0.5, b_n=0.035, z_ref_m=50.0, e0_m=4.0, horizon_s=600.0, ts_s=0.01),
    "mirror": dict(u_switch_v=10.0, a_m=0.5, b_n=0.07, z_ref_m=30.0, e0_m=-3.0, horizon_s=900.0),
    "near_band": dict(u_switch_v=12.0, a_m=0.5, b_n=0.0175, z_ref_m=80.0, e0_m=0.52, horizon_s=900.0),
    "dead_band": dict(u_switch_v=12.0, a_m=0.5, b_n=0.035, z_ref_m=80.0, e0_m=0.3, horizon_s=300.0),
    "diverges": dict(u_switch_v=2.0, a_m=0.5, b_n=0.035, z_ref_m=90.0, e0_m=3.0, horizon_s=900.0, div_depth_m=95.0),
}


def test_reference_on_a_hand_built_trajectory():
    # a = 0.5: samples   0    1    2    3    4     5     6     7    8    9   10   11
    e = np.array([1.0, 0.9, 0.7, 0.2, -0.6, -0.8, -0.7, 0.1, 0.6, 1.1, 0.9, 0.3])
    u = np.array([-1., -1., 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1., 0.0, 0.0, 0.0])
    f = np.array([0.0, -0.5, -1.0, -1.2, -1.3, -1.0, -1.0, -1.0, -0.9, -1.0, -1.0, -1.0])
    z = 50.0 - e
    r = cycle_metrics(e, u, f, z, a=0.5, ts=0.1, last_sample=11)
    assert r["alpha_e_m"] == 0.7 and r["alpha_f_net_n"] == -1.0  # sample 2: U back to 0 with |E| > a
    assert list(r["peak_errors_m"][:3]) == [1.0, -0.8, 1.1] and np.isnan(r["peak_errors_m"][3])
    assert r["growth_3a_m"] == pytest.approx(1.1 - 0.7)  # same side: alpha (0.7), then peak 1.1
    assert list(r["exit_f_net_n"][:2]) == [1.3, 0.9]  # band exits at samples 4 (E < -a) and 8
    assert np.isnan(r["growth_3b_n"])  # one exit per side: no same-side pair
    # rates sign(U) dF/ts over the ON periods 0, 1, 4, 8: 5, 5, 3, 1 N/s
    assert r["eta_measured_n_per_s"] == pytest.approx(1.0)
    assert r["z_deepest_m"] == pytest.approx(50.8)
    assert np.isnan(r["limit_cycle_m"])


@pytest.mark.parametrize("name", list(CASES))
def test_cycle_metrics_match_the_trajectory(name):
    case = CASES[name]
    m, tr = run_traj(**case)
    ref = from_trajectory(m, tr, case["a_m"], case.get("ts_s", 0.1))
    for k in CYCLE_KEYS:
        np.testing.assert_allclose(m[k], ref[k], rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=k)
    if name == "grows":
        assert m["alpha_e_m"] == pytest.approx(0.6, abs=2e-3)
        assert m["growth_3a_m"] > 0.15  # the 0.6 -> 0.797 m at ts = 0.01 s
        assert 0.7 < m["limit_cycle_m"] < 0.9
    if name == "contracts":
        assert m["growth_3a_m"] < 0.01 and m["peak_errors_m"][2] < 0.25 * m["alpha_e_m"]
    if name == "mirror":
        assert m["alpha_e_m"] < -0.5
    if name == "dead_band":
        assert np.isnan(m["alpha_e_m"]) and np.isnan(m["growth_3a_m"]) and np.isnan(m["eta_measured_n_per_s"])
    if name == "diverges":
        assert m["diverged"] and m["z_deepest_m"] > 95.0


def test_batch_records_the_same_cycle_points_as_single_runs():
    # the batch writes its event buffers only on samples where some run has an event: each run's
    # points must not depend on its neighbours
    names = ["contracts", "mirror", "near_band", "diverges"]
    cases = [{**CASES[n], "horizon_s": 900.0, "ts_s": 0.1, "div_depth_m": CASES[n].get("div_depth_m", 150.0)}
             for n in names]
    vals = {k: np.array([c[k] for c in cases], float) for k in cases[0]}
    p, _ = make_params(vals)
    out = integrate.simulate(p, n_periods=9000, chunk_size=4, engine="per-period")  # per-period batch vs single
    for i, c in enumerate(cases):
        single, _ = run_traj(**c)
        for k in CYCLE_KEYS:
            np.testing.assert_array_equal(out[k][i], single[k], err_msg=f"{names[i]} {k}")


@pytest.mark.slow
def test_confirmation_at_finer_ts_converges():
    # the continuous-time growth is the limit of the sampled one: differences between successive
    # refinements (ts, ts/10, ts/100) of the same-side peak shrink
    p, _ = make_params(u_switch_v=14.0, a_m=0.5, b_n=0.035, z_ref_m=50.0, e0_m=0.6, horizon_s=300.0,
                       ts_s=[0.1, 0.01, 0.001])
    g = integrate.simulate(p, n_periods=300_000)["growth_3a_m"]
    assert abs(g[2] - g[1]) < abs(g[1] - g[0])
    assert min(g) > 0.1  # and the growth persists as ts -> 0 (0.6 -> ~0.78 m, MODEL.md)
