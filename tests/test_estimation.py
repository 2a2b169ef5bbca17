"""The filterpy navigation filter: accuracy vs raw USBL, gating, delayed fixes, covariance health, bad input."""

import math

import numpy as np
import pytest

from torchsub.perception.estimation import CHI2_99, NavigationEKF, SensorSpec, lawnmower, run_estimator, simulate_sensors


@pytest.fixture(scope="module")
def ten_minutes():
    truth = lawnmower(600.0)
    sensors = simulate_sensors(truth, seed=0)
    return truth, sensors, run_estimator(truth, sensors)


def test_estimate_beats_raw_usbl_by_2x_over_10_minutes_without_diverging(ten_minutes):
    _, sensors, r = ten_minutes
    assert r["duration_s"] >= 599.0
    assert r["usbl_rmse_m"] / r["estimate_rmse_m"] >= 2.0, r
    assert r["estimate_max_error_m"] < 10.0  # no divergence (raw fixes jump 20 m)
    assert r["min_covariance_eigenvalue"] > 0  # P stayed positive definite throughout
    assert r["usbl_fixes"] < 600 * 0.95  # dropouts happened


def test_planted_outliers_are_rejected_by_the_gate(ten_minutes):
    _, _, r = ten_minutes
    assert r["outliers"] >= 3 and r["outliers_rejected"] == r["outliers"]


def test_covariance_stays_positive_definite():
    ekf = NavigationEKF()
    rng = np.random.default_rng(0)
    for k in range(1, 2000):
        ekf.predict_imu(k * 0.02, [0.1, 0.0, -9.81] + rng.normal(0, 0.01, 3), 0.01)
        if k % 5 == 0:
            ekf.update_depth(5.0 + rng.normal(0, 0.01))
        if k % 50 == 0:
            ekf.update_usbl(rng.normal(0, 1.0, 3) + [k * 0.002, 0, 5.0], 1.0)
        assert np.linalg.eigvalsh(ekf.P).min() > 0, k


def test_gate_rejects_a_planted_20m_jump_and_accepts_a_consistent_fix():
    ekf = NavigationEKF(x0=[0, 0, 5, 0, 0, 0, 0], P0=np.diag([0.5, 0.5, 0.1, 0.1, 0.1, 0.1, 0.1]))
    assert not ekf.update_usbl([20.0, 0.0, 5.0], 1.0)
    assert ekf.rejected["usbl"] == 1 and np.allclose(ekf.x[0:3, 0], [0, 0, 5])
    assert ekf.update_usbl([0.5, -0.3, 5.0], 1.0)
    assert CHI2_99[3] == pytest.approx(11.345, abs=1e-3)


def test_sustained_rejection_resets_the_position():
    ekf = NavigationEKF(x0=[0, 0, 5, 0, 0, 0, 0], P0=np.diag([0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]), reset_after=3)
    for _ in range(3):  # the vehicle really is 30 m away: the filter was wrong, not the fixes
        ekf.update_usbl([30.0, 0.0, 5.0], 0.5)
    assert ekf.resets == 1 and np.allclose(ekf.x[0:3, 0], [30, 0, 5])


def test_delayed_fixes_are_fused_at_their_measurement_time():
    spec = SensorSpec(usbl_base_sigma=0.05, usbl_angle_deg=0.2, usbl_latency=1.0, usbl_outlier=0.0, usbl_dropout=0.0)
    truth = lawnmower(200.0, speed=1.0)
    sensors = simulate_sensors(truth, spec, seed=1)
    delayed = run_estimator(truth, sensors, spec, delayed=True)
    naive = run_estimator(truth, sensors, spec, delayed=False)
    assert delayed["estimate_rmse_m"] < 0.5 * naive["estimate_rmse_m"], (delayed["estimate_rmse_m"], naive["estimate_rmse_m"])


def test_a_delayed_fix_keeps_the_updates_fused_after_its_measurement_time():
    ekf = NavigationEKF(x0=[0, 0, 5, 0, 0, 0, 0])
    for k in range(1, 51):
        ekf.predict_imu(k * 0.02, [0.0, 0.0, -9.81], 0.0)
        if k in (20, 30, 40):
            ekf.update_depth(5.5)
    depth, var = float(ekf.x[2, 0]), float(ekf.P[2, 2])
    assert depth == pytest.approx(5.5, abs=0.01)
    assert ekf.update_usbl([0.1, 0.0, 5.5], 1.0, t_meas=0.3)  # fused 0.7 s late, before two depth updates
    assert float(ekf.x[2, 0]) == pytest.approx(depth, abs=0.01) and float(ekf.P[2, 2]) <= var * 1.01
    assert 0.0 < float(ekf.x[0, 0]) < 0.1  # and the fix itself moved the position


def test_non_finite_measurements_never_reach_the_state():
    ekf = NavigationEKF(x0=[1, 2, 5, 0, 0, 0, 0])
    assert not ekf.update_usbl([math.nan, 0, 5], 1.0)
    assert not ekf.update_depth(math.inf)
    assert not ekf.update_usbl([1, 2, 5], math.nan) and not ekf.update_usbl([1, 2, 5], -1.0)
    ekf.predict_imu(0.02, [math.nan, 0, -9.81], 0.0)
    assert np.isfinite(ekf.x).all() and np.allclose(ekf.x[0:3, 0], [1, 2, 5])
