"""Analysis functions on synthetic data with known answers."""

import math

import numpy as np
import pytest

import gcjax


def test_series_arrival_times_exact_for_ramps():
    dt = 1e-7
    t = np.arange(4000) * dt
    onsets = np.array([5.3e-6, 12.71e-6, 20.0e-6])  # kinks off the sampling grid
    slopes = np.array([2.0e3, 1.0e3, 4.0e3])
    speed = np.maximum(t[:, None] - onsets[None, :], 0.0) * slopes[None, :]
    # the peak is at the last sample; the 0.5 % crossing lies well after the kink, on a straight segment
    expected = onsets + 0.005 * (t[-1] - onsets)
    arrival = gcjax.series_arrival_times(speed, dt, fraction=0.005)
    np.testing.assert_allclose(arrival, expected, rtol=1e-10)
    assert np.isnan(gcjax.series_arrival_times(np.zeros((10, 1)), dt)[0])


def test_layer_means_and_local_speeds():
    layer = np.array([0, 0, 1, 1, 2, 2])
    arrival = np.array([1.0, 3.0, 4.0, 4.0, np.nan, 7.0])
    np.testing.assert_array_equal(gcjax.layer_arrival_times(arrival, layer)[:2], [2.0, 4.0])
    assert np.isnan(gcjax.layer_arrival_times(arrival, layer)[2])
    h, v = 5.5e-3, 900.0
    times = np.arange(30) * h / v
    times[10] += 1e-7  # one late layer changes two local speeds, both inside layers 5-25
    local = gcjax.local_wave_speeds(times, h)
    assert local.shape == (29,)
    expected = np.full(29, v)
    expected[9] = h / (h / v + 1e-7)
    expected[10] = h / (h / v - 1e-7)
    np.testing.assert_allclose(local, expected, rtol=1e-10)
    assert gcjax.mean_wave_speed(local) == pytest.approx(np.mean(expected[4:24]), rel=1e-14)
    with pytest.raises(ValueError, match="layers"):
        gcjax.mean_wave_speed(local[:3])


def test_power_law_fit():
    x = np.linspace(2000, 16000, 10)
    a, err, c = gcjax.fit_power_law(x, 3.0 * x ** -0.5)
    assert a == pytest.approx(-0.5, abs=1e-12) and err < 1e-12 and c == pytest.approx(3.0, rel=1e-10)
    rng = np.random.default_rng(1)
    noisy = 3.0 * x ** 0.45 * np.exp(rng.normal(scale=0.01, size=x.size))
    a, err, _ = gcjax.fit_power_law(x, noisy)
    assert abs(a - 0.45) < 4 * err and 0.001 < err < 0.05


def test_momentum_weighted_angle():
    down = np.array([0.0, 0.0, -1.0])
    at30 = np.array([math.sin(math.radians(30)), 0.0, -math.cos(math.radians(30))])
    assert gcjax.momentum_weighted_angle(at30[None, :], [1.0]) == pytest.approx(30.0, abs=1e-12)
    assert gcjax.momentum_weighted_angle((at30 * [-1, 1, 1])[None, :], [1.0]) == pytest.approx(-30.0, abs=1e-12)
    # a heavy particle moving straight down outweighs a light one at 30 degrees
    v = np.stack([down, at30])
    angle = gcjax.momentum_weighted_angle(v, [3.0, 1.0])
    expected = math.degrees(math.atan2(0.5, 3.0 + math.cos(math.radians(30))))
    assert angle == pytest.approx(expected, abs=1e-12)
    # over several records (frames): (F, N, 3)
    assert gcjax.momentum_weighted_angle(np.stack([v, v]), [3.0, 1.0]) == pytest.approx(expected, abs=1e-12)


def test_normalized_speed_is_seed_eq5():
    value = gcjax.normalized_speed(800.0, stiffness=1.7889e7, radius=3.175e-3, density=7860.0,
                                   geometry_factor=3 / (2 * math.sqrt(2)))
    assert value == pytest.approx(800.0 / (1.06066017 * math.sqrt(1.7889e7 / (3.175e-3 * 7860.0))), rel=1e-8)
