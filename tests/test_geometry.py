"""Geometry core against closed-form cases and independent implementations (OpenCV, scipy)."""

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from recon import geometry as g


def test_axis_angle_matches_opencv_rodrigues():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(16, 3)) * 0.7
    R = g.axis_angle_to_matrix_np(aa)
    for a, r in zip(aa, R):
        np.testing.assert_allclose(r, cv2.Rodrigues(a)[0], atol=1e-6)


def test_matrix_quaternion_round_trip_against_scipy():
    rots = Rotation.random(32, random_state=1)
    R = rots.as_matrix()
    q = g.matrix_to_quaternion_xyzw_np(R)
    q_ref = rots.as_quat()  # xyzw
    q_ref = np.where(q_ref[:, 3:] < 0, -q_ref, q_ref)
    np.testing.assert_allclose(q, q_ref, atol=1e-9)
    np.testing.assert_allclose(g.quaternion_xyzw_to_matrix_np(q), R, atol=1e-9)
    aa = g.matrix_to_axis_angle(torch.as_tensor(R)).numpy()
    np.testing.assert_allclose(aa, rots.as_rotvec(), atol=1e-7)


def test_pose_vec_convention_translation_after_rotation_and_inverse():
    aa = torch.tensor([[0.0, 0.0, np.pi / 2]], dtype=torch.float64)
    t = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    M = g.pose_vec_to_matrix(aa, t)
    p = torch.tensor([[[1.0], [0.0], [0.0]]], dtype=torch.float64)
    # rotate (1,0,0) by 90 deg about z -> (0,1,0), then translate.
    np.testing.assert_allclose(g.transform_points(M, p)[0, :, 0].numpy(), [1.0, 3.0, 3.0], atol=1e-6)
    Minv = g.pose_vec_to_matrix(aa, t, invert=True)
    np.testing.assert_allclose((Minv @ M)[0].numpy(), np.eye(4), atol=1e-6)
    np.testing.assert_allclose(g.invert_transform(M).numpy(), torch.linalg.inv(M).numpy(), atol=1e-6)


