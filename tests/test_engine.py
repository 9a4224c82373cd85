"""The simulator against independent references (scipy, closed forms, MODEL.md statements)."""

import jax
import numpy as np
import pytest
import scipy.linalg
from reference import TABLE2, reference_run

from vbmsweep.engine import integrate, period
from vbmsweep.engine.controllers import Controller
from vbmsweep.engine.params import ParameterError, make_params, n_periods


def run_traj(method="exact", substeps=1, controller=None, start="trimmed", **values):
    p, st = make_params(values)
    n = n_periods(values.get("horizon_s", 3600.0), values.get("ts_s", 0.1))
    kw = {"start": start} if controller is None else {"controller": controller, "start": start}
    return integrate.simulate_trajectory(p, n_periods=n, substeps=substeps or st["substeps"], method=method, **kw)


STABLE = dict(u_switch_v=14.0, a_m=0.5, b_n=0.035, z_ref_m=50.0, e0_m=1.0, horizon_s=600.0)
# 2 V cannot beat the pressure load (kz/ku)*Z = 3.0 V at 90 m: the VBM cannot regain buoyancy
# once the vehicle overshoots, so it sinks away past the 150 m divergence depth.
DIVERGING = dict(u_switch_v=2.0, a_m=0.5, b_n=0.035, z_ref_m=90.0, e0_m=3.0, horizon_s=600.0, div_depth_m=95.0)


@pytest.mark.parametrize("case", [STABLE, DIVERGING], ids=["stable", "diverging"])
@pytest.mark.parametrize("method", ["exact", "rk4"])
def test_matches_scipy_dop853_over_600s(case, method):
    m, tr = run_traj(method=method, **case)
    us, zs, _ = reference_run(u_switch=case["u_switch_v"], a=case["a_m"], b=case["b_n"], z_ref=case["z_ref_m"],
                              e0=case["e0_m"], horizon=case["horizon_s"])
    if m["diverged"]:
        k = int(round(m["diverged_at_s"] / 0.1))  # frozen after the period that left the envelope
        assert case is DIVERGING
        assert np.array_equal(tr.u_v[:k], us[:k]), "switching sequence differs"
        assert zs[k] > case["div_depth_m"] and np.all(zs[:k] <= case["div_depth_m"])
        assert abs(tr.z_m[k] - zs[k]) < 1e-9
        assert abs(m["final_error_m"] - (case["z_ref_m"] - zs[k])) < 1e-9
    else:
        assert case is STABLE
        assert np.array_equal(tr.u_v[:-1], us), "switching sequence differs"
        # 1e-9 m over 600 s: the tolerance; rounding amplification stays below it here
        assert abs(m["final_error_m"] - (case["z_ref_m"] - zs[-1])) < 1e-9
        assert np.max(np.abs(tr.z_m - zs)) < 1e-9


def test_exact_and_rk4_agree_over_an_hour_in_statistics():
    # MODEL.md: over 3600 s the two agree only to ~1e-6 m, and a switching decision may move by a
    # sample; compare the statistics, with tolerances stated by kind.
    a, _ = run_traj(method="exact", **{**STABLE, "horizon_s": 3600.0})
    b, _ = run_traj(method="rk4", **{**STABLE, "horizon_s": 3600.0})
    assert a["diverged"] == b["diverged"]
    assert abs(a["switch_count"] - b["switch_count"]) <= 2
    assert abs(a["on_time_s"] - b["on_time_s"]) <= 0.2 + 1e-9  # two samples
    assert abs(a["cycle_amplitude_m"] - b["cycle_amplitude_m"]) < 1e-3


def _released_closed_form(u, x0, t):
    """x(t) for dx/dt = A x + B u (brake released, U held, F_dist = 0) from scipy's expm."""
    p = TABLE2
    rg = p["rho"] * p["g"]
    k = p["K2"] / (p["T2_s"] * rg)
    kf = rg * p["K1"] * p["A_m2"]
    m = np.zeros((4, 4))
    m[0, 1] = 1.0
    m[1, 0], m[1, 1], m[1, 2] = k * p["psi"] * rg, -1.0 / p["T2_s"], -k
    m[2, 0], m[2, 3] = -kf * p["kz_ku"], kf * u
    return (scipy.linalg.expm(m * t) @ np.r_[x0, 1.0])[:3]


