"""The paper's bounds against hand-worked values (arithmetic from MODEL.md, written out here) and
the paper's own reading of its Fig. 9."""

import math

import numpy as np
import pytest

from vbmsweep.analysis import bounds
from vbmsweep.engine.params import make_params

P, _ = make_params()
# Table 2 by hand
RG = 1e3 * 9.81
K1A = 4.44e-4 * 7.7e-3
K2, PSI, T2, KZ = 7.9355e3, 3.4e-7, 36.3, 3.31e-2


def hand(eta, e_alpha, b, a=0.5, zmax=100.0, variant="paper"):
    lower = eta / (RG * K1A) + KZ * zmax + K2 * PSI * b / (RG * K1A) + K2 * PSI ** 2 * (a + e_alpha) / K1A
    c = K2 * b / RG
    v = K2 * PSI * (a + e_alpha) + c
    de = T2 * (v - c * math.log(1 + v / c))
    d = (b if variant == "paper" else 2 * b) + PSI * RG * (a + e_alpha)
    up95 = eta / d * PSI / K1A * (2 * e_alpha + 2 * b / (PSI * RG) - de)
    return lower, up95, up95 - KZ * zmax, de


@pytest.mark.parametrize("variant", bounds.VARIANTS)
@pytest.mark.parametrize("eta, e_alpha, b", [(0.3, 1.0, 0.035), (0.1, 0.2, 0.0175), (1.0, 5.0, 0.07)])
def test_bounds_equal_hand_arithmetic(eta, e_alpha, b, variant):
    lo, u95, u107, de = hand(eta, e_alpha, b, variant=variant)
    assert bounds.lower_113_v(eta, e_alpha, b, p=P) == pytest.approx(lo, rel=1e-13)
    assert bounds.upper_95_v(eta, e_alpha, b, p=P, variant=variant) == pytest.approx(u95, rel=1e-12)
    assert bounds.upper_107_v(eta, e_alpha, b, p=P, variant=variant) == pytest.approx(u107, rel=1e-12)
    v = bounds.v_gamma1_mps(e_alpha, b, 0.5, P)
    assert bounds.delta_e_m(v, b, P) == pytest.approx(de, rel=1e-12)


def test_worked_numbers_for_the_prototype():
    # b = 0.035 N, E_alpha = 1 m, a = 0.5 m, Z_max = 100 m, by hand:
    # rho g K1 A = 9810 * 4.44e-4 * 7.7e-3 = 0.0335384, so lower = 29.8165 eta + 3.3132 V
    # (3.31 + 0.0028159 + 0.0004022); c = 7935.5 * 0.035 / 9810 = 0.0283122 m/s,
    # V_gamma1 = 0.0026981 * 1.5 + c = 0.0323593 m/s, Delta E = 36.3 (V - c ln(1 + V/c)) = 0.391324 m;
    # upper_95 = eta / 0.0400031 * 0.0994501 * (2 + 20.98697 - 0.391324) = 56.1742 eta V.
    assert RG * K1A == pytest.approx(0.0335384, rel=1e-5)
    assert bounds.lower_113_v(1.0, 1.0, 0.035, p=P) - bounds.lower_113_v(0.0, 1.0, 0.035, p=P) == pytest.approx(29.8165, rel=1e-5)
    assert bounds.lower_113_v(0.0, 1.0, 0.035, p=P) == pytest.approx(3.3132, rel=1e-5)
    assert bounds.delta_e_m(bounds.v_gamma1_mps(1.0, 0.035, 0.5, P), 0.035, P) == pytest.approx(0.391324, rel=1e-5)
    assert bounds.upper_95_v(1.0, 1.0, 0.035, p=P) == pytest.approx(56.1742, rel=1e-5)
    # 14 V: eta from (14 + 3.31)/56.1742 = 0.308149 to (14 - 3.3132)/29.8165 = 0.358418
    adm = bounds.admissible(14.0, 1.0, 0.035, p=P)
    assert adm.admissible
    assert adm.eta_min == pytest.approx(0.308149, rel=1e-5)
    assert adm.eta_max == pytest.approx(0.358418, rel=1e-5)


