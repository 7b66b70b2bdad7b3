"""Coloured point clouds from depth maps, voxel downsampling, and PLY output.

Units: points in millimetres (world = the first camera's frame unless said otherwise),
colours float32 RGB in [0, 1]. PLY files are binary little-endian with float32 ``x y z``, optional
float32 unit normals ``nx ny nz`` and uint8 ``red green blue`` per vertex (and int32 triangle
lists for meshes), which trimesh, Open3D, MeshLab and CloudCompare all read; the header states
the unit (``comment recon (units: mm)``, ``ply_units``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.errors import ReconError
from recon.geometry import DEPTH_CAP_MM, backproject_np, transform_points_np
from recon.io import write_atomic


@dataclass
class PointCloud:
    """points: (M, 3) float32 mm; colors: (M, 3) float32 RGB in [0, 1]."""

    points: np.ndarray
    colors: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @classmethod
    def empty(cls) -> "PointCloud":
        return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32))


def depth_to_world_points(depth: np.ndarray, image: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                          max_depth: float = DEPTH_CAP_MM, min_depth: float = 1e-3, step: int = 1) -> PointCloud:
    """Back-project one frame into coloured world points.

    depth: (H, W) mm (0 / NaN = unknown); image: (H, W, 3) float RGB [0, 1]; K: (3, 3) at that
    resolution; T_world_cam: (4, 4) camera-to-world, mm. Pixels outside (min_depth, max_depth]
    are dropped. ``step``: use every step-th pixel in u and v (pixel u' = u / step, so the
    intrinsics divide by step exactly; see ``pixel_step``). Returns a PointCloud in the world frame.
    Many frames of one camera: ``PixelRays`` (the same points, rays computed once).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or image.shape[:2] != depth.shape:
        raise ValueError(f"depth (H,W) and image (H,W,3) must match, got {depth.shape} and {image.shape}")
    H, W = depth.shape
    return PixelRays(K, (W, H), step).world_points(depth, image, T_world_cam, max_depth, min_depth)


class PixelRays:
    """Camera rays K^-1 [u, v, 1] of every ``step``-th pixel, for back-projecting many frames of one
    camera with the rays computed once (``depth_to_world_points`` is one frame of it).

    rays: (H // step, W // step, 3) float64 (ceil), made by ``recon.geometry.backproject_np`` on a
    depth of ones, so ray x depth is the same float64 product ``backproject`` forms: the points are
    bit for bit ``geometry.backproject``'s (tested), without a per-frame inverse of K, matrix
    product and full-frame float64 copies (~half the CPU time at 320x256).
    """

    def __init__(self, K: np.ndarray, size: tuple[int, int], step: int = 1):
        W, H = size
        self.step, self.shape = int(step), (H, W)
        K = np.asarray(K, np.float64)[:3, :3].copy()
        K[:2, :3] /= self.step  # pixel u' = u / step (as depth_to_world_points)
        h, w = len(range(0, H, self.step)), len(range(0, W, self.step))
        self.rays = backproject_np(np.ones((h, w)), K)

    def world_points(self, depth: np.ndarray, image: np.ndarray, T_world_cam: np.ndarray, max_depth: float,
                     min_depth: float = 1e-3):
        """depth: (H, W) run units (0 / NaN = unknown); image: (H, W, 3) [0, 1]; T_world_cam: (4, 4).
        Pixels outside (min_depth, max_depth] are dropped. Returns a ``recon.pointcloud.PointCloud``
        (float32) in the world frame."""
        if depth.shape != self.shape or image.shape[:2] != self.shape:
            raise ValueError(f"depth {depth.shape} and image {image.shape} for rays of a {self.shape} camera")
        s = self.step
        d, im = depth[::s, ::s], image[::s, ::s]
        valid = np.isfinite(d) & (d > min_depth) & (d <= max_depth)  # the one valid-depth rule of back-projection
        points_cam = self.rays[valid] * d[valid].astype(np.float64)[:, None]  # (M, 3)
        return PointCloud(transform_points_np(T_world_cam, points_cam).astype(np.float32),
                          np.asarray(im, np.float32)[valid])


def pixel_step(voxel_size: float, depth: float, focal: float) -> int:
    """Largest pixel step whose footprint at ``depth`` (depth / focal * step, mm) stays within one
    voxel, so subsampling the pixels still puts a point in every voxel the full frame would."""
    return max(1, int(voxel_size / max(depth / focal, 1e-9)))


