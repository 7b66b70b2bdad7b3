"""GT intermediates of ``recon synth --intermediates`` (issue 14, item 1).

Closed-form cases on hand-made depth maps (a fronto-parallel plane under a known translation,
a near strip occluding a far plane), then consistency on tiny generated sequences, checked
with OpenCV's projection and remapping rather than the code under test.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.cli import main
from recon.errors import ReconError
from recon.synth import SynthConfig, generate, sequence_is_current
from recon.synth.intermediates import FrameLayers, list_pairs, load_pair, pair_ground_truth

W, H = 64, 48
SEQ_W, SEQ_H, SEQ_N, SEED = 96, 80, 3, 4


def _K(width=W, height=H) -> np.ndarray:
    # the SCARED normalisation, written out independently of the code under test
    return np.array([[0.82 * width, 0, 0.5 * width], [0, 1.02 * height, 0.5 * height], [0, 0, 1.0]])


def _pose(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _frame(depth, t=(0, 0, 0), image=None, **layers) -> FrameLayers:
    image = np.full((*depth.shape, 3), 128, np.uint8) if image is None else image
    return FrameLayers(image, np.asarray(depth, np.float32), _pose(t), **layers)


# ----------------------------------------------------------------------------- closed form
@pytest.mark.parametrize("tx, ty", [(2.9, 0.0), (-1.7, 1.3)])
def test_plane_translation_flow_and_visibility(tx, ty):
    """Plane Z = 50 mm, the source camera moved by (tx, ty, 0): flow = -(fx tx, fy ty) / Z at
    every pixel; visible = the pixels whose shifted position is inside the image."""
    Z, K = 50.0, _K()
    depth = np.full((H, W), Z)
    gt = pair_ground_truth(_frame(depth), _frame(depth, (tx, ty, 0)), K, 0, 1)
    du, dv = -K[0, 0] * tx / Z, -K[1, 1] * ty / Z
    np.testing.assert_allclose(gt.flow[0], du, atol=1e-5)
    np.testing.assert_allclose(gt.flow[1], dv, atol=1e-5)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    inside = (u + du >= 0) & (u + du <= W - 1) & (v + dv >= 0) & (v + dv <= H - 1)
    assert gt.flow_valid.all()
    np.testing.assert_array_equal(gt.visible, inside)
    np.testing.assert_allclose(gt.T_src_tgt[:3, 3], [-tx, -ty, 0], atol=1e-12)


def test_plane_forward_motion_flow():
    """Source camera moved forward by tz: u' - cx = (u - cx) Z / (Z - tz)."""
    Z, tz, K = 60.0, 3.0, _K()
    depth = np.full((H, W), Z)
    gt = pair_ground_truth(_frame(depth), _frame(depth, (0, 0, tz)), K, 0, 1)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(gt.flow[0], (u - K[0, 2]) * tz / (Z - tz), atol=1e-5)
    np.testing.assert_allclose(gt.flow[1], (v - K[1, 2]) * tz / (Z - tz), atol=1e-5)


def test_occluding_strip_band():
    """A strip of columns [a, b) at Z1 in front of a plane at Z2, source moved by +tx: the strip
    shifts by s1 = fx tx / Z1, the background by s2 < s1, so the background columns
    [a - (s1 - s2), a) are hidden behind the strip in the source. Pixels within 1.5 px of a
    depth edge (where bilinear sampling mixes both surfaces) are not checked."""
    K, Z1, Z2, tx, a, b = _K(), 30.0, 90.0, 5.0, 24, 40
    s1, s2 = K[0, 0] * tx / Z1, K[0, 0] * tx / Z2
    u = np.broadcast_to(np.arange(W, dtype=float)[None], (H, W))
    depth = np.where((u >= a) & (u < b), Z1, Z2)
    depth_src = np.where((u + s1 >= a) & (u + s1 < b), Z1, Z2)  # the strip as the source sees it
    gt = pair_ground_truth(_frame(depth), _frame(depth_src, (tx, 0, 0)), K, 0, 1)
    fg = (u >= a) & (u < b)
    landing = u - np.where(fg, s1, s2)
    occluded = ~fg & (u >= a - (s1 - s2)) & (u < a)
    expected = (landing >= 0) & ~occluded
    edges = [a - 0.5, b - 0.5, a - (s1 - s2)]
    src_edges = [a - s1, b - s1]
    far = np.min([np.abs(u - e) for e in edges], axis=0) > 1.5
    far &= np.min([np.abs(landing - e) for e in src_edges], axis=0) > 1.5
    assert far.mean() > 0.6 and (occluded & far).sum() >= 2 * H
    np.testing.assert_array_equal(gt.visible[far], expected[far])


