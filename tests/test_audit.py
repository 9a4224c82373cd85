"""The proof-step audit (vbmsweep.analysis.audit): cycle points on hand-built arrays, each audited quantity
against an independent scipy ``solve_ivp`` integration or a closed form, and the known finding
(E_alpha = 0.6 m grows although the paper variant admits U = 14 V)."""

import re

import numpy as np
import pytest
from reference import TABLE2
from scipy.integrate import solve_ivp

from vbmsweep.analysis import audit, bounds
from vbmsweep.engine.integrate import simulate_trajectory
from vbmsweep.engine.params import make_params, n_periods

A, B = 0.5, 0.035
RG = TABLE2["rho"] * TABLE2["g"]
PSI_RG = TABLE2["psi"] * RG


# ----- cycle points on a hand-built trajectory ----------------------------------------------------

def _hand_built():
    """E, U, F_net by hand, with the points at known samples (a = 0.5, b = 0.035):
    0-4 region 2a (U = -14) from E = 1.0; alpha = 5 (U off, F_net = -0.04 < -b); band crossing;
    beta = 12 (E = -0.6 < -a, U = +14); gamma1 = 15 (U off, F_net = +0.04 > b); one sliding pulse
    (U on at 17, off again at 18: not gamma1); gamma2 = 20 (peak |E| = 1.0); band from 24; delta = 30
    (E = 0.6, U = -14); eps1 = 32 (U off, F_net = -0.04); eps2 = 35 (peak 0.9); band from 38."""
    n = 45
    e = np.zeros(n)
    u = np.zeros(n)
    f = np.zeros(n)
    e[0:6] = [1.0, 1.0, 1.0, 0.999, 0.998, 0.997]
    u[0:5] = -14.0
    f[0:6] = [0.0, -0.01, -0.02, -0.03, -0.034, -0.04]
    e[6:12] = np.linspace(0.8, -0.45, 6)
    f[6:12] = np.linspace(-0.041, -0.045, 6)
    e[12:24] = [-0.6, -0.65, -0.7, -0.75, -0.8, -0.85, -0.9, -0.95, -1.0, -0.95, -0.8, -0.6]
    u[12:15] = 14.0
    f[12:15] = [-0.046, -0.01, 0.02]
    f[15:24] = [0.04, 0.037, 0.034, 0.036, 0.036, 0.036, 0.038, 0.039, 0.040]
    u[17] = 14.0
    e[24:30] = np.linspace(-0.45, 0.45, 6)
    f[24:30] = 0.041
    e[30:38] = [0.6, 0.65, 0.7, 0.8, 0.85, 0.9, 0.8, 0.6]
    u[30:32] = -14.0
    f[30:38] = [0.042, 0.0, -0.04, -0.039, -0.039, -0.039, -0.04, -0.041]
    e[38:] = np.linspace(0.45, 0.1, n - 38)
    f[38:] = -0.041
    return dict(e_m=e, u_v=u, f_net_n=f)


EXPECTED = dict(side=1, alpha=5, beta=12, gamma1=15, gamma2=20, beta_end=23, delta=30, eps1=32, eps2=35,
                delta_end=37)


def test_cycle_points_on_a_hand_built_trajectory():
    assert audit.cycle_points(_hand_built(), A, B)._asdict() == EXPECTED


def test_cycle_points_mirror_image():
    mirrored = {k: -v for k, v in _hand_built().items()}
    assert audit.cycle_points(mirrored, A, B)._asdict() == {**EXPECTED, "side": -1}


def test_cycle_points_incomplete_excursion_has_no_turning_point():
    cut = {k: v[:34] for k, v in _hand_built().items()}  # ends inside delta's excursion
    pts = audit.cycle_points(cut, A, B)
    assert (pts.alpha, pts.gamma2, pts.delta, pts.eps1) == (5, 20, 30, 32)
    assert pts.eps2 is None and pts.delta_end is None


def test_cycle_points_requires_f_net_beyond_b_at_a_region2_exit():
    tr = _hand_built()
    tr["f_net_n"][15] = 0.03  # U off at 15 but F_net <= b: not a region-2 exit (not gamma1)
    pts = audit.cycle_points(tr, A, B)
    assert pts.gamma1 == 18  # the next U-off of the excursion (F_net = 0.036 > b)


def test_cycle_points_at_rest_in_band_has_none():
    n = 10
    pts = audit.cycle_points(dict(e_m=np.full(n, 0.2), u_v=np.zeros(n), f_net_n=np.zeros(n)), A, B)
    assert pts == audit.CyclePoints(*([None] * 10))


# ----- closed forms against solve_ivp ---------------------------------------------------------------

