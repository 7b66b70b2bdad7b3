"""Writers for the two SCARED layouts (see FACTS.md, "SCARED as users hold it").

* ``scared`` (as users extract it): ``image_02/data/0000000001.png`` (1-based),
  ``image_02/data/groundtruth/scene_points000000.tiff`` and
  ``image_02/data/frame_data/frame_data000000.json`` (0-based: PNG i <-> index i - 1).
* ``scared-download`` (as downloaded): ``data/rgb.mp4`` (left view on top of the right view),
  ``data/frame_data.tar.gz`` and ``data/scene_points.tar.gz`` with the same member names.

Both also get ``endoscope_calibration.yaml`` (written by ``write_calibration``). The writers
write into whatever folder they are given; ``recon.synth.generate`` gives them a temporary
folder that it renames when everything is written.

``ClipWriter`` is the user-like input without ground truth (``recon synth --format video``):
``clip.mp4`` (the left view) and ``K.txt`` (its 3x3 intrinsics), nothing else.

TIFFs: float32, 3 channels, stored so that ``cv2.imread(p, cv2.IMREAD_UNCHANGED)`` returns
``[Z, Y, X]`` (OpenCV's BGR order), millimetres in the current left camera frame, 0 = no hit.
``camera-pose`` maps points of the first camera's frame into the current camera.
"""

from __future__ import annotations

import gzip
import io
import json
import tarfile
from pathlib import Path

import numpy as np

from recon.io import write_image, writer_failed, writing

VIDEO_FPS = 25.0  # frame rate written into the videos (SCARED's endoscope records 25 fps)
VIDEO_FOURCC = "mp4v"  # in every opencv-python wheel with FFmpeg


def scene_points_bgr(points: np.ndarray) -> np.ndarray:
    """Camera-frame points (H, W, 3) as XYZ -> the array to pass to cv2 (channels Z, Y, X)."""
    return np.ascontiguousarray(points[..., ::-1], dtype=np.float32)


def frame_data(camera_pose: np.ndarray, K: np.ndarray, baseline_mm: float) -> dict:
    """The ``frame_data%06d.json`` content for one frame (stereo pair with identity rotation)."""
    zeros5 = [[0.0] * 5]
    return {
        "camera-pose": np.asarray(camera_pose, float).tolist(),
        "camera-calibration": {
            "KL": np.asarray(K, float).tolist(), "DL": zeros5,
            "KR": np.asarray(K, float).tolist(), "DR": zeros5,
            "R": np.eye(3).tolist(),
            # OpenCV stereo convention: X_right = R X_left + T; the right camera sits at +x
            "T": [[-float(baseline_mm)], [0.0], [0.0]],
        },
    }


def write_calibration(path: Path, K: np.ndarray, baseline_mm: float) -> None:
    """``endoscope_calibration.yaml`` (cv2.FileStorage): M1, D1, M2, D2, R, T. Composed in memory
    and written by Python, so a refused write raises OSError."""
    import cv2

    fs = cv2.FileStorage(Path(path).name, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    K = np.asarray(K, np.float64)
    fs.write("M1", K)
    fs.write("D1", np.zeros((1, 5)))
    fs.write("M2", K)
    fs.write("D2", np.zeros((1, 5)))
    fs.write("R", np.eye(3))
    fs.write("T", np.array([[-float(baseline_mm)], [0.0], [0.0]]))
    with writing(path, "the calibration"):
        Path(path).write_text(fs.releaseAndGetString())


def write_mesh_ply(path: Path, mesh) -> None:
    """Binary PLY (double vertices in mm, faces) with Open3D, which the renderer imports anyway."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))
    if not o3d.io.write_triangle_mesh(str(path), m, write_ascii=False, compressed=False, write_vertex_normals=False,
                                      write_vertex_colors=False, write_triangle_uvs=False, print_progress=False):
        raise writer_failed(path, "the GT mesh", "Open3D's PLY writer failed")


def _tiff_bytes(points: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".tiff", scene_points_bgr(points))
    if not ok:  # pragma: no cover - OpenCV always has a TIFF encoder
        raise RuntimeError("OpenCV could not encode a float TIFF")
    return buf.tobytes()


class ScaredWriter:
    """The extracted layout under ``root``."""

    def __init__(self, root: Path, K: np.ndarray, baseline_mm: float, width: int, height: int):
        self.data = Path(root) / "image_02" / "data"
        (self.data / "groundtruth").mkdir(parents=True)
        (self.data / "frame_data").mkdir(parents=True)
        self.K, self.baseline = K, baseline_mm

    needs_right_view = False

    def write(self, index: int, left: np.ndarray, right: np.ndarray | None, points: np.ndarray,
              camera_pose: np.ndarray) -> None:
        """index: 0-based frame; left/right: (H, W, 3) uint8 RGB; points: (H, W, 3) mm."""
        png = self.data / f"{index + 1:010d}.png"
        tiff = self.data / "groundtruth" / f"scene_points{index:06d}.tiff"
        pose = self.data / "frame_data" / f"frame_data{index:06d}.json"
        with writing(png, f"frame {index + 1}"):
            write_image(png, left[..., ::-1])
        with writing(tiff, f"the GT points of frame {index + 1}"):
            tiff.write_bytes(_tiff_bytes(points))
        with writing(pose, f"the GT pose of frame {index + 1}"):
            pose.write_text(json.dumps(frame_data(camera_pose, self.K, self.baseline), indent=1))

    def close(self) -> None:
        pass

    def check(self) -> None:
        pass


def _open_tar_gz(path: Path) -> tuple[tarfile.TarFile, gzip.GzipFile, io.BufferedWriter]:
    # gzip header mtime 0 and member mtime 0: archives are reproducible byte for byte
    raw = open(path, "wb")
    gz = gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0)
    return tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT), gz, raw


def _add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644
    tar.addfile(info, io.BytesIO(data))


def check_video(path: Path, frames: int) -> None:
    """After ``release``: the video opens and holds ``frames`` frames, else the error of a writer
    that failed without saying so (OpenCV's video writer reports no write error)."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else -1
    finally:
        cap.release()
    if count != frames:
        raise writer_failed(path, "the video", f"it holds {max(count, 0)} of {frames} frames")


def open_video(path: Path, fps: float, width: int, height: int, fallback: str):
    """An OpenCV mp4v writer of ``width x height`` frames (BGR uint8); ReconError naming the
    file and ``fallback`` (what to use instead) when this OpenCV build cannot write it."""
    import cv2

    video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), float(fps), (int(width), int(height)))
    if not video.isOpened():
        from recon.errors import ReconError

        raise ReconError(f"{path}: OpenCV cannot write {VIDEO_FOURCC} video here; "
                         f"install an opencv-python build with FFmpeg or use {fallback}")
    return video


