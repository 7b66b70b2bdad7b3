"""Procedural solid texture for tissue: mottling and vessels as functions of 3D position.

Everything is vectorised numpy over arrays of points (no per-point Python). The texture is a
pure function of the point (mm, in the mesh frame) and the seed, so the same surface point has
the same albedo in every frame: that is what makes brightness constancy exact under the
``constant`` lighting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_TABLE = 256


@dataclass(frozen=True)
class Palette:
    """Tissue colours (RGB albedo in [0, 1])."""

    base: tuple[float, float, float]
    light: tuple[float, float, float]
    dark: tuple[float, float, float]
    artery: tuple[float, float, float]
    vein: tuple[float, float, float]


PALETTES = {
    # peritoneum / bowel serosa: pink with yellowish patches, red and purple vessels
    "abdomen": Palette(base=(0.78, 0.42, 0.38), light=(0.86, 0.62, 0.50), dark=(0.62, 0.26, 0.24),
                       artery=(0.55, 0.10, 0.10), vein=(0.38, 0.14, 0.24)),
    # colonic mucosa: orange-pink, fine submucosal vessels
    "colon": Palette(base=(0.84, 0.50, 0.40), light=(0.90, 0.66, 0.52), dark=(0.70, 0.34, 0.30),
                     artery=(0.62, 0.16, 0.14), vein=(0.50, 0.20, 0.26)),
}


class SolidTexture:
    """Seeded value-noise texture. ``albedo(points (N, 3) mm) -> (N, 3) float32 in [0, 1]``."""

    def __init__(self, seed: int, palette: Palette, scale_mm: float = 1.0):
        rng = np.random.default_rng([int(seed), 0x7E47])
        perm = rng.permutation(_TABLE).astype(np.int32)
        self._perm = np.concatenate([perm, perm])  # doubled: index sums stay in range
        values = rng.uniform(-1.0, 1.0, _TABLE).astype(np.float32)
        self._perm_values = values[self._perm]  # value at hash h is values[perm[h]]
        self._offsets = rng.uniform(0.0, 256.0, (8, 3)).astype(np.float32)
        self._palette = {k: np.asarray(getattr(palette, k), np.float32) for k in
                         ("base", "light", "dark", "artery", "vein")}
        self._scale = float(scale_mm)

    # ------------------------------------------------------------------ noise primitives
    def noise(self, p: np.ndarray) -> np.ndarray:
        """Smooth value noise in about [-1, 1]. p: (N, 3) float32 in lattice units. Returns (N,)."""
        q = np.ascontiguousarray(p.T)  # (3, N): contiguous per-axis rows make the gathers fast
        pf = np.floor(q)
        f = q - pf
        w = f * f * (3.0 - 2.0 * f)
        i = pf.astype(np.int32)
        i &= _TABLE - 1
        perm, pv = self._perm, self._perm_values
        x0, y0, z0 = i[0], i[1], i[2]
        hx0, hx1 = perm.take(x0), perm.take(x0 + 1)
        h00, h10 = perm.take(hx0 + y0), perm.take(hx1 + y0)
        h01, h11 = perm.take(hx0 + y0 + 1), perm.take(hx1 + y0 + 1)
        wx, wy, wz = w[0], w[1], w[2]

        def lerp(a, b, t):
            return a + (b - a) * t

        def corner(h):  # values at z0 and z0 + 1, blended by wz
            hz = h + z0
            return lerp(pv.take(hz), pv.take(hz + 1), wz)

        return lerp(lerp(corner(h00), corner(h10), wx), lerp(corner(h01), corner(h11), wx), wy)

    def fbm(self, p: np.ndarray, octaves: int, offset_index: int) -> np.ndarray:
        """Fractal sum of ``octaves`` noise layers (gain 0.5, lacunarity 2.03), about [-1, 1]."""
        total = np.zeros(len(p), np.float32)
        amp, norm = 1.0, 0.0
        q = p + self._offsets[offset_index]
        for _ in range(octaves):
            total += amp * self.noise(q)
            norm += amp
            amp *= 0.5
            q = q * 2.03
        return total / norm

    # ------------------------------------------------------------------ the tissue
    def fields(self, points: np.ndarray) -> np.ndarray:
        """The smooth (>= 4 mm wavelength) noise fields the albedo is made of: (N, 3) float32.

        They vary slowly enough to be evaluated at mesh vertices and interpolated linearly to
        hit points (the renderer does that for speed); ``albedo_from_fields`` then applies the
        sharp, non-linear parts (vessel lines, fine grain) at the hit points themselves.
        """
        p = np.asarray(points, np.float32) / np.float32(self._scale)
        mottle = self.fbm(p * np.float32(1 / 9.0), 3, 0)
        warp = mottle[:, None] * np.float32(6.0)
        big = self.fbm((p + warp) * np.float32(1 / 14.0), 2, 1)
        small = self.noise((p - warp) * np.float32(1 / 4.0) + self._offsets[2])
        return np.stack([mottle, big, small], axis=1).astype(np.float32)

    def albedo_from_fields(self, fields: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Albedo from ``fields`` (N, 3) at surface ``points`` (N, 3) mm: (N, 3) float32 RGB in [0, 1]."""
        pal = self._palette
        m, big, small = fields[:, 0:1], fields[:, 1:2], fields[:, 2:3]
        # mottling: large soft patches, lighter and darker than the base colour
        col = pal["base"] + np.maximum(m, 0) * (2.0 * (pal["light"] - pal["base"])) \
            + np.maximum(-m, 0) * (2.0 * (pal["dark"] - pal["base"]))
        # vessels: zero crossings of the domain-warped noise fields are connected curvy lines
        big_w = np.clip(1.0 - np.abs(big) * np.float32(1 / 0.045), 0.0, 1.0)
        small_w = np.clip(1.0 - np.abs(small) * np.float32(1 / 0.06), 0.0, 1.0) * np.float32(0.7)
        col = col + big_w * (pal["artery"] - col)
        col = col + small_w * (pal["vein"] - col)
        # fine grain (0.7 mm), so that every small patch has photometric texture
        p = np.asarray(points, np.float32) / np.float32(self._scale)
        grain = self.noise(p * np.float32(1 / 0.7) + self._offsets[3])
        col = col * (1.0 + np.float32(0.06) * grain)[:, None]
        return np.clip(col, 0.0, 1.0).astype(np.float32)

    def albedo(self, points: np.ndarray) -> np.ndarray:
        """Albedo of surface points. points: (N, 3) mm. Returns (N, 3) float32 RGB in [0, 1]."""
        return self.albedo_from_fields(self.fields(points), points)
