"""The exact period skipping (vbmsweep.engine.leap) against the per-period engine, run for run.

The two engines share the per-period code; the leap replaces whole brake-mode stretches by
x + (Phi^(2^i) - I) x and folds the skipped samples in closed form.  Independent checks of the per-period
engine itself (DOP853 references, closed-form linear modes) are in test_engine.py and
test_cycle.py and run through the leap by default.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vbmsweep.engine import integrate, leap, period
from vbmsweep.engine import metrics as mx
from vbmsweep.engine.params import N_STEPS_MAX, PlantState, RunParams, make_params

COUNTS = ("diverged", "switch_count", "brake_releases", "on_time_s", "volt_seconds")
EVENTS = ("diverged_at_s", "alpha_errors_m", "peak_errors_m", "exit_f_net_n", "alpha_e_m", "alpha_f_net_n")
TOL = 1e-8
"""Continuous metrics agree to TOL x max(1, |value|).  The two engines round differently and the
sampled closed loop amplifies rounding (the brake mode has an unstable real root for psi > 0);
benchmarks/LEAP_600S.md gives the worst difference on 20 000 of these runs, an order below TOL,
and what stepping with Phi instead of its displacement Phi - I would cost.  TOL leaves room for
another CPU's rounding; counts and event instants agree exactly."""

ONE_E9_SHARE_MAX = 1e-3
"""At most this share of test_random_runs_agree's runs (and at least 2 runs) may differ by more than
1e-9 in a continuous metric; benchmarks/leap_600s.py measures the share on 20 000 runs."""


def random_runs(n: int, seed: int, horizon_s: float = 600.0):
    """Runs over the parameter table's ranges: controller, mission, constant and step disturbances,
    ts from 0.01 to 2 s, Monte Carlo plant parameters; some diverge."""
    rng = np.random.default_rng(seed)
    ts = np.exp(rng.uniform(np.log(0.01), np.log(2.0), n))
    step_times = np.zeros((n, N_STEPS_MAX))
    step_n = np.zeros((n, N_STEPS_MAX))
    has = rng.random(n) < 0.3
    step_times[:, 0] = rng.uniform(0.0, horizon_s, n)
    step_n[:, 0] = np.where(has, rng.uniform(-0.3, 0.3, n), 0.0)
    step_times[:, 1] = rng.uniform(0.0, horizon_s, n)
    step_n[:, 1] = np.where(has, rng.uniform(-0.3, 0.3, n), 0.0)
    mc = lambda: np.exp(rng.normal(0.0, 0.1, n))  # noqa: E731
    vals = dict(
        u_switch_v=rng.uniform(0.3, 14.8, n), a_m=rng.uniform(0.05, 2.0, n), b_n=rng.uniform(0.005, 0.5, n),
        z_ref_m=rng.uniform(5.0, 140.0, n), e0_m=rng.uniform(-20.0, 20.0, n),
        f_dist_n=np.where(rng.random(n) < 0.5, rng.uniform(-1.0, 1.0, n), 0.0),
        ts_s=ts, horizon_s=np.full(n, horizon_s),
        K1=4.44e-4 * mc(), K2=7.9355e3 * mc(), T2_s=36.3 * mc(), psi=3.4e-7 * mc(),
    )
    # dead-band starts (an exact equilibrium of the brake mode) and band-edge starts
    edge = rng.random(n) < 0.1
    vals["e0_m"] = np.where(edge, vals["a_m"] * rng.choice([-1.0, -0.5, 0.0, 0.5, 1.0], n), vals["e0_m"])
    vals["e0_m"] = np.clip(vals["e0_m"], vals["z_ref_m"] - 150.0, vals["z_ref_m"])  # start inside the envelope
    p, _ = make_params(vals)
    p = p._replace(step_times_s=step_times, step_n=step_n)
    return p, int(np.max(np.round(horizon_s / ts)))


def one_plant(p):
    """``p`` with the nominal plant and ts = 0.2 s in every run: the lane engine then shares one step
    matrix and one leap table over the batch, and its layouts compile in seconds."""
    n = len(np.asarray(p.K2))
    return p._replace(ts_s=np.full(n, 0.2), K1=np.full(n, 4.44e-4), K2=np.full(n, 7.9355e3),
                      T2_s=np.full(n, 36.3), psi=np.full(n, 3.4e-7))


