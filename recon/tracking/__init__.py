"""Tracking: refine each frame's pose, starting from PoseNet's motion, against the last keyframe
(``photo``, direct photometric alignment: the default of ``recon run``, the best measured in
``benchmarks/tracking.py``) or against the TSDF fused so far (``icp``, ``icp-prior``).

The stream of ``recon run`` gives poses chained from PoseNet's relative motions, so their errors
accumulate. ``ModelTracker`` takes, for frame i,

    T_pred = T_refined(i-1) @ inv(T_raw(i-1)) @ T_raw(i)      (PoseNet's motion as the initial guess)

or, for ``photo`` with ``init`` "motion" (the default), the last tracked motion repeated,
T_refined(i-1) @ inv(T_refined(i-2)) @ T_refined(i-1), with PoseNet asked on demand (frame 1, and
a fallback's motion) instead of on every pair;

and, for ``photo``, aligns the frame's image to the reference keyframe's textured points with
their depth (``photometric_align``); for ``icp`` (KinectFusion-style) it ray-casts the model at
``T_pred`` (vertex and normal maps) and aligns the frame's depth to it by projective
point-to-plane ICP (Gauss-Newton, Huber weights); ``icp-prior`` adds a Gaussian prior on the
correction (PoseNet's motion is trusted to ``--track-prior-*``), because network depth (~6 %
error) biases the geometric term. When the alignment is poor (too few inliers / points in view,
large residual, a correction too large to be plausible, or a singular system) the frame keeps
``T_pred`` and the fallback is counted.

Units (ICP). Open3D's ``VoxelBlockGrid.ray_cast`` finds no surface at millimetre scale (a 0.9 mm voxel
grid in mm renders nothing; the same grid in metres or decimetres works: FACTS.md and a probe on
the demo sequence). The tracker therefore keeps its own small TSDF in *tracking units*: the run's
units times ``TRACK_MEDIAN_DEPTH / median depth`` of the first fused keyframe, so the scene sits at
a metre-like scale whatever the run's units (mm or relative). Every threshold is a multiple of
the fusion voxel (or a fraction of that median depth), so it is scale-aware. The tracker's grid
fuses the same keyframes with the same (refined) poses as ``FusionSink``'s; the outputs' TSDF is
left as it is (``--tracking none`` is byte-identical to the plain chain).

State: the model grid, the previous raw and refined poses, and per-frame scalars for the summary.
"""

from recon.tracking.icp import ICPResult, icp_point_to_plane, sample_points, vertex_normal_maps  # noqa: F401
from recon.tracking.photometric import PhotoReference, PhotoResult, photo_reference, photometric_align  # noqa: F401
from recon.tracking.tracker import (NO_TRACKING, SKIPS, STATUS, TRACK_MEDIAN_DEPTH, ModelTracker, TrackingLog,  # noqa: F401
                                    TrackingSummary, max_correction, track_frames, validate)