def write_K_txt(path: Path, K: np.ndarray) -> None:
    """The 3x3 K as three lines of whitespace-separated numbers (what ``--intrinsics K.txt`` reads)."""
    np.savetxt(path, np.asarray(K, np.float64).reshape(3, 3), fmt="%.10g")


class ClipWriter:
    """A plain video under ``root``: ``clip.mp4`` (left view, mp4v, ``fps``) and ``K.txt`` (3x3 at
    the video's resolution). No ground truth: the points and poses given to ``write`` are dropped."""

    needs_right_view = False

    def __init__(self, root: Path, K: np.ndarray, width: int, height: int, fps: float = VIDEO_FPS):
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        self.path, self.frames = root / "clip.mp4", 0
        self.video = open_video(self.path, fps, width, height, "--format tree")
        with writing(root / "K.txt", "the intrinsics"):
            write_K_txt(root / "K.txt", K)

    def write(self, index: int, left: np.ndarray, right: np.ndarray | None, points: np.ndarray,
              camera_pose: np.ndarray) -> None:
        """left: (H, W, 3) uint8 RGB; the other arguments are ignored (no GT is written)."""
        self.video.write(np.ascontiguousarray(left[..., ::-1]))
        self.frames += 1

    def close(self) -> None:
        self.video.release()

    def check(self) -> None:
        """After ``close``: the video is complete (``check_video``)."""
        check_video(self.path, self.frames)


class ScaredDownloadWriter:
    """The download layout under ``root``: ``data/rgb.mp4`` + the two tar.gz archives."""

    needs_right_view = True

    def __init__(self, root: Path, K: np.ndarray, baseline_mm: float, width: int, height: int,
                 fps: float = VIDEO_FPS):
        self.dir = Path(root) / "data"
        self.dir.mkdir(parents=True)
        self.K, self.baseline = K, baseline_mm
        self.path, self.frames = self.dir / "rgb.mp4", 0
        self.video = open_video(self.path, fps, width, 2 * int(height), "--layout scared")
        self.tar_paths = (self.dir / "frame_data.tar.gz", self.dir / "scene_points.tar.gz")
        with writing(self.tar_paths[0], "the GT poses"):
            self.frames_tar = _open_tar_gz(self.tar_paths[0])
        with writing(self.tar_paths[1], "the GT points"):
            self.points_tar = _open_tar_gz(self.tar_paths[1])

    def write(self, index: int, left: np.ndarray, right: np.ndarray | None, points: np.ndarray,
              camera_pose: np.ndarray) -> None:
        stacked = np.concatenate([left, right if right is not None else left], axis=0)
        self.video.write(np.ascontiguousarray(stacked[..., ::-1]))
        self.frames += 1
        with writing(self.tar_paths[0], "the GT poses"):
            _add_member(self.frames_tar[0], f"frame_data{index:06d}.json",
                        json.dumps(frame_data(camera_pose, self.K, self.baseline), indent=1).encode())
        with writing(self.tar_paths[1], "the GT points"):
            _add_member(self.points_tar[0], f"scene_points{index:06d}.tiff", _tiff_bytes(points))

    def close(self) -> None:
        self.video.release()
        for path, (tar, gz, raw) in zip(self.tar_paths, (self.frames_tar, self.points_tar)):
            with writing(path, "a GT archive"):
                try:
                    tar.close()
                    gz.close()
                finally:
                    raw.close()

    def check(self) -> None:
        """After ``close``: the video is complete (``check_video``)."""
        check_video(self.path, self.frames)


WRITERS = {"scared": ScaredWriter, "scared-download": ScaredDownloadWriter}