def test_brightness_and_its_parts_closed_form():
    """Integer shift (4 px) of a textured plane: the warped source is the target exactly, so the
    brightness change is 0; with constant radiance r, exposures e_t, e_s and specular parts
    a (target), c (source) the parts are exp(-e_s r) - exp(-e_t r), f(r, e_s) - f(r - a + c, e_s)
    and f(r - a + c, e_s) - f(r_s, e_s) with f(x, e) = 1 - exp(-e x)."""
    K, Z, shift = _K(), 50.0, 4
    tx = shift * Z / K[0, 0]
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (H, W + shift, 3), dtype=np.uint8)
    img_t, img_s = tex[:, :W], tex[:, shift:]  # source pixel u' sees the target's u' + shift
    depth = np.full((H, W), Z)
    a, c, diffuse, e_t, e_s = 0.05, 0.2, 0.4, 1.3, 0.9
    rad = lambda spec: np.full((H, W, 3), diffuse + spec, np.float32)  # noqa: E731
    tgt = _frame(depth, image=img_t, radiance=rad(a), specular=np.full((H, W), a, np.float32), exposure=e_t)
    src = _frame(depth, (tx, 0, 0), image=img_s, radiance=rad(c), specular=np.full((H, W), c, np.float32),
                 exposure=e_s)
    gt = pair_ground_truth(tgt, src, K, 0, 1)
    vis = gt.visible
    assert vis[:, shift + 1:].all() and not vis[:, :shift].any()  # column `shift` lands on 0 +- rounding
    np.testing.assert_allclose(gt.flow[0], -shift, atol=1e-6)
    assert np.abs(gt.brightness[:, vis]).max() < 1e-5
    f = lambda x, e: 1 - np.exp(-e * x)  # noqa: E731
    r = diffuse + a
    np.testing.assert_allclose(gt.exposure[:, vis], f(r, e_t) - f(r, e_s), atol=1e-5)
    np.testing.assert_allclose(gt.specular[:, vis], f(r, e_s) - f(r - a + c, e_s), atol=1e-5)
    np.testing.assert_allclose(gt.shading[:, vis], 0.0, atol=1e-5)  # same diffuse radiance in both
    assert (gt.exposure[:, ~vis] == 0).all() and (gt.brightness[:, ~vis] == 0).all()


# ----------------------------------------------------------------------------- generated sequences
@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    root = tmp_path_factory.mktemp("inter")
    out = {}
    for lighting in ("constant", "severe"):
        cfg = SynthConfig(lighting=lighting, frames=SEQ_N, width=SEQ_W, height=SEQ_H, seed=SEED)
        out[lighting] = generate(cfg, root / lighting, progress=False, intermediates=True)
    out["plain"] = generate(SynthConfig(lighting="severe", frames=SEQ_N, width=SEQ_W, height=SEQ_H, seed=SEED),
                            root / "plain", progress=False)
    return out


