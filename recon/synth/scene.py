"""Scene geometry built with numpy, in millimetres: triangle meshes that ARE the surface.

The ground truth is the ray cast of exactly these triangles, so the mesh resolution only
matters for how smooth the tissue looks (shading uses interpolated vertex normals), never for
the accuracy of the ground truth.

* ``abdomen``: a bowl-shaped height field ``z = h(x, y)`` (camera looking along +z) with
  bowel-loop-like folds and bumps, seen from about 40-110 mm.
* ``colon``: a gently curving tube with haustral folds (interrupted at the three taeniae),
  capped at both ends, traversed from inside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.geometry import vertex_normals_np
from recon.synth.texture import SolidTexture, PALETTES


@dataclass
class Mesh:
    """Triangle mesh. vertices: (V, 3) float64 mm; faces: (F, 3) int64 vertex indices."""

    vertices: np.ndarray
    faces: np.ndarray


def grid_faces(rows: int, cols: int, wrap_cols: bool = False) -> np.ndarray:
    """Two triangles per cell of a ``rows x cols`` vertex grid (row-major). Returns (F, 3)."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    right = np.roll(idx, -1, axis=1) if wrap_cols else idx[:, 1:]
    left = idx if wrap_cols else idx[:, :-1]
    a, b = left[:-1].ravel(), right[:-1].ravel()
    c, d = left[1:].ravel(), right[1:].ravel()
    return np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int64)


def vertex_normals(mesh: Mesh) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float64 (orientation follows the faces;
    ``recon.geometry.vertex_normals_np``)."""
    return vertex_normals_np(mesh.vertices, mesh.faces)


def _noise2d(tex: SolidTexture, x: np.ndarray, y: np.ndarray, scale: float, octaves: int, k: int) -> np.ndarray:
    p = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3).astype(np.float32) / np.float32(scale)
    return tex.fbm(p, octaves, k).reshape(x.shape).astype(np.float64)


# --------------------------------------------------------------------------- abdomen
ABDOMEN_HALF_EXTENT = 170.0  # mm
ABDOMEN_SPACING = 0.85  # mm between grid vertices
ABDOMEN_BASE_DEPTH = 95.0  # mm from the plane z = 0 to the bottom of the bowl


def abdomen_mesh(seed: int) -> Mesh:
    """Bowl-shaped tissue height field with folds; the surface faces -z (towards cameras at z ~ 0-40)."""
    rng = np.random.default_rng([int(seed), 0xAB])
    shape_tex = SolidTexture(int(seed) + 1000, PALETTES["abdomen"])
    n = int(round(2 * ABDOMEN_HALF_EXTENT / ABDOMEN_SPACING)) + 1
    xs = np.linspace(-ABDOMEN_HALF_EXTENT, ABDOMEN_HALF_EXTENT, n)
    X, Y = np.meshgrid(xs, xs)
    # the bowl walls rise towards the camera so that oblique rays still hit tissue
    Z = ABDOMEN_BASE_DEPTH - 0.0024 * (X**2 + Y**2)
    # bowel-loop-like folds: ridges along wobbly lines, bulging towards the camera
    for _ in range(5):
        ang = rng.uniform(0, np.pi)
        off = rng.uniform(-70, 70)
        amp, width = rng.uniform(7, 14), rng.uniform(6, 11)
        wob_a, wob_l, wob_p = rng.uniform(5, 15), rng.uniform(60, 140), rng.uniform(0, 2 * np.pi)
        along = X * np.cos(ang) + Y * np.sin(ang)
        across = -X * np.sin(ang) + Y * np.cos(ang) - off - wob_a * np.sin(2 * np.pi * along / wob_l + wob_p)
        Z -= amp * np.exp(-0.5 * (across / width) ** 2)
    # broad undulation and small bumps
    Z -= 6.0 * _noise2d(shape_tex, X, Y, 28.0, 3, 4)
    Z -= 0.8 * _noise2d(shape_tex, X, Y, 5.0, 2, 5)
    vertices = np.stack([X, Y, Z], -1).reshape(-1, 3)
    # winding chosen so that face normals point towards -z (the cameras)
    faces = grid_faces(n, n)[:, [0, 2, 1]]
    return Mesh(vertices, faces)


# --------------------------------------------------------------------------- colon
COLON_RING_SPACING = 0.5  # mm along the axis
COLON_SEGMENTS = 128  # vertices around the circumference


@dataclass
class Centreline:
    """Dense samples of a smooth space curve: points (M, 3), arc length s (M,), unit tangents (M, 3)."""

    points: np.ndarray
    s: np.ndarray
    tangents: np.ndarray

    def at(self, s: np.ndarray) -> np.ndarray:
        """Points at arc lengths ``s`` (linear interpolation of the dense samples). (..., 3)."""
        return np.stack([np.interp(s, self.s, self.points[:, k]) for k in range(3)], -1)


def colon_centreline(seed: int, length: float) -> Centreline:
    """A gently bending curve starting at the origin heading +z; curvature radius >= ~90 mm."""
    rng = np.random.default_rng([int(seed), 0xC0])
    z = np.arange(0.0, length + COLON_RING_SPACING, COLON_RING_SPACING / 4)
    ax, ay = rng.uniform(6, 9, 2)
    lx, ly = rng.uniform(200, 260, 2)
    px, py = rng.uniform(0, 2 * np.pi, 2)
    # subtract the start value so the curve passes through the origin
    x = ax * (np.sin(2 * np.pi * z / lx + px) - np.sin(px))
    y = ay * (np.sin(2 * np.pi * z / ly + py) - np.sin(py))
    pts = np.stack([x, y, z], -1)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    tan = np.gradient(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    return Centreline(pts, s, tan)


def ring_frames(tangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to each tangent (no twist for gentle curves)."""
    ref = np.array([1.0, 0.0, 0.0])
    n1 = ref - (tangents @ ref)[:, None] * tangents
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tangents, n1)
    return n1, n2


