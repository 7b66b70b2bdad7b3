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
* ``wet``: as ``severe`` (falloff, Lambert, ambient, auto-exposure) with the specular of a thin
  water / mucus film instead of the broad dry lobe. Physics and numbers:

  - Reflectance: water's Fresnel reflectance at normal incidence is F0 = ((1.33 - 1) / 2.33)^2
    = 0.02. With the light at the camera, light comes back only from film facets that face the
    camera, i.e. at normal incidence, so the specular is F0 for every glint (the Fresnel rise
    towards grazing does not brighten retro-reflection); it does dim the diffuse light, which
    crosses the film in and out: a factor (1 - F(theta))^2, Schlick's F (``film_transmission``).
  - Lobe: a smooth film is a mirror, the glint is the reflected image of the light guide's exit
    (~1.5 mm, seen from ~70 mm: ~0.01 rad, ~0.007 rad in normal space), a Blinn-Phong exponent of
    WET_SHININESS = 20000; energy-normalised Blinn-Phong puts its peak at F0 (n + 8) / 8 = 50x the
    albedo, so glints saturate the sensor (the ``1 - exp`` tone curve and the 8-bit clip).
  - Relief: the film is not flat. ``relief_gradient``: a random field of 32 plane waves fixed in
    the mesh frame, wavelengths 5-20 mm, RMS slope 0.25 rad (film-thickness undulations and
    shallow mucosal folds under it), tilts the normal the lobe is evaluated on, so the
    highlight of each fold breaks into many small glints.
  - Pixel integration (Toksvig): a lobe that narrow cannot be point-sampled. The part of the
    relief a pixel's footprint does not resolve is filtered out and its slope variance, plus the
    spread of n' - v over the pixel (from the neighbouring pixels), widens the lobe with its
    energy kept (``film_lobe``), so a glint's brightness does not depend on where pixel centres fall.
  - Flow: the film is not fixed to the tissue; it drains and is moved by irrigation, here by
    ``film_drift`` = 1 mm per frame (25 mm/s at 25 fps) along the first camera's y axis. Why:
    a glint's position depends on the camera position only through r t / Z (r the curvature
    radius where it sits, t the camera's motion, Z the distance), and the glints of tissue-fixed
    relief (r of a few mm at Z ~ 70 mm) and of this scene's folds stayed pinned to the texture:
    the data term's optimum moved by < 0.02 mm with them (see data/README.md); a film that flows
    moves them independently of the tissue, which is what misleads correspondence.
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
    # wet film (all 0 = off, the other presets): the specular lobe is evaluated on the normal of
    # a fine relief fixed to the tissue (RMS slope ``relief_slope`` rad, wavelengths
    # ``relief_mm`` / RELIEF_OCTAVE_SPAN to ``relief_mm``), and the diffuse light crosses the film twice,
    # scaled by (1 - F)^2 with Schlick's Fresnel F of reflectance ``film_f0`` at normal incidence
    relief_slope: float = 0.0
    relief_mm: float = 1.0
    film_f0: float = 0.0
    film_drift: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mm per frame the film flows over the tissue


WET_F0 = 0.02  # reflectance of water / mucus (refractive index ~1.33-1.34) at normal incidence
WET_SHININESS = 20000.0  # mirror-like film: the lobe is the light guide's exit (~1.5 mm) seen from ~70 mm
LIGHTINGS = {
    "constant": Lighting(falloff=False, specular=0.0, shininess=1.0, ambient=0.0, auto_exposure=False),
    "endoscope": Lighting(falloff=True, specular=0.3, shininess=40.0, ambient=0.0, auto_exposure=False),
    "severe": Lighting(falloff=True, specular=0.8, shininess=12.0, ambient=0.35, auto_exposure=True),
    # as severe, but the specular is a water film's mirror lobe (see the module doc for the numbers)
    "wet": Lighting(falloff=True, specular=WET_F0 * (WET_SHININESS + 8) / 8, shininess=WET_SHININESS, ambient=0.35,
                    auto_exposure=True, relief_slope=0.25, relief_mm=20.0, film_f0=WET_F0,
                    film_drift=(0.0, 1.0, 0.0)),
}
CONSTANT_GAIN = 0.92  # image = gain * albedo under ``constant``
TARGET_LEVEL = 0.36  # the exposure maps the median radiance of a frame to this grey level
AE_RATE = 0.5  # fraction of the log-exposure error the auto-exposure corrects per frame
AE_JITTER = 0.07  # std of the per-frame log-exposure jitter under ``severe``
# Endoscope optics and demosaicing are not pixel-sharp; a point-sampled image with no blur also
# makes the photometric loss a narrow, many-minima function of motion (see optical_blur).
PSF_SIGMA_PX = 0.7
RELIEF_WAVES = 32  # plane waves summed into the wet film's relief (an isotropic random field)
RELIEF_OCTAVE_SPAN = 4.0  # the relief's wavelengths span relief_mm / 4 to relief_mm (log-uniform)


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
    # (H*W, 3) the interpolated smooth-shading normal (not unit length) and the unit world ray
    normal: np.ndarray | None = None
    ray: np.ndarray | None = None


