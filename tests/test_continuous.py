"""The continuous-time reference (vbmsweep.engine.continuous) against an independent event-driven
scipy simulator, against closed forms of its modes, and against the sampled engine as ts -> 0."""

import numpy as np
import pytest
from reference import TABLE2
from reference_ct import ct_run
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from vbmsweep.engine import continuous as ct
from vbmsweep.engine.integrate import simulate
from vbmsweep.engine.params import make_params

CASES = [
    dict(u_switch=14.0, e0=2.0),
    dict(u_switch=8.0, e0=-3.0),
    dict(u_switch=6.0, e0=0.6),  # below the limit cycle: 3(a) breaks
    dict(u_switch=14.0, e0=1.0, b=0.1, z_ref=53.7),
    dict(u_switch=4.0, e0=3.0, z_ref=80.0),
    dict(u_switch=10.0, e0=-1.5, a=1.0, b=0.05, f_dist=0.1, neutral=True),
]


def _batch(cases, horizon=600.0, **extra):
    keys = dict(u_switch="u_switch_v", e0="e0_m", z_ref="z_ref_m", b="b_n", a="a_m", f_dist="f_dist_n")
    rows = [{keys[k]: v for k, v in c.items() if k in keys} for c in cases]
    names = sorted({k for r in rows for k in r})
    from vbmsweep.engine.params import PARAMETERS

    vals = {k: np.array([r.get(k, PARAMETERS[k].default) for r in rows]) for k in names}
    vals["horizon_s"] = np.full(len(rows), horizon)
    vals.update({k: np.full(len(rows), v) for k, v in extra.items()})
    return make_params(vals)[0]


def test_matches_an_independent_event_driven_scipy_simulator():
    # DOP853 at rtol 1e-12 with terminal events and its own sliding mode (tests/reference_ct.py)
    trimmed = [c for c in CASES if not c.get("neutral")]
    neutral = [c for c in CASES if c.get("neutral")]
    for group, start in ((trimmed, "trimmed"), (neutral, "neutral")):
        got = ct.simulate(_batch(group), start=start)
        for i, c in enumerate(group):
            want = ct_run(horizon=600.0, **c)
            assert got["alpha_e_m"][i] == pytest.approx(want["alpha_e_m"], abs=1e-9), c
            for k in ("growth_3a_m", "growth_3b_n"):
                assert got[k][i] == pytest.approx(want[k], abs=1e-9, nan_ok=True), (c, k)
            assert len(got["exit_f_net_n"][i][np.isfinite(got["exit_f_net_n"][i])]) == len(want["exits"]), c
    assert ct.simulate(_batch(CASES[2:3]))["growth_3a_m"][0] > 0.15  # the start below the cycle grows


def test_the_brake_mode_is_its_two_exponentials():
    # a neutral start inside the band with an upward load: F stays frozen, Z follows
    # Z* + c1 exp(l1 t) + c2 exp(l2 t), and the run leaves the band at E = +a when that reaches it
    rg = TABLE2["rho"] * TABLE2["g"]
    q, k, t2 = TABLE2["psi"] * rg, TABLE2["K2"] / (TABLE2["T2_s"] * rg), TABLE2["T2_s"]
    z_ref, a, fd = 50.0, 0.5, 0.01
    out = ct.simulate(_batch([dict(e0=0.0, f_dist=fd)], horizon=200.0), start="neutral", record=True)
    ev = out["events"][0]
    t_exit, z_exit = next((t, z) for t, name, _, z, *_ in ev if name == "band")
    disc = np.sqrt(1 / t2 ** 2 + 4 * k * q)
    l1, l2 = (-1 / t2 + disc) / 2, (-1 / t2 - disc) / 2
    f0 = q * z_ref  # neutral: F(0) = psi rho g Z(0)
    z_eq = (f0 + fd) / q
    w0 = z_ref - z_eq
    c1 = -l2 * w0 / (l1 - l2)
    c2 = w0 - c1

    def z(t):
        return z_eq + c1 * np.exp(l1 * t) + c2 * np.exp(l2 * t)

    assert t_exit == pytest.approx(brentq(lambda t: z(t) - (z_ref - a), 1e-6, 200.0, xtol=1e-14), abs=1e-9)
    assert z_exit == pytest.approx(z_ref - a, abs=1e-12)


