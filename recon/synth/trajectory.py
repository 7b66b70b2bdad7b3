"""Smooth camera trajectories (camera-to-world ``T_world_cam``, mm, OpenCV axes).

Positions advance by a constant arc-length step per frame (drawn per seed in 1.5-2.5 mm);
orientation is a look direction plus roll that vary sinusoidally with arc length, which keeps
the rotation per frame around 0.5-1.5 degrees.
"""

from __future__ import annotations

import numpy as np

from recon.geometry import rotation_angle_np
from recon.synth.scene import Centreline, ring_frames


def look_rotation(forward: np.ndarray, roll: np.ndarray, down: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world rotations (N, 3, 3) whose z axis is ``forward`` (N, 3), rolled by ``roll`` (N,) rad.

    ``down`` (3,) is the world direction the image's y axis leans to before the roll (default +y).
    """
    down = np.array([0.0, 1.0, 0.0]) if down is None else np.asarray(down, float)
    z = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    x = np.cross(down, z)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z], axis=-1)


def _poses(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return T


def _arc_length_samples(curve, s_query: np.ndarray, du: float = 0.05) -> np.ndarray:
    """Points of ``curve(u) -> (M, 3)`` at arc lengths ``s_query`` (extends u until long enough)."""
    u_max = 64.0
    while True:
        u = np.arange(0.0, u_max, du)
        p = curve(u)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        if s[-1] > s_query.max():
            return np.stack([np.interp(s_query, s, p[:, k]) for k in range(3)], -1)
        u_max *= 2


def abdomen_trajectory(seed: int, frames: int, step: float) -> np.ndarray:
    """Lissajous-like drift over the bowl at 40-110 mm from the tissue. Returns (N, 4, 4)."""
    rng = np.random.default_rng([int(seed), 0x7A])
    ph = rng.uniform(0, 2 * np.pi, 6)

    def curve(u):
        return np.stack([35 * np.sin(2 * np.pi * u / 400 + ph[0]),
                         30 * np.sin(2 * np.pi * u / 290 + ph[1]),
                         18 + 14 * np.sin(2 * np.pi * u / 230 + ph[2])], -1)

    s = np.arange(frames) * step
    t = _arc_length_samples(curve, s)
    # tilt slightly towards the bowl centre so the tissue stays in view at the edges
    fx = 0.26 * np.sin(2 * np.pi * s / 260 + ph[3]) - 0.002 * t[:, 0]
    fy = 0.22 * np.sin(2 * np.pi * s / 210 + ph[4]) - 0.002 * t[:, 1]
    forward = np.stack([fx, fy, np.ones_like(fx)], -1)
    roll = 0.16 * np.sin(2 * np.pi * s / 330 + ph[5])
    return _poses(look_rotation(forward, roll), t)


COLON_START = 20.0  # mm of tube behind the first camera
COLON_LOOK_AHEAD = 45.0  # mm along the centreline to the point the camera looks at


def colon_trajectory(seed: int, frames: int, step: float, centreline: Centreline) -> np.ndarray:
    """Forward travel along the tube, a few mm off its axis, looking ~45 mm ahead. (N, 4, 4)."""
    rng = np.random.default_rng([int(seed), 0x7C])
    ph = rng.uniform(0, 2 * np.pi, 5)
    s = COLON_START + np.arange(frames) * step
    centre = centreline.at(s)
    tang = np.stack([np.interp(s, centreline.s, centreline.tangents[:, k]) for k in range(3)], -1)
    n1, n2 = ring_frames(tang / np.linalg.norm(tang, axis=1, keepdims=True))
    o1 = 2.0 * np.sin(2 * np.pi * s / 130 + ph[0])
    o2 = 1.6 * np.sin(2 * np.pi * s / 110 + ph[1])
    t = centre + o1[:, None] * n1 + o2[:, None] * n2
    ahead = centreline.at(s + COLON_LOOK_AHEAD) - t
    ahead /= np.linalg.norm(ahead, axis=1, keepdims=True)
    wobble = (0.05 * np.sin(2 * np.pi * s / 150 + ph[2]))[:, None] * n1 \
        + (0.04 * np.sin(2 * np.pi * s / 130 + ph[3]))[:, None] * n2
    roll = 0.2 * np.sin(2 * np.pi * s / 450 + ph[4])
    return _poses(look_rotation(ahead + wobble, roll, down=np.array([0.0, 1.0, 0.0])), t)


def motion_per_frame(T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (mm) and rotation (degrees) between consecutive poses: two (N-1,) arrays."""
    if len(T_world_cam) < 2:
        return np.zeros(0), np.zeros(0)
    trans = np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1)
    R_rel = np.einsum("nji,njk->nik", T_world_cam[:-1, :3, :3], T_world_cam[1:, :3, :3])
    return trans, np.degrees(rotation_angle_np(R_rel))
