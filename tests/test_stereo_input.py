"""Stereo input for any stereo scope (issue 30): ``--right`` / ``--stereo`` with ``--stereo-calib``.

The calibration reader is checked against files written here by cv2.FileStorage (YAML, XML,
JSON), by hand (OpenCV 3/4's ``%YAML:1.0`` header), by PyYAML and by json, with the values
known from what was written (a Rodrigues vector against scipy's rotation). The splitter against
a hand-made array. The acceptance test renders one synthetic stereo pair and writes it as a
SCARED keyframe, as left/right folders + an OpenCV stereo YAML, and as a side-by-side mp4 (and a
top-bottom folder) + the same YAML: the stereo scale factors agree within 1 %.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from recon.cli import main
from recon.data import open_sequence
from recon.data.stereo_calib import read_stereo_calibration
from recon.data.stereo_input import split_views, view_size
from recon.errors import ReconError

K_A = np.array([[500.0, 0, 320.0], [0, 505.0, 256.0], [0, 0, 1]])  # for 640x512 views
K_B = np.array([[498.0, 0, 318.0], [0, 503.0, 259.0], [0, 0, 1]])
D_A = np.array([-0.12, 0.05, 0.001, -0.0008, 0.0])
D_B = np.array([-0.10, 0.03, -0.0005, 0.001, 0.0])
R_VEC = np.array([0.01, -0.03, 0.02])  # radians
T_MM = np.array([-4.2, 0.05, 0.1])


def _R() -> np.ndarray:
    return Rotation.from_rotvec(R_VEC).as_matrix()


def _write_fs(path: Path, entries: dict) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in entries.items():
        fs.write(k, v if isinstance(v, str) else np.asarray(v, np.float64))
    fs.release()
    return path


def _entries(names=("K1", "D1", "K2", "D2", "R", "T"), T=T_MM) -> dict:
    return dict(zip(names, (K_A, D_A.reshape(1, 5), K_B, D_B.reshape(1, 5), _R(), np.asarray(T).reshape(3, 1))))


def _check(c, T=T_MM):
    np.testing.assert_allclose(c.K1, K_A)
    np.testing.assert_allclose(c.K2, K_B)
    np.testing.assert_allclose(c.D1, D_A)
    np.testing.assert_allclose(c.D2, D_B)
    np.testing.assert_allclose(c.R, _R(), atol=1e-12)
    np.testing.assert_allclose(c.T, T)


# ----------------------------------------------------------------------------- the calibration reader
@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".xml", ".json"])
def test_filestorage_files(tmp_path, suffix):
    """What cv2.stereoCalibrate's results look like stored with cv2.FileStorage (JSON included)."""
    entries = _entries()
    entries["imageSize"] = np.array([640, 512])
    c = read_stereo_calibration(_write_fs(tmp_path / f"stereo{suffix}", entries))
    _check(c)
    assert c.size == (640, 512) and c.baseline_mm == pytest.approx(np.linalg.norm(T_MM))
    assert "mm" in c.unit and c.names["K1"] == "K1"


def test_opencv_yaml_1_0_header_written_by_hand(tmp_path):
    """OpenCV 3/4 wrote ``%YAML:1.0`` (OpenCV 5 writes ``%YAML 1.2``); SCARED-style M1/M2 names."""
    m = lambda a: f"!!opencv-matrix\n   rows: {a.shape[0]}\n   cols: {a.shape[1]}\n   dt: d\n   data: [ " + \
        ", ".join(repr(float(v)) for v in a.ravel()) + " ]"
    text = "%YAML:1.0\n---\n" + "".join(f"{k}: {m(np.atleast_2d(v))}\n" for k, v in
                                        (("M1", K_A), ("D1", D_A), ("M2", K_B), ("D2", D_B), ("R", _R()),
                                         ("T", T_MM.reshape(3, 1)))) + "image_width: 640\nimage_height: 512\n"
    p = tmp_path / "endo.yaml"
    p.write_text(text)
    c = read_stereo_calibration(p)
    _check(c)
    assert c.size == (640, 512) and c.names["K1"] == "M1" and c.names["D2"] == "D2"


@pytest.mark.parametrize("names", [
    ("M1", "dist1", "M2", "dist2", "R", "T"),
    ("cameraMatrix1", "distCoeffs1", "cameraMatrix2", "distCoeffs2", "rotation", "translation"),
    ("camera_matrix_left", "distortion_coefficients_left", "camera_matrix_right", "distortion_coefficients_right",
     "R", "T"),
    ("left_camera_matrix", "left_distortion", "right_camera_matrix", "right_distortion", "R", "tvec"),
    ("mtxL", "distL", "mtxR", "distR", "R", "T"),
    ("KL", "DL", "KR", "DR", "R", "T"),
])
def test_alternative_spellings(tmp_path, names):
    c = read_stereo_calibration(_write_fs(tmp_path / "s.yaml", _entries(names)))
    _check(c)
    assert tuple(c.names[k] for k in ("K1", "D1", "K2", "D2", "R", "T")) == names


