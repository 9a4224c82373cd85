"""The disturbance observer against its designed linear error dynamics, the psi-mismatch bias,
and the seeded depth sensor."""

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from reference import TABLE2

from vbmsweep.engine import integrate
from vbmsweep.engine.params import make_params, n_periods

RG = 9810.0


def brake_mode_ad(ts, psi=TABLE2["psi"]):
    """A_d of (Z, V, F_dist) with the brake on, from MODEL.md's equations and scipy's expm."""
    k = TABLE2["K2"] / (TABLE2["T2_s"] * RG)
    a = np.array([[0.0, 1.0, 0.0], [k * psi * RG, -1.0 / TABLE2["T2_s"], -k], [0.0, 0.0, 0.0]])
    return scipy.linalg.expm(a * ts)  # F is a constant input; its column is not needed for the error


def run(**vals):
    vals = {"horizon_s": 600.0, "a_m": 100.0, "e0_m": 0.0, **vals}  # brake on throughout
    p, st = make_params(vals)
    return integrate.simulate_trajectory(p, n_periods=n_periods(vals["horizon_s"], vals.get("ts_s", 0.1)),
                                         observer=True)


def test_observer_error_follows_the_designed_linear_dynamics():
    poles_c = np.array([0.1, 0.12, 0.14])
    m, tr = run(f_dist_n=0.05)
    assert np.all(tr.u_v == 0) and np.all(tr.z_m == tr.z_m[0])  # the plant stays at rest
    ts = 0.1
    ad = brake_mode_ad(ts)
    c = np.array([[1.0, 0.0, 0.0]])
    # current estimator: e_{k+1} = (I - L C) A_d e_k; place the eigenvalues with scipy
    l_gain = scipy.signal.place_poles(ad.T, (c @ ad).T, np.exp(-poles_c * ts)).gain_matrix.T
    closed = (np.eye(3) - l_gain @ c) @ ad
    assert np.allclose(np.sort(np.linalg.eigvals(closed).real), np.sort(np.exp(-poles_c * ts)), atol=1e-12)
    # prediction at k = 0: Z exact, V = 0 exact, F_dist_hat = 0 -> error (0, 0, 0.05), then corrected
    e = (np.eye(3) - l_gain @ c) @ np.array([0.0, 0.0, 0.05])
    want = []
    for _ in range(len(tr.t_s) - 1):
        want.append(0.05 - e[2])
        e = closed @ e
    got = tr.f_dist_hat_n[:-1]
    assert np.max(np.abs(got - np.array(want))) < 1e-9
    # and it decays as the slowest designed pole predicts: still visible at 30 s, gone by 300 s
    # (exp(-0.1 * 300) = 1e-13 times a polynomial factor of the triple-ish pole)
    assert abs(got[300] - 0.05) > 1e-4 and abs(got[3000] - 0.05) < 1e-7


@pytest.mark.parametrize("z_ref", [30.0, 90.0])
def test_psi_mismatch_gives_a_depth_proportional_bias(z_ref):
    m, tr = run(z_ref_m=z_ref, f_dist_n=0.02, obs_psi_scale=1.5, horizon_s=900.0)
    bias = tr.f_dist_hat_n[-2] - 0.02
    assert bias == pytest.approx(0.5 * TABLE2["psi"] * RG * z_ref, rel=1e-6)
    # the estimated F_net is still right: the model's extra psi term cancels the bias (MODEL/RELATED)
    assert abs(tr.f_net_hat_n[-2] - tr.f_net_n[-2]) < 1e-9


def test_depth_sensor_quantisation_and_seeded_noise():
    vals = dict(depth_quant_m=0.002, depth_noise_m=0.003, horizon_s=60.0)
    _, a = run(noise_seed=1, **vals)
    _, b = run(noise_seed=1, **vals)
    _, c = run(noise_seed=2, **vals)
    assert np.array_equal(a.z_meas_m, b.z_meas_m) and not np.array_equal(a.z_meas_m, c.z_meas_m)
    steps = a.z_meas_m[:-1] / 0.002
    assert np.allclose(steps, np.round(steps), atol=1e-9)
    resid = a.z_meas_m[:-1] - a.z_m[:-1]
    assert 0.0025 < np.std(resid) < 0.0036 and abs(np.mean(resid)) < 0.0005


def test_vsc_on_estimated_f_net_stays_bounded():
    p, _ = make_params(dict(f_dist_n=0.05, depth_quant_m=0.002, depth_noise_m=0.002, noise_seed=4, horizon_s=1800.0))
    m, tr = integrate.simulate_trajectory(p, n_periods=18000, observer=True)
    assert not m["diverged"] and m["cycle_amplitude_m"] < 3.0
    assert abs(tr.f_dist_hat_n[-2] - 0.05) < 0.01
