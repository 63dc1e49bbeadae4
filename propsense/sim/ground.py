"""The ground: a procedural log-intensity texture fixed in the world (z = 0 plane).

A periodic tile of 1/f^β noise (β = 1.8, close to natural ground imagery) between 15 cm
and 1.5 m (grass tufts and patches). Sampled bilinearly with wrap-around,
so the ground is unbounded. Log intensity is relative to the mean (0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class GroundTexture:
    log_intensity: np.ndarray  # (N, N) float32, N a power of two
    texel_m: float

    @property
    def size(self) -> int:
        return self.log_intensity.shape[0]


def make_ground(rng: np.random.Generator, size: int = 1024, texel_m: float = 0.03, beta: float = 1.8,
                std_log: float = 0.2, cutoff_m: float = 0.15, largest_m: float = 1.5) -> GroundTexture:
    """A periodic ground tile: ``size``² texels of ``texel_m``.

    Features finer than ``cutoff_m`` are damped (what a 12 m view resolves of grass), and so
    are those larger than ``largest_m``, so that no large region is as dark as a blade.
    """
    white = rng.standard_normal((size, size))
    # amp depends on |f| only (Hermitian-symmetric), so the real transforms on the half
    # spectrum give the same field as ifft2(fft2(white) * amp).real at about half the cost
    fx, fy = np.meshgrid(np.fft.rfftfreq(size, d=texel_m), np.fft.fftfreq(size, d=texel_m))
    fr = np.sqrt(fx * fx + fy * fy)
    fr[0, 0] = 1.0
    amp = fr ** (-beta / 2.0) * np.exp(-((fr * cutoff_m) ** 2)) * (1.0 - np.exp(-((fr * largest_m) ** 2)))
    amp[0, 0] = 0.0
    field = np.fft.irfft2(np.fft.rfft2(white) * amp, s=white.shape)
    field *= std_log / field.std()
    return GroundTexture(np.ascontiguousarray(field, dtype=np.float32), texel_m)