@pytest.mark.parametrize("v0", [0.02, 0.0283, 0.045])
def test_eq50_and_eq49_match_solve_ivp_of_the_sliding_phase(v0):
    # eq. 45: dV/dt = -V/T2 - K2 b/(T2 rho g) (F_net = +b, speed away from the target V > 0)
    t2, k2 = TABLE2["T2_s"], TABLE2["K2"]

    def rhs(t, x):
        return [x[1], -x[1] / t2 - k2 * B / (t2 * RG)]

    stop = lambda t, x: x[1]  # noqa: E731
    stop.terminal, stop.direction = True, -1
    sol = solve_ivp(rhs, (0, 500), [0.0, v0], events=stop, rtol=1e-12, atol=1e-14)
    t_stop, dz = sol.t_events[0][0], sol.y_events[0][0][0]
    assert audit.eq50_abs_e_gamma2_m(0.5, v0, B) - 0.5 == pytest.approx(dz, rel=1e-8)
    assert audit.sliding_time_s(v0, B) == pytest.approx(t_stop, rel=1e-8)
    assert audit.eq50_abs_e_gamma2_m(0.5, -v0, B) == 0.5  # lambda = 0: moving back, no sliding


HORIZON = 250.0  # one cycle alpha -> eps2 and back into the band at ts = 0.01 for these starts (~230 s)
TS = 0.01


def _run(e0, u=14.0):
    vals = dict(u_switch_v=u, a_m=A, b_n=B, z_ref_m=50.0, e0_m=e0, ts_s=TS, horizon_s=HORIZON)
    p, _ = make_params(vals)
    _, tr = simulate_trajectory(p, n_periods=n_periods(HORIZON, TS))
    return p, tr, audit.audit_trajectory(tr, p)


@pytest.fixture(scope="module")
def run_1m():
    return _run(1.0)


def _released(u):
    p = TABLE2
    k1a = p["K1"] * p["A_m2"]

    def rhs(t, x):
        z, v, f = x
        fn = f - p["psi"] * RG * z
        return [v, -v / p["T2_s"] - p["K2"] / (p["T2_s"] * RG) * fn, RG * k1a * (u - p["kz_ku"] * z)]
    return rhs


def _braked(t, x):
    p = TABLE2
    z, v, f = x
    return [v, -v / p["T2_s"] - p["K2"] / (p["T2_s"] * RG) * (f - p["psi"] * RG * z), 0.0]


def test_crossing_time_against_solve_ivp(run_1m):
    # From the recorded state at beta, region 2b holds U = +14 V: integrate that linear mode until
    # F_net = +b.  The sampled controller leaves region 2 at the first sample past that instant.
    p, tr, row = run_1m
    kb = int(round(row["t_beta_s"] / TS))
    x0 = [tr.z_m[kb], tr.v_mps[kb], tr.f_vbm_n[kb]]
    hit = lambda t, x: x[2] - TABLE2["psi"] * RG * x[0] - B  # noqa: E731
    hit.terminal, hit.direction = True, 1
    sol = solve_ivp(_released(14.0), (0, 5), x0, events=hit, rtol=1e-12, atol=1e-14)
    t_c = sol.t_events[0][0]
    assert row["t_cross_measured_s"] == pytest.approx(TS * np.ceil(t_c / TS), abs=1e-9)
    # the consistent closed form (to +b, eq. 93 corrected) is within a sample of it; the paper's
    # (to 0) is about half of it
    assert abs(row["t_cross_consistent_s"] - t_c) < TS
    assert 0.4 < row["t_cross_paper_s"] / t_c < 0.6
    # the achieved rate is the plant's eq. 12 rate rho g K1 A (U - (kz/ku) Z) - psi rho g V
    z, v = tr.z_m[kb], tr.v_mps[kb]
    eta12 = RG * TABLE2["K1"] * TABLE2["A_m2"] * (14.0 - TABLE2["kz_ku"] * z) - PSI_RG * v
    assert row["eta_cross_mean_n_per_s"] == pytest.approx(eta12, rel=1e-3)


def test_brake_phase_alpha_to_beta_against_solve_ivp(run_1m):
    # Brake on from alpha: F frozen, so F_net(beta) = F_net(alpha) - psi rho g (E(alpha) - E(beta))
    # exactly (eq. 38 with the sampled F_net(alpha)), and beta is the first sample past E = -a.
    p, tr, row = run_1m
    ka = int(round(row["t_alpha_s"] / TS))
    x0 = [tr.z_m[ka], tr.v_mps[ka], tr.f_vbm_n[ka]]
    hit = lambda t, x: (50.0 - x[0]) + A  # noqa: E731
    hit.terminal, hit.direction = True, -1
    sol = solve_ivp(_braked, (0, 500), x0, events=hit, rtol=1e-12, atol=1e-12)
    t_b = row["t_alpha_s"] + sol.t_events[0][0]
    assert row["t_beta_s"] == pytest.approx(TS * np.ceil(t_b / TS), abs=1e-6)
    closed = row["f_net_alpha_n"] - PSI_RG * (row["e_alpha_m"] - row["e_beta_m"])
    assert row["f_net_beta_measured_n"] == pytest.approx(closed, abs=1e-12)
    assert row["f_net_beta_eq38_n"] == pytest.approx(-B - PSI_RG * (A + row["e_alpha_abs_m"]), rel=1e-12)