class Renderer:
    """Renders views of one mesh with pinhole intrinsics K at ``width x height``."""

    def __init__(self, mesh: Mesh, texture: SolidTexture, K: np.ndarray, width: int, height: int,
                 relief_seed: int = 0):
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
        # the wet film's relief (used only by lightings with relief_slope > 0): plane waves with
        # random 3D directions, phases and log-uniform wavelengths, fixed in the mesh frame
        rng = np.random.default_rng([int(relief_seed), 0xF11])
        dirs = rng.standard_normal((RELIEF_WAVES, 3))
        self.relief_dirs = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).astype(np.float32)
        self.relief_phase = rng.uniform(0.0, 2 * np.pi, RELIEF_WAVES).astype(np.float32)
        self.relief_octave = rng.uniform(0.0, 1.0, RELIEF_WAVES).astype(np.float32)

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
                   world=world, cos_in=cos, dist=t, fields=attr[:, 3:], normal=n, ray=d_world)

    def footprint(self, hit: Hit) -> np.ndarray:
        """Size (mm) of each pixel on the surface, (H*W,) float32: the distance times the pixel's
        angular size, stretched by 1/sqrt(cos) for slanted surfaces (the geometric mean of the
        footprint's two axes, which are 1 and 1/cos pixel sizes)."""
        return hit.dist * self._pixel_angle / np.sqrt(np.maximum(hit.cos_in, np.float32(0.1)))

    def relief_gradient(self, world: np.ndarray, lighting: Lighting, sigma_mm: np.ndarray | None = None,
                        frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Gradient (N, 3) float32 of the wet film's relief height h (mm) at mesh-frame points
        ``world`` (N, 3), and the slope variance (N,) the pixel filter removed from it.

        h = sum_j a_j cos(k_j . p + phi_j) over RELIEF_WAVES plane waves with |k_j| = 2 pi / lambda_j,
        lambda_j = relief_mm * RELIEF_OCTAVE_SPAN^-u_j and a_j |k_j| = relief_slope sqrt(3 / RELIEF_WAVES),
        so that the RMS of the gradient's component along a surface (2/3 of a random 3D direction's,
        in the mean) is relief_slope. With ``sigma_mm`` (N,), the pixel's Gaussian filter on the
        surface, wave j is attenuated by att_j = exp(-(|k_j| sigma)^2 / 2) (what a pixel resolves of
        it) and the slope variance it loses, relief_slope^2 / J * (1 - att_j^2), is returned: it
        widens the lobe instead (``film_lobe``). Without it the relief is point-sampled (0 removed).
        """
        wavelength = np.float32(lighting.relief_mm) * np.float32(RELIEF_OCTAVE_SPAN) ** -self.relief_octave
        k_norm = np.float32(2 * np.pi) / wavelength  # (J,) rad / mm
        k = self.relief_dirs * k_norm[:, None]
        J = len(self.relief_dirs)  # RELIEF_WAVES
        amp_k = np.float32(lighting.relief_slope * np.sqrt(3.0 / J))  # a_j |k_j|, rad
        x = world.astype(np.float32, copy=False)
        if frame and any(lighting.film_drift):  # the film has flowed by frame * film_drift since frame 0
            x = x - np.float32(frame) * np.asarray(lighting.film_drift, np.float32)
        phase = x[:, 0:1] * k[:, 0] + x[:, 1:2] * k[:, 1] + x[:, 2:3] * k[:, 2] + self.relief_phase  # (N, J)
        w = np.sin(phase) * -amp_k  # grad h = -sum_j a_j |k_j| sin(.) k_j / |k_j|
        removed = np.zeros(len(x), np.float32)
        if sigma_mm is not None:
            ks = np.asarray(sigma_mm, np.float32)[:, None] * k_norm
            att = np.exp(np.float32(-0.5) * ks * ks)
            w = w * att
            removed = np.float32(lighting.relief_slope**2 / J) * (np.float32(1) - att * att).sum(axis=1)
        grad = w[:, 0:1] * self.relief_dirs[0]
        for j in range(1, J):  # (N, J) x (J, 3) without BLAS (see rows_times)
            grad += w[:, j:j + 1] * self.relief_dirs[j]
        return grad, removed

    def film_specular(self, hit: Hit, lighting: Lighting, frame: int = 0) -> np.ndarray:
        """Specular strength (H*W,) float32 of the wet film (before the falloff).

        The film's normal is the tissue's smooth normal n (turned towards the camera) tilted by the
        relief as a pixel resolves it, n' = unit(n - grad_t h) (grad_t: along the surface). With the
        light at the camera the half vector is the view direction v, so the lobe is Blinn-Phong's
        (n'.v)^shininess, widened by what the pixel does not resolve (``film_lobe``): the relief's
        filtered-out slopes and the spread of n' - v over the pixel (its change to the next pixels,
        a box of one pixel: variance |d|^2 / 12 per axis).
        """
        H, W = self.height, self.width
        n = hit.normal / np.maximum(np.sqrt((hit.normal * hit.normal).sum(axis=1, keepdims=True)),
                                    np.float32(1e-12))
        view = -hit.ray
        n = n * np.where((n * view).sum(axis=1, keepdims=True) < 0, np.float32(-1), np.float32(1))
        variance = np.zeros(H * W, np.float32)
        if lighting.relief_slope > 0:
            g, removed = self.relief_gradient(hit.world, lighting, np.float32(0.5) * self.footprint(hit), frame)
            g = g - (g * n).sum(axis=1, keepdims=True) * n  # along the surface
            n = n - g
            n = n / np.sqrt((n * n).sum(axis=1, keepdims=True))
            variance += np.float32(0.5) * removed  # per axis of the normal's two tilt angles
        cos = np.clip((n * view).sum(axis=1), 0.0, 1.0)
        dev = np.where(hit.valid.reshape(-1, 1), n - view, np.float32(0)).reshape(H, W, 3)
        du = np.empty_like(dev)
        dv = np.empty_like(dev)
        du[:, 1:-1] = (dev[:, 2:] - dev[:, :-2]) * np.float32(0.5)
        du[:, 0], du[:, -1] = dev[:, 1] - dev[:, 0], dev[:, -1] - dev[:, -2]
        dv[1:-1] = (dev[2:] - dev[:-2]) * np.float32(0.5)
        dv[0], dv[-1] = dev[1] - dev[0], dev[-1] - dev[-2]
        variance += ((du * du).sum(axis=2) + (dv * dv).sum(axis=2)).reshape(-1) * np.float32(1 / 24)
        return film_lobe(cos, lighting.shininess, lighting.specular, variance)

    def _direct_light(self, hit: Hit, lighting: Lighting, ref_distance: float, frame: int = 0):
        """Per pixel (H*W,) float32 factors of the light at the camera: clipped incidence cosine
        (times the film's Fresnel transmission, in and out, when the lighting has a film), falloff
        (inverse square x vignetting) and the Blinn-Phong specular strength (on the film's relief
        normal when it has one)."""
        cos = np.clip(hit.cos_in, 0.0, 1.0)
        fall = (np.float32(ref_distance) / hit.dist) ** 2 * self.vignetting
        if lighting.film_f0 > 0:
            spec = self.film_specular(hit, lighting, frame)
            cos = cos * film_transmission(cos, lighting.film_f0)
        else:
            spec = np.float32(lighting.specular) * cos ** np.float32(lighting.shininess)
        return cos, fall, spec

    def specular_radiance(self, hit: Hit, lighting: Lighting, ref_distance: float, frame: int = 0) -> np.ndarray:
        """The direct specular part of ``radiance``: (H, W) float32, the same for every channel;
        0 where no hit and under lighting without falloff (for the GT brightness-change parts)."""
        H, W = self.height, self.width
        if not lighting.falloff:
            return np.zeros((H, W), np.float32)
        _, fall, spec = self._direct_light(hit, lighting, ref_distance, frame)
        return np.where(hit.valid.reshape(-1), fall * spec, np.float32(0)).reshape(H, W)

    def radiance(self, hit: Hit, lighting: Lighting, ref_distance: float, frame: int = 0) -> np.ndarray:
        """Linear radiance (H, W, 3) float32 of a cast frame (0 where no hit)."""
        H, W = self.height, self.width
        albedo = self.texture.albedo_from_fields(hit.fields, hit.world, self.footprint(hit))
        valid = hit.valid.reshape(-1, 1)
        if not lighting.falloff:
            return np.where(valid, albedo, np.float32(0)).reshape(H, W, 3)
        cos, fall, spec = self._direct_light(hit, lighting, ref_distance, frame)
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


def film_lobe(cos: np.ndarray, shininess: float, specular: float, variance: np.ndarray) -> np.ndarray:
    """Blinn-Phong lobe ``specular * cos^shininess`` widened by a normal ``variance`` (rad^2 per
    tilt axis) within the pixel, keeping its energy (Toksvig's filtering): cos^n is about
    exp(-n theta^2 / 2), a variance 1/n per axis, so n_eff = 1 / (1/n + variance) and the peak
    scales by (n_eff + 8) / (n + 8), the normalisation of an energy-conserving Blinn-Phong lobe.
    variance 0 gives the plain lobe. All (N,) float32."""
    n = np.float32(shininess)
    n_eff = np.float32(1) / (np.float32(1) / n + variance)
    return np.float32(specular) * (n_eff + np.float32(8)) / (n + np.float32(8)) * cos ** n_eff


def film_transmission(cos: np.ndarray, f0: float) -> np.ndarray:
    """(1 - F)^2: the fraction of light that enters a water film at incidence cosine ``cos`` and
    leaves it again towards the co-located camera, F = Schlick's f0 + (1 - f0)(1 - cos)^5."""
    f = np.float32(f0) + np.float32(1 - f0) * (np.float32(1) - cos) ** 5
    return (np.float32(1) - f) ** 2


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