def test_a_motor_stretch_without_pressure_load_has_linear_f():
    # kz/ku = 0: dF/dt = rho g K1 A U exactly, so F(alpha) = F(0) - rho g K1 A U_switch t_alpha, and
    # t_alpha (F_net reaching -b) agrees with DOP853 on the same ODE
    p = _batch([dict(u_switch=10.0, e0=2.0)], horizon=30.0, kz_ku=0.0)
    out = ct.simulate(p, record=True)
    t_a, name, mode, z_a, v_a, f_a, fn_a, e_a = out["events"][0][1]
    assert name == "surface" and mode == "brake"
    rg = TABLE2["rho"] * TABLE2["g"]
    r = rg * TABLE2["K1"] * TABLE2["A_m2"]
    f0 = TABLE2["psi"] * rg * 48.0
    assert f_a == pytest.approx(f0 - r * 10.0 * t_a, abs=1e-13)
    q, k, t2 = TABLE2["psi"] * rg, TABLE2["K2"] / (TABLE2["T2_s"] * rg), TABLE2["T2_s"]

    def rhs(t, x):
        return [x[1], -x[1] / t2 - k * (x[2] - q * x[0]), -r * 10.0]

    hit = lambda t, x: x[2] - q * x[0] + 0.035  # noqa: E731
    hit.terminal = True
    sol = solve_ivp(rhs, (0, 30), [48.0, 0.0, f0], method="DOP853", rtol=1e-12, atol=1e-15, events=hit)
    assert t_a == pytest.approx(sol.t_events[0][0], abs=1e-10)
    assert fn_a == pytest.approx(-0.035, abs=1e-13)


@pytest.mark.slow
def test_the_sampled_engine_converges_to_it_as_ts_goes_to_zero():
    cases = CASES[:5]
    got = ct.simulate(_batch(cases))
    err = {}
    for f in (1, 10, 100):
        m = simulate(_batch(cases, ts_s=0.1 / f), n_periods=6000 * f)
        err[f] = {k: np.max(np.abs(m[k] - got[k])) for k in ("alpha_e_m", "z_deepest_m", "cycle_amplitude_m")}
    for k in err[1]:
        assert err[100][k] < err[10][k] < err[1][k], (k, err)
    assert err[100]["alpha_e_m"] < 1e-5 and err[100]["cycle_amplitude_m"] < 0.01


def test_a_diverging_run_is_caught_and_frozen():
    # 2 V cannot beat the pressure load at 90 m (3.0 V): the piston meets its stop (saturated) and
    # the vehicle sinks past the divergence depth
    out = ct.simulate(_batch([dict(u_switch=2.0, e0=3.0, z_ref=90.0)], div_depth_m=95.0))
    assert out["diverged"][0] and 0 < out["diverged_at_s"][0] < 600
    assert out["final_error_m"][0] == pytest.approx(90.0 - 95.0, abs=1e-9)


def test_psi_zero_is_refused_naming_it():
    with pytest.raises(ValueError, match="psi"):
        ct.simulate(_batch([dict(e0=2.0)], psi=0.0))


def test_the_proofs_return_map_predicts_the_continuous_time_limit_cycle():
    # the fixed point of the half-cycle map (vbmsweep.analysis.repaired, region 2 crossed in the
    # motor mode's closed form) against the settled turning points of the continuous-time reference,
    # over the paper's ranges of b and Z_ref and U_switch from 0.05 V above the pressure load
    # (kz/ku Z_ref) to the battery, a = 0.5 m: the same value where the run stays bounded, no cycle
    # (inf) where it diverges
    from vbmsweep.analysis.repaired import predicted_limit_cycle_m

    g = np.array([(min(3.31e-2 * z + du, 14.8), b, z) for du in (0.05, 0.1, 0.15, 0.3, 1.0, 4.0, 14.8)
                  for b in (0.0175, 0.035, 0.07) for z in (10.0, 40.0, 70.0, 100.0)])
    n = len(g)
    p, _ = make_params(u_switch_v=g[:, 0], b_n=g[:, 1], z_ref_m=g[:, 2], e0_m=np.full(n, 1.0),
                       horizon_s=np.full(n, 3600.0), div_depth_m=np.full(n, 1000.0))
    out = ct.simulate(p)
    above, below = predicted_limit_cycle_m(g[:, 0], 0.5, g[:, 1], g[:, 2])
    ok = ~out["diverged"]
    assert 0.8 * n <= ok.sum() < n  # both kinds of setting are on the grid
    assert not np.isfinite(above[~ok]).any() and not np.isfinite(below[~ok]).any()
    last = [np.asarray(pk[-6:]) for pk in out["peak_errors_m"]]
    meas = np.array([(x[x > 0].mean(), -x[x < 0].mean()) for x, good in zip(last, ok) if good])
    np.testing.assert_allclose(above[ok], meas[:, 0], rtol=1e-6)
    np.testing.assert_allclose(below[ok], meas[:, 1], rtol=1e-6)


