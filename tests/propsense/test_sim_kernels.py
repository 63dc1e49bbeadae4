"""The simulator kernels' fast paths against the plain computations they stand for."""

import math

import numba
import numpy as np

from propsense.sim import _kernels as K
from propsense.sim.ground import make_ground


@numba.njit(cache=False)
def _atan2_all(ys, xs, out):
    for i in range(ys.shape[0]):
        out[i] = K.fast_atan2(ys[i], xs[i])


def test_fast_atan2_matches_atan2_to_its_stated_bound():
    rng = np.random.default_rng(3)
    a = rng.uniform(-math.pi, math.pi, 200_000)
    r = 10 ** rng.uniform(-6, 0, a.size)
    # the axes, the diagonals and the origin are where a range reduction goes wrong
    ys = np.concatenate([r * np.sin(a), [0.0, 0.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0, 0.0]])
    xs = np.concatenate([r * np.cos(a), [1.0, -1.0, 0.0, 0.0, 1.0, -1.0, 1.0, -1.0, 0.0]])
    got = np.empty_like(ys)
    _atan2_all(ys, xs, got)
    d = np.abs(got - np.arctan2(ys, xs))
    d = np.minimum(d, 2 * math.pi - d)  # -pi and pi are the same angle
    assert d.max() < 1e-9
    assert got[-1] == 0.0


def test_padded_tile_wraps_its_first_row_and_column():
    tex = make_ground(np.random.default_rng(0), size=64).log_intensity
    p = K.padded_tile(tex)
    assert p.shape == (65, 65)
    i = np.arange(65) % 64
    assert np.array_equal(p, tex[np.ix_(i, i)])


def test_ground_kernel_samples_the_tile_bilinearly_with_wraparound():
    """The level every pixel gets (emit off) equals a float64 bilinear sample of the ground."""
    ground = make_ground(np.random.default_rng(1), size=128, texel_m=0.03)
    H, W = 24, 40
    rng = np.random.default_rng(2)
    ray_x = rng.uniform(-0.6, 0.6, (H, W)).astype(np.float32)
    ray_y = rng.uniform(-0.4, 0.4, (H, W)).astype(np.float32)
    c, s = math.cos(0.3), math.sin(0.3)
    # looking down (camera z along world -z) and yawed; far from the origin so the tile wraps
    R = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    o = np.array([-7.31, 12.9, 6.5])
    npx = H * W
    lprev = np.zeros(npx, np.float32)
    state = [np.zeros(npx, np.float32), np.full(npx, 0.2, np.float32), np.full(npx, 0.2, np.float32),
             np.full(npx, -1e12)]
    out = [np.empty(16, np.float64), np.empty(16, np.uint16), np.empty(16, np.uint16), np.empty(16, np.uint8)]
    n, row = K.ground_kernel(ray_x, ray_y, R, o, K.padded_tile(ground.log_intensity), 1.0 / ground.texel_m,
                             0, 0, 0, 0, 0.0, 0.0, lprev, *state, 100.0, False, *out, 0, 0, 1)
    assert (n, row) == (0, H)
    d = np.stack([ray_x.astype(float), ray_y.astype(float), np.ones((H, W))], axis=-1) @ R.T
    lam = -o[2] / d[..., 2]
    u = (o[0] + lam * d[..., 0]) / ground.texel_m
    v = (o[1] + lam * d[..., 1]) / ground.texel_m
    i0, j0 = np.floor(u).astype(int), np.floor(v).astype(int)
    au, av = u - i0, v - j0
    t = ground.log_intensity.astype(float)
    N = t.shape[0]

    def at(j, i):
        return t[j % N, i % N]

    ref = ((1 - au) * ((1 - av) * at(j0, i0) + av * at(j0 + 1, i0))
           + au * ((1 - av) * at(j0, i0 + 1) + av * at(j0 + 1, i0 + 1)))
    # float32 ray arithmetic at ~450 texels from the origin: ~1e-4 texel, far below a feature
    assert np.abs(lprev.reshape(H, W) - ref).max() < 2e-4



def test_unit_exponentials_are_minus_log_of_the_uniform_and_exponential():
    bits = np.random.default_rng(5).bit_generator.random_raw(1_000_000).view(np.uint32)
    e = np.empty(bits.size, np.float32)
    K.unit_exponentials(bits, e)
    u = (bits.astype(np.int64) | 1) / 2.0**32
    assert np.abs(e - (-np.log(u))).max() < 2e-6  # 3e-5 µs at the paper's 15 µs mean
    n = e.size
    # moments and tail of Exp(1), each within 5 standard errors of 2M draws
    assert abs(e.mean() - 1.0) < 5 / np.sqrt(n)
    assert abs(e.var() - 1.0) < 5 * np.sqrt(8 / n)
    for a in (0.01, 1.0, 4.0):
        p = np.exp(-a)
        assert abs((e > a).mean() - p) < 5 * np.sqrt(p * (1 - p) / n)
    assert e.min() > 0 and e.max() <= 32 * np.log(2) + 1e-5
