"""AF-SfMLearner's self-supervised loss, one small function per term (paper Section 3).

    L_self = D + kappa * R,      R = lambda_rs * L_rs + lambda_ax * L_ax + lambda_es * L_es

Where the paper and the reference implementation differ, this module follows the reference
(it produced the released weights and the published numbers) and says so:

* ``auxiliary_term`` (L_ax) is an L1 error, not the paper's Phi.
* ``appearance_flow_smoothness`` (L_rs) and ``edge_aware_smoothness`` (L_es) use forward
  differences averaged over channels, as the reference does; L_es is divided by 2^scale.
* The visibility mask V comes from the scale-0 backward flow and is used for every scale.

Per scale s and source frame, the caller (the training model) prepares full-resolution maps:

* ``warped_source``: the source frame warped into the target by depth (upsampled from scale s
  with ``upsample_to``) and pose, via ``geometry.rigid_flow_pixels`` + ``geometry.sample``;
* ``registered_source``: the source frame warped by the (upsampled) forward optical flow with
  ``geometry.warp_by_flow``;
* ``visibility``: ``visibility_mask`` of the upsampled backward flow (OFNet on the reversed pair);
* ``refined``: ``calibrate_brightness(target, upsample_to(af_s, size), visibility)``.

The reference's exact recipe, per scale s and source frame (V and the L_ax registration always
from scale 0; L_rs uses the registration of scale s; L_es the native-resolution disparity):

    V      = visibility_mask(upsample_to(of_backward[0], size))
    reg_s  = warp_by_flow(source, upsample_to(of_forward[s], size))
    ref_s  = calibrate_brightness(target, upsample_to(af[s], size), V)
    data   = data_term(warp(source, upsample_to(disp[s], size), pose), ref_s, V)
    ax     = auxiliary_term(reg_0, ref_s, V)
    rs     = appearance_flow_smoothness(upsample_to(af[s], size), target, reg_s, V)
    es     = edge_aware_smoothness(disp[s], target_at_scale_s, s)   (once per scale, not per source)

``combine_scales`` then averages over source frames and scales as the reference does. The
reference upsamples flows bilinearly *without* rescaling their values (so its OFNet learns
full-resolution pixel flow at every scale); ``upsample_to`` does the same, ``upsample_flow``
is there for flows that really are in pixels of their own scale.

Stage one (OFNet alone; ``pipelines.objective``'s ``flow`` objective) is the reference's
(``trainer_stage_one.py``): per scale ``registration_term`` (per-pixel minimum of Phi over the
sources, no V; the reference's only minimum reprojection) + ``lambda_of`` x ``flow_smoothness``
averaged over the sources. Monodepth2's auto-masking is
not part of AF-SfMLearner's loss and is absent. All resampling goes through ``recon.geometry``
(align_corners=True; the reference used PyTorch's align_corners=False default when upsampling,
which its README blames for degraded trajectories).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import torch
import torch.nn.functional as F

from recon import geometry

EPS = 1e-7
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2

#: Names of the terms ``combine_scales`` knows: stage two / end-to-end (paper order), then the
#: OFNet-only stage one of the reference.
TERMS = ("data", "rs", "ax", "es", "registration", "of_smooth")


@dataclass
class LossWeights:
    """Weights of the loss terms (paper, "Experimental Settings"; the reference's option names in brackets)."""

    kappa: float = 1.0  #: weight of the regulariser R against the data term D (paper Eq. 16)
    lambda_rs: float = 0.01  #: lambda_1, residual-based AF smoothness L_rs [transform_smoothness]
    lambda_ax: float = 0.01  #: lambda_2, auxiliary OF-registration term L_ax [transform_constraint]
    lambda_es: float = 1e-4  #: lambda_3, edge-aware disparity smoothness L_es [disparity_smoothness]
    lambda_of: float = 1e-3  #: stage one only: OF smoothness weight [position_smoothness]
    ssim_alpha: float = 0.85  #: alpha of Phi: share of SSIM against L1 in the photometric error
    visibility_threshold: float = 0.95  #: V = range map > this

    def term_weight(self, name: str) -> float:
        """Weight of term ``name`` (one of ``TERMS``) in the total."""
        table = {"data": 1.0, "rs": self.kappa * self.lambda_rs, "ax": self.kappa * self.lambda_ax,
                 "es": self.kappa * self.lambda_es, "registration": 1.0, "of_smooth": self.lambda_of}
        if name not in table:
            raise ValueError(f"unknown loss term {name!r}; expected one of {TERMS} or pass extra_weights")
        return table[name]


# --------------------------------------------------------------------------- helpers
def _check_image(name: str, x: torch.Tensor, channels: int | None = None) -> None:
    if x.dim() != 4 or (channels is not None and x.shape[1] != channels):
        want = f"(B,{channels},H,W)" if channels is not None else "(B,C,H,W)"
        raise ValueError(f"{name} must be {want}, got {tuple(x.shape)}")


def _same_size(**maps: torch.Tensor) -> None:
    sizes = {k: tuple(v.shape[-2:]) for k, v in maps.items()}
    batches = {k: v.shape[0] for k, v in maps.items()}
    if len(set(sizes.values())) > 1 or len(set(batches.values())) > 1:
        shapes = ", ".join(f"{k} {tuple(v.shape)}" for k, v in maps.items())
        raise ValueError(f"batch and spatial sizes must agree: {shapes}")


def upsample_to(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Bilinearly resize maps (B, C, h, w) to ``size = (H, W)`` (values unchanged), as the reference
    upsamples disparity, AF and flow; uses ``geometry.resize`` (align_corners=True)."""
    return geometry.resize(x, size)


def upsample_flow(flow: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Resize a flow (B, 2, h, w) given in pixels of its own resolution to ``size = (H, W)`` and
    rescale its values so it is in pixels of the new resolution. Channels ``(du, dv)``."""
    _check_image("flow", flow, 2)
    H, W = size
    h, w = flow.shape[-2:]
    scale = flow.new_tensor([W / w, H / h]).view(1, 2, 1, 1)
    return geometry.resize(flow, size) * scale


def _dx(x: torch.Tensor) -> torch.Tensor:
    """|forward difference| along width, averaged over channels: (B, C, H, W) -> (B, 1, H, W-1)."""
    return (x[..., :, :-1] - x[..., :, 1:]).abs().mean(1, keepdim=True)


def _dy(x: torch.Tensor) -> torch.Tensor:
    """|forward difference| along height, averaged over channels: (B, C, H, W) -> (B, 1, H-1, W)."""
    return (x[..., :-1, :] - x[..., 1:, :]).abs().mean(1, keepdim=True)


def masked_mean(error: torch.Tensor, mask: torch.Tensor, eps: float = EPS) -> torch.Tensor:
    """Sum(error * mask) / (Sum(mask) + eps) over the whole batch -> scalar.

    error: (B, C, H, W); mask: broadcastable to it, e.g. (B, 1, H, W), values in [0, 1]. With C > 1
    the mask counts once per pixel (the error should be channel-averaged first, as every caller here
    does). The reference normalises by the batch's total mask, not per sample.
    """
    return (error * mask).sum() / (mask.sum() + eps)


# --------------------------------------------------------------------------- photometric
def ssim_loss(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Monodepth2's 3x3 SSIM dissimilarity: clamp((1 - SSIM) / 2, 0, 1).

    x, y: (B, C, H, W), H, W >= 2. Statistics over 3x3 windows (uniform weights, population
    variances) after reflection padding by 1; C1 = 0.01^2, C2 = 0.03^2 (images in [0, 1]).
    Returns (B, C, H, W) in [0, 1]; 0 for identical images.
    """
    _check_image("x", x)
    _same_size(x=x, y=y)
    return _ssim(x, y)


def _ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return ((1 - num / den) / 2).clamp(0, 1)


def _phi(pred: torch.Tensor, target: torch.Tensor, alpha: float) -> torch.Tensor:
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return alpha * _ssim(pred, target).mean(1, keepdim=True) + (1 - alpha) * l1


def _reflect_pad1(x: torch.Tensor) -> torch.Tensor:
    """``F.pad(x, (1, 1, 1, 1), mode="reflect")`` as concatenated edge slices (same values)."""
    x = torch.cat([x[..., 1:2, :], x, x[..., -2:-1, :]], dim=-2)
    return torch.cat([x[..., :, 1:2], x, x[..., :, -2:-1]], dim=-1)


def _box3(x: torch.Tensor) -> torch.Tensor:
    """3x3 mean of (B, C, H + 2, W + 2) -> (B, C, H, W) as a sum of the 9 shifted slices, added in
    ``avg_pool2d(x, 3, 1)``'s order (row by row, left to right) and then divided by 9, so the
    forward values are aten's (a row-sums-first order moved Phi's gradient by ~20 ulps)."""
    H, W = x.shape[-2] - 2, x.shape[-1] - 2
    total = x[..., 0:H, 0:W]
    for i, j in ((0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)):
        total = total + x[..., i:i + H, j:j + W]
    return total / 9


def _phi_fusable(pred: torch.Tensor, target: torch.Tensor, alpha: float) -> torch.Tensor:
    """``_phi`` written for inductor (what ``CompiledPhi`` compiles): the reflection padding and the
    3x3 pooling as slices, whose backward is slice additions inductor fuses (aten's pooling and
    padding backward compiled to slower kernels: one full-resolution batch-4 call, one thread, took
    8 ms forward + 34 ms backward compiled from ``_phi``, 10 + 23 ms from this form). Forward values
    equal ``_phi``'s; gradients to a few float ulps."""
    x, y = _reflect_pad1(pred), _reflect_pad1(target)
    mu_x, mu_y = _box3(x), _box3(y)
    sigma_x = _box3(x * x) - mu_x**2
    sigma_y = _box3(y * y) - mu_y**2
    sigma_xy = _box3(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    ssim = ((1 - num / den) / 2).clamp(0, 1)
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return alpha * ssim.mean(1, keepdim=True) + (1 - alpha) * l1


PhiFn = Callable[[torch.Tensor, torch.Tensor, float], torch.Tensor]
"""A Phi implementation: (pred (B,C,H,W), target (B,C,H,W), alpha) -> (B,1,H,W); ``_phi`` or a
``CompiledPhi``. Passed explicitly (``phi=``) to the photometric terms: no process-wide switch."""


class CompiledPhi:
    """``torch.compile`` of Phi (SSIM + L1; of its inductor-friendly form ``_phi_fusable``), same
    values as ``_phi``.

    The SSIM's pooling and ~20 elementwise passes over full-resolution maps, forward and
    backward, are most of a CPU training step; fused by inductor they run ~3x faster (measured:
    ``benchmarks/train_speed.py``). The first call compiles (about a minute on a small CPU).
    Where compilation is impossible (no C++ compiler, an unsupported platform) it warns once and
    this instance computes eagerly from then on (``compiled`` turns False); other instances and
    the default eager path are unaffected.
    """

    def __init__(self):
        self._fn = torch.compile(_phi_fusable, dynamic=False)
        self.compiled = True

    def __call__(self, pred: torch.Tensor, target: torch.Tensor, alpha: float) -> torch.Tensor:
        if not self.compiled:
            return _phi(pred, target, alpha)
        try:
            return self._fn(pred, target, alpha)
        except Exception as e:  # torch._dynamo / inductor failures have many types
            import warnings

            warnings.warn(f"torch.compile of the photometric loss failed ({type(e).__name__}: "
                          f"{str(e).splitlines()[0][:120] if str(e) else ''}); using the eager loss "
                          f"(set device.compile_losses=false to skip the attempt)", stacklevel=2)
            self.compiled = False
            return _phi(pred, target, alpha)


def photometric_impl(compiled: bool) -> PhiFn:
    """The Phi to pass as ``phi=`` to ``photometric_error`` / ``data_term`` / ``registration_term``:
    a fresh ``CompiledPhi`` (``device.compile_losses``) or the eager ``_phi``."""
    return CompiledPhi() if compiled else _phi


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85,
                      phi: PhiFn | None = None) -> torch.Tensor:
    """Phi (paper Eq. 3): alpha * SSIM-loss + (1 - alpha) * |pred - target|, averaged over channels.

    pred, target: (B, C, H, W) in [0, 1]. phi: the implementation (``photometric_impl``; None =
    eager). Returns (B, 1, H, W).
    """
    _same_size(pred=pred, target=target)
    if alpha == 0:
        return (pred - target).abs().mean(1, keepdim=True)
    _check_image("pred", pred)
    return (phi if phi is not None else _phi)(pred, target, float(alpha))


# --------------------------------------------------------------------------- visibility
def range_map(flow: torch.Tensor) -> torch.Tensor:
    """Range map R (paper Eq. 17): how much of the image lands on each pixel under ``flow``.

    flow: (B, 2, H, W) pixels ``(du, dv)``; pixel (u, v) moves to (u + du, v + dv) and splats
    bilinear weights max(0, 1-|dx|) * max(0, 1-|dy|) onto its 4 integer neighbours; neighbours
    outside the image are dropped. Returns R: (B, 1, H, W) >= 0 (1 everywhere for zero flow).
    Differentiable in ``flow`` (through the weights).
    """
    _check_image("flow", flow, 2)
    B, _, H, W = flow.shape
    pix = geometry.flow_to_pixels(flow).reshape(B, H * W, 2)
    x, y = pix[..., 0], pix[..., 1]
    x0, y0 = torch.floor(x), torch.floor(y)
    R = flow.new_zeros(B, H * W)
    for nx in (x0, x0 + 1):
        for ny in (y0, y0 + 1):  # 4 neighbours, each a vectorised scatter over all pixels
            weight = (1 - (x - nx).abs()) * (1 - (y - ny).abs())
            inside = (nx >= 0) & (nx <= W - 1) & (ny >= 0) & (ny <= H - 1)
            index = (ny.clamp(0, H - 1) * W + nx.clamp(0, W - 1)).long()
            R = R.scatter_add(1, index, weight * inside.to(weight.dtype))
    return R.reshape(B, 1, H, W)


def visibility_mask(backward_flow: torch.Tensor, threshold: float = 0.95) -> torch.Tensor:
    """Visibility mask V = R > threshold (paper Eq. 18), float, no gradient.

    backward_flow: (B, 2, H, W) pixels ``(du, dv)``: OFNet on the reversed pair, i.e. for each
    source pixel where it lands in the target. Target pixels that nothing lands on (occluded or
    out of view in the source) get V = 0. Returns (B, 1, H, W) in {0, 1}.
    """
    with torch.no_grad():
        return (range_map(backward_flow) > threshold).to(backward_flow.dtype)


# --------------------------------------------------------------------------- appearance
def calibrate_brightness(target: torch.Tensor, appearance_flow: torch.Tensor,
                         visibility: torch.Tensor) -> torch.Tensor:
    """Brightness-calibrated ("refined") target clamp(I_t + C * V, 0, 1) (paper Eq. 15).

    target: (B, 3, H, W) in [0, 1]; appearance_flow C: (B, 3, H, W) at the same resolution
    (``upsample_to`` it first); visibility V: (B, 1, H, W), detached here as in the reference.
    Returns (B, 3, H, W) in [0, 1]; gradients reach C (where V = 1 and not clamped), not V.
    """
    _check_image("target", target)
    _check_image("visibility", visibility, 1)
    if appearance_flow.shape != target.shape:
        raise ValueError(f"appearance_flow {tuple(appearance_flow.shape)} must match target "
                         f"{tuple(target.shape)}; upsample it with upsample_to first")
    _same_size(target=target, visibility=visibility)
    return (target + appearance_flow * visibility.detach()).clamp(0, 1)


# --------------------------------------------------------------------------- loss terms
def data_term(warped_source: torch.Tensor, refined_target: torch.Tensor, visibility: torch.Tensor,
              alpha: float = 0.85, phi: PhiFn | None = None) -> torch.Tensor:
    """Data-fidelity term D (paper Eq. 16) for one source frame and scale -> scalar.

    warped_source I^{s->t}: (B, 3, H, W), the source warped by depth and pose; refined_target:
    (B, 3, H, W), ``calibrate_brightness`` output; visibility: (B, 1, H, W) (detached); phi: the
    Phi implementation (``photometric_impl``; None = eager).
    Returns Sum(V * Phi) / Sum(V) (the reference's normalisation of the paper's sum).
    """
    _same_size(warped_source=warped_source, refined_target=refined_target, visibility=visibility)
    return masked_mean(photometric_error(warped_source, refined_target, alpha, phi), visibility.detach())


def auxiliary_term(registered_source: torch.Tensor, refined_target: torch.Tensor,
                   visibility: torch.Tensor) -> torch.Tensor:
    """Auxiliary term L_ax for one source frame and scale -> scalar.

    registered_source: (B, 3, H, W), the source warped by the forward optical flow
    (``geometry.warp_by_flow``); refined_target: (B, 3, H, W); visibility: (B, 1, H, W) (detached).
    Returns Sum(V * mean_c |refined - registered|) / Sum(V). The paper writes Phi here; the
    reference uses this L1 error, and so do we. Gradients reach both images (AF through refined,
    OF through registered); the reference's stage two freezes OFNet and passes the registered
    source detached, which the caller reproduces with ``registered_source.detach()``.
    """
    _same_size(registered_source=registered_source, refined_target=refined_target, visibility=visibility)
    l1 = (refined_target - registered_source).abs().mean(1, keepdim=True)
    return masked_mean(l1, visibility.detach())


def appearance_flow_smoothness(af: torch.Tensor, target: torch.Tensor, registered_source: torch.Tensor,
                               visibility: torch.Tensor) -> torch.Tensor:
    """Residual-based smoothness L_rs (paper Eq. 20) for one source frame and scale -> scalar.

    af: (B, 3, H, W) appearance flow at full resolution; target, registered_source: (B, 3, H, W);
    visibility: (B, 1, H, W). Convention (the reference's): forward differences
    g_x = mean_c |a(u) - a(u+1)| (likewise g_y, and for the residual r = I_t - I_registered),
    weighted by exp(-g(r)), masked by V at the first pixel of each pair, normalised by that
    mask's sum, and the x and y parts added:
        L_rs = Sum(g_x(C) e^{-g_x(r)} V_x) / Sum V_x + Sum(g_y(C) e^{-g_y(r)} V_y) / Sum V_y.
    The residual weight carries no gradient (as in the reference, which detaches the registered
    source); only ``af`` is penalised.
    """
    _same_size(af=af, target=target, registered_source=registered_source, visibility=visibility)
    residual = (target - registered_source).detach()
    v = visibility.detach()
    wx, wy = torch.exp(-_dx(residual)), torch.exp(-_dy(residual))
    return (masked_mean(_dx(af) * wx, v[..., :, :-1]) + masked_mean(_dy(af) * wy, v[..., :-1, :]))


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor, scale: int = 0,
                          mask: torch.Tensor | None = None) -> torch.Tensor:
    """Edge-aware disparity smoothness L_es (paper Eq. 21), divided by 2^scale -> scalar.

    disp: (B, 1, h, w) sigmoid disparity at ``scale``; image: (B, 3, h, w), the target at the same
    resolution. The disparity is divided by its per-image mean (scale invariance), then
        (mean(|d_x disp| e^{-g_x(I)}) + mean(|d_y disp| e^{-g_y(I)})) / 2^scale,
    with forward differences and g = channel-mean |forward difference| of the image (Monodepth2).
    mask: optional (B, 1, h, w) valid pixels (1 = in the field of view): the mean of the
    normalisation and the two means are then over valid pixels (pairs of valid pixels), so masked
    pixels take no part (None: every pixel, the reference). Gradients reach ``disp`` only.
    """
    _check_image("disp", disp, 1)
    _same_size(disp=disp, image=image)
    image = image.detach()
    if mask is None:
        norm = disp / (disp.mean(dim=(2, 3), keepdim=True) + EPS)
        gx = _dx(norm) * torch.exp(-_dx(image))
        gy = _dy(norm) * torch.exp(-_dy(image))
        return (gx.mean() + gy.mean()) / 2**scale
    _same_size(disp=disp, mask=mask)
    m = mask.detach().to(disp.dtype)
    mean = (disp * m).sum(dim=(2, 3), keepdim=True) / (m.sum(dim=(2, 3), keepdim=True) + EPS)
    norm = disp / (mean + EPS) * m  # masked pixels' values do not reach the differences below
    mx, my = m[..., :, :-1] * m[..., :, 1:], m[..., :-1, :] * m[..., 1:, :]
    gx = _dx(norm) * torch.exp(-_dx(image * m))
    gy = _dy(norm) * torch.exp(-_dy(image * m))
    return (masked_mean(gx, mx) + masked_mean(gy, my)) / 2**scale


def downsample_mask(mask: torch.Tensor, scale: int) -> torch.Tensor:
    """A valid-pixel mask (B, 1, H, W) in {0, 1} at scale s -> (B, 1, H/2^s, W/2^s): a coarse pixel
    is valid only where all its 2^s x 2^s fine pixels are (min pooling)."""
    return mask if scale == 0 else -F.max_pool2d(-mask, 2**scale)


def erode_mask(mask: torch.Tensor, radius: int = 1) -> torch.Tensor:
    """(B, 1, H, W) in {0, 1} -> the pixels whose (2 r + 1)^2 neighbourhood is all valid (the image
    border counts as valid): a pixel whose 3x3 SSIM window reaches a masked pixel is left out."""
    if radius <= 0:
        return mask
    k = 2 * radius + 1
    return -F.max_pool2d(-mask, k, stride=1, padding=radius)


# --------------------------------------------------------------------------- stage one (OFNet)
def registration_term(registered_sources: Sequence[torch.Tensor], target: torch.Tensor | Sequence[torch.Tensor],
                      alpha: float = 0.85, phi: PhiFn | None = None) -> torch.Tensor:
    """Stage-one photometric term for OFNet alone -> scalar.

    registered_sources: each (B, 3, H, W), one source frame warped by its forward optical flow;
    target: (B, 3, H, W), the raw (unaugmented) target at full resolution, or one target per
    source (OFNet-dagger's brightness-calibrated targets); phi: the Phi implementation
    (``photometric_impl``; None = eager). Returns mean over pixels of min over
    sources of Phi. The paper says stage one uses "the data fidelity loss without the AF term";
    the reference's stage one uses this per-pixel minimum over the sources (no V), and so do we.
    """
    if not registered_sources:
        raise ValueError("registration_term needs at least one registered source")
    targets = [target] * len(registered_sources) if isinstance(target, torch.Tensor) else list(target)
    if len(targets) != len(registered_sources):
        raise ValueError(f"registration_term: {len(targets)} targets for {len(registered_sources)} sources")
    for i, (r, t) in enumerate(zip(registered_sources, targets)):
        _same_size(**{f"registered_sources[{i}]": r, f"target[{i}]": t})
    errors = torch.cat([photometric_error(r, t, alpha, phi) for r, t in zip(registered_sources, targets)], dim=1)
    return errors.min(dim=1).values.mean()


def flow_smoothness(flow: torch.Tensor, scale: int = 0) -> torch.Tensor:
    """Stage-one first-order smoothness of an optical flow, divided by 2^scale -> scalar.

    flow: (B, 2, h, w) at its own scale (not upsampled, as in the reference). Returns
    (mean |d_x flow| + mean |d_y flow|) / 2^scale, means over batch, channels and pixels; no
    edge weighting (the reference's registration smoothness, weighted by ``lambda_of``).
    """
    _check_image("flow", flow, 2)
    return (_dx(flow).mean() + _dy(flow).mean()) / 2**scale


def edge_aware_flow_smoothness(flow: torch.Tensor, image: torch.Tensor, scale: int = 0) -> torch.Tensor:
    """Edge-aware smoothness of an optical flow, divided by 2^scale -> scalar: the OF step of the
    reference's end-to-end trainer (its ``get_smooth_loss`` on the flow, weighted by ``lambda_of``).

    flow: (B, 2, h, w) at its own scale; image: (B, 3, h, w), the target at the same resolution.
    Returns (mean(|d_x flow| e^{-g_x(I)}) + mean(|d_y flow| e^{-g_y(I)})) / 2^scale, forward
    differences, |d flow| averaged over channels, g = channel-mean |forward difference| of the
    image. Unlike ``edge_aware_smoothness`` the flow is not divided by its mean (a flow's mean may
    be 0). Gradients reach ``flow`` only.
    """
    _check_image("flow", flow, 2)
    _same_size(flow=flow, image=image)
    image = image.detach()
    return ((_dx(flow) * torch.exp(-_dx(image))).mean() + (_dy(flow) * torch.exp(-_dy(image))).mean()) / 2**scale


# --------------------------------------------------------------------------- combination
def combine_scales(per_scale: Sequence[Mapping[str, torch.Tensor | Sequence[torch.Tensor]]],
                   weights: LossWeights | None = None,
                   extra_weights: Mapping[str, float] | None = None) -> dict[str, torch.Tensor]:
    """Average the terms over source frames and scales and weight them, as the reference does.

    per_scale: one mapping per scale (0..3); each maps a term name to either a scalar tensor or
    a sequence of scalars, one per source frame (averaged: the reference sums the two sources and
    halves). Terms from ``TERMS`` ("data", "rs", "ax", "es", and for stage one "registration",
    "of_smooth"; pass "es"/"of_smooth" already divided by 2^scale, as ``edge_aware_smoothness`` /
    ``flow_smoothness`` return them) use ``weights``; any other name needs a weight in
    ``extra_weights``. A term may be missing at some scales (e.g. no AF in stage one); it is
    averaged over all scales all the same, like the reference's per-scale sum / num_scales.
    Returns {name: scale-averaged unweighted term} plus "total" = Sum_name weight * term.
    """
    if not per_scale:
        raise ValueError("combine_scales needs at least one scale")
    weights = weights or LossWeights()
    extra = dict(extra_weights or {})
    n = len(per_scale)
    out: dict[str, torch.Tensor] = {}
    for terms in per_scale:
        for name, value in terms.items():
            if isinstance(value, torch.Tensor):
                v = value.reshape(-1).mean()
            else:
                v = torch.stack([t.reshape(()) for t in value]).mean()
            out[name] = out.get(name, 0.0) + v / n
    total = 0.0
    for name, value in out.items():
        w = extra[name] if name in extra else weights.term_weight(name)
        total = total + w * value
    out["total"] = total
    return out