def test_plain_json_with_a_unit_and_plain_yaml_with_maps(tmp_path):
    """json.dump of nested lists with T in metres and ``unit``; PyYAML (no OpenCV header) with
    left/right maps and R as a Rodrigues vector (checked against scipy's rotation)."""
    p = tmp_path / "stereo.json"
    p.write_text(json.dumps({"K1": K_A.tolist(), "D1": D_A.tolist(), "K2": K_B.tolist(), "D2": D_B.tolist(),
                             "R": _R().tolist(), "T": (T_MM / 1000).tolist(), "unit": "m",
                             "image_size": [640, 512]}))
    c = read_stereo_calibration(p)
    _check(c)
    assert c.unit == "T in m (unit field)" and c.size == (640, 512)
    q = tmp_path / "plain.yaml"
    q.write_text(yaml.safe_dump({"left": {"K": K_A.tolist(), "D": D_A.tolist()},
                                 "right": {"camera_matrix": {"rows": 3, "cols": 3, "data": K_B.ravel().tolist()},
                                           "dist": D_B.tolist()},
                                 "om": R_VEC.tolist(), "T": (T_MM / 10).tolist(), "units": "cm"}))
    c = read_stereo_calibration(q)
    _check(c)
    assert c.names["K1"] == "left.K" and c.names["K2"] == "right.camera_matrix" and c.size is None


def test_intrinsics_and_extrinsics_files_as_opencvs_sample_writes_them(tmp_path):
    """OpenCV's stereo_calib sample: intrinsics.yml (M1 D1 M2 D2), extrinsics.yml (R T R1 R2 P1 P2 Q):
    R1/R2 (rectification) are not R."""
    a = _write_fs(tmp_path / "intrinsics.yml", {k: v for k, v in _entries(("M1", "D1", "M2", "D2", "R", "T")).items()
                                                if k in ("M1", "D1", "M2", "D2")})
    b = _write_fs(tmp_path / "extrinsics.yml", {"R1": np.eye(3), "R": _R(), "T": T_MM.reshape(3, 1),
                                                "R2": np.eye(3), "P1": np.zeros((3, 4)), "Q": np.zeros((4, 4))})
    c = read_stereo_calibration(f"{a},{b}")
    _check(c)
    assert str(a) in c.source and str(b) in c.source


def test_unit_rules(tmp_path):
    base = _entries()
    metres = read_stereo_calibration(_write_fs(tmp_path / "m.yaml", {**base, "T": [[-0.0042], [0.0], [0.0]]}))
    assert metres.baseline_mm == pytest.approx(4.2) and "metres" in metres.unit and "0.0042 < 1" in metres.unit
    mm = read_stereo_calibration(_write_fs(tmp_path / "mm.yaml", {**base, "T": [[-0.5], [0.0], [0.0]], "unit": "mm"}))
    assert mm.baseline_mm == pytest.approx(0.5)  # a stated unit beats the size rule
    assumed = read_stereo_calibration(_write_fs(tmp_path / "a.yaml", base))
    assert assumed.unit == "T read as mm (no unit field; baseline >= 1)"
    with pytest.raises(ReconError, match=r"u.yaml: unit 'inch' is not a length unit; use mm, cm or m"):
        read_stereo_calibration(_write_fs(tmp_path / "u.yaml", {**base, "unit": "inch"}))


@pytest.mark.parametrize("key, spelt", [("K1", "cameraMatrix1"), ("D1", "distCoeffs1"), ("K2", "camera_matrix_right"),
                                         ("D2", "distCoeffs2"), ("R", "rotation"), ("T", "translation")])