def test_the_limit_cycle_near_the_pressure_limit_against_the_independent_scipy_simulator():
    # tests/reference_ct.py shares no code with vbmsweep; the proof's own crossing (constant speed,
    # linear F_net) overestimates the cycle below the band there by more than 5 %
    from vbmsweep.analysis.repaired import predicted_limit_cycle_m

    for u, b, z in ((2.0, 0.07, 56.3), (3.31e-2 * 56.3 + 0.15, 0.07, 56.3), (3.31e-2 * 30.0 + 0.05, 0.0175, 30.0)):
        turns = np.array(ct_run(u_switch=u, b=b, z_ref=z, e0=1.0, horizon=3600.0)["turns"])[-6:, 1]
        want = (turns[turns > 0].mean(), -turns[turns < 0].mean())
        assert np.ptp(turns[turns < 0]) < 1e-9  # settled
        np.testing.assert_allclose(predicted_limit_cycle_m(u, 0.5, b, z), want, rtol=1e-6)
        linear_below = predicted_limit_cycle_m(u, 0.5, b, z, crossing="linear")[1]
        assert linear_below > 1.03 * want[1], (u, b, z)
    assert predicted_limit_cycle_m(2.0, 0.5, 0.07, 56.3, crossing="linear")[1] > 1.05 * 2.0509
    # 2 V cannot beat the pressure load at 100 m (3.3 V): no finite cycle
    assert not np.isfinite(predicted_limit_cycle_m(2.0, 0.5, 0.035, 100.0)[1])


def test_the_repaired_condition_is_checked_before_the_run_and_refuses_the_known_diverging_case():
    # the case: 1.70 V at Z_ref = 50 m is above the pressure load (1.655 V) yet every start
    # diverges (the overshoot takes the vehicle deeper, where the load exceeds U): not admitted
    from vbmsweep.analysis.repaired import admissible_repaired, half_cycle_m, overshoot_bound_m

    for e0 in (-3.0, -0.75, 0.75, 3.0):
        ok, z_max, lower = admissible_repaired(1.70, e0, 0.5, 0.035, 50.0)
        assert not ok and z_max > 51.0 and lower > 1.70
        assert admissible_repaired(14.0, e0, 0.5, 0.035, 50.0)[0]
    out = ct.simulate(_batch([dict(u_switch=1.70, e0=e0, z_ref=50.0) for e0 in (-3.0, 0.75, 3.0)], horizon=3600.0))
    assert out["diverged"].all()
    # the bound on the next turning point is an upper bound on the map's prediction and on the
    # continuous-time run's own first overshoot
    for e_in in (0.6, 1.0, 3.0):
        assert overshoot_bound_m(e_in, 14.0, 0.5, 0.035, 50.0, 1) >= half_cycle_m(e_in, 14.0, 0.5, 0.035, 50.0, 1)
    got = ct.simulate(_batch([dict(u_switch=14.0, e0=3.0)], horizon=600.0))
    first_below = -next(x for x in got["peak_errors_m"][0] if x < 0)
    assert first_below <= overshoot_bound_m(3.0, 14.0, 0.5, 0.035, 50.0, 1)


def test_the_cycle_nearest_the_band_is_found_where_a_start_at_2a_lies_outside_its_basin():
    # an independent review's cases (its own DOP853 simulator, starts at +-(a + 0.01 m)): the
    # iteration once started at 2a and returned inf although these cycles exist
    from vbmsweep.analysis.repaired import predicted_limit_cycle_m

    for (u, a, b, z), want in (((0.3738, 0.5, 0.0175, 10.0), (0.716001, 1.244959)),
                               ((1.92623, 0.5, 0.035, 56.3), (0.838518, 1.875637)),
                               ((1.826, 2.0, 0.07, 50.0), (2.851679, 4.988066))):
        np.testing.assert_allclose(predicted_limit_cycle_m(u, a, b, z), want, rtol=1e-5)
        turns = np.array(ct_run(u_switch=u, a=a, b=b, z_ref=z, e0=a + 0.01, horizon=7200.0)["turns"])[-4:, 1]
        np.testing.assert_allclose(sorted(np.abs(turns))[::3], sorted(want), rtol=1e-5)


