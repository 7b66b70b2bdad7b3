"""recon.evaluation.surface_metrics (meshes, clouds, the crop rule), deterministic meshes,
export-gt's TUM output and training validation on the shared depth protocol."""

import contextlib
import json
import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
import trimesh

from data_fixtures import write_scared
from recon.cli import main
from recon.errors import ReconError
from recon.evaluation import surface_metrics


def _quad(z=0.0, half=5.0, x0=0.0):
    v = np.array([[x0 - half, -half, z], [x0 + half, -half, z], [x0 + half, half, z], [x0 - half, half, z]])
    return trimesh.Trimesh(vertices=v, faces=[[0, 1, 2], [0, 2, 3]], process=False)


def _grid(z, step, half=5.0):
    x, y = np.meshgrid(np.arange(-half, half + 1e-9, step), np.arange(-half, half + 1e-9, step))
    return np.c_[x.ravel(), y.ravel(), np.full(x.size, z)]


def _json(p):
    return json.loads(Path(p).read_text())


def test_vertices_only_obj_gt_is_a_cloud_and_the_crop_rule(tmp_path):
    # SCARED's point_cloud.obj: 'v x y z' lines and no faces. GT: a 0.5 mm grid 1 mm above the
    # predicted quad ([-5, 5]^2), plus 3 points at x = 9.9 (inside bbox + 5 mm) and 3 at x = 10.1
    # and 3 at x = 100 (outside): the crop keeps 21 * 21 + 3 points.
    grid = _grid(1.0, 0.5)
    extra = np.array([[9.9, 0, 1], [9.9, 1, 1], [9.9, 2, 1], [10.1, 0, 1], [10.1, 1, 1], [10.1, 2, 1],
                      [100, 0, 1], [100, 1, 1], [100, 2, 1]])
    pts = np.concatenate([grid, extra])
    (tmp_path / "point_cloud.obj").write_text("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts))
    _quad().export(tmp_path / "mesh.ply")
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "mesh.ply"), "--gt", str(tmp_path / "point_cloud.obj"),
                 "--samples", "20000", "--tau", "1.1", "--json", str(tmp_path / "o.json")]) == 0
    r = _json(tmp_path / "o.json")
    assert r["gt_kind"] == "cloud" and r["pred_kind"] == "mesh"
    assert r["n_gt_points"] == 441 + 3 and r["n_pred_points"] == 20000
    # every pred sample is 1 mm below the grid plane, at most (0.25, 0.25) off a grid point
    assert 1.0 <= r["accuracy"] <= math.sqrt(1 + 2 * 0.25**2) and r["precision"] == 1.0
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "mesh.ply"), "--gt", str(tmp_path / "point_cloud.obj"),
                 "--samples", "2000", "--no-crop", "--json", str(tmp_path / "n.json")]) == 0
    assert _json(tmp_path / "n.json")["n_gt_points"] == len(pts) and _json(tmp_path / "n.json")["crop_margin"] is None


def test_mesh_gt_cropped_by_triangle_centroid():
    # GT: the pred quad shifted up 1 mm plus a far quad around x = 100. Cropped, all GT samples lie
    # on the near quad: completeness ~ 1 mm; uncropped, about half of them are ~90 mm away.
    gt = trimesh.util.concatenate([_quad(1.0), _quad(1.0, x0=100.0)])
    cropped = surface_metrics(_quad(), gt, n_samples=20000)
    assert cropped.completeness == pytest.approx(1.0, abs=0.05) and cropped.gt_kind == "mesh"
    full = surface_metrics(_quad(), gt, n_samples=20000, crop_margin=None)
    assert full.completeness > 40 and full.accuracy == pytest.approx(cropped.accuracy, abs=0.05)
    with pytest.raises(ReconError, match="no GT inside"):
        surface_metrics(_quad(x0=500.0), _grid(0, 1.0))


