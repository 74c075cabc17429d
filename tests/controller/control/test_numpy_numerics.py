"""The controller's own spline and zero-phase filter equal SciPy's (the controller
process loads no SciPy; these tests may)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.signal import filtfilt

from controller.control.gait_events import _butter2_lowpass, filtfilt2
from controller.control.torque import PeriodicCubicSpline, TorqueProfiles
from controller.core.config import load_config


def test_periodic_spline_equals_scipy_on_random_knots() -> None:
    rng = np.random.default_rng(3)
    for n in (3, 4, 7, 51):
        x = np.cumsum(rng.uniform(0.5, 3.0, n))
        y = rng.normal(0.0, 5.0, n)
        y[-1] = y[0]
        ours = PeriodicCubicSpline(x, y)
        ref = CubicSpline(x, y, bc_type="periodic")
        v = np.concatenate([np.linspace(x[0], x[-1], 997), x])
        np.testing.assert_allclose(ours(v), ref(v), rtol=0, atol=1e-9)


def test_torque_profiles_equal_scipy_spline() -> None:
    cfg = load_config()
    profiles = TorqueProfiles.load(cfg.resolve(cfg.paths.torque_profiles_dir), 1e9)
    phase = np.linspace(0.0, 99.999, 5001)
    for task in profiles.tasks:
        data = np.loadtxt(
            cfg.resolve(cfg.paths.torque_profiles_dir) / f"{task}.csv", delimiter=",", skiprows=1
        )
        y = data[:, 1].copy()
        y[-1] = y[0]
        ref = CubicSpline(data[:, 0], y, bc_type="periodic")(phase)
        np.testing.assert_allclose(profiles.torque_nm(task, 1.0, phase), ref, rtol=0, atol=1e-9)


def test_periodic_spline_refuses_bad_knots() -> None:
    with pytest.raises(ValueError, match="y\\[-1\\] == y\\[0\\]"):
        PeriodicCubicSpline(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match="strictly increasing"):
        PeriodicCubicSpline(np.array([0.0, 0.0, 2.0]), np.array([0.0, 1.0, 0.0]))


@pytest.mark.parametrize("n", [2, 5, 10, 11, 60, 181, 400])
def test_filtfilt2_equals_scipy(n: int) -> None:
    rng = np.random.default_rng(n)
    coeffs = _butter2_lowpass(6.0, 100.0)
    b, a = list(coeffs[:3]), [1.0, coeffs[3], coeffs[4]]
    x = 20.0 * np.sin(np.arange(n) / 9.0) + rng.normal(0.0, 2.0, n)
    pad = min(n - 1, 9)
    np.testing.assert_allclose(filtfilt2(coeffs, x, pad), filtfilt(b, a, x, padlen=pad), atol=1e-9)


def test_filtfilt2_refuses_padding_longer_than_signal() -> None:
    with pytest.raises(ValueError, match="padlen"):
        filtfilt2(_butter2_lowpass(6.0, 100.0), np.zeros(5), 5)
