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

Memory budget (``block_count``): Open3D's hash map, left alone, doubles its capacity whenever the
blocks held plus one frame's candidate blocks would not fit (so a grid of 16,385 blocks holds
32,768 blocks of memory, and the rehash copies the blocks held first: ~3x the budget at the
peak). Here the grid starts at ``block_count / 2^k`` and ``integrate`` reserves the room itself,
doubling up to ``block_count`` and never past it: the TSDF takes at most ``block_count x
BLOCK_BYTES`` (80 kB a block), 1.5x that while its last growth copies the blocks held (and holds
up to ``block_count - 1`` blocks: Open3D needs one free). A frame whose new blocks would not fit
either stops the run (``on_full = "stop"``: ``TSDFBudgetError``, which says how many blocks it
needed) or first evicts the blocks integrated longest ago (``"evict"``: the mesh then keeps the
recently seen part of the scene; ``evicted`` counts them).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

import numpy as np

from recon.errors import ReconError
from recon.geometry import DEPTH_CAP_MM, invert_transform_np

BLOCK_RESOLUTION = 16  # voxels per block edge (Open3D's default)
VOXEL_BYTES = 4 + 4 + 3 * 4  # float32 tsdf, weight and RGB colour
BLOCK_BYTES = BLOCK_RESOLUTION ** 3 * VOXEL_BYTES  # 81,920 bytes: the values of one block
EVICT_SHARE = 8  # evict mode: make room for 1 / EVICT_SHARE of the budget at once (not a few blocks a frame)
OnFull = Literal["stop", "evict"]


class TSDFBudgetError(ReconError):
    """A frame needs more voxel blocks than the TSDF's budget; ``needed``: the blocks it would hold."""

    def __init__(self, message: str, needed: int, budget: int):
        super().__init__(message)
        self.needed, self.budget = int(needed), int(budget)


def budget_bytes(block_count: int) -> int:
    """Bytes of the values of ``block_count`` voxel blocks (the TSDF's memory at its budget)."""
    return int(block_count) * BLOCK_BYTES


