"""TSDF fusion, back-projection, voxel downsampling and PLY output, against closed-form scenes."""

from __future__ import annotations

import numpy as np
import pytest

from recon.errors import ReconError
from recon.fusion import TSDFVolume, default_voxel_size
from recon.geometry import vertex_normals_np
from recon.pointcloud import (PointCloud, VoxelCloudAccumulator, depth_to_world_points, ply_units, point_normals,
                              voxel_downsample, write_ply)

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


# --------------------------------------------------------------------------- normals (issue 30)
def test_vertex_normals_of_a_sphere_point_out_and_a_plane_up():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=7.0)  # counter-clockwise seen from outside
    n = vertex_normals_np(sphere.vertices, sphere.faces)
    radial = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0) and np.einsum("ij,ij->i", n, radial).min() > 0.99
    quad = np.array([[0, 0, 5.0], [2, 0, 5.0], [2, 3, 5.0], [0, 3, 5.0]])
    np.testing.assert_allclose(vertex_normals_np(quad, [[0, 1, 2], [0, 2, 3]]), [[0, 0, 1.0]] * 4, atol=1e-12)
    np.testing.assert_allclose(vertex_normals_np(quad, [[0, 2, 1], [0, 3, 2]]), [[0, 0, -1.0]] * 4, atol=1e-12)


def test_tsdf_mesh_normals_face_the_cameras():
    """Open3D's marching-cubes winding puts the normals on the free-space side: towards the camera,
    against the closed-form plane normal N (the cameras look along +z at the plane)."""
    tsdf = TSDFVolume(voxel_size=1.0)
    for T in POSES:
        tsdf.integrate(_plane_depth(T), np.full((H, W, 3), 0.5, np.float32), K, T)
    mesh = tsdf.extract_mesh()
    n = vertex_normals_np(mesh.vertices, mesh.faces)
    towards_camera = -N / np.linalg.norm(N)
    assert np.median(n @ towards_camera) > 0.999 and np.mean(n @ towards_camera > 0.9) > 0.95


def test_point_normals_of_a_sphere_seen_from_inside_and_a_plane_from_above():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    on_sphere = 20.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    inward = -on_sphere / 20.0  # an endoscope inside: the normals point at the centre camera
    n = point_normals(on_sphere, np.zeros((1, 3)), k=12)
    assert n.dtype == np.float32 and np.einsum("ij,ij->i", n, inward).min() > 0.95
    outside = point_normals(on_sphere, np.array([[0, 0, 500.0], [0, 0, -500.0]]), k=12)  # nearest camera wins
    outward = on_sphere / 20.0  # each hemisphere's camera is outside it: the normals point out
    hemi = np.abs(on_sphere[:, 2]) > 5.0  # away from the equator, whose nearest camera is ambiguous
    assert np.einsum("ij,ij->i", outside, outward)[hemi].min() > 0.95
    xy = rng.uniform(-10, 10, (500, 2))
    plane = np.column_stack([xy, np.full(500, 30.0)])
    np.testing.assert_allclose(point_normals(plane, [[0, 0, 0.0]]), [[0, 0, -1.0]] * 500, atol=1e-6)
    assert point_normals(plane[:2], [[0, 0, 0.0]]).tolist() == [[0, 0, 0]] * 2


def test_ply_normals_and_units_read_back_by_open3d_and_trimesh(tmp_path):
    import open3d as o3d
    import trimesh

    quad = np.array([[0, 0, 5.0], [2, 0, 5.0], [2, 3, 5.0], [0, 3, 5.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    normals = vertex_normals_np(quad, faces)
    write_ply(tmp_path / "m.ply", quad / 1000.0, np.full((4, 3), 0.5), faces, units="m", normals=normals)
    om = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert om.has_vertex_normals() and om.has_vertex_colors()
    np.testing.assert_allclose(np.asarray(om.vertex_normals), [[0, 0, 1.0]] * 4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(om.vertices), quad / 1000.0, atol=1e-7)
    tm = trimesh.load(tmp_path / "m.ply", process=False)
    assert len(tm.faces) == 2 and tm.visual.vertex_colors[0, 0] == 128
    header = (tmp_path / "m.ply").read_bytes()[:400].decode("ascii", "replace")
    assert "comment recon (units: m)" in header and "property float nx" in header
    assert ply_units(tmp_path / "m.ply") == "m"
    write_ply(tmp_path / "p.ply", quad, normals=normals)
    op = o3d.io.read_point_cloud(str(tmp_path / "p.ply"))
    assert op.has_normals() and ply_units(tmp_path / "p.ply") == "mm"
    (tmp_path / "other.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    assert ply_units(tmp_path / "other.ply") is None
    with pytest.raises(ValueError, match="normals"):
        write_ply(tmp_path / "x.ply", quad, normals=normals[:3])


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
