import pytest
import torch

from nets import NetConfig, Networks, ResNetEncoder
from nets.decoders import PoseDecoder, PyramidDecoder

SMALL = NetConfig(width=0.25, use_affine=True)


def count(module) -> float:
    return sum(p.numel() for p in module.parameters()) / 1e6


def test_parameter_counts_match_the_reference():
    nets = Networks(NetConfig(use_af=False, use_of=False))
    assert count(nets.depth.encoder) == pytest.approx(11.18, abs=0.01)  # ResNet-18 without fc
    assert count(nets.depth.decoder) == pytest.approx(3.15, abs=0.01)
    assert count(nets.pose.decoder) == pytest.approx(1.31, abs=0.01)
    # torchvision's ResNet-50 has 25.557 M parameters of which fc holds 2048*1000+1000
    assert count(ResNetEncoder(50)) == pytest.approx(25.557 - 2.049, abs=0.01)


def test_torchvision_parameter_names():
    keys = set(ResNetEncoder(18).state_dict())
    for k in ("conv1.weight", "bn1.running_var", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
              "layer2.0.downsample.1.weight", "layer4.1.bn2.bias"):
        assert k in keys
    assert "layer1.0.conv3.weight" in ResNetEncoder(50).state_dict()
    assert ResNetEncoder(18, num_input_images=2).conv1.weight.shape == (64, 6, 7, 7)


def test_full_size_outputs_at_320x256():
    torch.manual_seed(0)
    nets = Networks(NetConfig()).eval()
    x, y = torch.rand(1, 3, 256, 320), torch.rand(1, 3, 256, 320)
    with torch.no_grad():
        disp = nets.depth(x).disp
        pose = nets.pose(x, y)
        af = nets.af(x, y).flow
        of = nets.of(x, y).flow
    for s in range(4):
        size = (256 >> s, 320 >> s)
        assert disp[s].shape == (1, 1, *size) and 0 < disp[s].min() and disp[s].max() < 1
        assert af[s].shape == (1, 3, *size) and af[s].abs().max() <= 1
        assert of[s].shape == (1, 2, *size)
    assert pose.axis_angle.shape == (1, 3) and pose.translation.shape == (1, 3)


@pytest.mark.parametrize("hw", [(64, 64), (64, 96)])
def test_small_outputs_shapes_and_ranges(hw):
    torch.manual_seed(0)
    nets = Networks(SMALL).eval()
    h, w = hw
    x, y = torch.rand(2, 3, h, w), torch.rand(2, 3, h, w)
    with torch.no_grad():
        disp = nets.depth(x).disp
        pose = nets.pose(x, y)
        af = nets.af(x, y).flow
        of = nets.of(x, y).flow
        aff = nets.affine(x, y)
    assert [tuple(d.shape) for d in disp] == [(2, 1, h >> s, w >> s) for s in range(4)]
    assert all(((d > 0) & (d < 1)).all() for d in disp)
    assert [tuple(f.shape) for f in af] == [(2, 3, h >> s, w >> s) for s in range(4)]
    assert all(f.abs().max() <= 1 for f in af)
    assert [tuple(f.shape) for f in of] == [(2, 2, h >> s, w >> s) for s in range(4)]
    # OF heads start at N(0, 1e-5) weights and zero bias: the initial flow is almost zero
    assert max(f.abs().max().item() for f in of) < 1e-2
    assert pose.axis_angle.shape == (2, 3) and pose.translation.shape == (2, 3)
    # affine head starts at identity brightness
    assert torch.allclose(aff.a, torch.ones(2, 1, 1, 1)) and torch.allclose(aff.b, torch.zeros(2, 1, 1, 1))
    assert torch.allclose(aff.apply(x), x)


def test_encoder_channels_and_width():
    assert ResNetEncoder(18).num_ch_enc == [64, 64, 128, 256, 512]
    assert ResNetEncoder(50).num_ch_enc == [64, 256, 512, 1024, 2048]
    assert ResNetEncoder(50, width=0.25).num_ch_enc == [16, 64, 128, 256, 512]
    feats = ResNetEncoder(50, width=0.25)(torch.rand(1, 3, 64, 64))
    assert [tuple(f.shape) for f in feats] == [(1, c, 64 >> (i + 1), 64 >> (i + 1))
                                               for i, c in enumerate([16, 64, 128, 256, 512])]