def _read(seq: Path, i: int):
    d = seq / "image_02" / "data"
    img = cv2.imread(str(d / f"{i + 1:010d}.png"), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32)
    xyz = cv2.imread(str(d / "groundtruth" / f"scene_points{i:06d}.tiff"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    pose = np.array(json.loads((d / "frame_data" / f"frame_data{i:06d}.json").read_text())["camera-pose"])
    return img, xyz.astype(np.float64), pose


def test_pairs_listed_both_directions(seqs):
    pairs = [(i, i + 1) for i in range(SEQ_N - 1)] + [(i + 1, i) for i in range(SEQ_N - 1)]
    assert list_pairs(seqs["constant"]) == sorted(pairs)
    meta = json.loads((seqs["constant"] / "sequence.json").read_text())
    assert meta["intermediates"]["pairs"] == len(pairs)


def test_flow_matches_opencv_projection(seqs):
    """The stored flow equals cv2.projectPoints of the target's GT points under the JSON poses."""
    seq = seqs["severe"]
    K = _K(SEQ_W, SEQ_H)
    for t, s in [(0, 1), (2, 1)]:
        _, xyz, pose_t = _read(seq, t)
        _, _, pose_s = _read(seq, s)
        T = pose_s @ np.linalg.inv(pose_t)  # camera-pose maps first-camera points into the camera
        proj, _ = cv2.projectPoints(xyz.reshape(-1, 3), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, None)
        u, v = np.meshgrid(np.arange(SEQ_W), np.arange(SEQ_H))
        want = proj.reshape(SEQ_H, SEQ_W, 2) - np.stack([u, v], -1)
        gt = load_pair(seq, t, s)
        assert gt.flow_valid.all() and gt.visible.mean() > 0.8
        np.testing.assert_allclose(gt.flow.transpose(1, 2, 0), want, atol=2e-3)
        np.testing.assert_allclose(gt.T_src_tgt, T, atol=1e-6)


def test_constant_lighting_warp_reproduces_target(seqs):
    """Under constant lighting, the source remapped by the GT flow (OpenCV) matches the target
    on visible pixels to sensor noise (~1.2 grey levels per image); the stored brightness change
    is that difference."""
    seq = seqs["constant"]
    for t, s in list_pairs(seq):
        gt = load_pair(seq, t, s)
        img_t, img_s = _read(seq, t)[0], _read(seq, s)[0]
        u, v = np.meshgrid(np.arange(SEQ_W, dtype=np.float32), np.arange(SEQ_H, dtype=np.float32))
        warped = cv2.remap(img_s, u + gt.flow[0], v + gt.flow[1], cv2.INTER_LINEAR)
        diff = (img_t - warped)[gt.visible]
        assert np.abs(diff).mean() < 2.0 and np.median(np.abs(diff)) < 1.5, (t, s, np.abs(diff).mean())
        np.testing.assert_allclose(255 * gt.brightness.transpose(1, 2, 0)[gt.visible], diff, atol=0.2)
        assert np.abs(gt.lighting[:, gt.visible]).mean() < 1.0 / 255  # no lighting change, only resampling
        assert (gt.exposure == 0).all() and (gt.specular == 0).all()


def test_severe_parts_explain_the_change(seqs):
    """Under severe lighting the change is many grey levels; exposure + specular + shading leave
    only sensor noise: zero-mean, ~1-2 levels."""
    seq = seqs["severe"]
    for t, s in list_pairs(seq):
        gt = load_pair(seq, t, s)
        vis = gt.visible
        change = 255 * np.abs(gt.brightness[:, vis]).mean()
        noise = 255 * gt.noise[:, vis]
        assert change > 3.0 and noise.std() < 2.0 and abs(noise.mean()) < 0.3, (t, s, change, noise.std())
        assert 255 * np.abs(gt.specular[:, vis]).mean() > 0.1


def test_default_output_unchanged(seqs):
    """--intermediates adds files and a sequence.json key; everything else is byte-identical."""
    plain, inter = seqs["plain"], seqs["severe"]
    files = sorted(p.relative_to(plain) for p in plain.rglob("*") if p.is_file())
    extra = sorted(p.relative_to(inter) for p in inter.rglob("*") if p.is_file())
    assert [f for f in extra if f.parts[0] != "intermediates"] == files
    for f in files:
        if f.name not in ("sequence.json", ".recon-output"):  # both list what was written
            assert (plain / f).read_bytes() == (inter / f).read_bytes(), f
    meta_plain = json.loads((plain / "sequence.json").read_text())
    meta = json.loads((inter / "sequence.json").read_text())
    assert "intermediates" not in meta_plain and {k: v for k, v in meta.items() if k != "intermediates"} == meta_plain
    assert sequence_is_current(plain, SEQ_N) and sequence_is_current(inter, SEQ_N)


# ----------------------------------------------------------------------------- bad input
def test_load_pair_errors(seqs, tmp_path):
    with pytest.raises(ReconError, match="no GT intermediates for target 0, source 2"):
        load_pair(seqs["constant"], 0, 2)
    with pytest.raises(ReconError, match="no GT intermediates folder"):
        list_pairs(seqs["plain"])
    bad = tmp_path / "intermediates"
    bad.mkdir()
    (bad / "pair_000000_000001.npz").write_bytes(b"not a zip")
    with pytest.raises(ReconError, match="unreadable GT intermediates"):
        load_pair(tmp_path, 0, 1)
    np.savez(bad / "pair_000001_000000.npz", flow=np.zeros((2, 2, 2)), format_version=np.int64(99))
    with pytest.raises(ReconError, match="lacks flow_valid"):
        load_pair(bad, 1, 0)


def test_cli_intermediates_need_a_tree(tmp_path, capsys):
    code = main(["synth", "--out", str(tmp_path / "v"), "--format", "video", "--intermediates", "--frames", "2",
                 "--size", "64x48", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "--intermediates: needs the GT tree" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "v").exists()


# ----------------------------------------------------------------------------- the wet preset
def _plane_renderer(Z=50.0, size=(64, 48)):
    """A fronto-parallel plane z = Z (normals towards the camera at the origin)."""
    from recon.synth.render import Renderer
    from recon.synth.scene import Mesh
    from recon.synth.texture import PALETTES, SolidTexture

    xs = np.linspace(-200.0, 200.0, 21)
    X, Y = np.meshgrid(xs, xs)
    verts = np.stack([X, Y, np.full_like(X, Z)], -1).reshape(-1, 3)
    idx = np.arange(verts.shape[0]).reshape(X.shape)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    K = _K(*size)
    return Renderer(Mesh(verts, faces), SolidTexture(0, PALETTES["abdomen"]), K, *size), K


def test_film_lobe_closed_form():
    """No widening: the plain Blinn-Phong lobe; a normal variance v widens it to
    n_eff = 1 / (1/n + v) and scales its peak by (n_eff + 8) / (n + 8) (energy kept)."""
    from recon.synth.render import film_lobe

    cos = np.array([1.0, 0.999, 0.99, 0.5], np.float32)
    np.testing.assert_allclose(film_lobe(cos, 40.0, 0.3, np.zeros(4, np.float32)), 0.3 * cos.astype(float) ** 40,
                               rtol=1e-5)
    # n = 100, v = 0.01: n_eff = 50, peak 0.3 * 58 / 108
    got = film_lobe(cos, 100.0, 0.3, np.full(4, 0.01, np.float32))
    np.testing.assert_allclose(got, 0.3 * 58 / 108 * cos.astype(float) ** 50, rtol=1e-4)


def test_relief_single_wave_closed_form():
    """One plane wave along x of wavelength L: h = a cos(k x), grad h = -a k sin(k x) x_hat with
    a k = slope sqrt(3); a pixel filter of sigma attenuates it by exp(-(k sigma)^2 / 2) and
    returns slope^2 (1 - att^2) as the removed variance; the film's drift shifts it."""
    from recon.synth.render import Lighting

    r, _ = _plane_renderer()
    r.relief_dirs = np.array([[1.0, 0.0, 0.0]], np.float32)
    r.relief_phase = np.zeros(1, np.float32)
    r.relief_octave = np.zeros(1, np.float32)  # wavelength = relief_mm
    L, slope = 2.0, 0.2
    light = Lighting(falloff=True, specular=1.0, shininess=100.0, ambient=0.0, auto_exposure=False,
                     relief_slope=slope, relief_mm=L, film_f0=0.02, film_drift=(0.3, 0.0, 0.0))
    x = np.array([0.0, 0.1, 0.37, 1.5], np.float32)
    pts = np.stack([x, np.full(4, 3.0), np.full(4, 50.0)], 1).astype(np.float32)
    k = 2 * np.pi / L
    grad, removed = r.relief_gradient(pts, light)
    np.testing.assert_allclose(grad[:, 0], -slope * np.sqrt(3) * np.sin(k * x), atol=1e-5)
    np.testing.assert_allclose(grad[:, 1:], 0.0, atol=1e-7)
    assert (removed == 0).all()
    sigma = np.full(4, 0.25, np.float32)
    att = np.exp(-0.5 * (k * 0.25) ** 2)
    grad, removed = r.relief_gradient(pts, light, sigma)
    np.testing.assert_allclose(grad[:, 0], -slope * np.sqrt(3) * np.sin(k * x) * att, atol=1e-5)
    np.testing.assert_allclose(removed, slope**2 * (1 - att**2), rtol=1e-4)
    grad, _ = r.relief_gradient(pts, light, frame=2)  # the film has flowed 0.6 mm along +x
    np.testing.assert_allclose(grad[:, 0], -slope * np.sqrt(3) * np.sin(k * (x - 0.6)), atol=1e-5)


def test_film_specular_without_relief_is_blinn_phong():
    """Zero relief on a fronto-parallel plane: the film's specular is the ordinary Blinn-Phong
    term (as under ``endoscope``) but for the pixel's spread of n - v, which on a plane is the
    ray's change per pixel, 1/fx and 1/fy at the centre: a hand-computed glint there of
    specular (n_eff + 8)/(n + 8) with n_eff = 1 / (1/n + (1/fx^2 + 1/fy^2) / 24)."""
    from recon.synth.render import LIGHTINGS, Lighting

    r, K = _plane_renderer()
    hit = r.cast(np.eye(4))
    ref = 50.0
    endo = LIGHTINGS["endoscope"]
    film = Lighting(falloff=True, specular=endo.specular, shininess=endo.shininess, ambient=0.0, auto_exposure=False,
                    film_f0=1e-9)
    # the pixel spread (~5e-5 rad^2) barely widens a lobe of shininess 40 (1/n = 0.025): < 1 %
    np.testing.assert_allclose(r.specular_radiance(hit, film, ref), r.specular_radiance(hit, endo, ref), rtol=1e-2)
    n, spec = 20000.0, 50.0
    glint = Lighting(falloff=True, specular=spec, shininess=n, ambient=0.0, auto_exposure=False, film_f0=0.02)
    s = r.film_specular(hit, glint).reshape(48, 64)
    # pixel (32, 24) is the principal point: its ray is the view axis, cos = 1
    n_eff = 1 / (1 / n + (1 / K[0, 0] ** 2 + 1 / K[1, 1] ** 2) / 24)
    np.testing.assert_allclose(s[24, 32], spec * (n_eff + 8) / (n + 8), rtol=2e-3)
    assert s[24, 32] > 10 * s[24, 36] and s.argmax() == 24 * 64 + 32  # a sharp glint at the centre


def test_film_transmission_closed_form():
    from recon.synth.render import film_transmission

    cos = np.array([1.0, 0.5, 0.0], np.float32)
    F = 0.02 + 0.98 * (1 - cos.astype(float)) ** 5
    np.testing.assert_allclose(film_transmission(cos, 0.02), (1 - F) ** 2, rtol=1e-6)


@pytest.fixture(scope="module")
def wet(tmp_path_factory):
    cfg = SynthConfig(lighting="wet", frames=SEQ_N, width=SEQ_W, height=SEQ_H, seed=SEED)
    return generate(cfg, tmp_path_factory.mktemp("wet") / "wet", progress=False, intermediates=True)


def test_wet_parts_explain_the_change(wet):
    """Under ``wet`` the parts still telescope: brightness - (exposure + specular + shading) is
    sensor noise only, and the film's glints make a specular change of several grey levels."""
    for t, s in list_pairs(wet):
        gt = load_pair(wet, t, s)
        vis = gt.visible
        noise = 255 * gt.noise[:, vis]
        assert noise.std() < 2.5 and abs(noise.mean()) < 0.3, (t, s, noise.std(), noise.mean())
        assert 255 * np.abs(gt.specular[:, vis]).max() > 20  # glints appear / disappear / move


def test_existing_presets_unchanged():
    """The wet film's parameters are off for the other presets, and a tiny render of each
    matches the one made before the wet preset existed (per-frame means and pixels, seed 7,
    64x48, 3 frames, measured with the previous commit's code)."""
    from recon.synth import SyntheticScene
    from recon.synth.render import LIGHTINGS

    for name in ("constant", "endoscope", "severe"):
        lt = LIGHTINGS[name]
        assert (lt.relief_slope, lt.film_f0, tuple(lt.film_drift)) == (0.0, 0.0, (0.0, 0.0, 0.0))
    before = {  # (scene, lighting): (per-frame mean grey levels, pixel (24, 32) of frame 2)
        ("abdomen", "constant"): ([121.35, 121.67, 121.92], [171, 84, 77]),
        ("abdomen", "endoscope"): ([95.27, 93.99, 91.33], [166, 103, 96]),
        ("abdomen", "severe"): ([96.53, 88.83, 94.67], [141, 90, 85]),
        ("colon", "constant"): ([136.38, 136.11, 135.43], [196, 118, 96]),
        ("colon", "endoscope"): ([84.78, 87.52, 89.79], [29, 18, 15]),
        ("colon", "severe"): ([91.44, 88.88, 98.22], [50, 32, 27]),
    }
    for (scene, lighting), (means, pixel) in before.items():
        cfg = SynthConfig(scene=scene, lighting=lighting, frames=3, width=64, height=48, seed=7)
        frames = list(SyntheticScene(cfg).frames())
        np.testing.assert_allclose([f.left.astype(np.float64).mean() for f in frames], means, atol=0.05)
        np.testing.assert_allclose(frames[2].left[24, 32], pixel, atol=1)


def test_a_landing_on_the_border_counts_as_inside_whatever_the_rounding():
    """Row 0 under a motion without vertical part lands on v = 0; rounding puts it at +-1e-15 px
    depending on the CPU. Within 1e-6 px it is inside; 0.01 px outside it is not."""
    from recon.synth.intermediates import visibility

    h, w = 6, 8
    depth = np.full((h, w), 50.0)
    flow = np.zeros((2, h, w))
    flow[1, 0] = -5e-15  # row 0 rounded just above the image
    flow[1, 1] = -1.01  # row 1 lands 0.01 px above row 0
    vis = visibility(flow, depth, np.ones((h, w), bool), depth)
    assert vis[0].all() and not vis[1].any() and vis[2:].all()
