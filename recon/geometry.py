"""Camera geometry: one implementation of each formula.

Conventions (used everywhere in recon):

* OpenCV camera axes: x right, y down, z forward. Conversions to other viewers' axes happen
  only at the edges (Open3D, rerun), in named functions there.
* Pixel coordinates ``(u, v)`` are column/row indices of pixel centres: pixel ``(0, 0)``
  is at ``u = v = 0``. Warping uses ``grid_sample(..., align_corners=True)`` with the
  normalisation ``2 u / (W - 1) - 1``, which is exact for that convention (``ALIGN_CORNERS``).
* Intrinsics rescale multiplicatively (``fx' = fx * W'/W``, ``cx' = cx * W'/W``), the
  convention of the normalised SCARED intrinsics (``fx = 0.82 W, cx = 0.5 W``) that released
  checkpoints were trained with.
* Transforms are 4x4 and named by what they map: ``T_world_cam`` maps camera points into the
  world (camera-to-world); ``T_src_tgt`` maps target-camera points into the source camera.
* Poses from PoseNet follow Monodepth2: ``M = T @ R`` (rotate, then translate); with
  ``invert=True`` the inverse ``[R^T | -R^T t]``.

The functions are batched torch. The ``*_np`` helpers at the bottom are thin numpy adapters
over the same torch code (float64), for the reconstruction and evaluation pipelines.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

ALIGN_CORNERS = True
MIN_DEPTH = 0.1  # DepthNet's depth range (network units): disp_to_depth
MAX_DEPTH = 150.0
DEPTH_CAP_MM = 150.0  # the evaluation's GT cap on SCARED / Hamlyn (FACTS), also fusion's default depth limit


# --------------------------------------------------------------------------- intrinsics
def median_depth_ratio(depth: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """(B,) median(depth) / median(reference) over each sample's pixels where reference > 0.

    depth, reference: (B, 1, H, W) in any units (reference 0 = unknown). The factor that takes the
    reference's units into ``depth``'s (1.0 for a sample with no known pixel); differentiable in
    ``depth`` (through the median element).
    """
    out = []
    for d, r in zip(depth.float(), reference.to(depth.device).float()):
        valid = r > 0
        out.append(d[valid].median() / r[valid].median() if bool(valid.any()) else d.new_tensor(1.0))
    return torch.stack(out)


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Rescale intrinsics for an image resized by ``(sx, sy)``.

    K: (..., 3, 3) or (..., 4, 4). Returns a new tensor of the same shape.
    """
    K = K.clone()
    K[..., 0, :3] = K[..., 0, :3] * sx
    K[..., 1, :3] = K[..., 1, :3] * sy
    return K


def intrinsics_pyramid(K: torch.Tensor, num_scales: int = 4) -> list[torch.Tensor]:
    """Intrinsics at scales ``0..num_scales-1`` (scale s = resolution / 2^s).

    K: (..., 3, 3) at full resolution. Returns a list of tensors of the same shape.
    """
    return [scale_intrinsics(K, 1.0 / 2**s, 1.0 / 2**s) for s in range(num_scales)]


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel coordinates ``[u, v, 1]``: (3, H, W)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=0)


# --------------------------------------------------------------------------- projection
def backproject(depth: torch.Tensor, K: torch.Tensor, grid: torch.Tensor | None = None) -> torch.Tensor:
    """Lift a depth map to camera-frame points.

    depth: (B, 1, H, W), any length unit. K: (B, 3, 3) (or (B, 4, 4)) at that resolution.
    grid: optional cached ``pixel_grid(H, W)``. Returns points (B, 3, H, W), same unit.
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B,1,H,W), got {tuple(depth.shape)}")
    B, _, H, W = depth.shape
    if grid is None:
        grid = pixel_grid(H, W, depth.device, depth.dtype)
    K_inv = torch.linalg.inv(K[..., :3, :3].to(depth.dtype))
    rays = K_inv @ grid.reshape(3, -1)  # (B, 3, HW)
    return (rays * depth.reshape(B, 1, -1)).reshape(B, 3, H, W)


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms. T: (B, 4, 4); points: (B, 3, ...). Returns (B, 3, ...)."""
    B = points.shape[0]
    flat = points.reshape(B, 3, -1)
    out = T[:, :3, :3].to(points.dtype) @ flat + T[:, :3, 3:4].to(points.dtype)
    return out.reshape(points.shape)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-7) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points to pixels.

    points: (B, 3, H, W). K: (B, 3, 3). Returns ``(pix, z)``: pixels (B, H, W, 2) as (u, v)
    and depth z (B, 1, H, W). Points behind the camera get z <= 0; callers mask them.
    """
    B, _, H, W = points.shape
    cam = K[:, :3, :3].to(points.dtype) @ points.reshape(B, 3, -1)
    z = cam[:, 2:3]
    pix = cam[:, :2] / (z + eps)
    return pix.reshape(B, 2, H, W).permute(0, 2, 3, 1), z.reshape(B, 1, H, W)


def pixels_to_grid(pix: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates (B, H, W, 2) -> ``grid_sample`` coordinates in [-1, 1] (align_corners=True)."""
    scale = pix.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return pix * scale - 1.0


