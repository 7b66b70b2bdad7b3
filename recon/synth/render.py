"""Ray-cast rendering with Open3D: exact depth / camera-frame points, and tissue shading.

Depth is the Z coordinate in the camera frame of the first hit of each pixel's ray:
``Z = t_hit * d_z`` for the pixel's unit-norm camera-frame ray ``d = K^-1 [u, v, 1] / |.|``
(``t_hit`` is the distance along the unit ray), exact up to float32 rounding (~1e-5 mm).

The texture is anti-aliased for each pixel's footprint on the surface (a camera integrates
over the pixel; see ``SolidTexture.albedo_from_fields``) and the radiance blurred by the lens's
point-spread function (``optical_blur``) before the sensor.

Lighting models (all then get sensor noise and 8-bit quantisation):

* ``constant``: the image is the albedo (times a fixed gain): brightness constancy is exact.
* ``endoscope``: a point light at the camera centre: inverse-square falloff, Lambert plus
  Blinn-Phong specular highlights (the half vector is the view direction since light and
  camera coincide), cos^4 vignetting, a fixed exposure and a ``1 - exp(-x)`` tone curve.
* ``severe``: as ``endoscope`` with stronger, broader speculars, a low-frequency
  interreflection-like ambient term tinted by the tissue, and an auto-exposure that reacts to
  the previous frame with lag and jitters from frame to frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.geometry import backproject_np

from recon.synth.scene import Mesh, vertex_normals
from recon.synth.texture import SolidTexture


@dataclass(frozen=True)
class Lighting:
    """Parameters of one lighting mode (radiance is linear; ``exposure`` maps it to [0, 1))."""

    falloff: bool  # point light at the camera with inverse-square falloff and vignetting
    specular: float  # Blinn-Phong strength relative to the albedo
    shininess: float  # Blinn-Phong exponent
    ambient: float  # strength of the interreflection-like term
    auto_exposure: bool  # per-frame exposure changes
    noise_shot: float = 3e-5  # variance per unit of signal (photon noise)
    noise_read: float = 1.2e-3  # standard deviation of the signal-independent noise


LIGHTINGS = {
    "constant": Lighting(falloff=False, specular=0.0, shininess=1.0, ambient=0.0, auto_exposure=False),
    "endoscope": Lighting(falloff=True, specular=0.3, shininess=40.0, ambient=0.0, auto_exposure=False),
    "severe": Lighting(falloff=True, specular=0.8, shininess=12.0, ambient=0.35, auto_exposure=True),
}
CONSTANT_GAIN = 0.92  # image = gain * albedo under ``constant``
TARGET_LEVEL = 0.36  # the exposure maps the median radiance of a frame to this grey level
AE_RATE = 0.5  # fraction of the log-exposure error the auto-exposure corrects per frame
AE_JITTER = 0.07  # std of the per-frame log-exposure jitter under ``severe``
# Endoscope optics and demosaicing are not pixel-sharp; a point-sampled image with no blur also
# makes the photometric loss a narrow, many-minima function of motion (see optical_blur).
PSF_SIGMA_PX = 0.7


def rows_times(x: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``x @ M`` for x (N, 3) and M (3, 3) without BLAS (whose threads stall on tiny inner
    dimensions when the cores are busy)."""
    return x[:, 0:1] * M[0] + x[:, 1:2] * M[1] + x[:, 2:3] * M[2]


@dataclass
class Hit:
    """One frame's ray cast. depth: (H, W) float32 mm, 0 = no hit; points: (H, W, 3) float32 mm
    in the camera frame (0 where no hit); valid: (H, W) bool."""

    depth: np.ndarray
    points: np.ndarray
    valid: np.ndarray
    # per pixel (H*W, ...; meaningless where not valid): world hit points, cosine of the
    # incidence angle (smooth-shading normal), distance to the light, texture fields
    world: np.ndarray
    cos_in: np.ndarray
    dist: np.ndarray
    fields: np.ndarray


