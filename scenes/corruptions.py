"""Sensor corruptions like the paper's five (Fig. 4), procedurally generated from a seed.

The paper overlays photographed transparent layers; we generate comparable layers (no
image files): fingerprints, frost, mild and heavy mud are alpha-composited over the image,
handprints are added ("linear dodge"), as the paper blends them. One call draws one overlay
(a dirty lens stays the same across the frames it sees) from `seed`; severity of mud grows
from mild to heavy through its covered area.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

KINDS = ("fingerprints", "handprints", "frost", "mud_mild", "mud_heavy")
# Share of the image covered by mud (our choice; the paper shows mild < heavy, Fig. 4).
MUD_COVERAGE = {"mud_mild": 0.12, "mud_heavy": 0.40}


def _noise(rng: np.random.Generator, height: int, width: int, octaves: int = 4) -> np.ndarray:
    """Fractal value noise in [0, 1], float64 [height, width] (bilinear octaves)."""
    out = np.zeros((height, width))
    amplitude, total = 1.0, 0.0
    for octave in range(octaves):
        cells = 2 ** (octave + 2)
        coarse = rng.random((cells, cells)).astype(np.float32)
        image = Image.fromarray(coarse, mode="F").resize((width, height), Image.BILINEAR)
        out += amplitude * np.asarray(image, dtype=np.float64)
        total += amplitude
        amplitude *= 0.5
    out /= total
    return (out - out.min()) / max(out.max() - out.min(), 1e-9)


def _grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates normalised to [0, 1]: (y [H, W], x [H, W])."""
    y = (np.arange(height) + 0.5) / height
    x = (np.arange(width) + 0.5) / width
    return np.meshgrid(y, x, indexing="ij")


def _ellipse(y, x, cy, cx, ry, rx, angle):
    """Normalised elliptic radius (1 on the ellipse) of every pixel."""
    c, s = np.cos(angle), np.sin(angle)
    u = (x - cx) * c + (y - cy) * s
    v = -(x - cx) * s + (y - cy) * c
    return np.sqrt((u / rx) ** 2 + (v / ry) ** 2)


def _fingerprints(rng, h, w):
    y, x = _grid(h, w)
    alpha = np.zeros((h, w))
    wobble = _noise(rng, h, w, 3)
    for _ in range(int(rng.integers(3, 7))):
        cy, cx = rng.uniform(0.1, 0.9, 2)
        ry, rx = rng.uniform(0.07, 0.14, 2)
        r = _ellipse(y, x, cy, cx, ry, rx, rng.uniform(0, np.pi))
        ridges = 0.5 + 0.5 * np.sin(2 * np.pi * (r * rng.uniform(5, 8) + 1.5 * wobble))
        alpha = np.maximum(alpha, 0.45 * ridges * np.clip(1.2 - r, 0, 1) ** 0.7 * (r < 1.2))
    colour = np.array([205.0, 200.0, 190.0])
    return colour, alpha


def _handprints(rng, h, w):
    y, x = _grid(h, w)
    mask = np.zeros((h, w))
    for _ in range(int(rng.integers(1, 3))):
        cy, cx = rng.uniform(0.35, 0.8), rng.uniform(0.2, 0.8)
        angle = rng.uniform(-0.5, 0.5)
        size = rng.uniform(0.8, 1.2)
        palm = _ellipse(y, x, cy, cx, 0.14 * size, 0.12 * size, angle)
        mask = np.maximum(mask, np.clip(1.0 - palm, 0, 1))
        for finger in range(5):
            spread = angle + (finger - 2) * 0.32
            length = (0.16 if 0 < finger < 4 else 0.11) * size
            fy = cy - np.cos(spread) * (0.14 * size + length / 2)
            fx = cx + np.sin(spread) * (0.14 * size + length / 2)
            r = _ellipse(y, x, fy, fx, length / 2, 0.03 * size, spread)
            mask = np.maximum(mask, np.clip(1.0 - r, 0, 1))
    grease = 0.55 + 0.45 * _noise(rng, h, w, 4)
    intensity = np.clip(mask * 1.6, 0, 1) * grease
    colour = np.array([70.0, 66.0, 60.0])  # added light, linear dodge
    return colour, intensity


def _frost(rng, h, w):
    y, x = _grid(h, w)
    border = np.maximum(np.abs(y - 0.5), np.abs(x - 0.5)) * 2  # 0 centre .. 1 edge
    crystals = _noise(rng, h, w, 5)
    fine = _noise(rng, h, w, 5)
    alpha = np.clip((crystals - 0.55) * 2.0 + border**2 * 0.6, 0, 0.8)
    alpha = alpha * (0.75 + 0.25 * fine)
    colour = np.array([225.0, 235.0, 245.0])
    return colour, alpha


def _mud(rng, h, w, coverage):
    field = _noise(rng, h, w, 4)
    y, x = _grid(h, w)
    for _ in range(int(rng.integers(8, 20))):  # splatter drops
        cy, cx = rng.uniform(0, 1, 2)
        radius = rng.uniform(0.01, 0.04)
        field = np.maximum(field, 1.0 - _ellipse(y, x, cy, cx, radius, radius, 0.0) * 0.4)
    threshold = np.quantile(field, 1.0 - coverage)
    alpha = np.clip((field - threshold) / 0.04, 0, 1) * 0.95
    shade = 0.8 + 0.4 * _noise(rng, h, w, 3)
    colour = np.array([92.0, 66.0, 40.0])[None, None, :] * shade[..., None]
    return colour, alpha


def overlay(kind: str, height: int, width: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The corruption layer: (colour float64 [3] or [H, W, 3], 0..255; alpha or intensity
    float64 [H, W] in [0, 1]). Same kind, size and seed -> same layer."""
    if kind not in KINDS:
        raise ValueError(f"unknown corruption {kind!r}; choose one of {KINDS}")
    rng = np.random.default_rng([int(seed), KINDS.index(kind)])
    if kind == "fingerprints":
        return _fingerprints(rng, height, width)
    if kind == "handprints":
        return _handprints(rng, height, width)
    if kind == "frost":
        return _frost(rng, height, width)
    return _mud(rng, height, width, MUD_COVERAGE[kind])


def apply(images: np.ndarray, kind: str, seed: int = 0) -> np.ndarray:
    """Corrupt images uint8 [n, H, W, 3] (or one [H, W, 3]) with `kind`; returns uint8, same
    shape. "nominal" returns an unchanged copy. Handprints add light (linear dodge), the
    others alpha-composite their layer."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim not in (3, 4) or images.shape[-1] != 3:
        raise ValueError(
            f"images must be uint8 [n, H, W, 3] or [H, W, 3], got {images.dtype} {images.shape}"
        )
    if kind == "nominal":
        return images.copy()
    height, width = images.shape[-3:-1]
    colour, alpha = overlay(kind, height, width, seed)
    colour = np.broadcast_to(np.asarray(colour, dtype=np.float64), (height, width, 3))
    base = images.astype(np.float64)
    if kind == "handprints":
        out = base + colour * alpha[..., None]
    else:
        out = base * (1.0 - alpha[..., None]) + colour * alpha[..., None]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


__all__ = ["KINDS", "MUD_COVERAGE", "apply", "overlay"]