# 1.6 V, just below the pressure load (kz/ku)*Z(0) = 1.62 V: over 200 s the vehicle sinks from
# 49 m to ~74 m with |F| < 1.1 N, far from the volume stops and the surface: one linear mode.
CONST_U = Controller("const-1.6V", lambda p: (), lambda obs, s, p: (1.6 + 0.0 * obs.z_m, s))


@pytest.mark.slow
def test_rk4_converges_at_order_4_on_the_released_mode():
    horizon, ts = 200.0, 20.0
    z0 = 50.0 - 1.0
    exact_x = _released_closed_form(1.6, [z0, 0.0, TABLE2["psi"] * 9810.0 * z0], horizon)
    assert abs(exact_x[2]) < 3.0 and exact_x[0] > 0
    errs = []
    for sub in (1, 2, 4, 8, 16, 32):  # > 4 also exercises the fori_loop path
        _, tr = run_traj(method="rk4", substeps=sub, controller=CONST_U, horizon_s=horizon, ts_s=ts,
                         u_switch_v=5.0, a_m=0.5, z_ref_m=50.0, e0_m=1.0, div_error_m=1e4, div_depth_m=1e4)
        assert tr.u_v[0] == 1.6
        errs.append(abs(tr.z_m[-1] - exact_x[0]))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    # observed order approaches 4 from below as h shrinks (3.73 at h = 20 s, pre-asymptotic)
    assert np.all(np.diff(orders) > 0) and np.all(np.abs(orders[-3:] - 4.0) < 0.1), (errs, orders)
    _, tr = run_traj(method="exact", controller=CONST_U, horizon_s=horizon, ts_s=ts, u_switch_v=5.0,
                     a_m=0.5, z_ref_m=50.0, e0_m=1.0, div_error_m=1e4, div_depth_m=1e4)
    assert abs(tr.z_m[-1] - exact_x[0]) < 1e-9 * max(1.0, abs(exact_x[0]))
    assert abs(tr.f_vbm_n[-1] - exact_x[2]) < 1e-11


@pytest.mark.parametrize("method", ["exact", "rk4"])
def test_brake_on_keeps_f_exactly_constant(method):
    m, tr = run_traj(method=method, **{**STABLE, "horizon_s": 1200.0})
    held = tr.u_v[:-1] == 0
    same_next = tr.f_vbm_n[1:][held] == tr.f_vbm_n[:-1][held]
    assert held.sum() > 1000 and np.all(same_next)


def test_steady_sinking_speed_is_k2_fnet_over_rho_g():
    # psi = 0 and the brake on (a huge dead band): a load step leaves F_net constant, and V tends to
    # -K2 F_net/(rho g) with time constant T2 (MODEL.md; 0.809 m/s per newton).
    f_net = -0.02  # sinking force
    m, tr = run_traj(psi=0.0, a_m=100.0, e0_m=0.0, z_ref_m=200.0, step0_time_s=0.0001, step0_n=f_net,
                     ts_s=1.0, horizon_s=20 * 36.3, div_depth_m=1e4, div_error_m=1e4)
    v_inf = -TABLE2["K2"] * f_net / (TABLE2["rho"] * TABLE2["g"])
    assert v_inf == pytest.approx(0.809 * 0.02, rel=1e-3)
    assert tr.v_mps[-1] == pytest.approx(v_inf, rel=1e-7)  # exp(-20) of the transient remains
    assert np.all(tr.u_v == 0)


def test_volume_stop_holds_the_piston():
    # A 4 N upward load step at 50 s: the VSC sinks the VBM until it reaches its stop; F never
    # passes rho*g*350 cm^3 = 3.43 N, and the vehicle rises away (diverges).
    m, tr = run_traj(step0_time_s=50.0, step0_n=4.0, z_ref_m=60.0, e0_m=2.0, horizon_s=600.0)
    f_lim = 1000 * 9.81 * 350e-6
    assert np.min(tr.f_vbm_n) >= -f_lim - 1e-12
    assert np.any(np.isclose(tr.f_vbm_n, -f_lim))
    assert m["diverged"]