def test_surface_inputs_agree():
    from recon.fusion import Mesh

    q = _quad()
    v, f = np.asarray(q.vertices), np.asarray(q.faces)
    ref = surface_metrics(q, _quad(0.5), n_samples=3000)
    assert surface_metrics((v, f), _quad(0.5), n_samples=3000) == ref
    assert surface_metrics(Mesh(v.astype(np.float32), f.astype(np.int32), np.zeros_like(v, np.float32)),
                           _quad(0.5), n_samples=3000) == ref
    cloud = surface_metrics(_grid(0, 0.1), _grid(0.5, 0.1))  # cloud-to-cloud: exactly 0.5 everywhere
    assert cloud.accuracy == pytest.approx(0.5) and cloud.completeness == pytest.approx(0.5)
    assert cloud.pred_kind == cloud.gt_kind == "cloud" and cloud.n_pred_points == len(_grid(0, 0.1))


def test_empty_and_unreadable_clouds_exit_2(tmp_path, capsys):
    _quad().export(tmp_path / "mesh.ply")
    (tmp_path / "empty.obj").write_text("# no vertices\n")
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "mesh.ply"), "--gt", str(tmp_path / "empty.obj")]) == 2
    err = capsys.readouterr().err
    assert "empty.obj" in err and "empty" in err and "Traceback" not in err
    with pytest.raises(ReconError, match="empty"):
        surface_metrics(np.zeros((0, 3)), _quad())
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "mesh.ply"), "--gt", str(tmp_path / "nope.ply")]) == 2


# --------------------------------------------------------------------------- deterministic meshes
def test_canonical_mesh_is_order_independent_and_keeps_orientation():
    from recon.fusion import Mesh, canonical_mesh

    s = trimesh.creation.icosphere(subdivisions=2)
    colors = np.abs(np.asarray(s.vertices, np.float32))
    m = Mesh(np.asarray(s.vertices, np.float32), np.asarray(s.faces, np.int32), colors)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(m.vertices))
    inv = np.argsort(perm)
    faces = inv[m.faces][rng.permutation(len(m.faces))]
    faces = np.roll(faces, 1, axis=1)  # same triangles, other starting vertex: same winding
    shuffled = Mesh(m.vertices[perm], faces.astype(np.int32), colors[perm])
    a, b = canonical_mesh(m), canonical_mesh(shuffled)
    for x, y in ((a.vertices, b.vertices), (a.faces, b.faces), (a.colors, b.colors)):
        np.testing.assert_array_equal(x, y)
    # outward normals (the icosphere is centred at the origin) survive the reordering
    tri = a.vertices[a.faces].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.sum(n * tri.mean(1), axis=1) > 0)
    assert len(a.faces) == len(s.faces) and len(a.vertices) == len(s.vertices)


