"""Event-sensor model parameters and the noise levels ``none``, ``low``, ``paper``, ``high``.

The pixel model (see ``_kernels``): each pixel holds a reference log intensity L_ref; when
its log intensity L reaches L_ref + C_on an ON event fires and L_ref += C_on (OFF likewise
at L_ref − C_off), unless the pixel fired less than the refractory period ago (the crossing
is then lost, as a pixel in reset misses it). C_on, C_off are drawn per pixel around their
nominal values (pixel-to-pixel mismatch). Timestamps get a positive latency jitter
(exponential). Background activity is a Poisson process per pixel, hot pixels fire at
tens of Hz. An IMX636 at default biases has contrast thresholds near 25 % (log 0.22).

A noise level also scales the wind: the observer's drift and oscillations and the gusts and
turbulence acting on the target (``motion_scale``), since an outdoor flight has both.
"""

from __future__ import annotations

from dataclasses import dataclass

NOISE_LEVELS = ("none", "low", "paper", "high")


@dataclass(frozen=True)
class SensorNoise:
    name: str
    c_on: float = 0.22
    c_off: float = 0.25
    c_sigma: float = 0.03  # pixel-to-pixel threshold mismatch (1σ, log units)
    refractory_us: float = 100.0
    jitter_us: float = 15.0  # mean of the exponential latency jitter
    background_hz: float = 0.08  # background activity per pixel
    hot_pixel_fraction: float = 3e-5
    hot_pixel_rate_hz: tuple[float, float] = (5.0, 120.0)
    motion_scale: float = 1.0  # observer ego-motion and target wind


def noise_profile(level: str) -> SensorNoise:
    """The sensor and wind parameters of a noise level (one of ``NOISE_LEVELS``)."""
    if level == "none":
        return SensorNoise("none", c_sigma=0.0, jitter_us=0.0, background_hz=0.0, hot_pixel_fraction=0.0,
                           motion_scale=1.0)
    if level == "low":
        return SensorNoise("low", c_sigma=0.015, jitter_us=3.0, background_hz=0.01, hot_pixel_fraction=5e-6,
                           motion_scale=0.5)
    if level == "paper":
        return SensorNoise("paper")
    if level == "high":
        return SensorNoise("high", c_sigma=0.05, refractory_us=120.0, jitter_us=50.0, background_hz=0.4,
                           hot_pixel_fraction=1.5e-4, motion_scale=1.8)
    raise ValueError(level)