def test_missing_key_names_it_and_its_spellings(tmp_path, key, spelt):
    entries = _entries()
    del entries[key]
    p = _write_fs(tmp_path / "c.yaml", entries)
    with pytest.raises(ReconError) as exc:
        read_stereo_calibration(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: no {key} in the stereo calibration") and spelt in msg and "\n" not in msg
    if key in ("D1", "D2"):  # SCARED's endoscope_calibration.yaml is read with the distortion optional
        c = read_stereo_calibration(p, distortion_optional=True)
        assert getattr(c, key) is None and not np.any(getattr(c.rig(640, 512), "D_left" if key == "D1" else "D_right"))


def test_unreadable_and_malformed_calibrations(tmp_path):
    with pytest.raises(ReconError, match=r"nope.yaml: stereo calibration file not found; check --stereo-calib"):
        read_stereo_calibration(tmp_path / "nope.yaml")
    garbage = tmp_path / "g.yaml"
    garbage.write_bytes(b"K1: [1, 2\n  - : ::\n\t\x00\xff")
    with pytest.raises(ReconError, match=r"g.yaml: cannot read the stereo calibration"):
        read_stereo_calibration(garbage)
    bad_json = tmp_path / "g.json"
    bad_json.write_text("{K1: ")
    with pytest.raises(ReconError, match=r"g.json: cannot read the stereo calibration \(not valid JSON\)"):
        read_stereo_calibration(bad_json)
    short = _write_fs(tmp_path / "short.yaml", {**_entries(), "K2": np.ones(5)})
    with pytest.raises(ReconError, match=r"short.yaml: K2 holds 5 numbers; a camera matrix needs 9"):
        read_stereo_calibration(short)
    not_rot = _write_fs(tmp_path / "r.yaml", {**_entries(), "R": 2 * np.eye(3)})
    with pytest.raises(ReconError, match=r"r.yaml: R is not a rotation matrix"):
        read_stereo_calibration(not_rot).rig(640, 512)


def test_rig_at_the_frames_size(tmp_path):
    """Stated 640x512, frames 320x256: both K's halved (multiplicative convention); another aspect
    is refused, naming the file."""
    entries = _entries()
    entries["imageSize"] = np.array([640, 512])
    c = read_stereo_calibration(_write_fs(tmp_path / "s.yaml", entries))
    rig = c.rig(320, 256)
    np.testing.assert_allclose(rig.K_left, [[250.0, 0, 160.0], [0, 252.5, 128.0], [0, 0, 1]])
    np.testing.assert_allclose(rig.K_right, [[249.0, 0, 159.0], [0, 251.5, 129.5], [0, 0, 1]])
    np.testing.assert_allclose(rig.D_left, D_A)
    np.testing.assert_allclose(rig.T, T_MM)
    with pytest.raises(ReconError, match=r"s.yaml: size mismatch"):
        c.rig(640, 256)


# ----------------------------------------------------------------------------- the splitter
def test_split_views_of_a_tiny_array():
    a = np.arange(2 * 4 * 3).reshape(2, 4, 3)  # 2 rows, 4 columns, 3 channels
    left, right = split_views(a, "side-by-side")
    np.testing.assert_array_equal(left, [[[0, 1, 2], [3, 4, 5]], [[12, 13, 14], [15, 16, 17]]])
    np.testing.assert_array_equal(right, [[[6, 7, 8], [9, 10, 11]], [[18, 19, 20], [21, 22, 23]]])
    top, bottom = split_views(a, "top-bottom")
    np.testing.assert_array_equal(top, [[[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]]])
    np.testing.assert_array_equal(bottom, [[[12, 13, 14], [15, 16, 17], [18, 19, 20], [21, 22, 23]]])
    assert view_size((640, 256), "side-by-side", "x") == (320, 256) and view_size((320, 512), "top-bottom", "x") == (320, 256)
    assert view_size((640, 255), "side-by-side", "x") == (320, 255)  # an odd height splits side by side
    with pytest.raises(ReconError, match=r"--stereo side-by-side: clip.mp4 frames are 641x256, an odd width .*--right"):
        view_size((641, 256), "side-by-side", "clip.mp4")
    with pytest.raises(ReconError, match=r"--stereo top-bottom: f frames are 3x5, an odd height"):
        split_views(np.zeros((5, 3, 3)), "top-bottom", "f")


# ----------------------------------------------------------------------------- one synthetic stereo pair, four layouts
W, H, N = 320, 256, 5


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> dict:
    """(a) a SCARED keyframe, (b) left/right folders, (c) a side-by-side mp4, (d) a top-bottom
    folder, of one rendered stereo sequence; (b)-(d) with an OpenCV stereo YAML."""
    from recon.synth import SynthConfig, SyntheticScene
    from recon.synth.writer import write_calibration

    root = tmp_path_factory.mktemp("pair")
    cfg = SynthConfig(frames=N, width=W, height=H, seed=5)
    dirs = {k: root / k for k in ("kf/image_02/data", "kf/image_03/data", "left", "right", "tb")}
    for d in dirs.values():
        d.mkdir(parents=True)
    sbs = root / "sbs.mp4"
    vw = cv2.VideoWriter(str(sbs), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (2 * W, H))
    for f in SyntheticScene(cfg).frames(right_view=True):
        left, right = f.left[..., ::-1], f.right[..., ::-1]  # RGB -> BGR for OpenCV
        cv2.imwrite(str(dirs["kf/image_02/data"] / f"{f.index + 1:010d}.png"), left)
        cv2.imwrite(str(dirs["kf/image_03/data"] / f"{f.index + 1:010d}.png"), right)
        cv2.imwrite(str(dirs["left"] / f"{f.index:04d}.png"), left)
        cv2.imwrite(str(dirs["right"] / f"{f.index:04d}.png"), right)
        cv2.imwrite(str(dirs["tb"] / f"{f.index:04d}.png"), np.vstack([left, right]))
        vw.write(np.hstack([left, right]))
    vw.release()
    write_calibration(root / "kf" / "endoscope_calibration.yaml", cfg.K, 4.0)  # SCARED's own file
    # the rendered rig: identical cameras, the right one 4 mm along +x (X_right = X_left - [4, 0, 0])
    calib = _write_fs(root / "stereo.yaml", {"K1": cfg.K, "D1": np.zeros((1, 5)), "K2": cfg.K, "D2": np.zeros((1, 5)),
                                             "R": np.eye(3), "T": [[-4.0], [0.0], [0.0]],
                                             "imageSize": np.array([W, H])})
    return {"root": root, "kf": root / "kf", "left": dirs["left"], "right": dirs["right"], "sbs": sbs,
            "tb": dirs["tb"], "calib": calib, "K": cfg.K}


def _stereo_factor(sequence: Path, **stereo) -> float:
    from pipelines.run_config import RunConfig, ScaleConfig
    from pipelines.run_plan import make_plan
    from pipelines.view_options import StereoInputConfig

    cfg = RunConfig(sequence=str(sequence), stereo=StereoInputConfig(**stereo), scale=ScaleConfig(mode="stereo"),
                    precision="fp32", verbose=False, progress=False)
    plan = make_plan(cfg)
    assert plan.scale.mode == "stereo" and plan.scale.details["frames"] == [0, 1, 2, 3, 4]
    return plan.scale.factor


def test_acceptance_stereo_factor_agrees_across_layouts(pair):
    scared = _stereo_factor(pair["kf"])
    folders = _stereo_factor(pair["left"], right=str(pair["right"]), calibration=str(pair["calib"]))
    video = _stereo_factor(pair["sbs"], layout="side-by-side", calibration=str(pair["calib"]))
    top_bottom = _stereo_factor(pair["tb"], layout="top-bottom", calibration=str(pair["calib"]))
    # measured: the folders and the top-bottom folder hold the SCARED frames' pixels (0.0 %), the mp4 -0.4 %
    for name, f in (("folders", folders), ("side-by-side mp4", video), ("top-bottom", top_bottom)):
        assert f == pytest.approx(scared, rel=0.01), (name, f, scared)


def test_views_read_from_each_layout(pair):
    """The left frames and right views of (b)-(d) are the SCARED keyframe's (the mp4 up to its codec)."""
    kf = open_sequence(str(pair["kf"]))
    seqs = {"folders": open_sequence(str(pair["left"]), right=str(pair["right"]), stereo_calib=str(pair["calib"])),
            "sbs": open_sequence(str(pair["sbs"]), stereo="side-by-side", stereo_calib=str(pair["calib"])),
            "tb": open_sequence(str(pair["tb"]), stereo="top-bottom", stereo_calib=str(pair["calib"]))}
    for name, seq in seqs.items():
        assert len(seq) == N and seq.stereo_rig().size == (W, H)
        np.testing.assert_allclose(seq.intrinsics.K, pair["K"])  # the left view's camera: K1
        for i in (0, 3):
            views = (seq._load_image(i), seq._load_right_image(i))
            refs = (kf._load_image(i), kf._load_right_image(i))
            for mine, ref, other in ((views[0], refs[0], refs[1]), (views[1], refs[1], refs[0])):
                assert mine.shape == (H, W, 3)
                if name == "sbs":  # mp4v: measured mean abs error 3/255, 16/255 from the other view
                    assert np.abs(mine - ref).mean() < min(6 / 255, 0.5 * np.abs(mine - other).mean())
                else:
                    np.testing.assert_array_equal(mine, ref)
    assert seqs["sbs"].timestamps()[1] == pytest.approx(1 / 25)  # the video's clock


def test_info_states_the_rig(pair, capsys):
    assert main(["info", "--sequence", str(pair["sbs"]), "--stereo", "side-by-side", "--stereo-calib",
                 str(pair["calib"]), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    st = s["stereo"]
    assert st["baseline_mm"] == pytest.approx(4.0) and st["T_unit"] == "T read as mm (no unit field; baseline >= 1)"
    assert st["calibration"].endswith("stereo.yaml") and not Path(st["calibration"]).is_absolute()
    assert st["right_view"] == "right half of sbs.mp4" and s["size"] == [W, H] and s["frame_size"] == [2 * W, H]
    assert s["intrinsics_source"].endswith("stereo.yaml (K1, D1)")
    assert main(["info", "--sequence", str(pair["kf"]), "--json"]) == 0  # SCARED's own rig, stated too
    st = json.loads(capsys.readouterr().out)["stereo"]
    assert st["baseline_mm"] == pytest.approx(4.0) and st["calibration"].endswith("endoscope_calibration.yaml")
    # --intrinsics still wins for the left view's frames
    seq = open_sequence(str(pair["left"]), intrinsics="250,251,160,128", right=str(pair["right"]),
                        stereo_calib=str(pair["calib"]))
    assert seq.intrinsics.fx == 250 and seq.intrinsics_source == "inline"
    assert seq.stereo_rig().K_left[0, 0] == pytest.approx(pair["K"][0, 0])


def test_run_with_a_side_by_side_video(pair, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--sequence", str(pair["sbs"]), "--stereo", "side-by-side", "--stereo-calib",
                 str(pair["calib"]), "--frames", "3", "--no-recording", "--no-progress", "--no-eval",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "stereo scale: right view right half of sbs.mp4, calibration" in err and "baseline 4 mm" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["scale"]["mode"] == "stereo" and s["units"]["name"] == "mm"  # auto: no GT, a rig -> stereo
    assert s["scale"]["rig"]["baseline_mm"] == pytest.approx(4.0) and s["input"]["stereo"]["right_view"]
    config = (out / "config.yaml").read_text()
    assert "layout: side-by-side" in config and str(pair["root"]) not in config  # no machine paths


# ----------------------------------------------------------------------------- bad input: one line, exit 2
def _tiny(folder: Path, n: int, w: int, h: int) -> Path:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:03d}.png"), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    return folder


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("tiny")
    K = np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    calib = _write_fs(root / "c.yaml", {"K1": K, "D1": np.zeros(5), "K2": K, "D2": np.zeros(5), "R": np.eye(3),
                                        "T": [-4.0, 0, 0]})
    return {"left": _tiny(root / "left", 4, 32, 24), "short": _tiny(root / "short", 3, 32, 24),
            "big": _tiny(root / "big", 4, 64, 48), "odd": _tiny(root / "odd", 4, 65, 24), "calib": calib,
            "nokey": _write_fs(root / "nokey.yaml", {"K1": K, "D1": np.zeros(5), "K2": K, "R": np.eye(3),
                                                     "T": [-4.0, 0, 0]})}


def test_bad_stereo_inputs_are_one_line_errors(tiny, capsys, tmp_path):
    L, C = str(tiny["left"]), str(tiny["calib"])
    cases = [
        (["--sequence", L, "--right", str(tiny["short"]), "--stereo-calib", C], ["3 frames but the left view", "has 4"]),
        (["--sequence", L, "--right", str(tiny["big"]), "--stereo-calib", C], ["64x48", "32x24", "same size"]),
        (["--sequence", str(tiny["odd"]), "--stereo", "side-by-side", "--stereo-calib", C], ["65x24", "odd width"]),
        (["--sequence", L, "--right", L, "--stereo", "top-bottom", "--stereo-calib", C], ["use one of them"]),
        (["--sequence", L, "--right", L], ["--right needs --stereo-calib FILE"]),
        (["--sequence", L, "--stereo-calib", C], ["--stereo-calib", "needs the right view"]),
        (["--sequence", L, "--right", L, "--stereo-calib", str(tmp_path / "missing.yaml")],
         ["missing.yaml: stereo calibration file not found"]),
        (["--sequence", L, "--right", L, "--stereo-calib", str(tiny["nokey"])], ["nokey.yaml: no D2", "distCoeffs2"]),
        (["--sequence", L, "--right", str(tmp_path / "nowhere"), "--stereo-calib", C], ["nowhere: not found"]),
    ]
    for argv, needles in cases:
        for command in (["info"], ["run", "--no-progress", "--out", str(tmp_path / "o")]):
            assert main(command + argv) == 2, argv
            err = capsys.readouterr().err
            lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("NOTICE")]
            assert len(lines) == 1 and "Traceback" not in err, err
            assert all(n in lines[0] for n in needles), (needles, lines[0])
    assert not (tmp_path / "o").exists()
