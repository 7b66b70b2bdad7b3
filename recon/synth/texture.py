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
GRAIN_MM = 0.7  # lattice spacing of the fine grain
GRAIN_AMPLITUDE = 0.06  # relative brightness modulation of the grain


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

    def fields_with_gradients(self, points: np.ndarray, normals: np.ndarray | None = None,
                              h: float = 0.05) -> np.ndarray:
        """``fields`` plus the gradient magnitudes (per mm) of the two vessel fields: (N, 5) float32.

        Central differences with step ``h`` mm; with unit surface ``normals`` (N, 3) only the
        gradient along the surface counts. The renderer evaluates this once per mesh vertex; the
        gradients turn a pixel's footprint (mm) into a footprint in field units, which is what
        the vessel lines are anti-aliased with (``albedo_from_fields``).
        """
        p = np.asarray(points, np.float32)
        grad = np.zeros((len(p), 2, 3), np.float32)
        for axis in range(3):
            step = np.zeros(3, np.float32)
            step[axis] = h
            grad[:, :, axis] = (self.fields(p + step)[:, 1:3] - self.fields(p - step)[:, 1:3]) / np.float32(2 * h)
        if normals is not None:
            n = np.asarray(normals, np.float32)[:, None, :]
            grad -= (grad * n).sum(-1, keepdims=True) * n
        return np.concatenate([self.fields(p), np.linalg.norm(grad, axis=-1)], axis=1).astype(np.float32)

    def albedo_from_fields(self, fields: np.ndarray, points: np.ndarray,
                           footprint: np.ndarray | None = None) -> np.ndarray:
        """Albedo from ``fields`` (N, 3) at surface ``points`` (N, 3) mm: (N, 3) float32 RGB in [0, 1].

        With ``footprint`` (N,) mm, the size of the pixel on the surface, and ``fields`` from
        ``fields_with_gradients`` (N, 5), the sharp parts are pre-filtered with a Gaussian
        pixel filter of sigma = footprint / 2 (analytic anti-aliasing): a camera integrates over
        the pixel, and point-sampled sub-pixel vessels and grain alias into noise that does not
        move with the surface, which breaks the photometric correspondence that self-supervised
        training relies on. Without ``footprint`` the texture is point-sampled (the ideal image).
        """
        pal = self._palette
        m, big, small = fields[:, 0:1], fields[:, 1:2], fields[:, 2:3]
        # mottling: large soft patches, lighter and darker than the base colour
        col = pal["base"] + np.maximum(m, 0) * (2.0 * (pal["light"] - pal["base"])) \
            + np.maximum(-m, 0) * (2.0 * (pal["dark"] - pal["base"]))
        # vessels: zero crossings of the domain-warped noise fields are connected curvy lines with
        # a triangular profile of half-width w (field units); filtering widens the triangle
        # (variances add: w_eff^2 = w^2 + 6 sigma^2) and lowers its peak so its area is kept
        w_big, w_small = np.float32(0.045), np.float32(0.06)
        peak_big = peak_small = np.float32(1.0)
        sigma = None if footprint is None else np.float32(0.5) * np.asarray(footprint, np.float32)[:, None]  # mm
        if sigma is not None:
            we_big = np.sqrt(w_big**2 + 6 * (sigma * fields[:, 3:4]) ** 2)
            we_small = np.sqrt(w_small**2 + 6 * (sigma * fields[:, 4:5]) ** 2)
            peak_big, peak_small, w_big, w_small = w_big / we_big, w_small / we_small, we_big, we_small
        big_w = np.clip(1.0 - np.abs(big) / w_big, 0.0, 1.0) * peak_big
        small_w = np.clip(1.0 - np.abs(small) / w_small, 0.0, 1.0) * (np.float32(0.7) * peak_small)
        col = col + big_w * (pal["artery"] - col)
        col = col + small_w * (pal["vein"] - col)
        # fine grain (0.7 mm lattice), so that every small patch has photometric texture. A
        # Gaussian of sigma attenuates a wavelength lambda by exp(-2 pi^2 sigma^2 / lambda^2);
        # value noise's dominant wavelength is two lattice cells (independent lattice values)
        p = np.asarray(points, np.float32) / np.float32(self._scale)
        grain = self.noise(p * np.float32(1 / GRAIN_MM) + self._offsets[3])
        amp = np.float32(GRAIN_AMPLITUDE)
        if sigma is not None:
            s = sigma[:, 0] / np.float32(self._scale * 2 * GRAIN_MM)
            amp = amp * np.exp(np.float32(-2 * np.pi**2) * s * s)
        col = col * (1.0 + amp * grain)[:, None]
        return np.clip(col, 0.0, 1.0).astype(np.float32)

    def albedo(self, points: np.ndarray) -> np.ndarray:
        """Albedo of surface points. points: (N, 3) mm. Returns (N, 3) float32 RGB in [0, 1]."""
        return self.albedo_from_fields(self.fields(points), points)
