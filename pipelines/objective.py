"""The training model: a ``Batch`` -> named outputs and a dict of named losses.

One forward pass, driven by the config's switches (``pipelines.train_config.MethodConfig``) and
the stage (objective + trained networks). Per source frame ``o`` (offsets from the batch):

* correspondence (``use_cm``): OFNet on [source, target] (augmented frames) gives the forward
  flow; the raw source warped by it is the *registered* source. OFNet on [target, source] gives
  the backward flow and, from it, the visibility mask V (``recon.losses.visibility_mask``).
* brightness (``brightness``): ``d3vo`` a, b from the affine net on [source, target];
  ``endosfm`` per-channel mean/std matching to the target (``match_mean_std``). Applied to the
  rigidly warped source and to the registered source (so also to AFNet's input: the cascade).
* appearance (``use_af``): AFNet on [registered source, target] (raw frames) gives C at 4 scales,
  upsampled; refined target = ``calibrate_brightness(target, C_s, V)``. A registered
  ``pipelines.sources.AppearanceSource`` named by ``method.appearance`` gives C instead: AFNet
  does not run and there is no L_rs.
* structure/motion: DepthNet on the target (4 scales, upsampled to full resolution), PoseNet per
  source on [source, target] for every offset (or a registered ``MotionSource`` named by
  ``method.motion``, PoseNet not run), no inversion (AF-SfMLearner's order, unlike
  Monodepth2's temporal order + invert): its matrix is T_src_tgt, mapping target points into
  the source view. Released AF-SfMLearner weights, ``recon predict`` and ``Predictor`` share
  this convention, so a model trained here and a released one are interchangeable.
* terms per scale: D(warped source, refined target; V), L_ax(registered source, refined; V),
  L_rs(C_s; target - registered_s; V), L_es(disp_s, target_s) / 2^s, combined by
  ``recon.losses.combine_scales`` (mean over sources and scales, weighted).

The ``flow`` objective (stage 1, OFNet alone), as the reference's stage one: per scale
``registration``, the per-pixel minimum over sources of Phi between the source registered by the
upsampled flow of that scale and the raw target (``recon.losses.registration_term``; no V, no
appearance flow), and ``of_smooth``, the plain first-order smoothness of each source's flow at
its own scale, divided by 2^s (``recon.losses.flow_smoothness``), averaged over sources and
weighted by ``LossWeights.lambda_of``. Training AFNet in that stage too is the paper's OFNet-dagger
(Table 7 ID 4): AFNet on [registered source (scale 0), target] calibrates the target per source,
``registration`` compares against those targets, and L_rs (without V) regularises AFNet.

The ``flow_refined`` objective is the OF step of the alternating schedule (Table 7 ID 3), as the
reference's end-to-end trainer (``compute_losses_0``): per scale s and source, ``of_data`` =
``data_term(registered_s, refined_s.detach(), V)`` (Phi masked by V, the refined target of AFNet
on [registered source (scale 0), target] a fixed goal) and ``of_es`` =
``recon.losses.edge_aware_flow_smoothness(flow_s, target_s, s)``, averaged over sources and
scales, total = of_data + ``lambda_of`` x of_es. Only OFNet gets gradients; depth and pose do
not run.

Work the loss never uses is skipped: networks that are frozen and fed by no trained network run
under ``torch.no_grad``; the backward flow and V are computed at scale 0 only (V of scale 0 is
used for every scale, as in the reference); the registered source at scales 1-3 only when L_rs
needs it; no depth/pose/AF and no V at all in the flow objective.

Networks run under autocast (``precision``) and channels_last when asked; geometry, warping and
losses always run in float32. Under autocast each weight is cast once per forward, not once per
network call: one forward is one ``autocast_cache_scope`` (autocast's cast cache of trainable
weights lives until it ends), and a frozen network runs on a low-precision copy of its conv /
linear weights kept across steps (``FrozenWeightCasts``). Both give the values of a fresh
autocast region per call (the same casts); the one difference is that a trainable weight used by
several calls (PoseNet, AFNet: once per source) sums its calls' gradients in bf16 before the
cast back, as autocast does for any weight used twice in one region.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from nets.decoders import NUM_SCALES
from pipelines import sources
from pipelines.sources import AppearanceSource
from recon import geometry
from recon import losses as L
from recon.training.batch import Batch


@dataclass
class StepOutput:
    """losses: {term: scalar} unweighted scale/source averages plus ``total`` (weighted sum).
    images: detached full-resolution maps of the first source frame for sample PNGs:
    ``depth`` (B,1,H,W) network units, ``disp``, ``refined`` (B,3,H,W), ``af`` (B,3,H,W),
    ``flow`` (B,2,H,W) px, ``visibility`` (B,1,H,W), ``registered``, ``warped`` (B,3,H,W)."""

    losses: dict[str, torch.Tensor]
    images: dict[str, torch.Tensor] = field(default_factory=dict)


def match_mean_std(image: torch.Tensor, reference: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """Endo-SfMLearner-style brightness alignment: shift and scale each channel of ``image`` to the
    per-image mean and standard deviation of ``reference``.

    image, reference: (B, C, H, W). Returns (B, C, H, W), (image - mu_i) / sigma_i * sigma_r + mu_r.
    """
    mu_i = image.mean(dim=(2, 3), keepdim=True)
    mu_r = reference.mean(dim=(2, 3), keepdim=True)
    sd_i = image.std(dim=(2, 3), keepdim=True)
    sd_r = reference.std(dim=(2, 3), keepdim=True)
    return (image - mu_i) / (sd_i + eps) * sd_r + mu_r


def in_view_mask(pix: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """1 where a warped pixel lands inside the source image and in front of its camera.

    pix: (B, H, W, 2) source pixels (u, v); z: (B, 1, H, W) source-camera depth. Returns
    (B, 1, H, W) float, no gradient (a mask, not a loss term).
    """
    H, W = pix.shape[1:3]
    u, v = pix[..., 0], pix[..., 1]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & (z[:, 0] > 0)
    return inside.unsqueeze(1).to(pix.dtype).detach()


def replaced_appearance(method) -> AppearanceSource | None:
    """The registered source that replaces AFNet's C under ``method`` (``use_af`` with an
    ``appearance`` other than ``afnet``), or None. (A method without the field, e.g. a namespace
    in a test, means AFNet.)"""
    if not method.use_af:
        return None
    return sources.appearance_source(getattr(method, "appearance", sources.NETWORK_APPEARANCE))


@contextlib.contextmanager
def autocast_cache_scope():
    """Keep autocast's cast cache across the autocast regions opened inside this block.

    PyTorch caches the low-precision cast of a leaf weight that requires grad, but clears the
    cache when the outermost autocast region exits; a fresh ``torch.autocast`` per network call
    therefore re-casts every weight at every call. This block holds the nesting count autocast
    keys the clearing on (what an enclosing ``torch.autocast`` would do) without enabling or
    disabling autocast, so the code between the network calls (geometry, losses) runs as before.
    """
    torch.autocast_increment_nesting()
    try:
        yield
    finally:
        if torch.autocast_decrement_nesting() == 0:
            torch.clear_autocast_cache()


# modules whose parameters autocast casts to the low-precision type (convolutions, linear layers;
# BatchNorm runs on its fp32 parameters)
_AUTOCAST_CAST_MODULES = (nn.modules.conv._ConvNd, nn.Linear)


class FrozenWeightCasts:
    """Low-precision copies of frozen networks' conv / linear weights, kept across calls and steps.

    Autocast caches no cast of a parameter without ``requires_grad``, so a frozen network (OFNet
    in stage two, run four times a step) is re-cast at every call. ``get`` returns the copies
    (``{parameter name: tensor}``, for ``torch.func.functional_call``) when autocast is on and no
    parameter of ``module`` requires grad, else None. A copy is ``p.to(dtype)``, the cast autocast
    would make (memory format kept), so outputs are bit-identical; it is rebuilt when a weight
    changes (in-place update, ``load_state_dict``, ``.to``: version counter or storage).
    """

    def __init__(self):
        self._copies: dict[str, tuple[tuple, dict[str, torch.Tensor]]] = {}

    def get(self, name: str, module: nn.Module, device_type: str) -> dict[str, torch.Tensor] | None:
        if not torch.is_autocast_enabled(device_type):
            return None
        if any(p.requires_grad for p in module.parameters()):
            self._copies.pop(name, None)
            return None
        dtype = torch.get_autocast_dtype(device_type)
        weights = {f"{mn}.{pn}" if mn else pn: p for mn, m in module.named_modules()
                   if isinstance(m, _AUTOCAST_CAST_MODULES) for pn, p in m.named_parameters(recurse=False)}
        weights = {k: p for k, p in weights.items() if p.is_floating_point() and p.device.type == device_type}
        key = (dtype, tuple((k, id(p), p.data_ptr(), p._version) for k, p in weights.items()))
        held = self._copies.get(name)
        if held is None or held[0] != key:
            with torch.no_grad():
                held = (key, {k: p.to(dtype) for k, p in weights.items()})
            self._copies[name] = held
        return held[1]


def downsample(image: torch.Tensor, scale: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, H/2^s, W/2^s) by area averaging (an anti-aliased resize)."""
    return image if scale == 0 else F.avg_pool2d(image, 2**scale)


