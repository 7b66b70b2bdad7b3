"""recon.quality: multi-view depth consistency and the held-out photometric error's pieces,
checked on hand-built cases with known answers (a fronto-parallel plane, a known translation)."""

import numpy as np
import pytest
import torch

from recon import quality as Q
from recon.errors import ReconError

H, W = 24, 32
K = np.array([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])


def _translation(tx: float) -> np.ndarray:
    """T_j_i for camera j at x = +tx in camera i's frame (no rotation): p_j = p_i - (tx, 0, 0)."""
    T = np.eye(4)
    T[0, 3] = -tx
    return T


def test_exact_plane_and_motion_is_consistent():
    d = np.full((H, W), 50.0)
    err = Q.depth_consistency_error(d, d, _translation(5.0), K)
    med, share, n = Q.consistency_stats(err)
    # the plane at 50 mm moves by 5 * 20 / 50 = 2 px: all but the 2 columns leaving the image are co-visible
    assert n == H * (W - 2)
    assert med == pytest.approx(0.0, abs=1e-12) and share == 1.0


def test_tilted_plane_with_rotation_is_consistent():
    """A slanted plane (depth varies along x) seen from a rotated and translated camera: exact GT
    depth of both views (computed independently by ray-plane intersection) gives ~0 error."""
    a = np.deg2rad(3.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T_j_i = np.eye(4)
    T_j_i[:3, :3], T_j_i[:3, 3] = R, [-2.0, 0.5, 1.0]
    n_i, c = np.array([0.2, 0.0, 1.0]), 50.0  # plane n . X = c in camera i

    def plane_depth(n, c):
        v, u = np.mgrid[0:H, 0:W].astype(float)
        rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        return (c / (n @ rays)).reshape(H, W)  # rays have z = 1, so the scale is the depth

    d_i = plane_depth(n_i, c)
    R_ji, t_ji = T_j_i[:3, :3], T_j_i[:3, 3]
    n_j = R_ji @ n_i  # n.X_i = c with X_i = R^T (X_j - t)  ->  (R n).X_j = c + (R n).t
    d_j = plane_depth(n_j, c + n_j @ t_ji)
    med, share, n = Q.consistency_stats(Q.depth_consistency_error(d_i, d_j, T_j_i, K))
    assert n > 0.7 * H * W
    assert med < 1e-4 and share == 1.0  # bilinear sampling of a depth that is not linear in pixels


def test_wrong_scale_on_one_frame_is_detected():
    d = np.full((H, W), 50.0)
    # neighbour scaled by 1.2: warp(d_j) = 60 everywhere, |50 - 60| / 50 = 0.2
    med, share, _ = Q.consistency_stats(Q.depth_consistency_error(d, 1.2 * d, _translation(5.0), K))
    assert med == pytest.approx(0.2) and share == 0.0
    # this frame scaled by 1.2: it lands where d_j = 50, |60 - 50| / 60 = 1/6
    med, share, _ = Q.consistency_stats(Q.depth_consistency_error(1.2 * d, d, _translation(5.0), K))
    assert med == pytest.approx(1 / 6) and share == 0.0
    # 3 % off is within the 5 % threshold
    _, share, _ = Q.consistency_stats(Q.depth_consistency_error(d, 1.03 * d, _translation(5.0), K))
    assert share == 1.0


def test_unknown_depth_and_mask_are_left_out():
    d = np.full((H, W), 50.0)
    dj = d.copy()
    dj[:, :10] = 0.0  # unknown in view j
    err = Q.depth_consistency_error(d, dj, np.eye(4), K)
    assert np.isnan(err[:, :10]).all() and np.isfinite(err[:, 10:]).all()  # identity: p_j = p
    mask = np.ones((H, W), bool)
    mask[:5] = False
    err = Q.depth_consistency_error(d, d, np.eye(4), K, mask=mask)
    assert np.isnan(err[:5]).all() and np.isfinite(err[5:]).all()
    assert Q.masked_share(mask) == pytest.approx(5 / H) and Q.masked_share(None) == 0.0


def test_bad_shapes_are_one_line_errors():
    with pytest.raises(ReconError, match="depth_j"):
        Q.depth_consistency_error(np.ones((H, W)), np.ones((H, W + 1)), np.eye(4), K)
    with pytest.raises(ReconError, match="mask"):
        Q.depth_consistency_error(np.ones((H, W)), np.ones((H, W)), np.eye(4), K, mask=np.ones((2, 2), bool))


def test_relative_motion_direction():
    T_world_i, T_world_j = np.eye(4), np.eye(4)
    T_world_j[0, 3] = 5.0  # camera j at x = 5 in the world
    assert np.allclose(Q.relative_motion(T_world_i, T_world_j), _translation(5.0))


def test_min_photometric_error_minimum_and_validity():
    tgt = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    same, other = tgt.clone(), torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(1))
    ones, zeros = torch.ones(1, 1, 8, 8), torch.zeros(1, 1, 8, 8)
    err, valid = Q.min_photometric_error(tgt, [other, same], [ones, ones])
    assert torch.allclose(err, torch.zeros_like(err), atol=1e-6) and valid.all()
    err, valid = Q.min_photometric_error(tgt, [other, same], [ones, zeros])  # the exact source is not valid
    assert (err > 0).all()
    err, valid = Q.min_photometric_error(tgt, [other], [zeros])
    assert not valid.any() and torch.isnan(Q.frame_means(err, valid)).all()


def test_doubtful_frames():
    c = Q.Consistency(median=0.01, share=0.9, frames=[0, 1, 2], per_frame_median=[0.01, 0.3, 0.01],
                      per_frame_share=[0.95, 0.2, 0.9])
    h = Q.HeldOutError(mean=0.1, frames=[0, 10, 20], per_frame=[0.1, 0.1, 0.5])
    assert Q.doubtful_frames(c, h) == [1, 20]
