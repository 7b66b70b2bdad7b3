"""Projective point-to-plane ICP (KinectFusion-style): a frame's depth against a ray-cast model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.geometry import backproject_np
from recon.tracking.se3 import rotation_vector, twist_to_matrix


@dataclass
class ICPResult:
    """T: (4, 4) correction, source camera -> predicted camera; fitness: inlier fraction of the
    valid source points; residual: RMS point-to-plane distance of the inliers (input units);
    points: valid source points; singular: the normal equations were ill-conditioned."""

    T: np.ndarray
    fitness: float
    residual: float
    points: int
    iterations: int
    singular: bool = False


def sample_points(depth: np.ndarray, K: np.ndarray, step: int) -> np.ndarray:
    """Every ``step``-th pixel of depth (H, W) (0 / non-finite = unknown) back-projected with K
    (3, 3): camera-frame points (M, 3) in the depth's units."""
    d = depth[::step, ::step]
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[v, u].astype(np.float64)
    u, v = u * step, v * step
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)


def vertex_normal_maps(depth: np.ndarray, K: np.ndarray, max_jump: float) -> tuple[np.ndarray, np.ndarray]:
    """depth (H, W) (0 = unknown) -> (vertex, normal), each (H, W, 3) float32 in the camera frame:
    back-projected points and unit normals from central differences (zero at the border, next to
    unknown pixels, and across depth jumps larger than ``max_jump``)."""
    V = backproject_np(depth, K).astype(np.float32)
    V[depth <= 0] = 0.0
    N = np.zeros_like(V)
    dx = V[1:-1, 2:] - V[1:-1, :-2]
    dy = V[2:, 1:-1] - V[:-2, 1:-1]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    d = depth
    ok = ((d[1:-1, 2:] > 0) & (d[1:-1, :-2] > 0) & (d[2:, 1:-1] > 0) & (d[:-2, 1:-1] > 0) & (d[1:-1, 1:-1] > 0)
          & (np.abs(dx[..., 2]) < 2 * max_jump) & (np.abs(dy[..., 2]) < 2 * max_jump) & (norm[..., 0] > 0))
    N[1:-1, 1:-1] = np.where(ok[..., None], n / np.maximum(norm, 1e-30), 0.0)
    V[1:-1, 1:-1][~ok] = 0.0
    V[[0, -1], :] = 0.0
    V[:, [0, -1]] = 0.0
    return V, N



def icp_point_to_plane(points: np.ndarray, vertex: np.ndarray, normal: np.ndarray, K: np.ndarray,
                       max_distance: float, huber: float, iterations: int = 10,
                       T_init: np.ndarray | None = None, prior: np.ndarray | None = None) -> ICPResult:
    """Projective point-to-plane ICP of source points onto a rendered target view.

    points: (M, 3) source camera frame; vertex, normal: (H, W, 3) the target view's surface points
    and unit normals in the target camera frame (zero where nothing was rendered); K: (3, 3) of the
    target view. Each source point, moved by the current estimate, is paired with the target pixel
    it projects to; pairs farther apart than ``max_distance`` are outliers; inliers are weighted
    by Huber with ``huber``. prior: (6,) information (1 / sigma^2 of rotation in rad and of
    translation in the input units, per residual variance ``huber^2``) pulling the correction
    towards the identity (the PoseNet prediction); None = no prior. Returns the correction T
    (source -> target camera).
    """
    H, W = vertex.shape[:2]
    T = np.eye(4) if T_init is None else np.array(T_init, np.float64)
    n_pts = len(points)
    fitness, residual, singular, it = 0.0, float("inf"), False, 0
    for it in range(1, iterations + 1):
        q = points @ T[:3, :3].T + T[:3, 3]
        z = q[:, 2]
        ok = z > 1e-9
        u = np.full(n_pts, -1, np.int64)
        v = np.full(n_pts, -1, np.int64)
        u[ok] = np.rint(q[ok, 0] / z[ok] * K[0, 0] + K[0, 2]).astype(np.int64)
        v[ok] = np.rint(q[ok, 1] / z[ok] * K[1, 1] + K[1, 2]).astype(np.int64)
        ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
        idx = np.nonzero(ok)[0]
        tv, tn = vertex[v[idx], u[idx]].astype(np.float64), normal[v[idx], u[idx]].astype(np.float64)
        has = tv[:, 2] > 0
        diff = q[idx] - tv
        inl = has & (np.linalg.norm(diff, axis=1) < max_distance)
        qi, ni, di = q[idx][inl], tn[inl], diff[inl]
        r = np.einsum("ij,ij->i", ni, di)
        fitness = float(len(r)) / max(n_pts, 1)
        residual = float(np.sqrt(np.mean(r ** 2))) if len(r) else float("inf")
        if len(r) < 6:
            singular = True
            break
        J = np.concatenate([np.cross(qi, ni), ni], axis=1)  # d r / d(omega, tau) for q -> q + omega x q + tau
        w = np.minimum(1.0, huber / np.maximum(np.abs(r), 1e-12))
        A = J.T @ (J * w[:, None])
        b = -J.T @ (w * r)
        if prior is not None:  # Gauss-Newton on |r|^2 / huber^2 + xi_total^T diag(prior) xi_total
            P = np.diag(prior) * huber ** 2
            xi_total = np.concatenate([rotation_vector(T[:3, :3]), T[:3, 3]])
            A = A + P
            b = b - P @ xi_total
        ev = np.linalg.eigvalsh(A)
        if ev[0] <= 1e-9 * max(ev[-1], 1e-30):
            singular = True
            break
        xi = np.linalg.solve(A, b)
        T = twist_to_matrix(xi) @ T
        if np.linalg.norm(xi[:3]) < 1e-6 and np.linalg.norm(xi[3:]) < 1e-4 * huber:
            break
    return ICPResult(T, fitness, residual, n_pts, it, singular)