def sample(image: torch.Tensor, pix: torch.Tensor, padding_mode: str = "border") -> torch.Tensor:
    """Bilinearly sample ``image`` (B, C, h, w) at pixel coordinates ``pix`` (B, H, W, 2)."""
    grid = pixels_to_grid(pix, image.shape[-2], image.shape[-1])
    return F.grid_sample(image, grid.to(image.dtype), mode="bilinear", padding_mode=padding_mode,
                         align_corners=ALIGN_CORNERS)


def resize(x: torch.Tensor, size: Sequence[int], mode: str = "bilinear") -> torch.Tensor:
    """Resize maps (B, C, h, w) to ``size = (H, W)``; the project's one upsampling convention."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "nearest":
        return F.interpolate(x, size=tuple(size), mode="nearest")
    return F.interpolate(x, size=tuple(size), mode=mode, align_corners=ALIGN_CORNERS)


def flow_to_pixels(flow: torch.Tensor) -> torch.Tensor:
    """Dense flow -> the pixel coordinates it points to.

    flow: (B, 2, H, W) pixels, channels ``(du, dv)`` = (horizontal, vertical). Returns
    ``pixel grid + flow`` as (B, H, W, 2) ``(u, v)``, the layout ``sample`` takes.
    """
    if flow.dim() != 4 or flow.shape[1] != 2:
        raise ValueError(f"flow must be (B,2,H,W), got {tuple(flow.shape)}")
    grid = pixel_grid(flow.shape[-2], flow.shape[-1], flow.device, flow.dtype)[:2]
    return (grid.unsqueeze(0) + flow).permute(0, 2, 3, 1)


def warp_by_flow(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward-warp ``image`` (B, C, H, W) by ``flow`` (B, 2, H, W) pixels ``(du, dv)``.

    Output pixel ``(u, v)`` is ``image`` sampled bilinearly at ``(u + du, v + dv)``, border
    padding outside. (The released OFNet predicts channels in ``(dv, du)`` order; the
    checkpoint adapter, not this function, must swap them.)
    """
    if image.shape[0] != flow.shape[0] or image.shape[-2:] != flow.shape[-2:]:
        raise ValueError(f"image {tuple(image.shape)} and flow {tuple(flow.shape)} differ in batch or size")
    return sample(image, flow_to_pixels(flow), padding_mode="border")


