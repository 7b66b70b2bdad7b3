"""Small SE(3) helpers of the trackers (numpy, float64)."""

from __future__ import annotations

import numpy as np

from recon.geometry import rotation_angle_np


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> rotation vector (3,), rad."""
    angle = float(rotation_angle_np(R))
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """(4, 4) with its rotation block projected onto SO(3) (SVD): composed small-step rotations
    drift off orthonormality, and ``invert_transform_np`` (R^T) would then amplify it."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = np.array(T, np.float64)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


def twist_to_matrix(xi: np.ndarray) -> np.ndarray:
    """Twist (6,) = (rotation vector, translation) -> (4, 4) (rotation exact, translation first order)."""
    T = np.eye(4)
    w = np.asarray(xi[:3], np.float64)
    angle = float(np.linalg.norm(w))
    if angle > 1e-15:  # Rodrigues in numpy: the torch round trip cost ~0.2 ms a step
        k = w / angle
        Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        T[:3, :3] += np.sin(angle) * Kx + (1.0 - np.cos(angle)) * (Kx @ Kx)
    T[:3, 3] = xi[3:]
    return T