class CompiledNetworks:
    """``torch.compile``'d forwards of the sub-networks (``device.compile_networks``), built once per
    run and shared by every stage's ``TrainModel``. The networks themselves are unchanged (their
    state-dict keys, train/eval modes and ``requires_grad`` flags, which the compiled code is
    guarded on: a stage that changes them recompiles once). Inductor fuses the BatchNorm / ReLU /
    ELU / padding / concatenation passes around the convolutions, forward and backward; values
    match eager to bf16 / float rounding. What it buys on the 2-core CPU
    (``benchmarks/train_speed.py``, stage 2, batch 4, 320x256, bf16): less memory (peak RSS
    2.55 GB against the eager fast path's 3.11 GB and fp32's 3.84 GB), not speed (1.99 samples/s
    both; the forward is faster, the compiled backward slower). Each network compiles on its first
    call (~2 min there). Where compilation fails it warns once and every network runs eagerly from
    then on (``compiled`` turns False).
    """

    def __init__(self, networks: nn.Module, names: tuple[str, ...] = ("depth", "pose", "af", "of")):
        self._fns = {n: torch.compile(getattr(networks, n), dynamic=False)
                     for n in names if getattr(networks, n, None) is not None}
        self.compiled = True

    def __call__(self, name: str, module: nn.Module, *inputs):
        """``module(*inputs)`` through the compiled forward of network ``name`` (eager if none)."""
        if self.compiled and name in self._fns:
            try:
                return self._fns[name](*inputs)
            except Exception as e:  # torch._dynamo / inductor failures have many types
                import warnings

                warnings.warn(f"torch.compile of the networks failed ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:120] if str(e) else ''}); running them eagerly "
                              f"(set device.compile_networks=false to skip the attempt)", stacklevel=3)
                self.compiled = False
        return module(*inputs)