def test_diverged_runs_are_frozen_and_finite():
    m, tr = run_traj(**{**DIVERGING, "horizon_s": 3600.0})
    assert m["diverged"] and 0 < m["diverged_at_s"] < 3600
    k = int(round(m["diverged_at_s"] / 0.1))
    assert np.all(tr.z_m[k:] == tr.z_m[k])
    # NaN where what they measure did not happen (docs/MODEL.md); every other metric is finite
    nan_when_absent = {"diverged_at_s", "alpha_e_m", "alpha_f_net_n", "growth_3a_m", "growth_3b_n",
                       "eta_measured_n_per_s", "limit_cycle_m", "alpha_errors_m", "peak_errors_m", "exit_f_net_n",
                       "energy_per_hour_j"}
    for name, v in m.items():
        if name not in nan_when_absent:
            assert np.all(np.isfinite(v)), name
    assert np.isfinite(m["diverged_at_s"]) and m["z_deepest_m"] > DIVERGING["div_depth_m"]


def test_a_single_run_without_trajectory_reports_progress_and_the_same_metrics():
    p, _ = make_params(STABLE)
    n = n_periods(STABLE["horizon_s"], 0.1)
    ticks = []
    m0, tr = integrate.simulate_trajectory(p, n_periods=n)
    m1, none = integrate.simulate_trajectory(p, n_periods=n, record=False, progress=ticks.append)
    assert none is None and tr is not None
    for k in m0:
        np.testing.assert_array_equal(m0[k], m1[k], err_msg=k)
    every = n // integrate.PROGRESS_TICKS
    assert sorted(ticks) == list(range(0, n, every))  # every 'every' periods, from the first
    assert integrate._PROGRESS[0] is None  # the hook does not outlive the run


def test_metrics_against_the_trajectory():
    m, tr = run_traj(**STABLE)
    e = tr.e_m
    u = tr.u_v[:-1]
    ts = 0.1
    assert m["max_abs_error_m"] == pytest.approx(np.max(np.abs(e)), rel=1e-12)
    assert m["rms_error_m"] == pytest.approx(np.sqrt(np.mean(e[1:] ** 2)), rel=1e-12)
    assert m["final_error_m"] == pytest.approx(e[-1], rel=1e-12)
    t_after = tr.t_s[1:]
    assert m["cycle_amplitude_m"] == pytest.approx(np.max(np.abs(e[1:][t_after >= 450.0 - 1e-9])), rel=1e-12)
    assert m["on_time_s"] == pytest.approx(ts * np.count_nonzero(u), rel=1e-12)
    assert m["volt_seconds"] == pytest.approx(ts * np.sum(np.abs(u)), rel=1e-12)
    u_prev = np.r_[0.0, u[:-1]]
    assert m["switch_count"] == np.count_nonzero(u != u_prev)
    assert m["brake_releases"] == np.count_nonzero((u_prev == 0) & (u != 0))
    alpha = [abs(e[k]) for k in range(len(u)) if u_prev[k] != 0 and u[k] == 0 and abs(e[k]) > 0.5][:8]
    got = m["alpha_errors_m"]
    assert np.allclose(got[: len(alpha)], alpha, rtol=1e-12) and np.all(np.isnan(got[len(alpha):]))
    assert len(alpha) >= 4