def _voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, 3) -> (M,) int64 key of each point's voxel (21 bits per axis, ~2 km at 1 mm)."""
    ijk = np.floor(points / voxel_size).astype(np.int64) + (1 << 20)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def voxel_downsample(cloud: PointCloud, voxel_size: float) -> PointCloud:
    """One point per occupied voxel of ``voxel_size`` mm: the mean position and colour of its points."""
    if len(cloud) == 0:
        return cloud
    keys = _voxel_keys(cloud.points, voxel_size)
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    pts = sum_by_group(inverse.reshape(-1), cloud.points, len(counts))
    col = sum_by_group(inverse.reshape(-1), cloud.colors, len(counts))
    return PointCloud((pts / counts[:, None]).astype(np.float32), (col / counts[:, None]).astype(np.float32))


def sum_by_group(group: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Per-group sums: group (M,) int in [0, n), values (M,) or (M, C) -> (n,) or (n, C) float64.

    Rows are added in their order in float64, so the sums equal ``np.add.at``'s bit for bit;
    ``np.bincount`` does it about 20x faster (np.add.at was most of the voxel merges' time)."""
    values = np.asarray(values, np.float64)
    if values.ndim == 1:
        return np.bincount(group, weights=values, minlength=n)
    return np.stack([np.bincount(group, weights=values[:, k], minlength=n) for k in range(values.shape[1])], axis=1)


def _block_code(ijk: np.ndarray) -> np.ndarray:
    """(N, 3) int64 cube coordinates (|c| < 2^20) -> (N,) int64 codes, one per cube."""
    c = ijk + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


class VoxelCloudAccumulator:
    """A fused cloud that stays one point per voxel, so memory follows the scene, not the frame count.

    Frames are buffered and merged every ``merge_every`` points (weighted means per voxel), which
    keeps the per-frame cost low.
    """

    def __init__(self, voxel_size: float, merge_every: int = 1_000_000):
        self.voxel_size = float(voxel_size)
        self.merge_every = int(merge_every)
        self._keys = np.zeros(0, np.int64)
        self._sum_pts = np.zeros((0, 3), np.float64)
        self._sum_col = np.zeros((0, 3), np.float64)
        self._count = np.zeros(0, np.int64)
        self._pending: list[PointCloud] = []
        self._pending_n = 0

    def add(self, cloud: PointCloud) -> None:
        if len(cloud):
            self._pending.append(cloud)
            self._pending_n += len(cloud)
        if self._pending_n >= self.merge_every:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        pts = np.concatenate([c.points for c in self._pending]).astype(np.float64)
        col = np.concatenate([c.colors for c in self._pending]).astype(np.float64)
        self._pending, self._pending_n = [], 0
        keys = np.concatenate([self._keys, _voxel_keys(pts, self.voxel_size)])
        uniq, inverse = np.unique(keys, return_inverse=True)
        inverse, n = inverse.reshape(-1), len(uniq)
        sum_pts = sum_by_group(inverse, np.concatenate([self._sum_pts, pts]), n)
        sum_col = sum_by_group(inverse, np.concatenate([self._sum_col, col]), n)
        count = np.bincount(inverse, weights=np.concatenate([self._count, np.ones(len(pts), np.int64)]), minlength=n)
        # (float64 sums of integer counts are exact far beyond any cloud's size)
        self._keys, self._sum_pts, self._sum_col, self._count = uniq, sum_pts, sum_col, count.astype(np.int64)

    def keep_within(self, blocks: np.ndarray, block_edge: float) -> None:
        """Drop every voxel whose mean point lies outside the cubes of edge ``block_edge`` at the
        integer coordinates ``blocks`` ((B, 3): cube b spans ``[b, b + 1) * block_edge``): the
        cloud then follows a TSDF whose other blocks were evicted."""
        self._merge()
        if not len(self._count):
            return
        mean = self._sum_pts / self._count[:, None]
        keep = np.isin(_block_code(np.floor(mean / float(block_edge)).astype(np.int64)),
                       _block_code(np.asarray(blocks, np.int64).reshape(-1, 3)))
        self._keys, self._sum_pts, self._sum_col, self._count = (
            self._keys[keep], self._sum_pts[keep], self._sum_col[keep], self._count[keep])

    def cloud(self) -> PointCloud:
        """The fused cloud: (M, 3) mean point and colour per voxel."""
        self._merge()
        if not len(self._count):
            return PointCloud.empty()
        c = self._count[:, None].astype(np.float64)
        return PointCloud((self._sum_pts / c).astype(np.float32), (self._sum_col / c).astype(np.float32))


def point_normals(points: np.ndarray, viewpoints: np.ndarray, k: int = 16) -> np.ndarray:
    """Unit normals (M, 3) float32 of a cloud: points (M, 3); viewpoints (C, 3) the camera centres
    that saw it (same unit). Each normal is the direction of least variance of the point's ``k``
    nearest neighbours (itself included; PCA of their covariance: Open3D's ``estimate_normals``,
    2.5-3x faster here than the same PCA in numpy, with the same normals), flipped to point
    towards the nearest viewpoint, i.e. out of the surface into the space the cameras looked
    through. A cloud of fewer than 3 points gets (0, 0, 0)."""
    import open3d as o3d  # local, as scipy: the eval commands import this module without them
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    V = np.asarray(viewpoints, np.float64).reshape(-1, 3)
    if len(P) < 3 or len(V) == 0:
        return np.zeros((len(P), 3), np.float32)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(min(int(k), len(P))))
    n = np.asarray(cloud.normals, np.float64)
    _, near = cKDTree(V).query(P, k=1, workers=-1)
    n[np.einsum("mi,mi->m", n, V[near] - P) < 0] *= -1.0
    return n.astype(np.float32)


def colors_to_uint8(colors: np.ndarray) -> np.ndarray:
    """(M, 3) float [0, 1] -> (M, 3) uint8."""
    return np.clip(np.rint(np.asarray(colors, np.float64) * 255.0), 0, 255).astype(np.uint8)


PLY_UNITS_COMMENT = "comment recon (units: "  # + unit + ")": the header line that states a PLY's unit


def write_ply(path: str | Path, vertices: np.ndarray, colors: np.ndarray | None = None,
              faces: np.ndarray | None = None, units: str = "mm", comments: tuple[str, ...] = (),
              normals: np.ndarray | None = None) -> Path:
    """Write a binary PLY atomically.

    vertices: (V, 3) in ``units`` (stated in the header: ``comment recon (units: ...)``, read back
    by ``ply_units``); colors: (V, 3) float [0, 1] or uint8; faces: (F, 3) vertex indices;
    normals: (V, 3) unit vectors, written as float ``nx ny nz``; comments: extra header lines.
    """
    for c in (units, *comments):
        if "\n" in c or "\r" in c:
            raise ValueError(f"PLY comment {c!r}: must be one line")
    vertices = np.ascontiguousarray(vertices, dtype="<f4").reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        normals = np.asarray(normals, "<f4").reshape(-1, 3)
        if len(normals) != len(vertices):
            raise ValueError(f"write_ply: {len(normals)} normals for {len(vertices)} vertices")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        colors = colors if colors.dtype == np.uint8 else colors_to_uint8(colors)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(vertices), dtype=fields)
    rec["x"], rec["y"], rec["z"] = vertices.T
    if normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = normals.T
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors.reshape(-1, 3).T
    header = ["ply", "format binary_little_endian 1.0", f"{PLY_UNITS_COMMENT}{units})",
              *(f"comment {c}" for c in comments), f"element vertex {len(vertices)}", "property float x", "property float y", "property float z"]
    if normals is not None:
        header += ["property float nx", "property float ny", "property float nz"]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    face_rec = None
    if faces is not None:
        faces = np.asarray(faces, dtype="<i4").reshape(-1, 3)
        face_rec = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
        face_rec["n"] = 3
        face_rec["idx"] = faces
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")

    def _write(p: Path) -> None:
        with open(p, "wb") as f:
            # PLY headers are ASCII: other characters (a sequence name's) are written as \u escapes
            f.write(("\n".join(header) + "\n").encode("ascii", errors="backslashreplace"))
            f.write(rec.tobytes())
            if face_rec is not None:
                f.write(face_rec.tobytes())

    return write_atomic(path, _write)