def physical_memory_bytes() -> int | None:
    """The machine's physical memory in bytes (None where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def check_budget(block_count: int, volumes: int = 1) -> None:
    """Refuse up front a TSDF budget that this machine cannot hold: ``volumes`` TSDFs of
    ``block_count`` blocks each (ICP tracking keeps a second one) over its physical memory."""
    need, have = volumes * budget_bytes(block_count), physical_memory_bytes()
    if have is not None and need > have:
        both = f" ({volumes} TSDFs: fusion and the ICP tracking model)" if volumes > 1 else ""
        raise ReconError(f"--block-count {block_count}: a TSDF budget of {need / 2**30:.1f} GiB{both}, more than "
                         f"this machine's {have / 2**30:.1f} GiB of memory; lower --block-count (at most "
                         f"{have // (volumes * BLOCK_BYTES)}) or use a larger --voxel-size")


def initial_capacity(block_count: int, initial: int) -> int:
    """The grid's first capacity: ``block_count`` halved (rounding up) while the half is still at
    least ``initial``, so that doubling reaches ``block_count`` exactly."""
    c = int(block_count)
    while (c + 1) // 2 >= initial and c > 1:
        c = (c + 1) // 2
    return c


def grown_capacity(capacity: int, needed: int, block_count: int) -> int:
    """The capacity to reserve for ``needed`` blocks: ``capacity`` doubled until it holds them,
    capped at ``block_count``; ``needed`` <= ``block_count``."""
    c = max(1, int(capacity))
    while c < needed:
        c = min(2 * c, int(block_count))
    return c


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

    # Blocks allocated at the start (at least; ``initial_capacity``): 4096 took 0.19 s and 335 MB
    # here before the first frame, while 320x256 runs use ~100-1,000 blocks (80 kB each).
    INITIAL_BLOCKS = 512

    def __init__(self, voxel_size: float, truncation: float | None = None, block_count: int = 20000,
                 max_depth: float = DEPTH_CAP_MM, device: str = "cpu", on_full: OnFull = "stop"):
        import open3d as o3d
        import open3d.core as o3c

        if voxel_size <= 0:
            raise ReconError(f"voxel size {voxel_size} mm: must be positive")
        self.voxel_size = float(voxel_size)
        self.truncation = float(truncation) if truncation is not None else 5.0 * self.voxel_size
        if self.truncation < self.voxel_size:
            raise ReconError(f"truncation {self.truncation} mm is below the voxel size {self.voxel_size} mm; raise --truncation")
        if int(block_count) < 1:
            raise ReconError(f"--block-count {block_count}: must be at least 1")
        if on_full not in ("stop", "evict"):
            raise ValueError(f"on_full {on_full!r}: expected 'stop' or 'evict'")
        self.block_count = int(block_count)
        self.on_full = on_full
        self.max_depth = float(max_depth)
        self.device = open3d_device(device)
        self.frames = 0
        self.evicted = 0  # blocks evicted (on_full "evict")
        self._o3d, self._o3c = o3d, o3c
        # Start small and grow up to the budget (the TSDF and mesh do not depend on the start: a
        # test checks); ``_make_room`` reserves the room before each frame.
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            ("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32), ((1), (1), (3)),
            voxel_size=self.voxel_size, block_resolution=BLOCK_RESOLUTION,
            block_count=initial_capacity(self.block_count, self.INITIAL_BLOCKS), device=self.device)
        # evict mode: per buffer index, the number of the frame that last touched its block
        self._last_seen = np.zeros(self.capacity, np.int64) if on_full == "evict" else None

    def _tensor(self, array: np.ndarray):
        """A float32 numpy array as an Open3D tensor on the grid's device; on the CPU it shares the
        array's memory (Open3D only reads it) instead of copying it each frame."""
        a = np.ascontiguousarray(array, np.float32)
        return self._o3c.Tensor.from_numpy(a).to(self.device)

    @property
    def active_blocks(self) -> int:
        return int(self._grid.hashmap().size())

    @property
    def capacity(self) -> int:
        """Blocks the hash map has memory for (<= ``block_count``)."""
        return int(self._grid.hashmap().capacity())

    def resident_blocks(self) -> np.ndarray:
        """(B, 3) int64 coordinates of the blocks held (block b spans ``[b, b + 1) x 16`` voxels)."""
        h = self._grid.hashmap()
        if int(h.size()) == 0:
            return np.zeros((0, 3), np.int64)
        return h.key_tensor()[h.active_buf_indices().to(self._o3c.int64)].cpu().numpy().astype(np.int64)

    def _make_room(self, blocks) -> int:
        """Make room for the frame's candidate ``blocks`` ((n, 3) block coordinates) and return how
        many of them one Open3D ``integrate`` call may take. Open3D grows (doubles) its hash map
        whenever the blocks held plus all the blocks of a call, new or not, exceed its capacity;
        here the capacity grows up to ``block_count`` only, and near it a frame is integrated in
        chunks that fit (the voxels of each block are updated alone, so the TSDF is the same)."""
        h = self._grid.hashmap()
        n, size = int(blocks.shape[0]), int(h.size())
        new = n - int(h.find(blocks)[1].to(self._o3c.int64).sum().item())
        if size + new + n > self.block_count and self.on_full == "evict":  # room for one call
            self._evict(blocks, size + new + n - self.block_count + self.block_count // EVICT_SHARE)
            size = int(h.size())
        need = size + new  # blocks held after this frame; Open3D keeps one free to activate any
        if need >= self.block_count:
            evicted = " with every block out of view evicted" if self.on_full == "evict" else ""
            raise TSDFBudgetError(
                f"the TSDF needs {need} voxel blocks ({size} held + {new} new in this frame{evicted}), over its "
                f"budget of {self.block_count} ({budget_bytes(self.block_count) / 2**20:.0f} MiB, one block kept "
                f"free; {BLOCK_RESOLUTION}^3 voxels of {self.voxel_size:g} each); raise --block-count to at least "
                f"{need + 1}, use a larger --voxel-size (2x: ~4x fewer blocks)"
                + ("" if evicted else ", or --tsdf-full evict"), need + 1, self.block_count)
        if need + n > int(h.capacity()):
            self._reserve(grown_capacity(int(h.capacity()), min(need + n, self.block_count), self.block_count))
        return max(1, min(n, int(h.capacity()) - need))

    def _reserve(self, capacity: int) -> None:
        """Grow the hash map to ``capacity`` blocks (a rehash: the buffers are renumbered, so the
        evict mode's ``_last_seen`` follows the blocks by their keys)."""
        o3c, h = self._o3c, self._grid.hashmap()
        if self._last_seen is None or int(h.size()) == 0:
            h.reserve(int(capacity))
            if self._last_seen is not None:
                self._last_seen = np.zeros(self.capacity, np.int64)
            return
        active = h.active_buf_indices().to(o3c.int64)
        keys = h.key_tensor()[active]  # a copy
        seen = self._last_seen[active.cpu().numpy()]
        h.reserve(int(capacity))
        buf, found = h.find(keys)
        found = found.cpu().numpy()
        self._last_seen = np.zeros(self.capacity, np.int64)
        self._last_seen[buf.to(o3c.int64).cpu().numpy()[found]] = seen[found]

    def _evict(self, in_view, count: int) -> None:
        """Erase up to ``count`` blocks, those integrated longest ago, none of ``in_view``, their
        values zeroed first (Open3D reuses the buffers of erased blocks as they are)."""
        o3c, h = self._o3c, self._grid.hashmap()
        active = h.active_buf_indices().to(o3c.int64).cpu().numpy()
        buf, found = h.find(in_view)
        keep = buf.to(o3c.int64).cpu().numpy()[found.cpu().numpy()]
        candidates = np.setdiff1d(active, keep)
        order = np.argsort(self._last_seen[candidates], kind="stable")
        chosen = candidates[order[:max(0, min(int(count), len(candidates)))]]
        if not len(chosen):
            return
        idx = o3c.Tensor(chosen, o3c.int64, self.device)
        for name in ("tsdf", "weight", "color"):
            self._grid.attribute(name)[idx] = 0
        h.erase(h.key_tensor()[idx])
        self._last_seen[chosen] = 0
        self.evicted += len(chosen)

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
        step = self._make_room(blocks)  # TSDFBudgetError when the budget cannot hold them
        n = int(blocks.shape[0])
        for a in range(0, n, step):
            chunk = blocks if step >= n else blocks[a:a + step]
            self._grid.integrate(chunk, depth_img, color_img, K_t, K_t, T_cam_world, 1.0, self.max_depth, mult)
        self.frames += 1
        if self._last_seen is not None:
            buf, found = self._grid.hashmap().find(blocks)
            self._last_seen[buf.to(o3c.int64).cpu().numpy()[found.cpu().numpy()]] = self.frames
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