class Renderer:
    """Renders views of one mesh with pinhole intrinsics K at ``width x height``."""

    def __init__(self, mesh: Mesh, texture: SolidTexture, K: np.ndarray, width: int, height: int):
        import open3d as o3d

        self._o3c = o3d.core
        self.width, self.height = int(width), int(height)
        self.K = np.asarray(K, np.float64)
        v32 = np.ascontiguousarray(mesh.vertices, np.float32)
        self.faces32 = np.ascontiguousarray(mesh.faces, np.int32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(v32), o3d.core.Tensor(self.faces32.astype(np.uint32)))
        self.texture = texture
        # per-vertex attributes interpolated at the hits: smooth-shading normal + texture fields
        normals = vertex_normals(mesh).astype(np.float32)
        self.vertex_attr = np.concatenate([normals, texture.fields_with_gradients(v32, normals)], axis=1)
        # footprint of a pixel at unit distance along its ray (mm per mm), for anti-aliasing
        self._pixel_angle = np.float32(1.0 / np.sqrt(self.K[0, 0] * self.K[1, 1]))
        # camera-frame rays through pixel centres: the project's back-projection at unit depth
        d = backproject_np(np.ones((self.height, self.width)), self.K).reshape(-1, 3)
        self.dirs_cam32 = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)  # (HW, 3) unit
        # vignetting of the light guide + lens, cos^4 of the off-axis angle
        self.vignetting = self.dirs_cam32[:, 2] ** 4

    def cast(self, T_world_cam: np.ndarray) -> Hit:
        """Ray-cast the view from ``T_world_cam`` (4, 4) camera-to-world, mm."""
        H, W = self.height, self.width
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
        d_world = rows_times(self.dirs_cam32, R.T.astype(np.float32))
        rays = np.empty((H * W, 6), np.float32)
        rays[:, :3] = c.astype(np.float32)
        rays[:, 3:] = d_world
        ans = self.scene.cast_rays(self._o3c.Tensor(rays))
        t = ans["t_hit"].numpy()
        valid = np.isfinite(t)
        all_valid = bool(valid.all())
        if not all_valid:  # misses: compute with harmless stand-ins, zero them at the end
            t = np.where(valid, t, np.float32(1.0))
        prim = ans["primitive_ids"].numpy().astype(np.int32)
        if not all_valid:
            prim[~valid] = 0
        uv = ans["primitive_uvs"].numpy()
        # camera-frame hit point: the camera-frame unit ray times the hit distance (float32)
        points = t[:, None] * self.dirs_cam32
        world = rays[:, :3] + t[:, None] * d_world
        corner_ids = np.take(self.faces32, prim, axis=0)
        a0, a1, a2 = (np.take(self.vertex_attr, corner_ids[:, k], axis=0) for k in range(3))
        attr = a0 + uv[:, 0:1] * (a1 - a0) + uv[:, 1:2] * (a2 - a0)
        n = attr[:, :3]
        cos = -(n[:, 0] * d_world[:, 0] + n[:, 1] * d_world[:, 1] + n[:, 2] * d_world[:, 2])
        cos = np.abs(cos) / np.maximum(np.sqrt((n * n).sum(axis=1)), np.float32(1e-12))  # two-sided tissue
        if not all_valid:
            points[~valid] = 0.0
        return Hit(depth=points[:, 2].reshape(H, W).copy(), points=points.reshape(H, W, 3), valid=valid.reshape(H, W),
                   world=world, cos_in=cos, dist=t, fields=attr[:, 3:])

    def footprint(self, hit: Hit) -> np.ndarray:
        """Size (mm) of each pixel on the surface, (H*W,) float32: the distance times the pixel's
        angular size, stretched by 1/sqrt(cos) for slanted surfaces (the geometric mean of the
        footprint's two axes, which are 1 and 1/cos pixel sizes)."""
        return hit.dist * self._pixel_angle / np.sqrt(np.maximum(hit.cos_in, np.float32(0.1)))

    def _direct_light(self, hit: Hit, lighting: Lighting, ref_distance: float):
        """Per pixel (H*W,) float32 factors of the light at the camera: clipped incidence cosine,
        falloff (inverse square x vignetting) and the Blinn-Phong specular strength."""
        cos = np.clip(hit.cos_in, 0.0, 1.0)
        fall = (np.float32(ref_distance) / hit.dist) ** 2 * self.vignetting
        spec = np.float32(lighting.specular) * cos ** np.float32(lighting.shininess)
        return cos, fall, spec

    def specular_radiance(self, hit: Hit, lighting: Lighting, ref_distance: float) -> np.ndarray:
        """The direct specular part of ``radiance``: (H, W) float32, the same for every channel;
        0 where no hit and under lighting without falloff (for the GT brightness-change parts)."""
        H, W = self.height, self.width
        if not lighting.falloff:
            return np.zeros((H, W), np.float32)
        _, fall, spec = self._direct_light(hit, lighting, ref_distance)
        return np.where(hit.valid.reshape(-1), fall * spec, np.float32(0)).reshape(H, W)

    def radiance(self, hit: Hit, lighting: Lighting, ref_distance: float) -> np.ndarray:
        """Linear radiance (H, W, 3) float32 of a cast frame (0 where no hit)."""
        H, W = self.height, self.width
        albedo = self.texture.albedo_from_fields(hit.fields, hit.world, self.footprint(hit))
        valid = hit.valid.reshape(-1, 1)
        if not lighting.falloff:
            return np.where(valid, albedo, np.float32(0)).reshape(H, W, 3)
        cos, fall, spec = self._direct_light(hit, lighting, ref_distance)
        out = fall[:, None] * (albedo * cos[:, None] + spec[:, None])
        out = np.where(valid, out, np.float32(0)).reshape(H, W, 3)
        if lighting.ambient > 0:
            import cv2

            # interreflection-like: low-pass of the directly lit image, re-reflected by the tissue
            lum = out.mean(axis=2)
            small = cv2.resize(lum, (max(W // 16, 2), max(H // 16, 2)), interpolation=cv2.INTER_AREA)
            small = cv2.GaussianBlur(small, (0, 0), 1.0)
            low = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR).reshape(-1, 1)
            amb = np.float32(lighting.ambient) * albedo * low
            out = out + np.where(valid, amb, np.float32(0)).reshape(H, W, 3)
        return out


def optical_blur(radiance: np.ndarray, sigma_px: float = PSF_SIGMA_PX) -> np.ndarray:
    """The lens's point-spread function: a Gaussian blur of the linear radiance (H, W, 3) float32,
    sigma in pixels (replicated borders)."""
    import cv2

    if sigma_px <= 0:
        return radiance
    return cv2.GaussianBlur(radiance, (0, 0), float(sigma_px), borderType=cv2.BORDER_REPLICATE)


def median_level(radiance: np.ndarray, valid: np.ndarray) -> float:
    """Median over valid pixels of the channel-mean radiance (> 0)."""
    vals = radiance[::4, ::4][valid[::4, ::4]].mean(axis=1)  # a subsample is plenty for exposure
    return float(max(np.median(vals), 1e-6)) if vals.size else 1.0


def exposure_for(level: float) -> float:
    """Exposure that maps radiance ``level`` to ``TARGET_LEVEL`` under ``1 - exp(-e x)``."""
    return float(-np.log(1.0 - TARGET_LEVEL) / level)


def tone_map(radiance: np.ndarray, exposure: float | None) -> np.ndarray:
    """Radiance -> [0, 1): ``1 - exp(-exposure x)``; ``None`` means the constant-lighting gain."""
    if exposure is None:
        return radiance * np.float32(CONSTANT_GAIN)
    return -np.expm1(-np.float32(exposure) * radiance)


def sensor(image: np.ndarray, lighting: Lighting, rng: np.random.Generator, valid: np.ndarray) -> np.ndarray:
    """Shot + read noise and 8-bit quantisation. image: (H, W, 3) in [0, 1]. Returns uint8 RGB."""
    sigma = np.sqrt(np.float32(lighting.noise_shot) * np.clip(image, 0, 1) + np.float32(lighting.noise_read) ** 2)
    noisy = image + sigma * rng.standard_normal(image.shape, dtype=np.float32)
    noisy[~valid] = 0.0
    return np.clip(np.rint(noisy * 255.0), 0, 255).astype(np.uint8)