LEAP_600S = dict(n_periods=60_000, chunk_size=16_384, pad_to=16_384)
"""The lane engine's layout for random_runs over 600 s (60 000 periods at the smallest ts): every
600 s test runs the programs test_random_runs_agree compiled (the per-run-plant programs take
~15 s to compile; a layout's rows do not depend on it)."""

PERIOD_BINS = (1_000, 3_000, 10_000, 20_000)
"""Upper edges of :func:`per_period_binned`'s groups of runs (control periods per run)."""


def per_period_binned(p) -> dict[str, np.ndarray]:
    """The per-period engine's metrics of every run of ``p``, simulated in groups of runs that need
    similar numbers of periods (edges PERIOD_BINS), each group for its own longest run: the
    per-period engine steps every run of a batch for the batch's ``n_periods`` (masked once a run
    is done), so one batch of random_runs' log-uniform ts costs 60 000 periods per run where they
    need 11 000 on average.  Rows are the full batch's to the last bit of a few F_net metrics
    (measured on 20 000 runs: counts, events and every other metric identical)."""
    need = np.round(np.asarray(p.horizon_s) / np.asarray(p.ts_s)).astype(np.int64)
    n = len(need)
    group = np.searchsorted(np.asarray(PERIOD_BINS), need, side="left")
    out: dict[str, np.ndarray] = {}
    for g in np.unique(group):
        rows = np.flatnonzero(group == g)
        part = type(p)(*(np.asarray(x)[rows] for x in p))
        res = integrate.simulate(part, n_periods=integrate.periods_needed(part.horizon_s, part.ts_s), engine="per-period")
        for k, v in res.items():
            v = np.asarray(v)
            if k not in out:
                out[k] = np.zeros((n,) + v.shape[1:], v.dtype)
            out[k][rows] = v
    return out


@contextlib.contextmanager
def phi_one_ulp_up():
    """Inside the block the per-period engine steps with every entry of both modes' Phi moved up by
    Phi_ij * 2^-52, i.e. by one or two units in the last place of a float64 Phi (its displacement
    Phi - I, model.exact_step_displacement, by the same amount; Gamma unchanged): a probe of the
    engine's sensitivity to its matrices (benchmarks/leap_600s.py).  Its programs are compiled
    afresh on entry and on exit."""
    exact = period.exact_step_displacement

    def rounded(p, released, dt_s):
        d, gamma = exact(p, released, dt_s)
        return d + (d + jnp.eye(3, dtype=d.dtype)) * 2.0 ** -52, gamma

    def fresh():
        integrate._batched.cache_clear()
        jax.clear_caches()

    fresh()
    period.exact_step_displacement = rounded
    try:
        yield
    finally:
        period.exact_step_displacement = exact
        fresh()


