"""Loss terms against hand computations, a naive SSIM loop, scikit-image, and gradient routing."""

import math
import shutil

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from recon import geometry as g
from recon import losses as L

E = math.e


def _naive_ssim_loss(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-pixel loop over 3x3 windows of reflect-padded (edge excluded) 2-D images."""
    xp, yp = np.pad(x, 1, mode="reflect"), np.pad(y, 1, mode="reflect")
    out = np.zeros_like(x)
    c1, c2 = 0.01**2, 0.03**2
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            a, b = xp[i:i + 3, j:j + 3].ravel(), yp[i:i + 3, j:j + 3].ravel()
            ma, mb = a.mean(), b.mean()
            va, vb = ((a - ma) ** 2).mean(), ((b - mb) ** 2).mean()
            cov = ((a - ma) * (b - mb)).mean()
            s = (2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2))
            out[i, j] = min(max((1 - s) / 2, 0.0), 1.0)
    return out


# --------------------------------------------------------------------------- SSIM / Phi
def test_ssim_identical_is_zero():
    x = torch.rand(2, 3, 7, 9, generator=torch.Generator().manual_seed(0))
    assert L.ssim_loss(x, x).abs().max().item() < 1e-6


def test_ssim_matches_naive_loop_and_skimage_interior():
    rng = np.random.default_rng(1)
    x = rng.random((6, 8))
    y = np.clip(x + 0.2 * rng.standard_normal((6, 8)), 0, 1)
    ours = L.ssim_loss(torch.as_tensor(x)[None, None], torch.as_tensor(y)[None, None])[0, 0].numpy()
    np.testing.assert_allclose(ours, _naive_ssim_loss(x, y), atol=1e-10)
    # scikit-image with the same 3x3 uniform window and population statistics; its filter pads
    # differently (edge-including reflect), so only interior pixels are comparable.
    _, S = structural_similarity(x, y, win_size=3, data_range=1.0, gaussian_weights=False,
                                 use_sample_covariance=False, K1=0.01, K2=0.03, full=True)
    np.testing.assert_allclose(ours[1:-1, 1:-1], np.clip((1 - S) / 2, 0, 1)[1:-1, 1:-1], atol=1e-10)


def test_photometric_error_hand_computed():
    # Two channels, each constant: windows have zero variance, so SSIM = (2ab+C1)/(a^2+b^2+C1).
    # float64: in float32, E[x^2] - mu^2 leaves ~1e-8 of variance, which moves SSIM by ~1e-4
    # against C2 = 9e-4 (the reference's formula has the same rounding).
    f64 = torch.float64
    pred = torch.tensor([0.2, 0.9], dtype=f64).view(1, 2, 1, 1).expand(1, 2, 2, 2)
    target = torch.tensor([0.5, 0.6], dtype=f64).view(1, 2, 1, 1).expand(1, 2, 2, 2)
    c1 = 1e-4
    s0 = (2 * 0.2 * 0.5 + c1) / (0.2**2 + 0.5**2 + c1)
    s1 = (2 * 0.9 * 0.6 + c1) / (0.9**2 + 0.6**2 + c1)
    expected = 0.85 * ((1 - s0) / 2 + (1 - s1) / 2) / 2 + 0.15 * 0.3
    phi = L.photometric_error(pred, target)
    assert phi.shape == (1, 1, 2, 2)
    np.testing.assert_allclose(phi.numpy(), expected, atol=1e-12)
    # Two pixels, pure L1 (alpha = 0): mean over the 3 channels of |diff|.
    p = torch.tensor([[0.0, 1.0], [0.5, 0.5], [0.2, 0.4]]).view(1, 3, 1, 2)
    t = torch.tensor([[0.1, 0.7], [0.5, 0.0], [0.8, 0.4]]).view(1, 3, 1, 2)
    np.testing.assert_allclose(L.photometric_error(p, t, alpha=0.0)[0, 0, 0].numpy(),
                               [(0.1 + 0 + 0.6) / 3, (0.3 + 0.5 + 0) / 3], atol=1e-6)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="sizes must agree"):
        L.photometric_error(torch.rand(1, 3, 4, 4), torch.rand(1, 3, 4, 5))
    with pytest.raises(ValueError, match="upsample"):
        L.calibrate_brightness(torch.rand(1, 3, 4, 4), torch.rand(1, 3, 2, 2), torch.ones(1, 1, 4, 4))


# --------------------------------------------------------------------------- flow warping
def test_warp_by_integer_flow_equals_rolled_image():
    img = torch.rand(2, 3, 6, 7, generator=torch.Generator().manual_seed(2))
    flow = torch.zeros(2, 2, 6, 7)
    flow[:, 0], flow[:, 1] = 2.0, -1.0  # sample at (u + 2, v - 1)
    out = g.warp_by_flow(img, flow)
    rolled = torch.roll(img, shifts=(1, -2), dims=(-2, -1))  # rolled[v, u] = img[v - 1, u + 2]
    torch.testing.assert_close(out[..., 1:, :-2], rolled[..., 1:, :-2], atol=1e-6, rtol=0)


# --------------------------------------------------------------------------- visibility
def test_zero_flow_gives_all_visible():
    R = L.range_map(torch.zeros(1, 2, 5, 6))
    torch.testing.assert_close(R, torch.ones(1, 1, 5, 6))
    assert L.visibility_mask(torch.zeros(1, 2, 5, 6)).min().item() == 1.0


def test_integer_shift_zeroes_exactly_the_uncovered_stripe():
    flow = torch.zeros(1, 2, 5, 8)
    flow[:, 0] = 3.0  # every pixel moves 3 to the right: columns 0..2 receive nothing
    flow[:, 1] = -1.0  # and one up: the last row receives nothing
    V = L.visibility_mask(flow)[0, 0]
    expected = torch.ones(5, 8)
    expected[:, :3] = 0
    expected[-1, :] = 0
    torch.testing.assert_close(V, expected)
    # R itself is exactly 1 where covered: pixels pushed off the image add nothing at the edge.
    torch.testing.assert_close(L.range_map(flow)[0, 0], expected)


def test_half_pixel_splat_weights():
    flow = torch.zeros(1, 2, 3, 3)
    flow[0, :, 0, 0] = torch.tensor([0.5, 0.25])  # only pixel (u=0, v=0) moves, to (0.5, 0.25)
    R = L.range_map(flow)[0, 0]
    expected = torch.ones(3, 3)
    expected[0, 0] = 0.5 * 0.75 + 0  # its own leftover share; nothing else lands on (0, 0)
    expected[0, 1] += 0.5 * 0.75
    expected[1, 0] += 0.5 * 0.25
    expected[1, 1] += 0.5 * 0.25
    torch.testing.assert_close(R, expected)
    assert L.visibility_mask(flow)[0, 0, 0, 0].item() == 0.0  # 0.375 < 0.95
    assert L.visibility_mask(flow)[0, 0, 0, 1].item() == 1.0  # 1.375 > 0.95


# --------------------------------------------------------------------------- calibration
def test_calibrate_brightness_clamps_and_detaches_visibility():
    target = torch.tensor([0.9, 0.1, 0.5, 0.5]).view(1, 1, 2, 2).repeat(1, 3, 1, 1)
    C = torch.tensor([0.3, -0.3, 0.2, 0.2]).view(1, 1, 2, 2).repeat(1, 3, 1, 1).requires_grad_()
    p = torch.tensor([5.0, 5.0, 5.0, -5.0]).view(1, 1, 2, 2).requires_grad_()
    V = (p > 0).float() + 0 * p  # carries a graph to p, values {1, 1, 1, 0}
    refined = L.calibrate_brightness(target, C, V)
    np.testing.assert_allclose(refined[0, 0].detach().numpy(), [[1.0, 0.0], [0.7, 0.5]], atol=1e-6)
    refined.sum().backward()
    assert p.grad is None or p.grad.abs().max().item() == 0
    # Gradient to C: 1 where V = 1 and not clamped (pixel (1, 0)), 0 elsewhere.
    np.testing.assert_allclose(C.grad[0, 0].numpy(), [[0, 0], [1, 0]])


# --------------------------------------------------------------------------- terms by hand
def test_auxiliary_term_hand_computed():
    refined = torch.full((1, 3, 2, 2), 0.5)
    reg = torch.zeros(1, 3, 2, 2)
    reg[0, :, 0, 0] = torch.tensor([0.2, 0.5, 0.8])  # mean |diff| 0.2
    reg[0, :, 0, 1] = 0.1  # 0.4
    reg[0, :, 1, 0] = 0.5  # 0
    reg[0, :, 1, 1] = 0.9  # 0.4 but masked out
    V = torch.tensor([[1.0, 1.0], [1.0, 0.0]]).view(1, 1, 2, 2)
    assert L.auxiliary_term(reg, refined, V).item() == pytest.approx(0.6 / 3, abs=1e-6)


def test_appearance_flow_smoothness_hand_computed():
    A = torch.tensor([[0.0, 1, 3], [0, 0, 0], [2, 2, 2]])
    af = A.expand(1, 3, 3, 3)  # equal channels: the channel mean of |grad| is |grad A|
    registered = torch.zeros(1, 3, 3, 3)
    target = torch.zeros(1, 3, 3, 3)
    target[0, :, 0, 2] = 1.0  # residual has one bright pixel at row 0, column 2
    V = torch.ones(1, 1, 3, 3)
    V[0, 0, 1, 1] = 0
    # x: grads [[1,2],[0,0],[0,0]], weights e^-1 at (0,1); mask V[:, :-1] sums to 5.
    # y: grads [[0,1,3],[2,2,2]], weight e^-1 at (0,2), (1,1) masked; mask V[:-1] sums to 5.
    expected = (1 + 2 / E) / 5 + (0 + 1 + 3 / E + 2 + 0 + 2) / 5
    assert L.appearance_flow_smoothness(af, target, registered, V).item() == pytest.approx(expected, rel=1e-6)


def test_edge_aware_smoothness_hand_computed_and_scale_invariant():
    D = torch.tensor([[0.5, 1.5, 1.0], [1, 1, 1], [1, 1, 1]]).view(1, 1, 3, 3)  # mean 1
    img = torch.zeros(1, 3, 3, 3)
    img[0, :, 0, 2] = torch.tensor([1.0, 0.5, 0.0])  # channel-mean |grad| 0.5 next to (0, 2)
    # x: disp grads [[1, .5], 0, 0], weight e^-0.5 on (0,1); y: [[.5, .5, 0], 0], mean over 6 each.
    expected = (1 + 0.5 * E**-0.5) / 6 + (0.5 + 0.5) / 6
    assert L.edge_aware_smoothness(D, img, 0).item() == pytest.approx(expected, rel=1e-6)
    assert L.edge_aware_smoothness(3 * D, img, 2).item() == pytest.approx(expected / 4, rel=1e-6)


def test_combine_scales_weights_and_averages():
    w = L.LossWeights()
    t = torch.tensor
    per_scale = [{"data": [t(1.0), t(3.0)], "ax": [t(2.0), t(2.0)], "rs": t([4.0, 0.0]), "es": t(8.0)}]
    per_scale += [{"data": [t(0.0), t(0.0)], "ax": [t(0.0), t(0.0)], "rs": t([0.0, 0.0]), "es": t(0.0)}] * 3
    out = L.combine_scales(per_scale, w)
    assert out["data"].item() == pytest.approx(2.0 / 4)
    assert out["es"].item() == pytest.approx(8.0 / 4)
    expected = 0.5 + 0.01 * 2.0 / 4 + 0.01 * 2.0 / 4 + 1e-4 * 2.0
    assert out["total"].item() == pytest.approx(expected)
    with pytest.raises(ValueError, match="unknown loss term"):
        L.combine_scales([{"bright": t(1.0)}], w)
    assert L.combine_scales([{"bright": t(1.0)}], w, {"bright": 0.5})["total"].item() == 0.5
    stage_one = L.combine_scales([{"registration": t(0.2), "of_smooth": [t(1.0), t(3.0)]}] * 2, w)
    assert stage_one["total"].item() == pytest.approx(0.2 + 1e-3 * 2.0)


def test_stage_one_terms_hand_computed():
    target = torch.zeros(1, 3, 1, 2)
    a = torch.tensor([0.3, 0.0]).view(1, 1, 1, 2).expand(1, 3, 1, 2)  # L1 per pixel 0.3, 0.0
    b = torch.tensor([0.1, 0.6]).view(1, 1, 1, 2).expand(1, 3, 1, 2)  # 0.1, 0.6
    # per-pixel minimum over sources: (0.1 + 0.0) / 2
    assert L.registration_term([a, b], target, alpha=0.0).item() == pytest.approx(0.05, abs=1e-7)
    flow = torch.zeros(1, 2, 2, 3)
    flow[0, 0] = torch.tensor([[0.0, 1.0, 1.0], [0.0, 0.0, 4.0]])  # du
    # x: du grads [1,0,0,4] (dv all 0) -> channel mean [.5,0,0,2] -> mean 0.625
    # y: du grads [0,1,3] -> channel mean [0,.5,1.5] -> mean 2/3
    assert L.flow_smoothness(flow, 1).item() == pytest.approx((0.625 + 2 / 3) / 2, rel=1e-6)


# --------------------------------------------------------------------------- composed cases
def _K(B, H, W):
    K = torch.tensor([[0.82 * W, 0, 0.5 * W], [0, 1.02 * H, 0.5 * H], [0, 0, 1.0]])
    return K.expand(B, 3, 3)


def test_identity_motion_constant_brightness_perfect_depth():
    B, H, W = 1, 12, 16
    target = torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(3))
    depth = torch.full((B, 1, H, W), 40.0)
    pix, _ = g.rigid_flow_pixels(depth, torch.eye(4).expand(B, 4, 4), _K(B, H, W))
    warped = g.sample(target.clone(), pix)
    torch.testing.assert_close(warped, target, atol=1e-5, rtol=0)
    V = L.visibility_mask(torch.zeros(B, 2, H, W))
    assert V[..., 1:-1, 1:-1].min().item() == 1.0
    refined = L.calibrate_brightness(target, torch.zeros_like(target), V)
    assert L.data_term(warped, refined, V).item() < 1e-5


def test_translation_with_perfect_depth_warps_onto_target():
    # A fronto-parallel plane at Z and a sideways translation tx shift the image by fx*tx/Z = 2 px.
    B, H, W, Z, s = 1, 8, 16, 20.0, 2
    K = _K(B, H, W)
    target = torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(4))
    source = torch.roll(target, shifts=s, dims=-1)  # source[u + s] = target[u]
    T = torch.eye(4).expand(B, 4, 4).clone()
    T[:, 0, 3] = s * Z / K[0, 0, 0]
    pix, _ = g.rigid_flow_pixels(torch.full((B, 1, H, W), Z), T, K)
    warped = g.sample(source, pix)
    backward = torch.zeros(B, 2, H, W)
    backward[:, 0] = -s  # source pixel u lands on target pixel u - s
    V = L.visibility_mask(backward)
    assert V[..., : W - s].min().item() == 1.0 and V[..., W - s:].max().item() == 0.0
    torch.testing.assert_close(warped[..., : W - s], target[..., : W - s], atol=1e-4, rtol=0)


def _textured(seed, B=1, H=10, W=12):
    # Smooth texture so bilinear sampling has useful gradients.
    x = torch.rand(B, 3, H // 2, W // 2, generator=torch.Generator().manual_seed(seed))
    return g.resize(x, (H, W))


def test_gradients_data_term_reach_depth_pose_af_not_visibility():
    B, H, W = 1, 10, 12
    target, source = _textured(5), _textured(6)
    depth = torch.full((B, 1, H, W), 10.0, requires_grad=True)
    aa = torch.tensor([[0.01, -0.02, 0.005]], requires_grad=True)
    tr = torch.tensor([[0.3, -0.1, 0.2]], requires_grad=True)
    af = torch.full((B, 3, H, W), 0.01, requires_grad=True)
    p = torch.zeros(B, 1, H, W, requires_grad=True)
    V = torch.sigmoid(p + 5)  # a mask that would carry a gradient if it were not detached
    pix, _ = g.rigid_flow_pixels(depth, g.pose_vec_to_matrix(aa, tr), _K(B, H, W))
    warped = g.sample(source, pix)
    loss = L.data_term(warped, L.calibrate_brightness(target, af, V), V)
    loss.backward()
    for name, x in {"depth": depth, "axis_angle": aa, "translation": tr, "af": af}.items():
        assert x.grad is not None and x.grad.abs().sum().item() > 0, name
    assert p.grad is None


def test_gradients_auxiliary_reach_of_and_af():
    B, H, W = 1, 10, 12
    target, source = _textured(7), _textured(8)
    flow = torch.full((B, 2, H, W), 0.3, requires_grad=True)
    af = torch.full((B, 3, H, W), 0.01, requires_grad=True)
    p = torch.zeros(B, 1, H, W, requires_grad=True)
    V = torch.sigmoid(p + 5)
    loss = L.auxiliary_term(g.warp_by_flow(source, flow), L.calibrate_brightness(target, af, V), V)
    loss.backward()
    assert flow.grad.abs().sum().item() > 0 and af.grad.abs().sum().item() > 0
    assert p.grad is None


def test_gradients_smoothness_terms_reach_only_their_map():
    B, H, W = 1, 10, 12
    target, source = _textured(9), _textured(10)
    flow = torch.full((B, 2, H, W), 0.3, requires_grad=True)
    af = (0.1 * torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(11))).requires_grad_()
    L.appearance_flow_smoothness(af, target, g.warp_by_flow(source, flow), torch.ones(B, 1, H, W)).backward()
    assert af.grad.abs().sum().item() > 0 and flow.grad is None
    disp = torch.rand(B, 1, H, W, generator=torch.Generator().manual_seed(12)).requires_grad_()
    image = target.clone().requires_grad_()
    L.edge_aware_smoothness(disp, image, 1).backward()
    assert disp.grad.abs().sum().item() > 0 and image.grad is None


# --------------------------------------------------------------------------- compiled Phi
@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None, reason="no C++ compiler for inductor")
def test_compiled_photometric_error_equals_eager():
    torch.manual_seed(0)
    pred = torch.rand(2, 3, 12, 16, requires_grad=True)
    target = torch.rand(2, 3, 12, 16)
    eager = L.photometric_error(pred, target)
    (g_eager,) = torch.autograd.grad(eager.sum(), pred)
    phi = L.photometric_impl(True)
    compiled = L.photometric_error(pred, target, phi=phi)
    (g_compiled,) = torch.autograd.grad(compiled.sum(), pred)
    assert phi.compiled  # still compiled: no silent fallback
    torch.testing.assert_close(compiled, eager, atol=1e-6, rtol=0)
    torch.testing.assert_close(g_compiled, g_eager, atol=1e-6, rtol=0)
    assert L.photometric_impl(False) is L._phi


def test_compile_failure_falls_back_to_eager_with_a_warning(monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no compiler here")

    pred, target = torch.rand(1, 3, 6, 8), torch.rand(1, 3, 6, 8)
    phi = L.photometric_impl(True)
    monkeypatch.setattr(phi, "_fn", broken)
    with pytest.warns(UserWarning, match="torch.compile of the photometric loss failed"):
        out = L.data_term(pred, target, torch.ones(1, 1, 6, 8), phi=phi)
    assert not phi.compiled  # later calls of this instance go straight to eager
    other = L.photometric_impl(True)  # no process-wide state: a new instance compiles again
    assert other.compiled and other is not phi
    hand = 0.85 * L.ssim_loss(pred, target).mean(1, keepdim=True) + 0.15 * (pred - target).abs().mean(1, keepdim=True)
    torch.testing.assert_close(out, hand.mean())
