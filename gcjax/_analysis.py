"""Analysis of observables: pure functions (numpy) of recorded arrays.

Wave-speed protocol (seed sections 2 and 4.2, PHYSICS.md section 6): the arrival time of a layer is
the mean arrival time of its particles; the local speed between consecutive layers is
h / (t_{k+1} - t_k); the reported speed is the mean of the local speeds from layer 5 to layer 25
(1-based, 20 gaps); the normalised speed is seed Eq. (5): V / (A sqrt(K_1D / (R rho))).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["pulse_duration", "series_arrival_times", "layer_arrival_times", "local_wave_speeds", "mean_wave_speed", "normalized_speed", "fit_power_law",
           "momentum_weighted_angle"]


def pulse_duration(force, dt: float, fraction: float = 0.01) -> float:
    """Time (s) from the first to the last sample where ``force`` exceeds ``fraction`` of its peak; 0 if
    it never rises above zero."""
    force = np.asarray(force, float)
    if not force.size or force.max() <= 0:
        return 0.0
    above = np.flatnonzero(force > fraction * force.max())
    return float((above[-1] - above[0] + 1) * dt)


def series_arrival_times(speed, dt: float, fraction: float = 0.005) -> np.ndarray:
    """First time each column of ``speed`` (T, K), sampled at t_n = n dt, reaches ``fraction`` of the
    column's maximum, linearly interpolated between samples (s); NaN for a column that never moves."""
    speed = np.asarray(speed, float)
    peak = speed.max(axis=0)
    threshold = fraction * peak
    above = speed >= threshold[None, :]
    first = np.argmax(above, axis=0)
    out = np.full(speed.shape[1], np.nan)
    for k in np.flatnonzero((peak > 0) & above.any(axis=0)):
        n = first[k]
        if n == 0:
            out[k] = 0.0
            continue
        s0, s1 = speed[n - 1, k], speed[n, k]
        out[k] = (n - 1 + (threshold[k] - s0) / (s1 - s0)) * dt
    return out


def layer_arrival_times(arrival_time, layer) -> np.ndarray:
    """Mean arrival time of each layer (s), NaN for a layer none of whose particles was reached."""
    arrival_time, layer = np.asarray(arrival_time, float), np.asarray(layer)
    n_layers = int(layer.max()) + 1
    out = np.full(n_layers, np.nan)
    for k in range(n_layers):
        values = arrival_time[layer == k]
        if values.size and np.all(np.isfinite(values)):
            out[k] = values.mean()
    return out


def local_wave_speeds(layer_times, spacing: float, *, stride: int = 1) -> np.ndarray:
    """Speeds between layers ``stride`` apart, stride h / (t_{k+stride} - t_k), m/s (length n_layers - stride).

    ``stride`` 1 is the seed's (consecutive layers); crystals whose contacts reach ``stride`` layers down
    (:attr:`gcjax.Lattice.contact_reach`) need that stride, since the wave reaches layer k + 2 straight
    from layer k about as soon as layer k + 1 and the consecutive differences alternate."""
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride: got {stride!r}; it must be a whole number of layers >= 1")
    times = np.asarray(layer_times, float)
    dt = times[stride:] - times[:-stride]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dt > 0, stride * spacing / dt, np.nan)


def mean_wave_speed(local_speeds, *, first_layer: int = 5, last_layer: int = 25, stride: int = 1) -> float:
    """Mean of the local speeds (of :func:`local_wave_speeds` with that ``stride``) between layers
    ``first_layer`` and ``last_layer`` (1-based, inclusive): the seed's layers 5 to 25 give 20 gaps."""
    local_speeds = np.asarray(local_speeds, float)
    last_layer = min(last_layer, len(local_speeds) + stride)
    if last_layer - first_layer < stride:
        raise ValueError(f"layers: need at least {first_layer + stride} layers for a wave speed from layer "
                         f"{first_layer}, got {len(local_speeds) + stride}")
    gaps = local_speeds[first_layer - 1:last_layer - stride]
    if not np.all(np.isfinite(gaps)):
        raise ValueError("wave speed: the wave did not reach every layer up to "
                         f"{last_layer}; run longer (duration)")
    return float(gaps.mean())


def normalized_speed(speed, *, stiffness, radius, density, geometry_factor=1.0):
    """Seed Eq. (5): V / (A sqrt(K_1D / (R rho))), with A = 1, 3/(2 sqrt 2), 2/sqrt 3 for 1D, 2D, 3D."""
    return speed / (geometry_factor * np.sqrt(stiffness / (radius * density)))


def fit_power_law(x, y):
    """Least-squares fit of log y = log c + a log x; returns (a, standard error of a, c)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    design = np.stack([lx, np.ones_like(lx)], axis=1)
    coef, residual, *_ = np.linalg.lstsq(design, ly, rcond=None)
    dof = max(len(lx) - 2, 1)
    sigma2 = float(np.sum((ly - design @ coef) ** 2)) / dof
    cov = sigma2 * np.linalg.inv(design.T @ design)
    return float(coef[0]), float(math.sqrt(cov[0, 0])), float(math.exp(coef[1]))


def momentum_weighted_angle(velocity, mass, *, axis=(0.0, 0.0, -1.0), lateral=(1.0, 0.0, 0.0)) -> float:
    """Momentum-weighted mean angle (degrees) of particle velocities to the drive axis, signed towards
    ``lateral``: atan2(sum m v.lateral, sum m v.axis) over all particles and records given.

    ``velocity`` has shape (..., N, 3) and ``mass`` (N,). Summing momenta before taking the angle
    weighs each particle by its momentum and is stable where speeds are tiny.
    """
    velocity = np.asarray(velocity, float)
    momentum = velocity * np.asarray(mass, float)[..., :, None]
    along = float(np.sum(momentum @ np.asarray(axis, float)))
    across = float(np.sum(momentum @ np.asarray(lateral, float)))
    return math.degrees(math.atan2(across, along))
