"""TSDF fusion, back-projection, voxel downsampling and PLY output, against closed-form scenes."""

from __future__ import annotations

import numpy as np
import pytest

from recon.errors import ReconError
from recon.fusion import TSDFVolume, default_voxel_size
from recon.pointcloud import (PointCloud, VoxelCloudAccumulator, depth_to_world_points, voxel_downsample,
                              write_ply)

W, H = 64, 48
K = np.array([[0.82 * W, 0, 0.5 * W], [0, 1.02 * H, 0.5 * H], [0, 0, 1.0]])
# World plane n . p = c (mm): tilted, about 50 mm in front of the first camera.
N = np.array([0.2, -0.1, 1.0])
C = 50.0


def _pose(tx: float, ty: float, yaw_deg: float) -> np.ndarray:
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [tx, ty, 0.0]
    return T


def _plane_depth(T_world_cam: np.ndarray) -> np.ndarray:
    """Depth (z in the camera) of the plane seen from T_world_cam: ray-plane intersection, by hand."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)  # z = 1
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    return ((C - N @ o) / (dirs @ R.T @ N)).astype(np.float32)


def _plane_distance(points: np.ndarray) -> np.ndarray:
    return np.abs(points @ N - C) / np.linalg.norm(N)


POSES = [_pose(0, 0, 0), _pose(3, 1, 4), _pose(-3, -1, -4)]


def test_backprojection_closed_form():
    T = _pose(5, -2, 10)
    depth = np.full((H, W), 40.0, np.float32)
    depth[0, 0] = 0.0  # unknown
    depth[1, 1] = 200.0  # beyond the cap
    img = np.random.default_rng(0).random((H, W, 3)).astype(np.float32)
    cloud = depth_to_world_points(depth, img, K, T, max_depth=150.0)
    assert len(cloud) == H * W - 2
    # pixel (u, v) = (10, 7) at depth 40: camera point by hand, then into the world.
    p_cam = np.array([(10 - K[0, 2]) / K[0, 0] * 40, (7 - K[1, 2]) / K[1, 1] * 40, 40.0])
    p_world = T[:3, :3] @ p_cam + T[:3, 3]
    mask = np.ones((H, W), bool)
    mask[0, 0] = mask[1, 1] = False
    k = int(mask.ravel()[: np.ravel_multi_index((7, 10), (H, W))].sum())  # index among kept pixels
    np.testing.assert_allclose(cloud.points[k], p_world, atol=1e-4)
    np.testing.assert_allclose(cloud.colors[k], img[7, 10])


def test_voxel_downsample_hand_case():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.5, 0.9], [1.5, 0.2, 0.2], [-0.2, 0.0, 0.0]], np.float32)
    cols = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], np.float32)
    out = voxel_downsample(PointCloud(pts, cols), 1.0)
    assert len(out) == 3  # voxels (0,0,0), (1,0,0), (-1,0,0)
    order = np.argsort(out.points[:, 0])
    np.testing.assert_allclose(out.points[order[1]], [0.2, 0.3, 0.5], atol=1e-6)
    np.testing.assert_allclose(out.colors[order[1]], [0.5, 0.5, 0.0], atol=1e-6)
    acc = VoxelCloudAccumulator(1.0, merge_every=2)
    acc.add(PointCloud(pts[:2], cols[:2]))
    acc.add(PointCloud(pts[2:], cols[2:]))
    merged = acc.cloud()
    assert len(merged) == 3
    np.testing.assert_allclose(np.sort(merged.points[:, 0]), np.sort(out.points[:, 0]), atol=1e-6)


def test_default_voxel_size_rule():
    assert default_voxel_size(80.0) == pytest.approx(1.0)
    assert default_voxel_size(5.0) == pytest.approx(0.25)
    assert default_voxel_size(1000.0) == pytest.approx(4.0)
    with pytest.raises(ReconError, match="voxel"):
        default_voxel_size(float("nan"))


def test_tsdf_plane_mesh_is_on_the_plane_with_colours():
    tsdf = TSDFVolume(voxel_size=1.0, truncation=5.0, block_count=2000, max_depth=150.0)
    colour = np.zeros((H, W, 3), np.float32)
    colour[...] = [0.8, 0.4, 0.2]
    for T in POSES:
        tsdf.integrate(_plane_depth(T), colour, K, T)
    mesh = tsdf.extract_mesh()
    assert len(mesh.vertices) > 500 and len(mesh.faces) > 500
    # Open3D samples the depth at the nearest pixel (~1 mm footprint here, plane slope ~0.22):
    # up to ~0.5 px * 0.22 mm/px of error on top of marching cubes' interpolation.
    d = _plane_distance(mesh.vertices)
    assert d.max() < 0.2 and d.mean() < 0.1  # mm, closed-form plane
    np.testing.assert_allclose(mesh.colors.mean(0), [0.8, 0.4, 0.2], atol=0.02)
    # Extent: with min_weight 1 (the union of the views) the mesh covers what camera 0 saw.
    seen = depth_to_world_points(_plane_depth(POSES[0]), colour, K, POSES[0])
    lo, hi = seen.points.min(0), seen.points.max(0)
    union = tsdf.extract_mesh(min_weight=1)
    assert len(union.vertices) > len(mesh.vertices)
    mesh = union
    assert np.all(mesh.vertices.min(0)[:2] < lo[:2] + 3) and np.all(mesh.vertices.max(0)[:2] > hi[:2] - 3)


def test_tsdf_errors():
    tsdf = TSDFVolume(voxel_size=1.0)
    with pytest.raises(ReconError, match="nothing was integrated"):
        tsdf.extract_mesh()
    tsdf.integrate(np.zeros((H, W), np.float32), np.zeros((H, W, 3), np.float32), K, np.eye(4))
    with pytest.raises(ReconError, match="nothing was integrated"):
        tsdf.extract_mesh()
    with pytest.raises(ReconError, match="NaN"):
        tsdf.integrate(np.full((H, W), np.nan, np.float32), np.zeros((H, W, 3), np.float32), K, np.eye(4))
    small = TSDFVolume(voxel_size=0.25, block_count=5)
    with pytest.raises(ReconError, match="--block-count"):
        small.integrate(_plane_depth(POSES[0]), np.zeros((H, W, 3), np.float32), K, POSES[0])


def test_ply_loads_in_trimesh_and_open3d(tmp_path):
    import open3d as o3d
    import trimesh

    tsdf = TSDFVolume(voxel_size=1.0)
    img = np.random.default_rng(1).random((H, W, 3)).astype(np.float32)
    tsdf.integrate(_plane_depth(POSES[0]), img, K, POSES[0])
    mesh = tsdf.extract_mesh(min_weight=1)
    write_ply(tmp_path / "mesh.ply", mesh.vertices, mesh.colors, mesh.faces)
    tm = trimesh.load(tmp_path / "mesh.ply", process=False)
    assert len(tm.vertices) == len(mesh.vertices) and len(tm.faces) == len(mesh.faces)
    np.testing.assert_allclose(tm.vertices, mesh.vertices, atol=1e-5)
    expected_rgb = np.clip(np.rint(mesh.colors * 255), 0, 255)
    np.testing.assert_array_equal(tm.visual.vertex_colors[:, :3], expected_rgb)
    om = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert len(om.vertices) == len(mesh.vertices) and len(om.triangles) == len(mesh.faces)
    np.testing.assert_allclose(np.asarray(om.vertex_colors) * 255, expected_rgb, atol=0.51)

    cloud = depth_to_world_points(_plane_depth(POSES[0]), img, K, POSES[0])
    write_ply(tmp_path / "points.ply", cloud.points, cloud.colors)
    tp = trimesh.load(tmp_path / "points.ply", process=False)
    assert isinstance(tp, trimesh.PointCloud) and len(tp.vertices) == len(cloud)
    op = o3d.io.read_point_cloud(str(tmp_path / "points.ply"))
    assert len(op.points) == len(cloud)
    np.testing.assert_allclose(np.asarray(op.colors), np.rint(cloud.colors * 255) / 255, atol=1e-6)


def test_backprojection_pixel_step_is_the_even_pixel_subset():
    from recon.pointcloud import pixel_step

    T = _pose(1, 2, 5)
    depth = _plane_depth(T)
    img = np.random.default_rng(2).random((H, W, 3)).astype(np.float32)
    full = depth_to_world_points(depth, img, K, T)
    sub = depth_to_world_points(depth, img, K, T, step=2)
    keep = np.zeros((H, W), bool)
    keep[::2, ::2] = True
    np.testing.assert_allclose(sub.points, full.points[keep.ravel()], atol=1e-4)
    np.testing.assert_array_equal(sub.colors, full.colors[keep.ravel()])
    assert pixel_step(1.0, 80.0, 262.4) == 3  # footprint 0.305 mm per pixel
    assert pixel_step(1.0, 80.0, 50.0) == 1