def test_audit_row_on_a_simulated_cycle(run_1m):
    p, tr, row = run_1m
    pts = audit.cycle_points(tr, A, B)
    assert pts.side == 1 and None not in pts
    assert row["e_alpha_abs_m"] == pytest.approx(1.0, abs=1e-3)
    # eq. 92: the measured speed at gamma1 is below the bound; eq. 50 with the measured sliding
    # force predicts the sampled turning point to a few mm (with b: to 1-2 cm)
    assert 0 < row["v_gamma1_measured_mps"] < row["v_gamma1_eq92_mps"]
    assert abs(row["e_gamma2_eq50_fslide_m"] - row["e_gamma2_measured_m"]) < 5e-3
    assert abs(row["e_gamma2_eq50_m"] - row["e_gamma2_measured_m"]) < 2e-2
    assert 0 < row["delta_e_gamma_measured_m"] < row["delta_e_gamma_eq88_m"]
    # the margin columns add up (module docstring)
    for var in bounds.VARIANTS:
        total = (row["margin_i_eq82_m"] + row["step_i_v_eq92_m"] + row["step_i_intz_m"]
                 + row[f"step_i_tcross_{var}_m"])
        assert total == pytest.approx(row[f"margin_i_eq95_{var}_m"], abs=1e-9)
        total2 = (row["margin_ii_eq84_m"] + row["step_ii_e_gamma2_eq107_m"] + row["step_ii_v_eq107_m"]
                  + row[f"step_ii_zmax_{var}_m"] + row[f"step_ii_tcross_{var}_m"])
        assert total2 == pytest.approx(row[f"margin_ii_eq107_{var}_m"], abs=1e-9)
    assert row["margin_i_measured_m"] + row["step_i_endpoints_m"] == pytest.approx(row["margin_i_eq82_m"])
    # endpoints term = the sampled overshoot of F_net past -b at alpha and +b at gamma1, in metres
    over = (row["f_net_gamma1_n"] - B) + (-B - row["f_net_alpha_n"])
    assert row["step_i_endpoints_m"] == pytest.approx(-over / PSI_RG, rel=2e-3)
    # eq. 95's margin with the consistent crossing and int Z dt kept tracks the measured margin
    assert abs(row["margin_i_eq95_consistent_keep_intz_m"] - row["margin_i_measured_m"]) < 0.15


def test_small_e_alpha_grows_although_the_paper_variant_admits_it():
    _, _, row = _run(0.6)
    assert row["admissible_paper"] and not row["admissible_consistent"]
    assert row["outcome_3a_m"] > 0.15  # 0.6 m -> ~0.8 m
    assert row["margin_i_measured_m"] < 0 < row["margin_i_eq95_paper_m"]
    assert row["step_i_tcross_paper_m"] > 10.0  # the crossing-time step carries the error


def test_min_u_switch_matches_bounds_and_what_ifs_lower_it():
    for var in bounds.VARIANTS:
        for ea in (0.6, 2.0, 5.0):
            ref = float(bounds.min_admissible_u_switch_v(ea, B, A, 51.0, None, var))
            assert audit.min_u_switch_v(ea, B, A, 50.0, 51.0, None, var) == pytest.approx(ref, rel=1e-9)
    both = audit.min_u_switch_v(5.0, B, A, 50.0, 51.0, None, "paper", keep_intz=True, rate_2a=True)
    assert TABLE2["kz_ku"] * 51.0 < both < 0.5 * audit.min_u_switch_v(5.0, B, A, 50.0, 51.0, None, "paper")


def test_table_and_markdown():
    df = audit.audit_table([dict(u_switch_v=14.0, e0_m=1.0, ts_s=0.1, horizon_s=HORIZON)])
    assert len(df) == 1 and df.loc[0, "side"] == 1
    md = audit.markdown_table(df)
    lines = md.strip().splitlines()
    assert len(lines) == 3 and len(re.findall(r"(?<!\\)\|", lines[0])) == len(audit.SUMMARY_COLUMNS) + 1
    assert audit.markdown_table(df, ["u_switch_v", "e0_m"]).splitlines()[2] == "| 14 | 1 |"