# --------------------------------------------------------------------------- reading PLY headers
PLY_TYPE_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
                  "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_PLURAL = {"vertex": "vertices", "face": "faces", "edge": "edges"}


@dataclass(frozen=True)
class PlyElement:
    """One ``element NAME COUNT`` of a PLY header; properties: ``("x", "float")`` for a scalar,
    ``("vertex_indices", "uchar", "int")`` for a list (count type, item type)."""

    name: str
    count: int
    properties: tuple[tuple[str, ...], ...]


def _ply_header_lines(path: Path) -> tuple[list[str], int] | None:
    """(the header's lines before ``end_header``, header length in bytes) of a PLY file, None when
    ``path`` has no complete PLY header (the one place that finds it)."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return None
    nl = head.find(b"\n", end)
    return head[:end].decode("ascii", errors="replace").splitlines(), len(head) if nl < 0 else nl + 1


def read_ply_header(path: str | Path) -> tuple[str, list[PlyElement], int]:
    """(format, elements, header length in bytes) of the PLY file ``path``; ReconError naming it
    when it has no complete PLY header."""
    path = Path(path)
    header = _ply_header_lines(path)
    if header is None:
        raise ReconError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header); pass a .ply/.obj mesh or point cloud")
    lines, length = header
    fmt, elements = "", []
    for line in lines:
        words = line.split()
        if not words:
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append(PlyElement(words[1], int(words[2]), ()))
            elif words[0] == "property" and elements:
                prop = (words[4], words[2], words[3]) if words[1] == "list" else (words[2], words[1])
                last = elements[-1]
                elements[-1] = PlyElement(last.name, last.count, (*last.properties, prop))
        except (IndexError, ValueError):
            raise ReconError(f"{path}: malformed PLY header line {line!r}; re-export the file") from None
    return fmt, elements, length


def _row_bytes(el: PlyElement, data: bytes, offset: int) -> int | None:
    """Bytes per row of a binary element: fixed-size properties, or a single list whose rows all
    hold the count the first row states (triangles); None when rows differ in size."""
    scalars = [PLY_TYPE_BYTES.get(p[1], 0) for p in el.properties if len(p) == 2]
    lists = [p for p in el.properties if len(p) == 3]
    if not lists:
        return sum(scalars)
    if len(lists) > 1 or el.properties[-1] not in lists or offset + sum(scalars) >= len(data):
        return None
    count_bytes, item_bytes = PLY_TYPE_BYTES.get(lists[0][1], 0), PLY_TYPE_BYTES.get(lists[0][2], 0)
    if count_bytes != 1:
        return None
    n = data[offset + sum(scalars)]
    row = sum(scalars) + 1 + n * item_bytes
    counts = np.frombuffer(data, np.uint8, offset=offset + sum(scalars))[::row] if row else None
    full = (len(data) - offset) // row if row else 0
    return row if counts is not None and np.all(counts[:full] == n) else None


def check_ply_complete(path: str | Path) -> None:
    """ReconError naming ``path`` when a PLY file holds fewer vertices / faces than its header
    declares (a truncated copy or download); nothing when it holds them all (or its rows cannot
    be counted without parsing: binary lists of mixed lengths)."""
    path = Path(path)
    fmt, elements, offset = read_ply_header(path)
    data = path.read_bytes()
    if fmt == "ascii":
        rows = len([ln for ln in data[offset:].splitlines() if ln.strip()])
        for el in elements:
            if rows < el.count:
                _truncated(path, el, rows)
            rows -= el.count
        return
    for el in elements:
        row = _row_bytes(el, data, offset)
        if row is None:
            return
        held = (len(data) - offset) // row if row else el.count
        if held < el.count:
            _truncated(path, el, held)
        offset += el.count * row


def _truncated(path: Path, el: PlyElement, held: int) -> None:
    name = _PLURAL.get(el.name, el.name + "s")
    raise ReconError(f"{path}: truncated PLY: its header declares {el.count} {name} but the file holds {max(held, 0)}; "
                     "copy or export the file again")


def ply_units(path: str | Path) -> str | None:
    """The unit a PLY file's header states in ``write_ply``'s comment (``mm``, ``m``, ``relative``),
    or None when it states none (not a recon file, or not a PLY)."""
    try:
        header = _ply_header_lines(Path(path))
    except OSError:
        return None
    for line in header[0] if header is not None else []:
        if line.startswith(PLY_UNITS_COMMENT) and line.endswith(")"):
            return line[len(PLY_UNITS_COMMENT):-1]
    return None
