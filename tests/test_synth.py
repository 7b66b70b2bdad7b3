"""Acceptance tests of ``recon synth`` (issue 2, item 4).

Sequences are tiny (96x80, 8 frames) and generated once per module. The outputs are read back
with OpenCV/json/tarfile directly (reading through the SCARED loader is tested with the loader),
and checked against independent computations: reprojection with the GT poses, and a second
ray caster (trimesh) on ``gt_mesh.ply``.
"""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.cli import main
from recon.geometry import backproject_np, invert_transform_np, transform_points_np
from recon.synth import SynthConfig, generate

W, H, N, SEED = 96, 80, 8, 3


def _gen(root: Path, name: str, **kw) -> Path:
    cfg = SynthConfig(frames=kw.pop("frames", N), width=kw.pop("width", W), height=kw.pop("height", H),
                      seed=kw.pop("seed", SEED), **kw)
    return generate(cfg, root / name, progress=False)


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    out = {}
    for scene in ("abdomen", "colon"):
        for lighting in ("constant", "endoscope", "severe"):
            out[scene, lighting] = _gen(root, f"{scene}-{lighting}", scene=scene, lighting=lighting)
    out["root"] = root
    return out


def _K(width=W, height=H) -> np.ndarray:
    # the SCARED normalisation, written out independently of the code under test
    return np.array([[0.82 * width, 0, 0.5 * width], [0, 1.02 * height, 0.5 * height], [0, 0, 1.0]])


def _load(seq: Path, n=N):
    d = seq / "image_02" / "data"
    images = [cv2.imread(str(d / f"{i + 1:010d}.png"), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) for i in range(n)]
    zyx = [cv2.imread(str(d / "groundtruth" / f"scene_points{i:06d}.tiff"), cv2.IMREAD_UNCHANGED) for i in range(n)]
    poses = [np.array(json.loads((d / "frame_data" / f"frame_data{i:06d}.json").read_text())["camera-pose"])
             for i in range(n)]
    return images, zyx, poses