def test_the_turning_points_predicted_from_the_start_are_the_runs_own():
    # the exact map from rest at E0 (F_net = 0): the first turning points of the continuous-time run,
    # a start farther out than the cycle returning from above it
    from vbmsweep.analysis.repaired import predicted_turns_m, repaired_growths

    cases = [dict(u_switch=1.80836, a=0.476, b=0.1908, z_ref=42.63, e0=-3.661), dict(u_switch=6.0, e0=2.0),
             dict(u_switch=2.1, b=0.07, z_ref=56.3, e0=-1.7)]
    out = ct.simulate(_batch(cases, horizon=3600.0))
    for i, c in enumerate(cases):
        want = np.asarray(out["peak_errors_m"][i][1:4])
        got = predicted_turns_m(c["e0"], c["u_switch"], c.get("a", 0.5), c.get("b", 0.035), c.get("z_ref", 50.0))
        np.testing.assert_allclose(got, want, rtol=1e-9)
        assert np.asarray(ct_run(horizon=1200.0, **c)["turns"])[1, 1] == pytest.approx(want[0], rel=1e-8)
    # the first case's turning points below the band (alpha's side) come down onto the cycle from
    # above while |E(alpha)| is below it: the cap holds them, to rounding
    c = cases[0]
    width = max(len(x) for x in out["peak_errors_m"])
    peaks = np.array([list(x) + [np.nan] * (width - len(x)) for x in out["peak_errors_m"]])[:1]
    g3a, _ = repaired_growths(peaks, out["exit_f_net_n"][:1], out["alpha_e_m"][:1], c["u_switch"], c["a"], c["b"],
                              c["z_ref"], e0_m=c["e0"])
    assert abs(out["alpha_e_m"][0]) < 3.4559 < abs(peaks[0, 2]) and -1e-9 < g3a[0] < 1e-9


def test_the_overshoot_bound_is_an_upper_bound_on_the_exact_half_cycle():
    # random settings far past the paper's ranges (a to 5 m, b to 0.5 N, |E_in| to 25 m, U_switch
    # from the pressure load up): wherever the exact half-cycle reaches a turning point the bound is
    # at least as far out, and wherever it does not (the run sinks away) the bound is inf
    from vbmsweep.analysis.repaired import half_cycle_m, overshoot_bound_m

    rng = np.random.default_rng(2)
    n = 4000
    a, b, z = rng.uniform(0.1, 5, n), rng.uniform(0.005, 0.5, n), rng.uniform(10, 100, n)
    e = a + rng.uniform(0, 20, n)
    u = np.minimum(3.31e-2 * z + 10 * rng.uniform(0.0, 1.0, n) ** 2, 14.8)
    for towards in (1, -1):
        exact, bound = half_cycle_m(e, u, a, b, z, towards), overshoot_bound_m(e, u, a, b, z, towards)
        made = np.isfinite(exact)
        assert made.mean() > 0.7
        assert np.all(bound[made] >= exact[made]) and not np.isfinite(bound[~made]).any()
    # one such run, by the independent scipy simulator: from 15.7 m above the band at rest on
    # F_net = -b it sinks away (the bound once read 6.9 m there)
    u, a, b, z, e0 = 3.361318, 3.4646194, 0.0094887, 95.533489, 15.740146
    assert len(ct_run(u_switch=u, a=a, b=b, z_ref=z, e0=e0, f_dist=-b, neutral=True, horizon=4000.0)["turns"]) == 1
    assert not np.isfinite(overshoot_bound_m(e0, u, a, b, z, 1))


def test_the_repaired_condition_refuses_a_mission_that_can_surface():
    # found by an independent review: a shallow target reached from 23 m below with a wide band
    # overshoots above the surface in continuous time; the a-priori peak above the band (11.6 m)
    # exceeds Z_ref (7.5 m), so the condition must refuse it
    from vbmsweep.analysis.repaired import a_priori_peaks_m, admissible_repaired

    case = dict(u_switch=13.49, a=5.0, b=0.4647, z_ref=7.538, e0=-22.87)
    above, _ = a_priori_peaks_m(case["e0"], case["u_switch"], case["a"], case["b"], case["z_ref"])
    assert above > case["z_ref"]
    assert not admissible_repaired(case["u_switch"], case["e0"], case["a"], case["b"], case["z_ref"])[0]
    out = ct.simulate(_batch([case], horizon=600.0))
    assert out["diverged"][0] and out["final_error_m"][0] == pytest.approx(case["z_ref"], abs=1e-6)  # surfaced
