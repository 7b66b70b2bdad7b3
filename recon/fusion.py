"""TSDF fusion of depth maps into a coloured surface mesh, on Open3D's tensor ``VoxelBlockGrid``.

(The legacy ``ScalableTSDFVolume`` returned empty meshes on this machine; the tensor grid works on
CPU and CUDA.) Lengths are in the run's units, one unit for everything: millimetres (depth with
``depth_scale = 1``, ``depth_max``, voxel size and truncation in mm), or relative units in
``recon run``'s relative scale mode. Open3D wants the extrinsic as world-to-camera, so
``integrate`` takes the project's camera-to-world pose and inverts it here. (Open3D's ray cast,
unlike integration, finds no surface at mm scale: ``ray_cast`` callers rescale; see
``recon.tracking``.)

Defaults derived from the scene (``default_voxel_size``): voxel = median depth / 80, clamped to
0.25-4 mm in mm (about 1 mm for SCARED's 50-100 mm working distance), truncation = 5 voxels.
The settings of a run are ``pipelines.run_config.FusionConfig``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.errors import ReconError
from recon.geometry import DEPTH_CAP_MM, invert_transform_np

BLOCK_RESOLUTION = 16  # voxels per block edge (Open3D's default)


@dataclass
class Mesh:
    """vertices: (V, 3) float32 mm; faces: (F, 3) int32; colors: (V, 3) float32 RGB [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray


def default_voxel_size(median_depth: float, metric: bool = True) -> float:
    """Voxel edge for a scene at ``median_depth``: median / 80, clamped to [0.25, 4] mm when the
    units are millimetres (``metric``); unclamped in relative units, where only the ratio means
    anything."""
    if not np.isfinite(median_depth) or median_depth <= 0:
        raise ReconError(f"median depth {median_depth}: no valid depth to size the TSDF voxels; pass --voxel-size")
    voxel = median_depth / 80.0
    return float(np.clip(voxel, 0.25, 4.0)) if metric else float(voxel)


def open3d_device(device: str):
    """'cpu' | 'cuda' | 'auto' -> ``open3d.core.Device`` (auto: CUDA:0 when Open3D has it)."""
    import open3d.core as o3c

    cuda_ok = bool(getattr(o3c, "cuda", None) and o3c.cuda.is_available())
    if device == "cuda":
        if not cuda_ok:
            raise ReconError("--device cuda: this Open3D build has no CUDA device; use --device cpu")
        return o3c.Device("CUDA:0")
    if device == "auto" and cuda_ok:
        return o3c.Device("CUDA:0")
    if device not in ("cpu", "auto"):
        raise ReconError(f"device {device!r}: expected cpu, cuda or auto")
    return o3c.Device("CPU:0")


class TSDFVolume:
    """A growing TSDF (attributes tsdf, weight, color) over a sparse voxel-block hash map."""

    # Blocks allocated at the start: 4096 took 0.19 s and 335 MB here before the first frame, while
    # 320x256 runs use ~100-1,000 blocks (each is 16^3 voxels x 20 bytes = 80 kB).
    INITIAL_BLOCKS = 512

    def __init__(self, voxel_size: float, truncation: float | None = None, block_count: int = 20000,
                 max_depth: float = DEPTH_CAP_MM, device: str = "cpu"):
        import open3d as o3d
        import open3d.core as o3c

        if voxel_size <= 0:
            raise ReconError(f"voxel size {voxel_size} mm: must be positive")
        self.voxel_size = float(voxel_size)
        self.truncation = float(truncation) if truncation is not None else 5.0 * self.voxel_size
        if self.truncation < self.voxel_size:
            raise ReconError(f"truncation {self.truncation} mm is below the voxel size {self.voxel_size} mm; raise --truncation")
        self.block_count = int(block_count)
        self.max_depth = float(max_depth)
        self.device = open3d_device(device)
        self.frames = 0
        self._o3d, self._o3c = o3d, o3c
        # Start small and let the hash map grow (the TSDF and mesh do not depend on the start: a
        # test checks); the budget is enforced in ``integrate``.
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            ("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32), ((1), (1), (3)),
            voxel_size=self.voxel_size, block_resolution=BLOCK_RESOLUTION,
            block_count=min(self.block_count, self.INITIAL_BLOCKS), device=self.device)

    def _tensor(self, array: np.ndarray):
        """A float32 numpy array as an Open3D tensor on the grid's device; on the CPU it shares the
        array's memory (Open3D only reads it) instead of copying it each frame."""
        a = np.ascontiguousarray(array, np.float32)
        return self._o3c.Tensor.from_numpy(a).to(self.device)

    @property
    def active_blocks(self) -> int:
        return int(self._grid.hashmap().size())

    def integrate(self, depth: np.ndarray, image: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> bool:
        """Fuse one frame. depth: (H, W) mm (0 = unknown); image: (H, W, 3) RGB [0, 1];
        K: (3, 3); T_world_cam: (4, 4) camera-to-world, mm. Returns False when the frame had no
        depth within (0, max_depth] (nothing to fuse)."""
        o3d, o3c = self._o3d, self._o3c
        depth = np.asarray(depth, np.float32)
        if not np.all(np.isfinite(depth)):
            raise ReconError("depth map with NaN/inf passed to the TSDF; mask it first")
        if image.shape[:2] != depth.shape:
            raise ValueError(f"image {image.shape} and depth {depth.shape} differ in size")
        if not np.any((depth > 0) & (depth <= self.max_depth)):
            return False  # Open3D aborts on a frame that touches no block
        depth_img = o3d.t.geometry.Image(self._tensor(depth))
        color_img = o3d.t.geometry.Image(self._tensor(image))
        K_t = o3c.Tensor(np.asarray(K, np.float64)[:3, :3])
        T_cam_world = o3c.Tensor(invert_transform_np(np.asarray(T_world_cam, np.float64)))
        mult = self.truncation / self.voxel_size
        blocks = self._grid.compute_unique_block_coordinates(depth_img, K_t, T_cam_world, 1.0, self.max_depth, mult)
        if blocks.shape[0] == 0:
            return False
        self._grid.integrate(blocks, depth_img, color_img, K_t, K_t, T_cam_world, 1.0, self.max_depth, mult)
        self.frames += 1
        if self.active_blocks > self.block_count:
            raise ReconError(
                f"the scene needs more than {self.block_count} voxel blocks ({BLOCK_RESOLUTION}^3 voxels of "
                f"{self.voxel_size:g} mm); raise --block-count or use a larger --voxel-size")
        return True

    def ray_cast(self, K: np.ndarray, T_world_cam: np.ndarray, size: tuple[int, int], depth_hint: np.ndarray,
                 weight_threshold: float = 1.0) -> np.ndarray:
        """Render the surface's depth seen from a camera: (H, W) float32 in the grid's units, 0 where
        no surface was hit. K: (3, 3); T_world_cam: (4, 4); size: (W, H); depth_hint: (H, W) a
        depth map near that view (its frustum's blocks bound the search). Works at metre-like
        scales only (FACTS: Open3D finds no surface in mm units).

        Open3D's own depth is off the surface by up to a voxel (on a fronto-parallel plane 0.3 mm
        from a voxel layer, 0.5 mm voxels, it rendered 0.6 mm: twice the offset); one correction
        step with the trilinearly interpolated TSDF at the rendered point (depth + tsdf x
        truncation, the projective distance the TSDF stores) puts it back on the surface."""
        o3d, o3c = self._o3d, self._o3c
        W, H = int(size[0]), int(size[1])
        K_t = o3c.Tensor(np.asarray(K, np.float64)[:3, :3])
        T_cam_world = o3c.Tensor(invert_transform_np(np.asarray(T_world_cam, np.float64)))
        mult = self.truncation / self.voxel_size
        hint = o3d.t.geometry.Image(self._tensor(depth_hint))
        # The frustum's blocks, not the whole hash map: ray_cast over all keys can hang (Open3D #6821).
        blocks = self._grid.compute_unique_block_coordinates(hint, K_t, T_cam_world, 1.0, self.max_depth, mult)
        if blocks.shape[0] == 0:
            return np.zeros((H, W), np.float32)
        expected = 0.5 * np.count_nonzero(np.asarray(depth_hint) > 0)
        for _ in range(2):
            r = self._grid.ray_cast(blocks, K_t, T_cam_world, W, H, ["depth", "index", "interp_ratio"], 1.0,
                                    self.voxel_size, self.max_depth, weight_threshold, mult, 8)
            depth = r["depth"].cpu().numpy().reshape(H, W)
            # When Open3D's range-map buffer is too small it grows it but renders little or nothing
            # that time (it logs "Reallocating ... fragments"): cast again.
            if np.count_nonzero(depth > 0) >= expected:
                break
        tsdf = self._grid.attribute("tsdf").reshape((-1,))
        phi = (tsdf[r["index"].reshape((-1,))].cpu().numpy().reshape(H, W, -1)
               * r["interp_ratio"].cpu().numpy().reshape(H, W, -1)).sum(-1)
        return np.where(depth > 0, depth + phi * self.truncation, 0.0).astype(np.float32)

    def extract_mesh(self, min_weight: float | None = None) -> Mesh:
        """Marching cubes on the zero level set, with vertex colours.

        min_weight: voxels observed by fewer frames are ignored (default min(3, frames integrated)).
        Raises ReconError when nothing was integrated or the surface is empty.
        """
        if self.frames == 0 or self.active_blocks == 0:
            raise ReconError("nothing was integrated into the TSDF (no valid depth within --max-depth); "
                             "check the depth source, --max-depth and --stride")
        w = float(min(3.0, self.frames)) if min_weight is None else float(min_weight)
        # Open3D keeps voxels with weight strictly above the threshold; each frame adds 1.
        mesh = self._grid.extract_triangle_mesh(weight_threshold=w - 0.5).to(self._o3c.Device("CPU:0"))
        vertices = mesh.vertex.positions.numpy().astype(np.float32)
        faces = mesh.triangle.indices.numpy().astype(np.int32) if "indices" in mesh.triangle else np.zeros((0, 3), np.int32)
        if len(vertices) == 0 or len(faces) == 0:
            raise ReconError("the TSDF has no surface (empty mesh); fuse more frames (lower --stride) "
                             "or raise --truncation / --voxel-size")
        colors = (mesh.vertex.colors.numpy().astype(np.float32) if "colors" in mesh.vertex
                  else np.full_like(vertices, 0.7))
        return canonical_mesh(Mesh(vertices, faces, np.clip(colors, 0.0, 1.0)))


def canonical_mesh(mesh: Mesh) -> Mesh:
    """The same surface with vertices and faces in a canonical order, so that one scene always
    gives byte-identical files (Open3D's parallel hash map numbers the vertices differently from
    run to run, which also moved surface samples and their metrics in the third digit).

    Vertices are sorted by (x, y, z, r, g, b) with exact duplicates merged; each face is rotated
    so its smallest vertex index comes first (the winding, hence the normal, is kept), faces
    that collapse are dropped, and the faces are sorted and de-duplicated.
    """
    key = np.concatenate([mesh.vertices, mesh.colors], axis=1)
    uniq, inverse = np.unique(key, axis=0, return_inverse=True)  # lexicographic rows
    faces = inverse.reshape(-1)[mesh.faces].astype(np.int64)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    shift = np.argmin(faces, axis=1)
    rows = np.arange(len(faces))[:, None]
    faces = faces[rows, (shift[:, None] + np.arange(3)) % 3]
    faces = np.unique(faces, axis=0)
    return Mesh(np.ascontiguousarray(uniq[:, :3], np.float32), faces.astype(np.int32),
                np.ascontiguousarray(uniq[:, 3:], np.float32))
