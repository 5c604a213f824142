"""Color spaces used by the color encoder and the color descriptors (paper Sec. 3.1: HSV indoors,
LAB outdoors). Inputs are (..., 3) RGB in [0, 1]; numpy in, numpy out."""

from __future__ import annotations

import numpy as np


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """RGB [0,1] -> HSV with H, S, V all in [0, 1] (H is the hue angle / 360 deg)."""
    rgb = np.asarray(rgb, dtype=np.float32)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    mx = rgb.max(-1)
    mn = rgb.min(-1)
    delta = mx - mn
    safe = np.where(delta > 1e-8, delta, 1.0)
    h = np.where(mx == r, ((g - b) / safe) % 6.0, np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0))
    h = np.where(delta > 1e-8, h / 6.0, 0.0)
    s = np.where(mx > 1e-8, delta / np.where(mx > 1e-8, mx, 1.0), 0.0)
    return np.stack([h, s, mx], -1).astype(np.float32)


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB [0,1] -> CIE L*a*b* (D65), scaled to roughly [0,1]: L/100, (a+128)/255, (b+128)/255."""
    rgb = np.asarray(rgb, dtype=np.float32)
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    M = np.array([[0.4124564, 0.3575761, 0.1804375],
                  [0.2126729, 0.7151522, 0.0721750],
                  [0.0193339, 0.1191920, 0.9503041]], dtype=np.float32)
    xyz = lin @ M.T / np.array([0.95047, 1.0, 1.08883], dtype=np.float32)
    eps = 216 / 24389
    f = np.where(xyz > eps, np.cbrt(xyz), (24389 / 27 * xyz + 16) / 116)
    L = 116 * f[..., 1] - 16
    a = 500 * (f[..., 0] - f[..., 1])
    b = 200 * (f[..., 1] - f[..., 2])
    return np.stack([L / 100.0, (a + 128) / 255.0, (b + 128) / 255.0], -1).astype(np.float32)


def convert(rgb: np.ndarray, space: str) -> np.ndarray:
    """Convert RGB to ``space`` in {'rgb', 'hsv', 'lab'}."""
    if space == "rgb":
        return np.asarray(rgb, dtype=np.float32)
    if space == "hsv":
        return rgb_to_hsv(rgb)
    if space == "lab":
        return rgb_to_lab(rgb)
    raise ValueError(f"unknown color space {space!r} (expected rgb, hsv or lab)")