def test_pose_decoder_scale_and_frame_zero():
    torch.manual_seed(0)
    dec = PoseDecoder(8, width=0.125, scale=0.001)
    feat = torch.rand(3, 8, 2, 3)
    # independent computation of the reference head: mean over space, x scale, (B, 2, 6), frame 0
    x = torch.relu(dec.squeeze(feat))
    x = torch.relu(dec.conv1(x))
    x = torch.relu(dec.conv2(x))
    expected = (0.001 * dec.head(x).mean(3).mean(2)).view(3, 2, 1, 6)[:, 0, 0]
    assert torch.allclose(dec(feat), expected, atol=1e-9)
    dec.scale = 0.01
    assert torch.allclose(dec(feat), 10 * expected, atol=1e-8)


def test_pose_decoder_rotation_scale_scales_the_axis_angle_alone():
    torch.manual_seed(0)
    dec = PoseDecoder(8, width=0.125, scale=0.01, rotation_scale=0.25)
    feat = torch.rand(3, 8, 2, 3)
    x = torch.relu(dec.conv2(torch.relu(dec.conv1(torch.relu(dec.squeeze(feat))))))
    raw = dec.head(x).mean(3).mean(2).view(3, 2, 1, 6)[:, 0, 0]  # the head before any scale
    out = dec(feat)
    assert torch.allclose(out[:, :3], 0.25 * raw[:, :3], atol=1e-9)
    assert torch.allclose(out[:, 3:], 0.01 * raw[:, 3:], atol=1e-9)
    nets = Networks(NetConfig(width=0.125, use_af=False, use_of=False, pose_scale=0.01, pose_rotation_scale=0.25))
    assert nets.pose.decoder.rotation_scale == 0.25 and nets.pose.decoder.scale == 0.01


def test_no_state_between_calls():
    torch.manual_seed(0)
    nets = Networks(SMALL).eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        a = nets.depth(x).disp[0]
        nets.depth(torch.rand(3, 3, 64, 96))
        b = nets.depth(x).disp[0]
    assert torch.equal(a, b)


def test_bad_input_shapes():
    nets = Networks(SMALL)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        nets.depth(torch.rand(1, 4, 64, 64))
    with pytest.raises(ValueError, match="equal shape"):
        nets.pose(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 96))
    with pytest.raises(ValueError):
        ResNetEncoder(19)


def test_networks_optional_members():
    nets = Networks(NetConfig(width=0.25, use_af=False, use_of=False))
    assert nets.af is None and nets.of is None and nets.affine is None
    assert list(nets.present()) == ["depth", "pose"]
    assert isinstance(Networks(SMALL).of.decoder, PyramidDecoder)


@pytest.mark.parametrize("fmt", [torch.contiguous_format, torch.channels_last])
def test_reflect_pad_cat_is_pad_of_cat(fmt):
    """The decoder's fused padding (the copy path, used without autograd) equals torch's
    reflection pad of the concatenation and keeps the input's memory format; with autograd the
    values and gradients are torch's own."""
    import torch.nn.functional as F

    from nets.decoders import reflect_pad_cat

    g = torch.Generator().manual_seed(0)
    a = torch.rand(2, 3, 5, 7, generator=g).contiguous(memory_format=fmt).requires_grad_()
    b = torch.rand(2, 4, 5, 7, generator=g).contiguous(memory_format=fmt).requires_grad_()
    ref = F.pad(torch.cat([a, b], 1), (1, 1, 1, 1), mode="reflect")
    with torch.no_grad():
        fused = reflect_pad_cat([a, b])
    assert torch.equal(fused, ref) and fused.is_contiguous(memory_format=fmt)
    assert fused[0, 0, 0, 0] == a[0, 0, 1, 1]  # a hand-checked corner: (0, 0) mirrors (1, 1)
    out = reflect_pad_cat([a, b])
    w = torch.rand(ref.shape, generator=g)
    for x, y in zip(torch.autograd.grad((ref * w).sum(), [a, b]), torch.autograd.grad((out * w).sum(), [a, b])):
        torch.testing.assert_close(x, y)