def relative(x, y) -> np.ndarray:
    """Per run: the largest |x - y| / max(1, |x|) over a metric's entries (NaN pairs count 0)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    d = np.where(np.isnan(x) | np.isnan(y), 0.0, np.abs(x - y) / np.maximum(1.0, np.abs(x)))
    return d.reshape(len(d), -1).max(axis=1)


def count_differs(a: dict, b: dict, names) -> np.ndarray:
    """Per run: whether any of the count metrics ``names`` differs between ``a`` and ``b`` (NaN = NaN)."""
    out = np.zeros(len(np.asarray(a[names[0]])), bool)
    for k in names:
        x, y = np.asarray(a[k], float), np.asarray(b[k], float)
        out |= ~((x == y) | (np.isnan(x) & np.isnan(y)))
    return out


def engine_step_matrices(p) -> list[np.ndarray]:
    """The per-period engine's [Phi - I | Gamma] of each run, brake released then engaged, as numpy
    (the matrices tests/xref_longdouble.py's port steps with, ``displacement=True``, to reproduce
    the engine)."""
    dev = integrate.as_device_params(p, "float64", RunParams(*(True for _ in p)))
    return [np.asarray(jax.vmap(lambda r, rel=rel: jnp.concatenate(
        period.exact_step_displacement(r, rel, r.ts_s), axis=1))(dev)) for rel in (True, False)]


def compare(a: dict, b: dict, tol: float = TOL) -> dict[str, float]:
    """Assert that the counts and events agree exactly and the continuous metrics to ``tol``;
    return the worst relative difference of each metric."""
    worst = {}
    for k in mx.METRIC_NAMES:
        x, y = np.asarray(a[k], float), np.asarray(b[k], float)
        assert np.array_equal(np.isnan(x), np.isnan(y)), k
        if k in COUNTS:
            np.testing.assert_array_equal(x, y, err_msg=k)
            continue
        d = np.where(np.isnan(x), 0.0, np.abs(x - y) / np.maximum(1.0, np.abs(x)))
        worst[k] = float(d.max())
        assert worst[k] <= tol, (k, worst[k], np.argwhere(d > tol)[:5].ravel())
    return worst


@pytest.mark.slow
def test_random_runs_agree():
    """2 000 random runs of 600 s (up to 60 000 periods each): identical switch counts, brake
    releases, on-time, divergence (and its instant), alpha and cycle points, every continuous
    metric to TOL, and all but a share ONE_E9_SHARE_MAX of the runs to 1e-9 (the 20 000-run
    sample is benchmarks/leap_600s.py)."""
    p, _ = random_runs(2_000, seed=1, horizon_s=600.0)
    a = per_period_binned(p)
    b = integrate.simulate(p, engine="auto", **LEAP_600S)
    assert 0.01 < np.mean(a["diverged"]) < 0.9  # the sample holds diverging and bounded runs
    compare(a, b)
    above = np.zeros(len(p.K2), bool)
    for k in mx.METRIC_NAMES:
        if k not in COUNTS:
            above |= relative(a[k], b[k]) > 1e-9
    assert above.sum() <= max(2, ONE_E9_SHARE_MAX * len(p.K2)), above.sum()


@pytest.mark.slow
def test_over_600_s_both_engines_match_a_long_double_reference():
    """Both float64 engines against the same discrete system in long double (tests/xref_longdouble.py,
    an independent port; run in float64 with the engine's displacement matrices it reproduces the
    per-period engine's counts), over 600 s, on final_error_m (the metric where they differ most).
    Measured on 2 000 runs (benchmarks/leap_xref.py): median error 2.8e-13 (per-period) and 1.0e-13
    (leap), none above 1e-9 where the counts match.  Stepping with Phi rather than Phi - I the per-period engine's median was
    3.3e-11 with 155 runs above 1e-9, and the leap's 2.2e-12 with 31: this test fails for that form."""
    from xref_longdouble import simulate_ref

    p, steps = random_runs(600, seed=5, horizon_s=600.0)
    a = integrate.simulate(p, n_periods=steps, engine="per-period")
    b = integrate.simulate(p, engine="auto", **LEAP_600S)
    mats = engine_step_matrices(p)
    counts = ("switch_count", "brake_releases", "diverged")
    port = simulate_ref(p, np.float64, mats, displacement=True)
    for k in counts:  # the port is the per-period recurrence
        np.testing.assert_array_equal(np.asarray(port[k]), np.asarray(a[k]), err_msg=k)
    x = simulate_ref(p)
    same = ~count_differs(x, a, counts) & ~count_differs(x, b, counts)
    assert same.mean() > 0.98  # counts of a few chaotic runs depend on the last bit
    for engine in (a, b):
        err = relative(x["final_error_m"], engine["final_error_m"])[same]
        assert np.median(err) < 1e-12, np.median(err)
        assert (err > 1e-9).sum() <= len(err) // 100, (err > 1e-9).sum()


@pytest.mark.slow
def test_rows_do_not_depend_on_lanes_chunks_or_order():
    # one plant and one ts for the batch (shared tables: these four layouts compile in seconds);
    # the per-run-table path of the refill is exercised by test_random_runs_agree (20 000 runs
    # over the default lanes, compared with the per-period engine)
    p = one_plant(random_runs(300, seed=3, horizon_s=600.0)[0])
    steps = 3000
    ref = integrate.simulate(p, n_periods=steps, engine="auto")
    perm = np.random.default_rng(0).permutation(300)
    inv = np.argsort(perm)
    shuffled = type(p)(*(np.asarray(x)[perm] for x in p))
    for kw in ({"lanes": 4}, {"lanes": 64, "chunk_size": 100}, {"chunk_size": 37}, {"chunk_size": 1}):
        out = integrate.simulate(shuffled, n_periods=steps, engine="auto", **kw)
        for k in mx.METRIC_NAMES:
            np.testing.assert_array_equal(np.asarray(out[k])[inv], ref[k], err_msg=f"{kw} {k}")


@pytest.mark.slow
def test_rows_with_per_run_plants_do_not_depend_on_the_lane_count():
    """Per-run plants and tables (the Monte Carlo path): 5 or 13 lanes give the rows of 64, bit for
    bit.  With one kernel per loop the compiled loop rounds lanes outside whole vectors differently,
    so lane counts are rounded up to leap.LANE_MULTIPLE (without that, 5 lanes changed
    final_error_m, rms_error_m and energy_j of this batch)."""
    p, steps = random_runs(64, seed=5, horizon_s=300.0)
    ref = integrate.simulate(p, n_periods=steps, engine="auto", chunk_size=64)
    for kw in ({"lanes": 5}, {"chunk_size": 13}):
        out = integrate.simulate(p, n_periods=steps, engine="auto", **kw)
        for k in mx.METRIC_NAMES:
            np.testing.assert_array_equal(np.asarray(out[k]), ref[k], err_msg=f"{kw} {k}")


@pytest.mark.slow
@pytest.mark.parametrize("schedule", [((0, 1),), ((14, 8),), ((3, 2), (1, 1), (0, 3))])
def test_any_schedule_of_descents_and_periods_reproduces_the_per_period_engine(schedule, monkeypatch):
    """A lane iteration's schedule (leap.SCHEDULE: descents over levels top..0, ordinary periods)
    changes how far each leap goes, never what the run computes: one-period leaps, the former
    single 15-level descent and three short descents each agree with the per-period engine (counts
    and events exactly, continuous metrics to TOL)."""
    p = one_plant(random_runs(200, seed=11, horizon_s=600.0)[0])
    steps = 3000
    ref = integrate.simulate(p, n_periods=steps, engine="per-period")
    assert 0.01 < np.mean(ref["diverged"]) < 0.9
    monkeypatch.setattr(leap, "SCHEDULE", schedule)
    compare(ref, integrate.simulate(p, n_periods=steps, engine="auto", lanes=64))


@pytest.mark.parametrize("schedule", [((15, 8),), ((-1, 8),), ((3, 0),), ((3, -1), (2, 4))])
def test_a_schedule_out_of_range_is_refused_naming_it(schedule):
    p, _ = make_params(dict(u_switch_v=np.full(4, 5.0)))
    dev = integrate.as_device_params(p, "float64", RunParams(*(True for _ in p)))
    with pytest.raises(ValueError, match=r"schedule: .*top in 0\.\.14"):
        leap.simulate_batch(dev, period.SimConfig(n_periods=36_000), 4, schedule=schedule)


CHUNK_LAYOUTS = [(0, 10, 10, 1), (0, 7, 8, 2), (8, 9, 8, 2), (0, 5, 8, 2), (16, 19, 16, 4), (0, 8191, 8192, 2),
                 (3, 1700, 8192, 2), (0, 5, 8, 4), (0, 6, 12, 3)]


@pytest.mark.parametrize("interleave", [False, True])
def test_chunk_slots_spread_the_real_runs_evenly(interleave):
    for start, stop, size, n_dev in CHUNK_LAYOUTS:
        idx, real, n_real = integrate.chunk_slots(start, stop, size, n_dev, interleave=interleave)
        assert idx.shape == real.shape == (size,)
        np.testing.assert_array_equal(np.sort(idx[real]), np.arange(start, stop))  # each run once
        assert np.all(idx[~real] == stop - 1)
        share = real.reshape(n_dev, size // n_dev)
        np.testing.assert_array_equal(share.sum(axis=1), n_real)
        for d in range(n_dev):  # each device's real runs are a prefix of its share
            assert not np.any(share[d, n_real[d]:])
            if interleave:  # round-robin: device d holds start + d, start + d + n_dev, ...
                np.testing.assert_array_equal(idx.reshape(n_dev, -1)[d, :n_real[d]],
                                              start + d + n_dev * np.arange(n_real[d]))
        if not interleave:  # contiguous blocks, the real slots in run order
            np.testing.assert_array_equal(idx[real], np.arange(start, stop))
        assert n_real.max() - n_real.min() <= 1 and n_real.sum() == stop - start


@pytest.mark.slow
def test_padding_runs_are_not_simulated():
    p, steps = random_runs(40, seed=6, horizon_s=120.0)
    cfg = period.SimConfig(n_periods=steps, terms=integrate.DisturbanceTerms.of(p))
    dev = integrate.as_device_params(p)
    full = leap.simulate_batch(dev, cfg, 40, lanes=8)
    part = leap.simulate_batch(dev, cfg, 40, lanes=8, n_real=[25])
    for k in mx.METRIC_NAMES:
        np.testing.assert_array_equal(np.asarray(part[k])[:25], np.asarray(full[k])[:25], err_msg=k)
    assert np.all(np.asarray(part["rms_error_m"])[25:] == 0) and np.all(np.asarray(full["rms_error_m"])[25:] > 0)


@pytest.mark.slow
@pytest.mark.parametrize("lanes, ts_s", [(16, None), (128, 0.1)])
def test_lane_machinery_alone_reproduces_the_per_period_engine_bit_for_bit(lanes, ts_s):
    # leap_on=False: lanes, refill and phases, one period per iteration: the same floating-point
    # operations as the per-period engine, so the same bits.  With one ts and one horizon for all
    # runs, the 128 lanes' first runs end in the same iteration: a refill serves 32 of them
    # (leap.REFILL_SLOTS), the others wait, idle, for the next refills
    p, steps = random_runs(200, seed=4, horizon_s=200.0)
    if ts_s is not None:
        p = p._replace(ts_s=np.full(200, ts_s))
        steps = 2000
    cfg = period.SimConfig(n_periods=steps, terms=integrate.DisturbanceTerms.of(p))
    dev = integrate.as_device_params(p)
    a, _ = integrate.simulate_batch(dev, cfg, 200)
    b = leap.simulate_batch(dev, cfg, 200, lanes=lanes, refill_every=8, leap_on=False)
    for k in mx.METRIC_NAMES:
        np.testing.assert_array_equal(np.asarray(b[k]), np.asarray(a[k]), err_msg=k)


@pytest.mark.slow
def test_a_batch_cut_short_by_n_periods_gives_the_per_period_engines_rows():
    # the per-period engine stops every run at n_periods; the lane engine runs each to its horizon,
    # so simulate() must not hand it a batch whose n_periods is shorter (found by the review)
    p, _ = random_runs(40, seed=8, horizon_s=100.0)
    p = p._replace(ts_s=np.full(40, 0.1))
    a = integrate.simulate(p, n_periods=500, engine="per-period")
    b = integrate.simulate(p, n_periods=500, engine="auto")
    for k in mx.METRIC_NAMES:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
    full = integrate.simulate(p, n_periods=1000, engine="per-period")
    assert not np.array_equal(np.asarray(full["final_error_m"]), np.asarray(a["final_error_m"]))


def test_where_the_leap_does_not_apply_the_per_period_engine_runs():
    p, _ = make_params(u_switch_v=[8.0, 10.0], e0_m=[2.0, -3.0], sine_amp_n=[0.05, 0.0], horizon_s=120.0)
    cfg = period.SimConfig(n_periods=1200, terms=integrate.DisturbanceTerms.of(p))
    assert not leap.applies(cfg)
    assert leap.applies(period.SimConfig(n_periods=1200))
    a = integrate.simulate(p, n_periods=1200, engine="per-period")
    b = integrate.simulate(p, n_periods=1200, engine="auto")
    for k in mx.METRIC_NAMES:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_a_leaps_last_sample_is_where_a_scan_of_the_engines_own_tests_puts_it(dtype):
    """leap._last_sample (the cycle window's first sample and the load-step samples, located from an
    estimate) against a scan over every sample with the tests the per-period engine applies: the
    last x_{s+L} such that in_cycle_window and the active load steps are those at x_k and t_{k-1}.
    Runs up to 40 000 periods (float32's k * ts rounds), leaps that start on a barrier or one before."""
    from vbmsweep.engine.disturbances import DisturbanceTerms

    rng = np.random.default_rng(4)
    n = 400
    ts = np.exp(rng.uniform(np.log(0.01), np.log(2.0), n))
    horizon = rng.uniform(1.0, 400.0, n)
    horizon[-60:] = rng.uniform(100.0, 400.0, 60)
    ts[-60:] = rng.uniform(0.01, 0.011, 60)  # 9 000 to 40 000 periods
    steps_t = rng.uniform(-5.0, 420.0, (n, N_STEPS_MAX))
    steps_t[:40, 0] = np.round(horizon[:40] * 0.3 / ts[:40]) * ts[:40]  # exactly on a sample
    steps_n = np.where(rng.random((n, N_STEPS_MAX)) < 0.7, 0.1, 0.0)
    p, _ = make_params(dict(ts_s=ts, horizon_s=horizon, u_switch_v=np.full(n, 5.0)))
    p = p._replace(step_times_s=steps_t, step_n=steps_n)
    dev = integrate.as_device_params(p, dtype, RunParams(*(True for _ in p)))
    cfg = period.SimConfig(n_periods=1, terms=DisturbanceTerms(steps=True))
    n_run = np.asarray(period.run_length(dev)[0])
    k = np.array([rng.integers(1, max(2, m + 1)) for m in n_run], np.int32)
    m = int(n_run.max()) + 2

    @jax.jit
    def scan(q):  # the tests on every sample 0..m-1 of every run, as the engine writes them
        n_r, h = period.run_length(q)
        t = jnp.arange(m, dtype=jnp.int32).astype(q.ts_s.dtype)[None, :] * q.ts_s[:, None]
        return (period.in_cycle_window(t, h[:, None]),
                (t[..., None] >= q.step_times_s[:, None, :]) & (q.step_n[:, None, :] != 0))

    window, active = (np.asarray(x) for x in scan(dev))
    # leaps that start on a barrier sample (the window's first, load step 0's first), or one before
    on = np.concatenate([np.argmax(window[:100], axis=1), np.argmax(active[100:200, :, 0], axis=1)])
    on = on - (np.arange(200) % 2)
    k[:200] = np.where((on >= 1) & (on <= n_run[:200]), on, k[:200])
    last, found = jax.jit(lambda k, q: leap._last_sample(k, q, cfg))(jnp.asarray(k), dev)
    last, found = np.asarray(last), np.asarray(found)
    assert found.all()
    for r in range(n):
        same = (window[r] == window[r, k[r]]) & (active[r] == active[r, k[r] - 1]).all(axis=1)
        same[n_run[r] + 1:] = False
        expect = k[r] + np.argmin(same[k[r]:]) - 1
        assert last[r] == expect, (r, last[r], expect)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_the_brake_side_test_is_the_controllers_decision_and_band_side(dtype):
    """leap._brake_on_side (one combined test per leap sample) against Table 1 as the controller
    computes it and the band side, on depths and forces at and next to E = +-a and F_net = +-b."""
    rng = np.random.default_rng(11)
    n = 20_000
    # U_switch 5 V, and values that round to 0 in float32 or are denormal in float64 (the controller
    # then commands U = 0 in region 2 too: the engines refuse such a U_switch
    # (params.check_representable), and the kernel's test stays exact for it all the same)
    u = np.choose(rng.integers(0, 4, n), [np.full(n, 5.0), np.full(n, 1e-46), np.full(n, 1e-310), np.full(n, 1e-3)])
    p, _ = make_params(dict(a_m=rng.uniform(0.1, 1.5, n), b_n=rng.uniform(0.01, 0.2, n),
                            z_ref_m=rng.uniform(10.0, 95.0, n), u_switch_v=u))
    dev = RunParams(*(jnp.asarray(np.asarray(x, dtype)) for x in p))  # cast as as_device_params, unchecked
    f = np.asarray
    a, b, z_ref = f(dev.a_m), f(dev.b_n), f(dev.z_ref_m)
    e = np.choose(rng.integers(0, 4, n), [a, -a, rng.uniform(-2, 2, n), np.zeros(n)]).astype(dtype)
    e = np.where(rng.random(n) < 0.3, np.nextafter(e, np.where(rng.random(n) < 0.5, np.inf, -np.inf).astype(dtype)), e)
    z = (z_ref - e).astype(dtype)
    fn_target = np.choose(rng.integers(0, 3, n), [b, -b, rng.uniform(-0.5, 0.5, n)]).astype(dtype)
    rg = f(dev.rho) * f(dev.g)
    force = (fn_target + f(dev.psi) * rg * z).astype(dtype)  # F_net near +-b at depth z
    side = rng.integers(-1, 2, n).astype(dtype)
    state = PlantState(jnp.asarray(z), jnp.zeros(n, dtype), jnp.asarray(force))

    def reference(x, q, s):
        return leap._holds_brake(x, 0.0, 0.0, q) & (leap._sigma(q.z_ref_m - x.z_m, q.a_m) == s)

    want = np.asarray(jax.vmap(reference)(state, dev, jnp.asarray(side)))
    got = np.asarray(jax.vmap(lambda x, q, s: leap._brake_on_side(x, 0.0, q, s))(state, dev, jnp.asarray(side)))
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


def test_brake_tables_are_the_powers_and_sums_they_claim():
    # against numpy: D_i = Phi^(2^i) - I by repeated multiplication (and, for its small entries,
    # against scipy's expm of the scaled matrix less I), Q_i by the explicit sum
    from vbmsweep.engine.params import RunParams

    p, _ = make_params()
    p1 = RunParams(*(np.asarray(x, float) for x in p))
    integrate._enable_x64()
    tab = leap.leap_tables(p1)
    from scipy.linalg import expm
    from xref_longdouble import expm_minus_identity_longdouble

    a = np.asarray(leap.brake_matrix(p1))
    phi = expm(a * 0.1)
    for i in (0, 3, 7, 14):
        n = 2 ** i
        d = np.linalg.matrix_power(phi, n)[:2] - np.eye(3)[:2]
        np.testing.assert_allclose(np.asarray(tab.d[i]), d, rtol=1e-9, atol=1e-14 * np.abs(d).max())
        # entry by entry, the smallest included (D_00 ~ 4e-7 at i = 0): D, not Phi rounded near 1
        # less I, against a long-double exp(a) - I (tests/xref_longdouble.py)
        exact = expm_minus_identity_longdouble(a * 0.1 * n)[:2]
        nonzero = exact != 0
        np.testing.assert_allclose(np.asarray(tab.d[i])[nonzero], exact[nonzero].astype(float), rtol=1e-11)
        if i > 7:
            continue
        q = sum(np.linalg.matrix_power(phi, l).T @ np.diag([1.0, 0, 0]) @ np.linalg.matrix_power(phi, l)
                for l in range(1, n + 1))
        np.testing.assert_allclose(np.asarray(tab.q[i]), [q[r, c] for r, c in leap.Q_ENTRIES], rtol=1e-10, atol=1e-12)
    assert bool(np.all(np.asarray(tab.ok)))


@pytest.mark.slow
def test_tables_cut_at_a_level_are_the_full_tables_first_levels_and_a_leap_refuses_a_higher_top():
    # the lane engine keeps the levels up to the schedule's top (_Chunk.tables); a descent from a
    # higher level would index past the last one, which a dynamic index clamps without a word
    from vbmsweep.engine.params import RunParams

    p, _ = make_params({"ts_s": np.array([0.1, 2.0])})
    p1 = RunParams(*(np.asarray(x, float) for x in p))
    integrate._enable_x64()
    full = jax.vmap(leap.leap_tables, out_axes=-1)(p1)
    cut = jax.vmap(lambda q: leap.leap_tables(q, levels=6), out_axes=-1)(p1)
    assert not bool(np.all(np.asarray(full.ok)))  # at ts = 2 s the unstable mode costs the top levels
    for a, b in zip(full, cut):
        assert b.shape[0] == 7
        np.testing.assert_array_equal(np.asarray(a)[:7], np.asarray(b))
    with pytest.raises(ValueError, match="top level 7 needs tables of at least 8 levels, got 7"):
        leap.leap(None, None, p1, cut, None, top=7)


@pytest.mark.parametrize("ts_s", [0.01, 0.1, 2.0])
def test_the_engines_step_is_phi_less_identity_to_its_smallest_entry(ts_s):
    # [Phi - I | Gamma] of both modes, entry by entry (the smallest ~4e-12 at ts = 0.01 s), against
    # a long-double exp(a) - I of the augmented matrix (tests/xref_longdouble.py).  Phi itself,
    # rounded near 1 and less I, misses its small entries by up to 1.4e-5 relative (ts = 0.01 s).
    from xref_longdouble import _mode_aug, expm_minus_identity_longdouble

    from vbmsweep.engine.model import exact_step_displacement, exact_step_matrices

    p, _ = make_params()
    p1 = RunParams(*(np.asarray(x, float) for x in p))
    batch = RunParams(*(np.asarray(x, float)[None] for x in p))
    integrate._enable_x64()
    for released in (True, False):
        d, gamma = (np.asarray(m) for m in exact_step_displacement(p1, released, ts_s))
        exact = expm_minus_identity_longdouble(_mode_aug(batch, 0, released, ts_s))[:3]
        got = np.concatenate([d, gamma], axis=1)
        nonzero = exact != 0
        assert np.all(got[~nonzero] == 0)
        np.testing.assert_allclose(got[nonzero], exact[nonzero].astype(float), rtol=1e-14)  # measured 6e-16
        phi, _ = (np.asarray(m) for m in exact_step_matrices(p1, released, ts_s))
        rounded = phi - np.eye(3)
        worst = np.max(np.abs(rounded - exact[:, :3].astype(float))[nonzero[:, :3]]
                       / np.abs(exact[:, :3][nonzero[:, :3]].astype(float)))
        assert worst > 1e-12  # the test tells the two forms apart (measured 2e-12 to 1.4e-5)


TWO_DEVICES = """
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import vbmsweep
assert vbmsweep.use_cpu_devices(2) == 2
import jax
jax.config.update("jax_enable_x64", True)
from test_leap import random_runs
from vbmsweep.engine import integrate, metrics as mx
p, steps = random_runs(301, seed=12, horizon_s=300.0)
out = integrate.simulate(p, n_periods=steps, engine="auto", chunk_size=128, lanes=16)
np.savez(sys.argv[2], **{k: np.asarray(out[k]) for k in mx.METRIC_NAMES})
"""


@pytest.mark.slow
def test_rows_do_not_depend_on_the_device_count(tmp_path):
    """Two CPU devices deal each chunk's runs round-robin (integrate.chunk_slots(interleave=True)),
    one device holds them in order: the rows are the same, in the same order, bit for bit (301 runs
    in chunks of 128: a short last chunk, padding, and devices with one run more than the other)."""
    import subprocess
    import sys
    from pathlib import Path

    f = tmp_path / "two.npz"
    proc = subprocess.run([sys.executable, "-c", TWO_DEVICES, str(Path(__file__).parent), str(f)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = np.load(f)
    p, steps = random_runs(301, seed=12, horizon_s=300.0)
    one = integrate.simulate(p, n_periods=steps, engine="auto", chunk_size=128, lanes=16)
    for k in mx.METRIC_NAMES:
        np.testing.assert_array_equal(two[k], np.asarray(one[k]), err_msg=k)


def test_the_engine_is_chosen_explicitly_and_a_refusal_says_why():
    p, _ = make_params({"u_switch_v": np.array([10.0, 12.0]), "horizon_s": 60.0})  # 600 periods at ts = 0.1 s
    assert integrate.engine_for(p, n_periods=600) == "leap"
    assert integrate.engine_for(p, n_periods=300) == "per-period"  # cut short: the leap runs to the horizon
    assert integrate.engine_for(p, n_periods=600, method="rk4") == "per-period"
    with pytest.raises(ValueError, match="engine='leap' cannot run this batch: n_periods is shorter"):
        integrate.simulate(p, n_periods=300, engine="leap")
    with pytest.raises(ValueError, match="engine='leap' cannot run this batch: the leap serves the VSC"):
        integrate.simulate(p, n_periods=600, method="rk4", engine="leap")
    with pytest.raises(ValueError, match="engine must be one of"):
        integrate.simulate(p, n_periods=600, engine="fast")
    a = integrate.simulate(p, n_periods=600, engine="leap")
    b = integrate.simulate(p, n_periods=600, engine="auto")
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
