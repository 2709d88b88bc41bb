"""sRGB to CIELAB (D65) and the CIEDE2000 colour difference, in numpy.

**sRGB to linear** (IEC 61966-2-1), per channel c in [0, 1]: ``c / 12.92`` when ``c <= 0.04045``, else
``((c + 0.055) / 1.055) ** 2.4``.

**Linear RGB to XYZ**: the sRGB primaries' matrix with the D65 white point (rows X, Y, Z)::

    0.4124564 0.3575761 0.1804375
    0.2126729 0.7151522 0.0721750
    0.0193339 0.1191920 0.9503041

**XYZ to CIELAB** relative to the reference white (Xn, Yn, Zn) = the matrix's row sums (0.95047, 1, 1.08883),
so RGB white is exactly L = 100, a = b = 0: with ``f(t) = t ** (1/3)`` when ``t > (6/29) ** 3``, else
``t / (3 (6/29) ** 2) + 4/29``::

    L = 116 f(Y / Yn) - 16,   a = 500 (f(X / Xn) - f(Y / Yn)),   b = 200 (f(Y / Yn) - f(Z / Zn))

**CIEDE2000** (CIE 142-2001; the formulation and test data of Sharma, Wu and Dalal, "The CIEDE2000
color-difference formula", Color Research & Application 30, 2005), with k_L = k_C = k_H = 1.
"""

from __future__ import annotations

import numpy as np

_RGB_TO_XYZ = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)
_WHITE = _RGB_TO_XYZ.sum(axis=1)
_DELTA = 6.0 / 29.0


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """float64 (..., 3) linear-light RGB of sRGB-encoded ``rgb`` (..., 3) in [0, 1] (clipped to it)."""
    c = np.clip(np.asarray(rgb, np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_lab(linear: np.ndarray) -> np.ndarray:
    """float64 (..., 3) CIELAB (L in [0, 100], a, b) of linear-light RGB (..., 3) in [0, 1], D65."""
    xyz = np.asarray(linear, np.float64) @ _RGB_TO_XYZ.T / _WHITE
    f = np.where(xyz > _DELTA**3, np.cbrt(xyz), xyz / (3.0 * _DELTA**2) + 4.0 / 29.0)
    return np.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]), 200.0 * (f[..., 1] - f[..., 2])], axis=-1)


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """float64 (..., 3) CIELAB of sRGB-encoded ``rgb`` (..., 3) in [0, 1] (D65)."""
    return linear_to_lab(srgb_to_linear(rgb))


def delta_e_2000(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIEDE2000 difference of CIELAB colours ``lab1`` and ``lab2`` (..., 3), broadcast; about 1 is a just
    noticeable difference."""
    L1, a1, b1 = np.moveaxis(np.asarray(lab1, np.float64), -1, 0)
    L2, a2, b2 = np.moveaxis(np.asarray(lab2, np.float64), -1, 0)
    c_mean = (np.hypot(a1, b1) + np.hypot(a2, b2)) / 2.0
    g = 0.5 * (1.0 - np.sqrt(c_mean**7 / (c_mean**7 + 25.0**7)))
    a1p, a2p = (1.0 + g) * a1, (1.0 + g) * a2
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p, h2p = np.degrees(np.arctan2(b1, a1p)) % 360.0, np.degrees(np.arctan2(b2, a2p)) % 360.0
    neutral = c1p * c2p == 0.0  # a hue is undefined on the neutral axis
    dh = h2p - h1p
    dh = np.where(dh > 180.0, dh - 360.0, np.where(dh < -180.0, dh + 360.0, dh))
    dh = np.where(neutral, 0.0, dh)
    d_l, d_c = L2 - L1, c2p - c1p
    d_h = 2.0 * np.sqrt(c1p * c2p) * np.sin(np.radians(dh) / 2.0)
    l_mean, cp_mean, h_sum = (L1 + L2) / 2.0, (c1p + c2p) / 2.0, h1p + h2p
    h_mean = np.where(np.abs(h1p - h2p) > 180.0, np.where(h_sum < 360.0, h_sum + 360.0, h_sum - 360.0), h_sum) / 2.0
    h_mean = np.where(neutral, h_sum, h_mean)
    t = (
        1.0
        - 0.17 * np.cos(np.radians(h_mean - 30.0))
        + 0.24 * np.cos(np.radians(2.0 * h_mean))
        + 0.32 * np.cos(np.radians(3.0 * h_mean + 6.0))
        - 0.20 * np.cos(np.radians(4.0 * h_mean - 63.0))
    )
    s_l = 1.0 + 0.015 * (l_mean - 50.0) ** 2 / np.sqrt(20.0 + (l_mean - 50.0) ** 2)
    s_c = 1.0 + 0.045 * cp_mean
    s_h = 1.0 + 0.015 * cp_mean * t
    r_c = 2.0 * np.sqrt(cp_mean**7 / (cp_mean**7 + 25.0**7))
    rotation = -np.sin(np.radians(60.0 * np.exp(-(((h_mean - 275.0) / 25.0) ** 2)))) * r_c
    dl, dc, dhh = d_l / s_l, d_c / s_c, d_h / s_h
    return np.sqrt(dl**2 + dc**2 + dhh**2 + rotation * dc * dhh)