class TrainModel(nn.Module):
    """Wraps ``nets.Networks`` so one forward computes the losses (and DDP can wrap it).

    method: ``MethodConfig``; weights: ``recon.losses.LossWeights`` (both objectives).
    ``autocast``: a zero-argument callable returning the autocast context for the networks
    (None = plain fp32). ``channels_last``: feed the networks NHWC tensors. ``phi``: the
    photometric error's implementation for every Phi term (``recon.losses.photometric_impl``;
    None = eager). ``compiled``: a ``CompiledNetworks`` of ``networks`` to run them through (None =
    eager). A model is built per stage (``pipelines.train``) and never reconfigured.
    """

    def __init__(self, networks: nn.Module, method, weights: L.LossWeights, autocast=None,
                 channels_last: bool = False, phi: L.PhiFn | None = None,
                 compiled: CompiledNetworks | None = None):
        super().__init__()
        self.networks = networks
        self.method = method
        self.weights = weights
        self._autocast = autocast
        self.channels_last = channels_last
        self.phi = phi
        self._compiled = compiled
        self._frozen_casts = FrozenWeightCasts()

    # ------------------------------------------------------------------ helpers
    def _net(self, name: str, grad: bool, *inputs):
        """Run sub-network ``name`` (grad or no_grad) under autocast; outputs as float32."""
        module = getattr(self.networks, name)
        if self.channels_last:
            inputs = tuple(x.contiguous(memory_format=torch.channels_last) for x in inputs)
        ctx = self._autocast() if self._autocast is not None else contextlib.nullcontext()
        with torch.set_grad_enabled(grad and torch.is_grad_enabled()), ctx:
            if self._compiled is not None:
                out = self._compiled(name, module, *inputs)
            else:  # a frozen network under autocast runs on its kept low-precision weights
                casts = self._frozen_casts.get(name, module, inputs[0].device.type)
                out = module(*inputs) if casts is None else torch.func.functional_call(module, casts, inputs)
        return out.to(torch.float32)

    def _cast_scope(self):
        """The block one forward runs in: ``autocast_cache_scope`` under autocast, else nothing."""
        return autocast_cache_scope() if self._autocast is not None else contextlib.nullcontext()

    @staticmethod
    def grad_networks(objective: str, trainable: set[str], method) -> set[str]:
        """Networks that must run with autograd: the trained ones and those a trained one feeds
        (OFNet's registration and the affine pre-alignment feed AFNet)."""
        grad = set(trainable)
        if objective == "full" and method.use_af and replaced_appearance(method) is None and ({"of", "affine"} & trainable):
            grad.add("af")
        return grad

    def forward(self, batch: Batch, objective: str = "full", trainable: tuple[str, ...] = ("depth", "pose", "af"),
                with_images: bool = False) -> dict:
        """batch: ``Batch`` on the model's device; objective: ``flow`` (stage one), ``full``
        (depth/pose objective of ``method``) or ``flow_refined`` (the alternating schedule's OF
        step; see the module docstring). Returns ``StepOutput`` fields as a dict (``losses``,
        ``images``) so DDP can traverse it."""
        trainable = set(trainable)
        if objective not in ("flow", "flow_refined", "full"):
            raise ValueError(f"unknown objective {objective!r}")
        with self._cast_scope():  # each weight cast once per forward (module docstring)
            if objective == "flow":
                out = self._flow_objective(batch, trainable, with_images)
            elif objective == "flow_refined":
                out = self._flow_refined_objective(batch, trainable)
            else:
                out = self._full_objective(batch, trainable, with_images)
        return {"losses": out.losses, "images": out.images}

    def _visibility(self, src_aug, tgt_aug, size) -> torch.Tensor:
        """V (B,1,H,W) from OFNet's backward flow (reversed pair), scale 0 only, no gradient."""
        with torch.no_grad():
            backward = self._net("of", False, tgt_aug, src_aug).flow[0]
            return L.visibility_mask(L.upsample_to(backward, size), self.weights.visibility_threshold)

    # ------------------------------------------------------------------ stage 1
    def _flow_objective(self, batch: Batch, trainable: set[str], with_images: bool) -> StepOutput:
        w = self.weights
        tgt, tgt_aug = batch.images[0], batch.images_aug[0]
        size = batch.size
        grad = "of" in trainable
        # OFNet-dagger (Table 7 ID 4): AFNet trained with OFNet, registration against calibrated targets
        dagger = "af" in trainable
        registered: list[list[torch.Tensor]] = [[] for _ in range(NUM_SCALES)]  # per scale, per source
        targets: list[list[torch.Tensor]] = [[] for _ in range(NUM_SCALES)]
        smooth: list[list[torch.Tensor]] = [[] for _ in range(NUM_SCALES)]
        rs: list[list[torch.Tensor]] = [[] for _ in range(NUM_SCALES)]
        images = {}
        ones = torch.ones_like(tgt[:, :1])  # no V in stage one
        for i, o in enumerate(batch.source_offsets):
            flow = self._net("of", grad, batch.images_aug[o], tgt_aug).flow
            for s in range(NUM_SCALES):
                registered[s].append(geometry.warp_by_flow(batch.images[o], L.upsample_to(flow[s], size)))
                smooth[s].append(L.flow_smoothness(flow[s], s))  # at the flow's own scale
            if dagger:
                C = self._net("af", True, registered[0][-1], tgt).flow
                for s in range(NUM_SCALES):
                    af = L.upsample_to(C[s], size)
                    targets[s].append(L.calibrate_brightness(tgt, af, ones))
                    rs[s].append(L.appearance_flow_smoothness(af, tgt, registered[s][-1], ones))
            if with_images and i == 0:
                images = {"flow": L.upsample_to(flow[0], size), "registered": registered[0][0]}
        per_scale = []
        for s in range(NUM_SCALES):
            terms = {"registration": L.registration_term(registered[s], targets[s] if dagger else tgt, w.ssim_alpha,
                                                         self.phi),
                     "of_smooth": smooth[s]}
            if dagger:
                terms["rs"] = rs[s]
            per_scale.append(terms)
        return StepOutput(L.combine_scales(per_scale, w), {k: v.detach() for k, v in images.items()})

    # ------------------------------------------------------------------ shared pieces
    def _register(self, src, src_aug, tgt_aug, size, grad: bool, scales: int, use_visibility: bool):
        """Correspondence module for one source frame.

        src: (B,3,H,W) raw source; src_aug, tgt_aug: the augmented network inputs; size: (H, W).
        Returns (flow, registered, V): OFNet's forward flow per scale (B,2,H/2^s,W/2^s) at its own
        resolution; the source warped by the upsampled flow of scales 0..scales-1 (the raw source
        for the others, which the caller leaves unused); V (B,1,H,W) from the backward flow, or
        ones without ``use_visibility``.
        """
        flow = self._net("of", grad, src_aug, tgt_aug).flow
        registered = [src] * NUM_SCALES
        for s in range(scales):
            registered[s] = geometry.warp_by_flow(src, L.upsample_to(flow[s], size))
        V = self._visibility(src_aug, tgt_aug, size) if use_visibility else torch.ones_like(src[:, :1])
        return flow, registered, V

    def _aligner(self, src_aug, tgt_aug, tgt, grad: bool):
        """The brightness transformer of ``method.brightness`` for one source: image -> image."""
        if self.method.brightness == "d3vo":
            return self._net("affine", grad, src_aug, tgt_aug).apply
        if self.method.brightness == "endosfm":
            return lambda img: match_mean_std(img, tgt)
        return lambda img: img

    def _appearance(self, af_input, tgt, V, grad: bool, size):
        """Appearance module: AFNet on [af_input, target] -> (C upsampled per scale (B,3,H,W),
        refined target per scale ``calibrate_brightness(tgt, C_s, V)`` (B,3,H,W))."""
        C = self._net("af", grad, af_input, tgt).flow
        af_up = [L.upsample_to(c, size) for c in C]
        return af_up, [L.calibrate_brightness(tgt, a, V) for a in af_up]

    def _motion(self, batch: Batch, o: int, src_aug, tgt_aug, grad: bool, depth0: torch.Tensor | None) -> torch.Tensor:
        """T_src_tgt (B, 4, 4) float32 of source ``o``: PoseNet on [source, target] (see module
        docstring), or the registered ``MotionSource`` of ``method.motion`` (PoseNet not run), in
        the units of DepthNet's depth ``depth0`` (B,1,H,W)."""
        source = sources.motion_source(getattr(self.method, "motion", sources.NETWORK_MOTION))
        if source is not None:
            return source.motion(batch, o, depth0)
        pose = self._net("pose", grad, src_aug, tgt_aug)
        return geometry.pose_vec_to_matrix(pose.axis_angle, pose.translation, invert=False)

    # ------------------------------------------------------------------ end-to-end OF step
    def _flow_refined_objective(self, batch: Batch, trainable: set[str]) -> StepOutput:
        """The OF step of the alternating schedule (the reference end-to-end trainer's
        ``compute_losses_0``), per scale s and source:

            of_data = Sum(V * Phi(reg_s, refined_s.detach())) / Sum(V)
            of_es   = edge_aware_flow_smoothness(flow_s, target_s, s)        (already / 2^s)

        averaged over sources and scales; total = of_data + lambda_of * of_es. AFNet (and the
        affine net) run without gradients on the frozen side; depth and pose are not run. With a
        brightness transformer the registered source is aligned before AFNet and before Phi (the
        cascade, as in the full objective; the reference has none).
        """
        m, w = self.method, self.weights
        tgt, tgt_aug = batch.images[0], batch.images_aug[0]
        size = batch.size
        per_scale: list[dict[str, list[torch.Tensor]]] = [{"of_data": [], "of_es": []} for _ in range(NUM_SCALES)]
        for o in batch.source_offsets:
            flow, registered, V = self._register(batch.images[o], batch.images_aug[o], tgt_aug, size,
                                                 "of" in trainable, NUM_SCALES, m.use_visibility)
            align = self._aligner(batch.images_aug[o], tgt_aug, tgt, "affine" in trainable)
            refined = [tgt] * NUM_SCALES
            replaced = replaced_appearance(m)
            if replaced is not None:
                refined = replaced.calibrate(batch, o, tgt, V)[1]
            elif m.use_af:
                refined = self._appearance(align(registered[0]), tgt, V, "af" in trainable, size)[1]
            for s in range(NUM_SCALES):
                # the refined target is a fixed goal here: only the registration moves
                per_scale[s]["of_data"].append(L.data_term(align(registered[s]), refined[s].detach(), V, w.ssim_alpha,
                                                           self.phi))
                per_scale[s]["of_es"].append(L.edge_aware_flow_smoothness(flow[s], downsample(tgt, s), s))
        return StepOutput(L.combine_scales(per_scale, w, extra_weights={"of_data": 1.0, "of_es": w.lambda_of}))

    # ------------------------------------------------------------------ stage 2 / end-to-end
    def _full_objective(self, batch: Batch, trainable: set[str], with_images: bool) -> StepOutput:
        m, w = self.method, self.weights
        grad = self.grad_networks("full", trainable, m)
        tgt, tgt_aug = batch.images[0], batch.images_aug[0]
        size = batch.size
        K = batch.K[:, 0, :3, :3].to(torch.float32)
        grid = geometry.pixel_grid(size[0], size[1], tgt.device, torch.float32)

        disp = self._net("depth", "depth" in grad, tgt_aug).disp
        depth_full = [geometry.disp_to_depth(L.upsample_to(d, size))[1] for d in disp]
        # target-camera points per scale: shared by every source frame
        points = [geometry.backproject(d, K, grid) for d in depth_full]

        per_scale: list[dict[str, list[torch.Tensor]]] = [{} for _ in range(NUM_SCALES)]
        images: dict[str, torch.Tensor] = {}
        for i, o in enumerate(batch.source_offsets):
            terms, maps = self._source_terms(batch, o, points, K, grad, trainable, with_images and i == 0,
                                             depth_full[0])
            for s, named in enumerate(terms):
                for name, value in named.items():
                    per_scale[s].setdefault(name, []).append(value)
            images = images or maps
        if m.use_es:
            for s in range(NUM_SCALES):
                mask_s = None if batch.valid_mask is None else L.downsample_mask(batch.valid_mask, s)
                per_scale[s].setdefault("es", []).append(L.edge_aware_smoothness(disp[s], downsample(tgt, s), s,
                                                                                 mask=mask_s))
        losses = L.combine_scales(per_scale, w)
        if with_images:
            images.update(disp=L.upsample_to(disp[0], size), depth=depth_full[0])
        return StepOutput(losses, {k: v.detach() for k, v in images.items()})

    def _source_terms(self, batch: Batch, o: int, points, K, grad: set[str], trainable: set[str],
                      with_images: bool, depth0: torch.Tensor | None = None
                      ) -> tuple[list[dict[str, torch.Tensor]], dict[str, torch.Tensor]]:
        """The full objective's terms of source ``o``: per scale {data, ax, rs} (as switched on),
        and the sample maps of scale 0 when ``with_images``. points: per scale (B,3,H*W) or as
        ``geometry.backproject`` returns them; K: (B,3,3); depth0: DepthNet's full-resolution depth
        of scale 0 (B,1,H,W), in whose units a registered motion source gives its motion."""
        m, w = self.method, self.weights
        tgt, tgt_aug = batch.images[0], batch.images_aug[0]
        src, src_aug = batch.images[o], batch.images_aug[o]
        size = batch.size

        # correspondence module: registration (all scales only where L_rs needs them) and V
        registered, V = [src] * NUM_SCALES, torch.ones_like(tgt[:, :1])
        flow = None
        replaced = replaced_appearance(m)
        use_rs = m.use_af and m.use_rs and replaced is None  # L_rs regularises AFNet alone
        if m.use_cm:
            n = NUM_SCALES if use_rs else 1
            flow, registered, V = self._register(src, src_aug, tgt_aug, size, "of" in grad, n, m.use_visibility)
        if batch.valid_mask is not None:  # the field of view: masked pixels leave every term below
            V = V * batch.valid_mask
        # the reference passes the registration detached unless OFNet is being trained (OFNet-dagger)
        reg_for_loss = registered[0] if "of" in trainable else registered[0].detach()

        align = self._aligner(src_aug, tgt_aug, tgt, "affine" in grad)
        refined, af_up = [tgt] * NUM_SCALES, [None] * NUM_SCALES
        reg_aligned = align(reg_for_loss)
        if replaced is not None:
            af_up, refined = replaced.calibrate(batch, o, tgt, V)
        elif m.use_af:
            # cascade: with a brightness transformer, AFNet sees the pre-aligned registered source
            af_up, refined = self._appearance(reg_aligned, tgt, V, "af" in grad, size)

        T_src_tgt = self._motion(batch, o, src_aug, tgt_aug, "pose" in grad, depth0)

        terms: list[dict[str, torch.Tensor]] = [{} for _ in range(NUM_SCALES)]
        images: dict[str, torch.Tensor] = {}
        for s in range(NUM_SCALES):
            pix, z = geometry.project(geometry.transform_points(T_src_tgt, points[s]), K)
            warped = align(geometry.sample(src, pix, padding_mode="border"))
            V_data = V * in_view_mask(pix, z) if m.use_in_view_mask else V
            if batch.valid_mask is not None:  # nor may a target pixel draw on the source's masked pixels
                V_data = V_data * (geometry.sample(batch.valid_mask, pix, padding_mode="zeros") > 0.999)
            terms[s]["data"] = L.data_term(warped, refined[s], V_data, w.ssim_alpha, self.phi)
            if m.use_ax:
                terms[s]["ax"] = L.auxiliary_term(reg_aligned, refined[s], V)
            if use_rs:
                terms[s]["rs"] = L.appearance_flow_smoothness(af_up[s], tgt, registered[s], V)
            if with_images and s == 0:
                images = {"warped": warped, "refined": refined[0], "visibility": V, "registered": registered[0]}
                if af_up[0] is not None:
                    images["af"] = af_up[0]
                if flow is not None:
                    images["flow"] = L.upsample_to(flow[0], size)
        return terms, images