@pytest.mark.slow
def test_batch_equals_single_runs_and_compiles_once():
    rng = np.random.default_rng(1)
    vals = dict(u_switch_v=rng.uniform(4, 14.8, 6), e0_m=rng.uniform(-2, 2, 6), horizon_s=300.0)
    p, _ = make_params(vals)
    p2, _ = make_params({**vals, "u_switch_v": rng.uniform(4, 14.8, 6)})
    compiles = []

    def listener(event, duration_s, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":  # JAX's own compile event
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        for engine in ("leap", "per-period"):
            out = integrate.simulate(p, n_periods=3000, chunk_size=4, engine=engine)  # 2 chunks, the last one padded
            first = len(compiles)
            integrate.simulate(p2, n_periods=3000, chunk_size=4, engine=engine)  # same shapes, other values
            assert len(compiles) == first, "a batch of the same shapes compiled again"
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    for i in (0, 5):
        single, _ = run_traj(u_switch_v=vals["u_switch_v"][i], e0_m=vals["e0_m"][i], horizon_s=300.0)
        for k in ("final_error_m", "switch_count", "on_time_s"):
            assert out[k][i] == pytest.approx(single[k], rel=1e-12, abs=1e-12)


@pytest.mark.slow
def test_compiled_memory_is_the_same_for_a_minute_and_for_a_hundred_hours():
    # issue 12's "memory independent of the horizon", for both engines: the compiled programs'
    # argument, output and scratch bytes (XLA's own accounting, the buffers a run allocates) do not
    # change from 600 to 3.6e6 periods.  The per-period engine once scanned over an index array of
    # n_periods int32 (14.4 MB more scratch at 100 h); the lane engine holds no time axis at all
    vals = dict(u_switch_v=np.linspace(4.0, 14.8, 64), e0_m=np.linspace(-2.0, 2.0, 64))
    for engine in ("leap", "per-period"):
        sizes = {}
        for horizon_s in (60.0, 360_000.0):
            p, _ = make_params({**vals, "horizon_s": horizon_s})
            programs = integrate.lower_programs(p, n_periods=n_periods(horizon_s, 0.1), engine=engine, n_devices=1)
            analyses = [prog.compile().memory_analysis() for prog in programs]
            sizes[horizon_s] = [(a.argument_size_in_bytes, a.output_size_in_bytes, a.temp_size_in_bytes)
                                for a in analyses]
        assert sizes[60.0] == sizes[360_000.0], (engine, sizes)
        assert all(t > 0 for prog in sizes[60.0] for t in prog[1:]), sizes  # the analysis is not empty


SWEEPABLE = ["u_switch_v", "a_m", "b_n", "z_ref_m", "e0_m", "f_dist_n", "ts_s", "A_m2", "K1", "K2",
             "kz_ku", "T2_s", "psi", "rho", "g"]


@pytest.mark.parametrize("name", SWEEPABLE)
def test_every_sweepable_parameter_changes_the_result(name):
    from vbmsweep.engine.params import PARAMETERS

    base = dict(STABLE, horizon_s=300.0)
    x0 = base.get(name, PARAMETERS[name].default)
    bumped = x0 * (0.6 if name == "u_switch_v" else 1.5) if x0 != 0 else 0.01
    if name == "f_dist_n":  # the trimmed start absorbs a constant F_dist unless F meets a stop
        bumped = -3.2
    a, _ = run_traj(**base)
    b, _ = run_traj(**{**base, name: bumped})
    assert a["final_error_m"] != b["final_error_m"] or a["switch_count"] != b["switch_count"]


@pytest.mark.parametrize("f_dist_n", [1.0, 3.0, -3.0])
def test_a_constant_disturbance_is_absorbed_by_the_trimmed_start(f_dist_n):
    # MODEL.md: the run starts at rest with F_net = 0, F(0) = psi rho g Z(0) - F_dist, and the
    # closed loop sees F only through F_net = F + F_dist - psi rho g Z: a constant F_dist shifts F
    # and changes nothing else, to rounding, while F stays off the VBM stops (|F| < 3.43 N here;
    # at -3.2 N it meets one and the run changes, see the test above)
    base = dict(STABLE, horizon_s=300.0)
    a, ta = run_traj(**base)
    b, tb = run_traj(**{**base, "f_dist_n": f_dist_n})
    np.testing.assert_allclose(tb.f_vbm_n, ta.f_vbm_n - f_dist_n, rtol=0, atol=1e-12)
    for k in a:
        x, y = np.asarray(a[k], float), np.asarray(b[k], float)
        np.testing.assert_allclose(y, x, rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=k)


@pytest.mark.parametrize("f_dist_n", [0.1, -0.1])
def test_a_neutral_start_lets_a_constant_disturbance_act_as_scipy_says(f_dist_n):
    # start = "neutral": F(0) = psi rho g Z(0), so F_net(0) = F_dist and the load acts from t = 0;
    # against DOP853 with the same start, and visibly different from the trimmed start
    case = dict(STABLE, horizon_s=300.0, f_dist_n=f_dist_n)
    m, tr = run_traj(start="neutral", **case)
    us, zs, _ = reference_run(u_switch=case["u_switch_v"], a=case["a_m"], b=case["b_n"], z_ref=case["z_ref_m"],
                              e0=case["e0_m"], f_dist=f_dist_n, horizon=case["horizon_s"], start="neutral")
    assert tr.f_net_n[0] == pytest.approx(f_dist_n, abs=1e-12)
    assert np.array_equal(tr.u_v[:-1], us), "switching sequence differs"
    assert np.max(np.abs(tr.z_m - zs)) < 1e-9
    trimmed, _ = run_traj(**case)
    assert trimmed["energy_j"] != pytest.approx(m["energy_j"], rel=1e-3)
    # the leap serves a neutral start and agrees with the per-period engine
    p, _ = make_params({k: np.full(2, v) for k, v in case.items()})
    n = n_periods(case["horizon_s"], 0.1)
    leap = integrate.simulate(p, n_periods=n, engine="leap", start="neutral")
    per = integrate.simulate(p, n_periods=n, engine="per-period", start="neutral")
    for k in ("energy_j", "final_error_m", "switch_count", "cycle_amplitude_m"):
        np.testing.assert_allclose(leap[k][0], m[k], rtol=1e-9, atol=1e-9, err_msg=k)
        np.testing.assert_allclose(per[k][0], m[k], rtol=1e-12, atol=1e-12, err_msg=k)


def test_an_unknown_start_is_refused():
    with pytest.raises(ValueError, match="start must be one of"):
        period.SimConfig(n_periods=1, start="zero")


@pytest.mark.slow
def test_float32_is_selectable_and_close():
    p, _ = make_params(dict(STABLE))
    f64 = integrate.simulate(p if np.ndim(p.K2) else _batch(p), n_periods=6000, dtype="float64")
    f32 = integrate.simulate(_batch(p), n_periods=6000, dtype="float32")
    assert f32["final_error_m"].dtype == np.float32
    assert f64["switch_count"][0] == f32["switch_count"][0]
    # float32 resolves Z to ~4e-6 m at 50 m; a threshold decision can move by one sample, which
    # moves F_net by U_switch*rho*g*K1*A*ts = 0.047 N and the cycle's extremes by millimetres.
    assert abs(f64["cycle_amplitude_m"][0] - f32["cycle_amplitude_m"][0]) < 1e-2


def _batch(p):
    from vbmsweep.engine.params import RunParams

    return RunParams(*(np.asarray(x)[None] for x in p))


@pytest.mark.parametrize("kind", ["steps", "sine", "ramp"])
def test_disturbances_follow_their_definition(kind):
    vals = {"steps": dict(step0_time_s=30.0, step0_n=0.05, step1_time_s=60.0, step1_n=-0.02),
            "sine": dict(sine_amp_n=0.02, sine_period_s=40.0, sine_phase_rad=0.3),
            "ramp": dict(ramp_start_s=20.0, ramp_end_s=70.0, ramp_delta_n=0.04)}[kind]
    _, tr = run_traj(horizon_s=100.0, f_dist_n=0.01, **vals)
    t = tr.t_s
    want = {"steps": 0.01 + 0.05 * (t >= 30.0) - 0.02 * (t >= 60.0),
            "sine": 0.01 + 0.02 * np.sin(2 * np.pi * t / 40.0 + 0.3),
            "ramp": 0.01 + 0.04 * np.clip((t - 20.0) / 50.0, 0, 1)}[kind]
    assert np.allclose(tr.f_dist_n, want, atol=1e-14)


def test_rk4_with_a_wave_matches_scipy():
    # time-varying F_dist: RK4 with substeps against DOP853 over 120 s (1e-9 m: 4th order at 0.025 s)
    from scipy.integrate import solve_ivp

    amp, period_s = 0.03, 30.0
    m, tr = run_traj(method="rk4", substeps=4, horizon_s=120.0, sine_amp_n=amp, sine_period_s=period_s)
    p = TABLE2
    rg = p["rho"] * p["g"]

    def fd(t):
        return amp * np.sin(2 * np.pi * t / period_s)

    def rhs(t, x, u):
        z, v, f = x
        fn = f + fd(t) - p["psi"] * rg * z
        return [v, -v / p["T2_s"] - p["K2"] / (p["T2_s"] * rg) * fn,
                rg * p["K1"] * p["A_m2"] * (u - p["kz_ku"] * z) if u != 0 else 0.0]

    x = np.array([tr.z_m[0], 0.0, tr.f_vbm_n[0]])
    for k, u in enumerate(tr.u_v[:-1]):
        x = solve_ivp(rhs, (k * 0.1, (k + 1) * 0.1), x, args=(u,), method="DOP853", rtol=1e-11, atol=1e-13).y[:, -1]
    assert abs(x[0] - tr.z_m[-1]) < 1e-9


def test_expm_matches_scipy_on_both_modes_and_on_random_matrices():
    from vbmsweep.engine.model import expm, mode_matrices
    from vbmsweep.engine.params import RunParams

    p, _ = make_params()
    p = RunParams(*(np.asarray(x, float) for x in p))
    for released in (True, False):
        a, b = (np.asarray(m) for m in mode_matrices(p, released))
        aug = np.zeros((5, 5))
        aug[:3, :3], aug[:3, 3:] = a, b
        for ts in (0.01, 0.1, 2.0, 60.0):
            ref = scipy.linalg.expm(aug * ts)
            np.testing.assert_allclose(np.asarray(expm(aug * ts)), ref, rtol=1e-13, atol=1e-15 * np.abs(ref).max())
    rng = np.random.default_rng(0)
    for scale in (1e-8, 1e-2, 0.3, 3.0):
        m = rng.normal(size=(4, 4)) * scale
        ref = scipy.linalg.expm(m)
        np.testing.assert_allclose(np.asarray(expm(m)), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    assert np.array_equal(np.asarray(expm(np.zeros((3, 3)))), np.eye(3))


def test_a_vmapped_expm_squares_each_matrix_as_often_as_its_own_norm_needs():
    # the squaring loop runs up to the batch's largest count, each matrix stopping at its own: in a
    # batch mixing norms from 1e-6 to 3e3 (0, 1, 5, 6, 9 and 16 squarings), each exponential must be
    # scipy's.  Rotations (exp of a skew-symmetric matrix) keep every result O(1) whatever the
    # norm, so one squaring too many or too few is off by O(1), far above the rounding tolerance.
    import jax
    import jax.numpy as jnp

    from vbmsweep.engine.model import expm

    rng = np.random.default_rng(3)
    s = rng.normal(size=(7, 5, 5))
    scales = np.array([1e-6, 0.1, 1.0, 3.0, 30.0, 3e3, 0.0])
    ms = (s - np.swapaxes(s, 1, 2)) * scales[:, None, None]
    for batch in (ms, ms[::-1], ms[5:6]):
        out = np.asarray(jax.jit(jax.vmap(expm))(jnp.asarray(batch)))
        for m, e in zip(batch, out):
            np.testing.assert_allclose(e, scipy.linalg.expm(m), rtol=0, atol=1e-9)


def test_no_program_calls_lapack():
    # a vmapped batch of LAPACK calls (jax.scipy.linalg.expm, jnp.linalg.solve) deadlocked XLA's
    # CPU thread pool with a few thousand per-run plants (model.expm); the per-run constants of
    # every engine, the observer's included, are plain array arithmetic
    import jax

    from vbmsweep.engine import leap
    from vbmsweep.engine.params import RunParams

    p, _ = make_params({"K2": np.linspace(7000.0, 9000.0, 8), "ts_s": np.linspace(0.05, 0.5, 8)})
    p = RunParams(*(np.asarray(x) for x in p))
    for cfg in (period.SimConfig(n_periods=10), period.SimConfig(n_periods=10, observer=True)):
        axes = RunParams(*(0 if np.ndim(x) > period.RUN_RANK[i] else None for i, x in enumerate(p)))
        chunk = leap._Chunk(cfg, axes, 8, 4, True, leap.SCHEDULE)
        hlo = jax.jit(chunk.tables).lower(p).as_text()
        assert "lapack" not in hlo.lower() and "custom_call" not in hlo, cfg


@pytest.mark.parametrize("dtype, name, value", [("float32", "u_switch_v", 1e-46), ("float32", "u_switch_v", 1e-40),
                                                ("float64", "u_switch_v", 1e-310), ("float32", "b_n", 1e-39),
                                                ("float32", "K1", 1e-40)])
def test_a_positive_parameter_that_vanishes_in_the_dtype_is_refused_naming_it(dtype, name, value):
    # make_params accepts any value in (0, hi]; cast to the run's dtype it rounds to 0 or to a
    # subnormal, which the CPU treats as 0 (a U_switch that commands nothing, a division by 0)
    p, _ = make_params({name: np.array([value, {"u_switch_v": 5.0, "b_n": 0.035, "K1": 4.44e-4}[name]]),
                        "horizon_s": 1.0})
    with pytest.raises(ParameterError, match=rf"'{name}' = {value:g} is outside .* in {dtype}: {dtype} holds"):
        integrate.simulate(p, n_periods=10, dtype=dtype)
    tiny = float(np.finfo(dtype).tiny)
    p, _ = make_params({name: np.array([tiny, 2 * tiny]), "horizon_s": 1.0})
    integrate.as_device_params(p, dtype)  # the smallest normal value passes