def test_tsdf_mesh_identical_across_runs():
    from recon.fusion import TSDFVolume

    W, H = 48, 36
    K = np.array([[0.82 * W, 0, 0.5 * W], [0, 1.02 * H, 0.5 * H], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    depth = (40.0 + 0.1 * u + 0.05 * v).astype(np.float32)
    img = np.dstack([u / W, v / H, np.full_like(u, 0.5, float)]).astype(np.float32)

    def fuse():
        tsdf = TSDFVolume(voxel_size=1.0, truncation=4.0, block_count=2000)
        for k in range(3):
            T = np.eye(4)
            T[0, 3] = 0.7 * k
            tsdf.integrate(depth, img, K, T)
        return tsdf.extract_mesh(min_weight=1)

    a, b = fuse(), fuse()
    assert len(a.faces) > 50
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    order = np.lexsort(np.c_[a.vertices, a.colors].T[::-1])  # rows sorted by x, then y, z, colours
    np.testing.assert_array_equal(order, np.arange(len(order)))


# --------------------------------------------------------------------------- export-gt TUM
def test_export_gt_writes_tum_in_metres(tmp_path):
    kf = write_scared(tmp_path / "kf", n=4)
    out = tmp_path / "gt.npz"
    assert main(["export-gt", "--sequence", str(kf), "--out", str(out), "--poses", "--fps", "25"]) == 0
    rows = [[float(x) for x in line.split(" ")] for line in (tmp_path / "gt_trajectory.txt").read_text().splitlines()
            if not line.startswith("#")]
    # data_fixtures.camera_pose: camera i centred at x = 2i mm -> 0.002 i m, frame i at i / 25 s
    assert [r[0] for r in rows] == pytest.approx([0, 0.04, 0.08, 0.12])
    assert [r[1] for r in rows] == pytest.approx([0, 0.002, 0.004, 0.006])
    with np.load(tmp_path / "gt_poses.npz") as z:
        assert z["data"].shape == (3, 4, 4)
    assert main(["eval-pose", "--pred", str(tmp_path / "gt_poses.npz"), "--relative", "--gt",
                 str(tmp_path / "gt_trajectory.txt"), "--json", str(tmp_path / "p.json")]) == 0
    assert _json(tmp_path / "p.json")["ate_sim3"] == pytest.approx(0, abs=1e-6)


def test_export_gt_out_extension_picks_the_format(tmp_path, capsys):
    """--out gt.txt writes the TUM trajectory alone (metres, seconds, header comment); .npz the
    reference layout; another extension, or a split to .txt, is a one-line error writing nothing."""
    kf = write_scared(tmp_path / "kf", n=4)
    out = tmp_path / "gt.txt"
    assert main(["export-gt", "--sequence", str(kf), "--out", str(out), "--fps", "25"]) == 0
    head, *lines = out.read_text().splitlines()
    assert head.startswith("# ") and "metres" in head
    rows = np.array([[float(x) for x in ln.split(" ")] for ln in lines])
    np.testing.assert_allclose(rows[:, 0], [0, 0.04, 0.08, 0.12])  # frame i at i / 25 s
    np.testing.assert_allclose(rows[:, 1], [0, 0.002, 0.004, 0.006])  # camera i at x = 2i mm, in metres
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt.txt", "kf"]  # nothing else written
    assert main(["export-gt", "--sequence", str(kf), "--out", str(tmp_path / "gt.csv")]) == 2
    assert "gt.csv: must end in .npz or .txt" in capsys.readouterr().err
    split = tmp_path / "split.txt"
    split.write_text("kf 1 l\n")
    assert main(["export-gt", "--split", str(split), "--out", str(tmp_path / "s.txt")]) == 2
    assert "needs --sequence" in capsys.readouterr().err and not (tmp_path / "s.txt").exists()


# --------------------------------------------------------------------------- training validation
class _ConstDisp(torch.nn.Module):
    def __init__(self, disp):
        super().__init__()
        self.disp = disp

    def forward(self, img):
        return SimpleNamespace(disp=[self.disp])


def test_training_validation_is_the_reference_protocol(tmp_path):
    from pipelines.train import validate

    kf = write_scared(tmp_path / "kf", n=3)
    sig = torch.rand(1, 1, 12, 16, generator=torch.Generator().manual_seed(0)) * 0.01 + 0.005
    networks = SimpleNamespace(depth=_ConstDisp(sig))
    cfg = SimpleNamespace(data=SimpleNamespace(val=[str(kf)], data_root=None, val_frames=3, width=16, height=12))
    got = validate(networks, cfg, torch.device("cpu"), contextlib.nullcontext)
    from recon.data import open_sequence

    seq = open_sequence(str(kf))
    expected = []
    for i in range(3):  # evaluate_depth.py restated: disp_to_depth's scaled disparity, resize, invert, ...
        gt = seq.frame(i).depth.astype(np.float64)
        scaled = 1 / 150 + (1 / 0.1 - 1 / 150) * sig[0, 0].double().numpy()
        pred = 1 / cv2.resize(scaled, (gt.shape[1], gt.shape[0]))
        mask = (gt > 1e-3) & (gt < 150)
        p, g = pred[mask], gt[mask]
        p = np.clip(p * np.median(g) / np.median(p), 1e-3, 150)
        expected.append(np.mean(np.abs(g - p) / g))
    assert got["abs_rel"] == pytest.approx(np.mean(expected), rel=1e-6)