def colon_mesh(seed: int, centreline: Centreline, radius: float) -> Mesh:
    """Tube around ``centreline`` with haustral folds, closed by caps at both ends."""
    rng = np.random.default_rng([int(seed), 0xC1])
    shape_tex = SolidTexture(int(seed) + 2000, PALETTES["colon"])
    s_rings = np.arange(0.0, centreline.s[-1], COLON_RING_SPACING)
    centre = centreline.at(s_rings)
    tang = np.stack([np.interp(s_rings, centreline.s, centreline.tangents[:, k]) for k in range(3)], -1)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    n1, n2 = ring_frames(tang)
    theta = np.linspace(0.0, 2 * np.pi, COLON_SEGMENTS, endpoint=False)
    S, TH = np.meshgrid(s_rings, theta, indexing="ij")
    # haustral folds: periodic ridges, interrupted where the three taeniae run
    period = rng.uniform(24.0, 32.0)
    taenia0 = rng.uniform(0, 2 * np.pi)
    dist_taenia = np.abs(((TH - taenia0) * 3 / (2 * np.pi) + 0.5) % 1.0 - 0.5) * (2 * np.pi / 3)
    depth = 0.30 * (1.0 - 0.75 * np.exp(-0.5 * (dist_taenia / 0.22) ** 2))
    phase = 3.0 * np.sin(3 * (TH - taenia0) + 0.5)  # semilunar: folds bend between the taeniae
    fold = ((1.0 + np.cos(2 * np.pi * (S + phase) / period)) / 2.0) ** 8
    r = radius * (1.0 - depth * fold)
    # slow swelling and small mucosal bumps, evaluated on the unit cylinder (seamless in theta)
    cyl = np.stack([np.cos(TH) * radius, np.sin(TH) * radius, S], -1).reshape(-1, 3).astype(np.float32)
    r *= 1.0 + 0.08 * shape_tex.fbm(cyl / np.float32(35.0), 2, 4).reshape(S.shape)
    r += 0.35 * shape_tex.fbm(cyl / np.float32(4.0), 2, 5).reshape(S.shape)
    wall = centre[:, None, :] + r[..., None] * (np.cos(TH)[..., None] * n1[:, None, :]
                                                + np.sin(TH)[..., None] * n2[:, None, :])
    rows = len(s_rings)
    vertices = [wall.reshape(-1, 3), centre[:1], centre[-1:]]
    faces = [grid_faces(rows, COLON_SEGMENTS, wrap_cols=True)]
    first, last = rows * COLON_SEGMENTS, rows * COLON_SEGMENTS + 1
    ring0 = np.arange(COLON_SEGMENTS)
    ringN = (rows - 1) * COLON_SEGMENTS + ring0
    faces.append(np.stack([np.full_like(ring0, first), np.roll(ring0, -1), ring0], 1))
    faces.append(np.stack([np.full_like(ring0, last), ringN, np.roll(ringN, -1)], 1))
    return Mesh(np.concatenate(vertices), np.concatenate(faces).astype(np.int64))