def _reproject(zyx, poses, i, j, K):
    """Frame i's GT depth moved into frame j. Returns pixel coords (u, v), predicted depth z and
    the mask of pixels that land inside frame j and agree with its GT depth there (visible)."""
    depth_i, depth_j = zyx[i][..., 0], zyx[j][..., 0]
    pts_i = backproject_np(depth_i, K)
    # camera-pose maps first-camera points into the camera: T_j_i = pose_j @ pose_i^-1
    pts_j = transform_points_np(poses[j] @ invert_transform_np(poses[i]), pts_i)
    z = pts_j[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pts_j[..., 0] / z + K[0, 2]
        v = K[1, 1] * pts_j[..., 1] / z + K[1, 2]
    h, w = depth_j.shape
    inside = (depth_i > 0) & (z > 0) & (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
    u32, v32 = np.where(inside, u, 0).astype(np.float32), np.where(inside, v, 0).astype(np.float32)
    z_j = cv2.remap(depth_j, u32, v32, cv2.INTER_LINEAR)
    err = np.abs(z_j - z)
    visible = inside & (err < 0.5)  # depth-consistency visibility test (occluded points differ by mm)
    return u32, v32, err, inside, visible


# ----------------------------------------------------------------------------- (1) GT exactness
@pytest.mark.parametrize("scene", ["abdomen", "colon"])
def test_gt_depth_reprojects_exactly(seqs, scene):
    _, zyx, poses = _load(seqs[scene, "endoscope"])
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    for i, j in [(0, 1), (0, 4), (2, 7), (7, 0)]:
        _, _, err, inside, visible = _reproject(zyx, poses, i, j, _K())
        assert inside.sum() > 0.3 * H * W
        # most pixels landing in frame j are visible there; wrong poses would give mm errors
        assert visible.sum() > 0.6 * inside.sum(), (i, j, visible.sum(), inside.sum())
        # measured: median 0.005-0.012 mm, which is the bilinear interpolation of depth_j
        assert np.median(err[visible]) < 0.05, (i, j, np.median(err[visible]))


def _flat_colour_diffs(images, zyx, poses, i, j, flat_dn=6.0):
    """|I_i - I_j(reprojected)| in 8-bit levels at visible pixels where frame j is locally flat
    (its 2x2 neighbourhood varies by <= flat_dn), so bilinear sampling does not blur texture."""
    u, v, _, _, visible = _reproject(zyx, poses, i, j, _K())
    img_j = images[j]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    nb = np.stack([img_j[v0, u0], img_j[v0, u0 + 1], img_j[v0 + 1, u0], img_j[v0 + 1, u0 + 1]])
    flat = (nb.max(0) - nb.min(0)).max(-1) <= flat_dn
    sel = visible & flat
    sampled = cv2.remap(img_j, u, v, cv2.INTER_LINEAR)
    return np.abs(sampled - images[i])[sel]


# ----------------------------------------------------------------------------- (2) brightness constancy
@pytest.mark.parametrize("scene", ["abdomen", "colon"])
def test_constant_lighting_colours_reproject(seqs, scene):
    images, zyx, poses = _load(seqs[scene, "constant"])
    for i, j in [(0, 1), (0, 4), (2, 7)]:
        d = _flat_colour_diffs(images, zyx, poses, i, j)
        assert d.size > 200 * 3
        # sensor noise ~1.1 levels per image at mid grey + quantisation: the difference of two
        # observations has sigma ~1.6, median |.| ~1.1. Measured: 0.93-1.13 (generator v1, which
        # point-sampled the texture, gave 1.6-1.8 on the abdomen: sub-pixel vessels aliased)
        assert np.median(d) <= 1.4, (i, j, np.median(d))
        # anti-aliased texture: textured pixels reproject too, not only flat ones (measured 0.99-1.24)
        everywhere = _flat_colour_diffs(images, zyx, poses, i, j, flat_dn=255.0)
        assert np.median(everywhere) <= 1.5, (i, j, np.median(everywhere))
        assert np.percentile(d, 95) <= 8.0, (i, j, np.percentile(d, 95))


# ----------------------------------------------------------------------------- (3) brightness changes
@pytest.mark.parametrize("scene", ["abdomen", "colon"])
@pytest.mark.parametrize("lighting", ["endoscope", "severe"])
def test_non_constant_lighting_changes_brightness(seqs, scene, lighting):
    images_c, zyx, poses = _load(seqs[scene, "constant"])
    images, _, _ = _load(seqs[scene, lighting])
    for i, j in [(0, 4), (2, 7)]:
        change = np.median(_flat_colour_diffs(images, zyx, poses, i, j))
        baseline = np.median(_flat_colour_diffs(images_c, zyx, poses, i, j))
        # measured (seed 3): 13-40 levels vs 0.9-1.8 under constant lighting
        assert change >= 8.0 and change >= 4 * baseline, (i, j, change, baseline)


# ----------------------------------------------------------------------------- (4) independent ray cast
@pytest.mark.parametrize("scene", ["abdomen", "colon"])
def test_gt_depth_matches_trimesh_ray_cast(seqs, scene):
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector

    seq = seqs[scene, "endoscope"]
    mesh = trimesh.load(seq / "gt_mesh.ply", process=False)
    verts = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.faces)
    _, zyx, poses = _load(seq)
    K_inv = np.linalg.inv(_K())
    rng = np.random.default_rng(0)
    errors = []
    for f in (0, 5):
        T_first_cam = invert_transform_np(poses[f])
        centre, R = T_first_cam[:3, 3], T_first_cam[:3, :3]
        for u, v in zip(rng.integers(0, W, 15), rng.integers(0, H, 15)):
            z_gt = float(zyx[f][v, u, 0])
            assert z_gt > 0
            ray_cam = K_inv @ np.array([u, v, 1.0])  # z = 1: the hit's camera z is the ray parameter
            d = R @ ray_cam
            # trimesh's intersector searches triangles by bounding box along the whole ray; keep
            # only triangles near the segment camera -> 1.2 x the GT distance (any earlier hit
            # lies on that segment, and a GT that is too short would find no hit here)
            end = centre + 1.2 * z_gt * d
            lo, hi = np.minimum(centre, end) - 2.0, np.maximum(centre, end) + 2.0
            inside = np.all((verts >= lo) & (verts <= hi), axis=1)
            keep = inside[faces].all(axis=1)
            sub = trimesh.Trimesh(verts, faces[keep], process=False)
            _, _, loc = RayMeshIntersector(sub).intersects_id(
                centre[None], d[None], multiple_hits=True, return_locations=True)
            assert len(loc), (f, u, v)
            z_hits = (loc - centre) @ R[:, 2]
            errors.append(abs(z_hits.min() - z_gt))
    assert max(errors) < 0.01, max(errors)


# ----------------------------------------------------------------------------- metadata + motion
def test_metadata_calibration_and_motion(seqs):
    from scipy.spatial.transform import Rotation

    seq = seqs["abdomen", "endoscope"]
    meta = json.loads((seq / "sequence.json").read_text())
    for key, value in {"generator": "recon.synth", "version": 2, "scene": "abdomen", "lighting": "endoscope",
                       "seed": SEED, "frames": N, "width": W, "height": H, "layout": "scared"}.items():
        assert meta[key] == value, key
    np.testing.assert_allclose(meta["K"], _K())
    fs = cv2.FileStorage(str(seq / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("M1").mat(), _K())
    np.testing.assert_allclose(fs.getNode("M2").mat(), _K())
    assert fs.getNode("D1").mat().size == 5 and fs.getNode("T").mat().size == 3
    fs.release()
    frame = json.loads((seq / "image_02/data/frame_data/frame_data000003.json").read_text())
    np.testing.assert_allclose(frame["camera-calibration"]["KL"], _K())
    # 1-3 mm and about 0.5-1.5 degrees per frame, from the written poses
    for scene in ("abdomen", "colon"):
        _, _, poses = _load(seqs[scene, "endoscope"])
        T = np.array([invert_transform_np(p) for p in poses])
        step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
        rot = np.degrees([Rotation.from_matrix(T[k, :3, :3].T @ T[k + 1, :3, :3]).magnitude() for k in range(N - 1)])
        assert 1.0 <= step.min() and step.max() <= 3.0, step
        assert 0.4 <= np.median(rot) <= 1.5 and rot.max() <= 2.0, rot


def test_ground_truth_files_format(seqs):
    d = seqs["colon", "constant"] / "image_02" / "data"
    assert sorted(p.name for p in d.glob("*.png"))[0] == "0000000001.png" and len(list(d.glob("*.png"))) == N
    zyx = cv2.imread(str(d / "groundtruth" / "scene_points000000.tiff"), cv2.IMREAD_UNCHANGED)
    assert zyx.dtype == np.float32 and zyx.shape == (H, W, 3)
    # channels are [Z, Y, X]: X / Z and Y / Z must be the pixel's ray (pixel-centre convention)
    K = _K()
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(zyx[..., 2] / zyx[..., 0], (u - K[0, 2]) / K[0, 0], atol=1e-5)
    np.testing.assert_allclose(zyx[..., 1] / zyx[..., 0], (v - K[1, 2]) / K[1, 1], atol=1e-5)
    img = cv2.imread(str(d / "0000000001.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint8 and img.shape == (H, W, 3)
    # tone-mapped, not saturated overall
    for lighting in ("endoscope", "severe"):
        img = cv2.imread(str(seqs["abdomen", lighting] / "image_02/data/0000000001.png"))
        assert (img >= 254).mean() < 0.05 and 40 < img.mean() < 200


# ----------------------------------------------------------------------------- (5) determinism
def test_deterministic_for_a_seed(seqs):
    again = _gen(seqs["root"], "again", scene="abdomen", lighting="severe", frames=3)
    other = _gen(seqs["root"], "other-seed", scene="abdomen", lighting="severe", frames=3, seed=SEED + 1)
    ref = seqs["abdomen", "severe"] / "image_02" / "data"
    for i in range(3):
        name = f"{i + 1:010d}.png"
        assert (again / "image_02/data" / name).read_bytes() == (ref / name).read_bytes()
        assert (other / "image_02/data" / name).read_bytes() != (ref / name).read_bytes()
        tiff = f"groundtruth/scene_points{i:06d}.tiff"
        assert (again / "image_02/data" / tiff).read_bytes() == (ref / tiff).read_bytes()


# ----------------------------------------------------------------------------- (6) download layout
def test_download_layout(seqs):
    n, w, h = 5, 64, 48
    dl = _gen(seqs["root"], "download", lighting="severe", frames=n, width=w, height=h, layout="scared-download")
    ex = _gen(seqs["root"], "extracted", lighting="severe", frames=n, width=w, height=h)
    assert {p.name for p in dl.iterdir()} == {".recon-output", "data", "endoscope_calibration.yaml", "gt_mesh.ply", "sequence.json"}
    frames, _ = _read_video(dl / "data" / "rgb.mp4")
    assert len(frames) == n and frames[0].shape == (2 * h, w, 3)
    for i, frame in enumerate(frames):
        left = cv2.imread(str(ex / "image_02/data" / f"{i + 1:010d}.png"))
        # mp4v is lossy: the top half is the left view up to compression error
        assert np.abs(frame[:h].astype(float) - left).mean() < 8.0
    # the bottom half is a real second view (4 mm baseline), not a copy of the top
    assert np.abs(frames[0][h:].astype(float) - frames[0][:h]).mean() > 2.0
    with tarfile.open(dl / "data" / "frame_data.tar.gz") as tar:
        names = tar.getnames()
        assert names == [f"frame_data{i:06d}.json" for i in range(n)]
        pose = json.load(tar.extractfile("frame_data000002.json"))["camera-pose"]
    ref_pose = json.loads((ex / "image_02/data/frame_data/frame_data000002.json").read_text())["camera-pose"]
    np.testing.assert_allclose(pose, ref_pose)
    with tarfile.open(dl / "data" / "scene_points.tar.gz") as tar:
        assert tar.getnames() == [f"scene_points{i:06d}.tiff" for i in range(n)]
        data = tar.extractfile("scene_points000004.tiff").read()
    assert data == (ex / "image_02/data/groundtruth/scene_points000004.tiff").read_bytes()
    assert json.loads((dl / "sequence.json").read_text())["layout"] == "scared-download"


# ----------------------------------------------------------------------------- (7) bad input
@pytest.mark.parametrize("args, needle", [
    (["--size", "320by256"], "320by256"),
    (["--size", "0x256"], "width 0"),
    (["--size", "7x5"], "width 7"),
    (["--size", "320x0"], "height 0"),
    (["--scene", "liver"], "'liver': unknown scene; choose one of abdomen, colon"),
    (["--lighting", "sun"], "'sun': unknown lighting; choose one of constant, endoscope, severe"),
    (["--layout", "zip"], "'zip': unknown layout"),
    (["--frames", "0"], "--frames 0"),
])
def test_bad_cli_input_exits_2(tmp_path, capsys, args, needle):
    code = main(["synth", "--out", str(tmp_path / "out"), "--no-progress", *args])
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_existing_output_needs_overwrite(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    args = ["synth", "--out", str(out), "--frames", "2", "--size", "64x48", "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"--out {out}: holds files recon did not write (keep.txt); pass --overwrite" in err
    assert (out / "keep.txt").exists()
    assert main(args + ["--overwrite"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert not (out / "keep.txt").exists() and len(list((out / "image_02/data").glob("*.png"))) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folders left behind


# ----------------------------------------------------------------------------- closed form + misses
def test_renderer_tilted_plane_closed_form_and_misses():
    from recon.synth.render import LIGHTINGS, Renderer, sensor, tone_map
    from recon.synth.scene import Mesh
    from recon.synth.texture import PALETTES, SolidTexture

    # plane z = 40 + 0.5 x, only for x >= 0 (the left part of the image sees nothing)
    xs = np.linspace(0.0, 200.0, 41)
    ys = np.linspace(-200.0, 200.0, 81)
    X, Y = np.meshgrid(xs, ys)
    verts = np.stack([X, Y, 40 + 0.5 * X], -1).reshape(-1, 3)
    idx = np.arange(verts.shape[0]).reshape(X.shape)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    K = _K(64, 48)
    r = Renderer(Mesh(verts, faces), SolidTexture(0, PALETTES["abdomen"]), K, 64, 48)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 5.0]  # camera 5 mm along +z: the plane is at z_cam = 35 + 0.5 x
    hit = r.cast(T)
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    xn = (u - K[0, 2]) / K[0, 0]  # x = xn * z on the pixel's ray
    # z_cam = 35 + 0.5 xn z  ->  z = 35 / (1 - 0.5 xn), hit where x = xn z >= 0
    expected = 35.0 / (1.0 - 0.5 * xn)
    hits = xn > 1e-3
    misses = xn < -1e-3
    assert hit.valid[hits].all() and not hit.valid[misses].any()
    np.testing.assert_allclose(hit.depth[hits], expected[hits], atol=1e-4)
    assert (hit.depth[misses] == 0).all() and (hit.points[misses] == 0).all()
    img = sensor(tone_map(r.radiance(hit, LIGHTINGS["endoscope"], 70.0), 1.0), LIGHTINGS["endoscope"],
                 np.random.default_rng(0), hit.valid)
    assert (img[misses] == 0).all() and img[hits].mean() > 10


def test_cli_names_match_library(capsys):
    """The flags are SynthOptions' fields: --help lists the generator's own names."""
    import recon.synth as synth

    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for names in (synth.SCENES, synth.LIGHTING_NAMES, synth.LAYOUTS, synth.FORMATS, synth.FOVS):
        assert "{" + ",".join(names) + "}" in text, names


# ----------------------------------------------------------------------------- anti-aliasing
def test_antialiased_albedo_matches_supersampled_pixels():
    """The footprint-filtered albedo approximates a pixel that integrates the point-sampled
    texture (dense Monte Carlo over a Gaussian pixel filter, sigma = footprint / 2), much
    better than point sampling does: aliasing is what made synthetic frames hard to register."""
    from recon.synth.texture import PALETTES, SolidTexture

    tex = SolidTexture(3, PALETTES["abdomen"])
    rng = np.random.default_rng(0)
    n, m, footprint = 300, 400, 0.6  # 0.6 mm: a 160x128 pixel at ~75 mm
    centres = np.zeros((n, 3), np.float32)
    centres[:, :2] = rng.uniform(0, 200, (n, 2))  # on the plane z = 0 (normal +z)
    offsets = np.zeros((m, 3), np.float32)
    offsets[:, :2] = rng.normal(0, footprint / 2, (m, 2))
    samples = (centres[:, None, :] + offsets[None]).reshape(-1, 3)
    integrated = tex.albedo(samples).reshape(n, m, 3).mean(axis=1)
    normals = np.tile(np.float32([0, 0, 1]), (n, 1))
    filtered = tex.albedo_from_fields(tex.fields_with_gradients(centres, normals), centres,
                                      np.full(n, footprint, np.float32))
    point = tex.albedo(centres)
    err_filtered = np.abs(filtered - integrated).mean()
    err_point = np.abs(point - integrated).mean()
    assert err_filtered < 0.5 * err_point, (err_filtered, err_point)
    # and with a vanishing footprint the filtered texture is the point-sampled one
    tiny = tex.albedo_from_fields(tex.fields_with_gradients(centres, normals), centres, np.full(n, 1e-6, np.float32))
    np.testing.assert_allclose(tiny, point, atol=1e-5)


def test_optical_blur_is_a_normalised_gaussian():
    from recon.synth.render import optical_blur

    img = np.zeros((31, 31, 3), np.float32)
    img[15, 15] = 1.0
    out = optical_blur(img, 0.7)
    assert abs(out[..., 0].sum() - 1.0) < 1e-4  # energy kept
    yy, xx = np.mgrid[:31, :31] - 15
    var = (out[..., 0] * (xx**2)).sum()
    assert abs(var - 0.49) < 0.05  # sigma^2 of the PSF
    assert optical_blur(img, 0.0) is img


def test_sequence_is_current_checks_version_and_frames(tmp_path):
    from recon.synth import GENERATOR_VERSION, sequence_is_current

    assert not sequence_is_current(tmp_path / "missing")
    (tmp_path / "sequence.json").write_text("{not json")
    assert not sequence_is_current(tmp_path)
    (tmp_path / "sequence.json").write_text(json.dumps({"version": GENERATOR_VERSION, "frames": 100}))
    assert sequence_is_current(tmp_path) and sequence_is_current(tmp_path, 100)
    assert not sequence_is_current(tmp_path, 60)
    (tmp_path / "sequence.json").write_text(json.dumps({"version": GENERATOR_VERSION - 1, "frames": 100}))
    assert not sequence_is_current(tmp_path, 100)


# ----------------------------------------------------------------------------- --format video (issue 11)
def _read_video(path: Path) -> tuple[list[np.ndarray], float]:
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames, fps


def _all_files(root: Path) -> set[str]:
    """Every path under ``root`` but recon's ownership marker (``recon.lock.MARKER``)."""
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.name != ".recon-output"}


@pytest.mark.parametrize("layout", ["scared", "scared-download"])
def test_video_format_writes_only_clip_and_K(seqs, tmp_path, capsys, layout):
    n, w, h = 5, 64, 48
    out, gt = tmp_path / "user", tmp_path / "hidden"
    args = ["synth", "--out", str(out), "--format", "video", "--frames", str(n), "--size", f"{w}x{h}",
            "--seed", str(SEED), "--lighting", "severe", "--layout", layout, "--no-progress"]
    assert main(args) == 0
    assert "clip.mp4" in capsys.readouterr().out
    assert _all_files(out) == {"clip.mp4", "K.txt"}  # no GT, no metadata: what a user holds
    np.testing.assert_allclose(np.loadtxt(out / "K.txt"), _K(w, h), rtol=1e-9)
    frames, fps = _read_video(out / "clip.mp4")
    assert len(frames) == n and frames[0].shape == (h, w, 3) and fps == pytest.approx(25.0)
    # the GT, only where asked for and elsewhere: the tree of the same frames
    assert main(args + ["--gt-dir", str(gt), "--overwrite"]) == 0
    assert "GT of the same frames" in capsys.readouterr().out
    assert _all_files(out) == {"clip.mp4", "K.txt"}
    assert "sequence.json" in _all_files(gt) and json.loads((gt / "sequence.json").read_text())["layout"] == layout
    reference = _gen(seqs["root"], f"ref-{layout}", lighting="severe", frames=n, width=w, height=h)
    for i, frame in enumerate(_read_video(out / "clip.mp4")[0]):
        left = cv2.imread(str(reference / "image_02/data" / f"{i + 1:010d}.png"))
        assert np.abs(frame.astype(float) - left).mean() < 8.0  # mp4v is lossy
    if layout == "scared":  # the hidden tree is exactly what --format tree writes
        for i in range(n):
            name = f"image_02/data/{i + 1:010d}.png"
            assert (gt / name).read_bytes() == (reference / name).read_bytes()
        assert (gt / "image_02/data/groundtruth/scene_points000004.tiff").read_bytes() == \
            (reference / "image_02/data/groundtruth/scene_points000004.tiff").read_bytes()
    else:
        assert (gt / "data" / "rgb.mp4").is_file() and (gt / "data" / "scene_points.tar.gz").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hidden", "user"]  # no temporary folders left


def test_video_format_library_call(tmp_path):
    out = generate(SynthConfig(frames=2, width=64, height=48), tmp_path / "v", progress=False, output_format="video")
    assert _all_files(out) == {"clip.mp4", "K.txt"}


@pytest.mark.parametrize("extra, needle", [
    (["--format", "mp4"], "--format 'mp4': unknown format; choose one of tree, video"),
    (["--gt-dir", "{tmp}/gt"], "only with --format video"),
    (["--format", "video", "--gt-dir", "{tmp}/out/gt"], "must lie outside --out"),
    (["--format", "video", "--gt-dir", "{tmp}"], "must lie outside --out"),
    (["--format", "video", "--gt-dir", "{tmp}/full"], "--gt-dir {tmp}/full: holds files recon did not write (keep.txt); pass --overwrite"),
])
def test_video_format_bad_input(tmp_path, capsys, extra, needle):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    extra = [e.replace("{tmp}", str(tmp_path)) for e in extra]
    code = main(["synth", "--out", str(tmp_path / "out"), "--frames", "2", "--size", "64x48", "--no-progress", *extra])
    err = capsys.readouterr().err
    assert code == 2 and needle.replace("{tmp}", str(tmp_path)) in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full"]  # nothing written