def test_eta_interval_is_exact():
    for u, ea, b in [(14.0, 1.0, 0.035), (12.5, 2.0, 0.07), (14.8, 0.5, 0.0175)]:
        adm = bounds.admissible(u, ea, b, p=P)
        assert adm.admissible  # each case has a non-empty eta interval (the first one by hand above)
        for eta, inside in [(adm.eta_min * (1 + 1e-9), True), (adm.eta_max * (1 - 1e-9), True),
                            (adm.eta_min * (1 - 1e-6), False), (adm.eta_max * (1 + 1e-6), False)]:
            lo = bounds.lower_113_v(eta, ea, b, p=P)
            up = min(bounds.upper_95_v(eta, ea, b, p=P), bounds.upper_107_v(eta, ea, b, p=P))
            assert (lo < u < up) == inside


def test_paper_reading_of_fig9():
    e_alphas = np.array([0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0])  # the plotted range of E_alpha
    assert not np.any(bounds.admissible(6.0, e_alphas, 0.035, p=P).admissible)
    assert np.all(bounds.admissible(14.0, e_alphas, 0.035, p=P).admissible)
    u_min = bounds.min_admissible_u_switch_v(e_alphas, 0.035, p=P)
    assert np.all(u_min < 14.8)
    # and the infimum is where lower and upper_107 meet: for E_alpha = 1,
    # eta* = (3.3132 + 3.31) / (56.1742 - 29.8165) = 0.251285, U = 3.3132 + 29.8165 eta* = 10.8056 V
    assert bounds.min_admissible_u_switch_v(1.0, 0.035, p=P) == pytest.approx(10.8056, rel=1e-5)


def test_affine_in_eta_and_gap_is_kz_zmax():
    eta = np.linspace(0.0, 2.0, 9)
    for f in (bounds.lower_113_v, bounds.upper_95_v, bounds.upper_107_v):
        y = f(eta, 1.5, 0.035, p=P)
        assert np.allclose(np.diff(y, 2), 0.0, atol=1e-12)
    for zmax in (50.0, 100.0):
        gap = bounds.upper_95_v(eta, 1.5, 0.035, p=P) - bounds.upper_107_v(eta, 1.5, 0.035, z_max_m=zmax, p=P)
        assert np.allclose(gap, KZ * zmax, rtol=1e-13)


def test_consistent_variant_halves_the_upper_slope_roughly_and_admits_nothing_under_the_battery():
    r = bounds.upper_95_v(1.0, 1.0, 0.035, p=P, variant="consistent") / bounds.upper_95_v(1.0, 1.0, 0.035, p=P)
    assert r == pytest.approx((0.035 + PSI * RG * 1.5) / (0.07 + PSI * RG * 1.5), rel=1e-12)
    assert 0.5 < r < 0.6
    e = np.linspace(0.1, 5, 50)
    for b in (0.0175, 0.035, 0.07):
        assert not np.any(bounds.admissible(14.8, e, b, p=P, variant="consistent").admissible)


def test_lower_12_reduces_to_113_at_the_worst_case():
    # region 2b (E < 0), Z = Z_max, V = K2 |F_net(beta)|/(rho g), constant F_dist
    e_alpha, b, a = 1.0, 0.035, 0.5
    v = K2 * (b + PSI * RG * (a + e_alpha)) / RG
    assert bounds.lower_12_v(0.3, -1.0, 100.0, v, p=P) == pytest.approx(bounds.lower_113_v(0.3, e_alpha, b, p=P), rel=1e-12)


def test_eq82_and_eq84_reduce_to_95_and_107():
    # With the paper's estimates (t = crossing/eta, int Z = 0 resp. Z_max t, E_gamma = -Delta E,
    # E_eps = +Delta E, E_gamma2 = E_alpha), a zero margin is exactly U = upper_95 resp. upper_107.
    eta, ea, b, a = 0.3, 1.0, 0.035, 0.5
    t = bounds.crossing_force_n(ea, b, a, P) / eta
    de = bounds.delta_e_m(bounds.v_gamma1_mps(ea, b, a, P), b, P)
    u95 = bounds.upper_95_v(eta, ea, b, p=P)
    u107 = bounds.upper_107_v(eta, ea, b, p=P)
    assert bounds.eq82_margin_vs(u95, t, 0.0, ea, -de, b, P) == pytest.approx(0.0, abs=1e-12)
    assert bounds.eq84_margin_vs(u107, t, 100.0 * t, ea, de, b, P) == pytest.approx(0.0, abs=1e-12)
    assert bounds.eq82_margin_vs(u95 - 1, t, 0.0, ea, -de, b, P) > 0
    assert bounds.eq84_margin_vs(u107 + 1, t, 100.0 * t, ea, de, b, P) < 0