def rigid_flow_pixels(depth: torch.Tensor, T_src_tgt: torch.Tensor, K: torch.Tensor,
                      grid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each target pixel lands in the source view.

    depth: (B, 1, H, W) target depth. T_src_tgt: (B, 4, 4). K: (B, 3, 3).
    Returns ``(pix, z)``: source pixels (B, H, W, 2) and source-frame depth (B, 1, H, W).
    """
    points = backproject(depth, K, grid)
    return project(transform_points(T_src_tgt, points), K)


# --------------------------------------------------------------------------- rotations
def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. axis_angle: (B, 3) radians. Returns R: (B, 3, 3)."""
    angle = torch.linalg.norm(axis_angle, dim=-1, keepdim=True)  # (B, 1)
    axis = axis_angle / (angle + 1e-7)
    x, y, z = axis.unbind(-1)
    c, s = torch.cos(angle[..., 0]), torch.sin(angle[..., 0])
    C = 1 - c
    R = torch.stack([
        x * x * C + c, x * y * C - z * s, x * z * C + y * s,
        y * x * C + z * s, y * y * C + c, y * z * C - x * s,
        z * x * C - y * s, z * y * C + x * s, z * z * C + c,
    ], dim=-1)
    return R.reshape(*axis_angle.shape[:-1], 3, 3)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Inverse of ``axis_angle_to_matrix``. R: (B, 3, 3). Returns (B, 3), angle in [0, pi]."""
    q = matrix_to_quaternion(R)  # (B, 4) wxyz, w >= 0
    xyz = q[..., 1:]
    sin_half = torch.linalg.norm(xyz, dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, q[..., :1])
    return xyz * (angle / sin_half.clamp_min(1e-12))


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation angle (radians, in [0, pi]) of R: (B, 3, 3). Returns (B,).

    atan2(|axis part| , trace - 1): accurate near 0 and pi, where arccos((tr - 1) / 2) is not.
    """
    axis = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return torch.atan2(torch.linalg.norm(axis, dim=-1), R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1)


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (B, 3, 3) -> unit quaternions (B, 4) as (w, x, y, z) with w >= 0."""
    m = R
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack([
        torch.stack([1 + t, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], dim=-2)  # (B, 4 candidates, 4)
    # Pick the numerically best-conditioned candidate (largest diagonal term).
    diag = torch.stack([1 + t, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternions (B, 4) as (w, x, y, z) (any norm) -> rotation matrices (B, 3, 3)."""
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return R.reshape(*q.shape[:-1], 3, 3)


# --------------------------------------------------------------------------- transforms
def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R: (B, 3, 3), t: (B, 3) -> (B, 4, 4) ``[R | t]``."""
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def pose_vec_to_matrix(axis_angle: torch.Tensor, translation: torch.Tensor, invert: bool = False) -> torch.Tensor:
    """PoseNet output -> 4x4, Monodepth2 convention.

    axis_angle, translation: (B, 3). Returns (B, 4, 4): ``[R | t]`` (translation applied after
    rotation), or with ``invert`` its inverse ``[R^T | -R^T t]``.
    """
    R = axis_angle_to_matrix(axis_angle)
    if invert:
        Rt = R.transpose(-1, -2)
        return make_transform(Rt, -(Rt @ translation.unsqueeze(-1)).squeeze(-1))
    return make_transform(R, translation)


def invert_transform(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (B, 4, 4), exact (no general matrix inverse)."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make_transform(Rt, -(Rt @ T[..., :3, 3:4]).squeeze(-1))


def compose(*Ts: torch.Tensor) -> torch.Tensor:
    """Compose transforms left to right as matrix products: ``compose(A, B) = A @ B``."""
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


def chain_relative_poses(T_next_prev: torch.Tensor, T_world_first: torch.Tensor | None = None) -> torch.Tensor:
    """Camera-to-world poses from relative motions.

    T_next_prev: (N-1, 4, 4), entry i maps camera-i points into camera i+1 (PoseNet's output
    for the pair source = i+1, target = i). Returns T_world_cam: (N, 4, 4) with camera 0 at
    ``T_world_first`` (identity by default).
    """
    n = T_next_prev.shape[0] + 1
    first = torch.eye(4, dtype=T_next_prev.dtype, device=T_next_prev.device) if T_world_first is None else T_world_first
    poses = [first]
    for i in range(n - 1):
        poses.append(poses[-1] @ invert_transform(T_next_prev[i : i + 1])[0])
    return torch.stack(poses)


# --------------------------------------------------------------------------- depth
def disp_to_depth(disp: torch.Tensor, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH):
    """Sigmoid disparity -> (scaled disparity, depth), Monodepth2 convention.

    depth = 1 / (1/max + (1/min - 1/max) * disp). Works on tensors and arrays of any shape.
    """
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled


def depth_to_disp(depth, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH):
    """Inverse of ``disp_to_depth``: depth -> sigmoid disparity in [0, 1]."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return (1.0 / depth - min_disp) / (max_disp - min_disp)


# --------------------------------------------------------------------------- numpy adapters
def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def backproject_np(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """depth: (H, W); K: (3, 3). Returns camera-frame points (H, W, 3), float64."""
    pts = backproject(_t(depth)[None, None], _t(K)[None])
    return pts[0].permute(1, 2, 0).numpy()


def transform_points_np(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T: (4, 4); points: (..., 3). Returns (..., 3)."""
    p = _t(points).reshape(-1, 3).T[None]
    return transform_points(_t(T)[None], p)[0].T.reshape(np.shape(points)).numpy()


def invert_transform_np(T: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4) rigid. Returns its inverse."""
    return invert_transform(_t(T)).numpy()


def axis_angle_to_matrix_np(axis_angle: np.ndarray) -> np.ndarray:
    return axis_angle_to_matrix(_t(axis_angle)).numpy()


def matrix_to_quaternion_xyzw_np(R: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3) -> quaternions (..., 4) as (x, y, z, w), the TUM / rerun order."""
    q = matrix_to_quaternion(_t(R)).numpy()
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quaternion_xyzw_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) as (x, y, z, w) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    return quaternion_to_matrix(_t(np.concatenate([q[..., 3:], q[..., :3]], axis=-1))).numpy()


def rotation_angle_np(R: np.ndarray) -> np.ndarray:
    return rotation_angle(_t(R)).numpy()


def chain_relative_poses_np(T_next_prev: np.ndarray, T_world_first: np.ndarray | None = None) -> np.ndarray:
    """T_next_prev: (N-1, 4, 4). Returns T_world_cam: (N, 4, 4), camera 0 at ``T_world_first``
    ((4, 4); the origin by default)."""
    first = None if T_world_first is None else _t(T_world_first)
    return chain_relative_poses(_t(np.asarray(T_next_prev).reshape(-1, 4, 4)), first).numpy()


def vertex_normals_np(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float64 of a triangle mesh: vertices (V, 3), faces
    (F, 3) vertex indices. Each face adds its cross product (length = 2 x area) to its three
    vertices, so the orientation follows the winding (counter-clockwise seen from the side the
    normal points to); a vertex of no face gets (0, 0, 0)."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        for j in range(3):
            n[:, j] += np.bincount(f[:, k], weights=fn[:, j], minlength=len(v))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 1e-12)