def test_backproject_project_round_trip_and_closed_form():
    K = torch.tensor([[[100.0, 0, 40], [0, 110.0, 30], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.full((1, 1, 60, 80), 50.0, dtype=torch.float64)
    pts = g.backproject(depth, K)
    # pixel (u=50, v=10): x = (50-40)/100*50 = 5, y = (10-30)/110*50
    np.testing.assert_allclose(pts[0, :, 10, 50].numpy(), [5.0, -20 / 110 * 50, 50.0])
    pix, z = g.project(pts, K)
    np.testing.assert_allclose(pix[0, 10, 50].numpy(), [50.0, 10.0], atol=1e-6)
    np.testing.assert_allclose(z.numpy(), depth.numpy())


def test_sample_is_exact_at_integer_pixels_and_identity_warp():
    img = torch.rand(1, 3, 7, 9)
    pix = g.pixel_grid(7, 9)[:2].permute(1, 2, 0)[None]
    torch.testing.assert_close(g.sample(img, pix), img, atol=1e-6, rtol=0)
    # half-pixel shift = mean of neighbours
    shifted = g.sample(img, pix[:, :, :-1] + torch.tensor([0.5, 0.0]))
    torch.testing.assert_close(shifted, 0.5 * (img[..., :-1] + img[..., 1:]), atol=1e-6, rtol=0)


def test_rigid_flow_identity_motion_maps_pixels_to_themselves():
    K = torch.tensor([[[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]]])
    depth = torch.rand(2, 1, 24, 32) * 100 + 1
    pix, z = g.rigid_flow_pixels(depth, torch.eye(4).expand(2, 4, 4), K.expand(2, 3, 3))
    grid = g.pixel_grid(24, 32)[:2].permute(1, 2, 0)
    torch.testing.assert_close(pix, grid.expand(2, -1, -1, -1), atol=1e-3, rtol=0)


def test_disp_depth_range_and_inverse():
    disp = torch.tensor([0.0, 1.0, 0.3])
    _, depth = g.disp_to_depth(disp)
    np.testing.assert_allclose(depth[:2].numpy(), [150.0, 0.1], rtol=1e-6)
    np.testing.assert_allclose(g.depth_to_disp(depth).numpy(), disp.numpy(), atol=1e-6)


def test_intrinsics_pyramid_halves():
    K = torch.tensor([[262.4, 0, 160.0], [0, 261.12, 128.0], [0, 0, 1]])
    Ks = g.intrinsics_pyramid(K, 4)
    assert len(Ks) == 4
    np.testing.assert_allclose(Ks[3][0, 0].item(), 262.4 / 8, rtol=1e-6)
    np.testing.assert_allclose(Ks[2][1, 2].item(), 32.0, rtol=1e-6)
    assert Ks[0][2, 2] == 1


def test_chain_relative_poses_recovers_absolute():
    rots = Rotation.random(6, random_state=3)
    T_world_cam = np.tile(np.eye(4), (6, 1, 1))
    T_world_cam[:, :3, :3] = rots.as_matrix()
    T_world_cam[:, :3, 3] = np.random.default_rng(2).normal(size=(6, 3))
    T_world_cam = np.linalg.inv(T_world_cam[0]) @ T_world_cam  # camera 0 at origin
    # relative: maps camera i into camera i+1 = inv(T_w_{i+1}) T_w_i
    rel = np.stack([np.linalg.inv(T_world_cam[i + 1]) @ T_world_cam[i] for i in range(5)])
    np.testing.assert_allclose(g.chain_relative_poses_np(rel), T_world_cam, atol=1e-9)


@pytest.mark.parametrize("shape", [(1, 3, 8, 8)])
def test_backproject_rejects_bad_shape(shape):
    with pytest.raises(ValueError, match="depth must be"):
        g.backproject(torch.ones(shape), torch.eye(3)[None])


def test_tum_round_trip_and_format(tmp_path):
    from recon.trajectory import read_tum, write_tum

    rots = Rotation.random(5, random_state=7)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = rots.as_matrix()
    T[:, :3, 3] = np.arange(15).reshape(5, 3) * 1.5
    p = write_tum(tmp_path / "t.txt", T)
    lines = [ln for ln in p.read_text().splitlines() if not ln.startswith("#")]  # a header comment first
    assert len(lines) == 5
    assert all(len(l.split(" ")) == 8 and "  " not in l and not l.endswith(" ") for l in lines)
    ts, T2 = read_tum(p)
    np.testing.assert_allclose(ts, np.arange(5))
    np.testing.assert_allclose(T2, T, atol=1e-7)


def test_rotation_angle_is_accurate_near_zero_and_pi():
    angles = np.array([1e-7, 1e-4, 0.3, 2.0, np.pi - 1e-6])
    axes = Rotation.random(len(angles), random_state=4).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    np.testing.assert_allclose(g.rotation_angle_np(R), angles, rtol=1e-6, atol=1e-12)


def test_chain_relative_poses_starts_at_the_given_pose():
    # Camera 0 sits at x = 1; the motion maps camera-0 points to p - (0, 0, 2), i.e. camera 1 is
    # 2 units further along camera 0's z axis: camera 1 at (1, 0, 2), same orientation.
    first = np.eye(4)
    first[0, 3] = 1.0
    rel = np.eye(4)[None].copy()
    rel[0, 2, 3] = -2.0
    out = g.chain_relative_poses_np(rel, first)
    assert out.shape == (2, 4, 4)
    np.testing.assert_allclose(out[0], first)
    np.testing.assert_allclose(out[1][:3, 3], [1.0, 0.0, 2.0])
    np.testing.assert_allclose(out[1][:3, :3], np.eye(3))
