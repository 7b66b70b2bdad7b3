"""Reference weights folders, the project checkpoint format and safe loading.

The reference layout is written by a hand-written mapping here (not recon.checkpoints), and
the reference forward passes are re-implemented functionally from the reference key names
(Monodepth2 / AF-SfMLearner semantics), so the adapter and the networks are checked against an
independent computation.
"""

from __future__ import annotations

import pathlib
import urllib.error

import pytest
import torch
import torch.nn.functional as F

from nets import NetConfig, Networks
from recon.checkpoints import (imagenet_state_for_encoder, init_from_imagenet, load_networks, safe_load,
                               save_checkpoint)
from recon.cli import main
from recon.errors import ReconError

REF_FILES = {"depth": ("encoder.pth", "depth.pth"), "pose": ("pose_encoder.pth", "pose.pth"),
             "af": ("transform_encoder.pth", "transform.pth"), "of": ("position_encoder.pth", "position.pth")}


def random_networks(cfg: NetConfig, seed: int = 0) -> Networks:
    """Networks with random weights and random BatchNorm statistics, in eval mode."""
    torch.manual_seed(seed)
    nets = Networks(cfg)
    with torch.no_grad():
        for m in nets.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.normal_(1, 0.1)
                m.bias.normal_(0, 0.1)
        if nets.of is not None:
            for head in nets.of.decoder.heads:  # make the flows non-trivial
                head.weight.normal_(0, 0.2)
                head.bias.copy_(torch.tensor([2.5, -1.5]))  # distinct du, dv: a channel swap would show
    return nets.eval()


def reference_files(nets: Networks, height: int = 64, width: int = 64) -> dict[str, dict]:
    """Hand-written reference layout of ``nets`` (Monodepth2/AF-SfMLearner key names)."""
    files: dict[str, dict] = {}
    for name, (enc_file, dec_file) in REF_FILES.items():
        net = getattr(nets, name)
        if net is None:
            continue
        enc = {"encoder." + k: v.clone() for k, v in net.encoder.state_dict().items()}
        enc["encoder.fc.weight"] = torch.randn(1000, net.encoder.num_ch_enc[-1])  # present but unused
        enc["encoder.fc.bias"] = torch.zeros(1000)
        dec: dict[str, torch.Tensor] = {}
        if name == "pose":
            d = net.decoder
            for i, layer in enumerate([d.squeeze, d.conv1, d.conv2, d.head]):
                dec[f"net.{i}.weight"], dec[f"net.{i}.bias"] = layer.weight.clone(), layer.bias.clone()
        else:
            d = net.decoder
            blocks = []
            for level in (4, 3, 2, 1, 0):  # (upconv i,0), (upconv i,1) for i = 4..0
                blocks += [d.upconv[level].conv, d.iconv[level].conv]
            for k, conv in enumerate(blocks):
                dec[f"decoder.{k}.conv.conv.weight"] = conv.weight.clone()
                dec[f"decoder.{k}.conv.conv.bias"] = conv.bias.clone()
            for s in range(4):
                w, b = d.heads[s].weight.clone(), d.heads[s].bias.clone()
                if name == "of":  # reference OFNet: plain conv heads, channels (dv, du)
                    dec[f"decoder.{10 + s}.weight"], dec[f"decoder.{10 + s}.bias"] = w[[1, 0]], b[[1, 0]]
                else:
                    dec[f"decoder.{10 + s}.conv.weight"], dec[f"decoder.{10 + s}.conv.bias"] = w, b
        files[enc_file], files[dec_file] = enc, dec
    files["encoder.pth"].update(height=height, width=width, use_stereo=False)
    return files


def write_folder(files: dict[str, dict], folder: pathlib.Path) -> pathlib.Path:
    folder.mkdir(parents=True, exist_ok=True)
    for fname, state in files.items():
        torch.save(state, folder / fname)
    return folder


# ----------------------------------------------------------------- functional reference forward
def ref_resnet18(sd: dict, x: torch.Tensor) -> list[torch.Tensor]:
    def bn(t, n):
        p = "encoder." + n
        return F.batch_norm(t, sd[p + ".running_mean"], sd[p + ".running_var"], sd[p + ".weight"], sd[p + ".bias"],
                            False, 0.0, 1e-5)

    x = F.relu(bn(F.conv2d(x, sd["encoder.conv1.weight"], stride=2, padding=3), "bn1"))
    feats = [x]
    x = F.max_pool2d(x, 3, 2, 1)
    for li in range(1, 5):
        for bi in range(2):
            n = f"layer{li}.{bi}."
            stride = 2 if li > 1 and bi == 0 else 1
            out = F.relu(bn(F.conv2d(x, sd["encoder." + n + "conv1.weight"], stride=stride, padding=1), n + "bn1"))
            out = bn(F.conv2d(out, sd["encoder." + n + "conv2.weight"], padding=1), n + "bn2")
            if "encoder." + n + "downsample.0.weight" in sd:
                x = bn(F.conv2d(x, sd["encoder." + n + "downsample.0.weight"], stride=stride), n + "downsample.1")
            x = F.relu(out + x)
        feats.append(x)
    return feats


def ref_decoder(sd: dict, feats: list[torch.Tensor], kind: str) -> dict[int, torch.Tensor]:
    def conv_refl(t, prefix):
        return F.conv2d(F.pad(t, (1, 1, 1, 1), mode="reflect"), sd[prefix + "weight"], sd[prefix + "bias"])

    x, outs = feats[-1], {}
    for i in range(4, -1, -1):
        x = F.elu(conv_refl(x, f"decoder.{2 * (4 - i)}.conv.conv."))
        x = [F.interpolate(x, scale_factor=2, mode="nearest")] + ([feats[i - 1]] if i > 0 else [])
        x = F.elu(conv_refl(torch.cat(x, 1), f"decoder.{2 * (4 - i) + 1}.conv.conv."))
        if i < 4:
            if kind == "position":
                outs[i] = F.conv2d(x, sd[f"decoder.{10 + i}.weight"], sd[f"decoder.{10 + i}.bias"], padding=1)
            else:
                y = conv_refl(x, f"decoder.{10 + i}.conv.")
                outs[i] = torch.sigmoid(y) if kind == "depth" else torch.tanh(y)
    return outs


def ref_pose(sd: dict, feat: torch.Tensor, scale: float = 0.001):
    x = F.relu(F.conv2d(feat, sd["net.0.weight"], sd["net.0.bias"]))
    x = F.relu(F.conv2d(x, sd["net.1.weight"], sd["net.1.bias"], padding=1))
    x = F.relu(F.conv2d(x, sd["net.2.weight"], sd["net.2.bias"], padding=1))
    x = F.conv2d(x, sd["net.3.weight"], sd["net.3.bias"])
    out = scale * x.mean(3).mean(2).view(-1, 2, 1, 6)
    return out[:, 0, 0, :3], out[:, 0, 0, 3:]


def ref_spatial_transformer(src: torch.Tensor, flow_rc: torch.Tensor) -> torch.Tensor:
    """The reference's warper: flow channels (row, col) on an 'ij' grid, align_corners=True."""
    H, W = flow_rc.shape[-2:]
    grid = torch.stack(torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")).float()[None]
    locs = grid + flow_rc
    locs = torch.stack([2 * (locs[:, 0] / (H - 1) - 0.5), 2 * (locs[:, 1] / (W - 1) - 0.5)], 1)
    locs = locs.permute(0, 2, 3, 1)[..., [1, 0]]
    return F.grid_sample(src, locs, mode="bilinear", padding_mode="border", align_corners=True)


# ----------------------------------------------------------------- tests
CFG = NetConfig(width=0.25)


@pytest.fixture(scope="module")
def ref_folder(tmp_path_factory):
    nets = random_networks(CFG)
    files = reference_files(nets)
    return write_folder(files, tmp_path_factory.mktemp("ref") / "weights"), files, nets


def test_reference_folder_matches_functional_reference(ref_folder):
    folder, files, _ = ref_folder
    nets, info = load_networks(folder)
    assert info["source"] == "reference" and info["size"] == (64, 64)
    assert info["net_config"]["width"] == 0.25 and info["net_config"]["num_layers"] == 18
    torch.manual_seed(1)
    src, tgt = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    pair = torch.cat([src, tgt], 1)
    with torch.no_grad():
        disp = nets.depth(tgt).disp
        ref = ref_decoder(files["depth.pth"], ref_resnet18(files["encoder.pth"], tgt), "depth")
        for s in range(4):
            torch.testing.assert_close(disp[s], ref[s], atol=1e-5, rtol=1e-4)
        pose = nets.pose(src, tgt)
        aa, t = ref_pose(files["pose.pth"], ref_resnet18(files["pose_encoder.pth"], pair)[-1])
        torch.testing.assert_close(pose.axis_angle, aa, atol=1e-8, rtol=1e-4)
        torch.testing.assert_close(pose.translation, t, atol=1e-8, rtol=1e-4)
        af = nets.af(src, tgt).flow
        ref_af = ref_decoder(files["transform.pth"], ref_resnet18(files["transform_encoder.pth"], pair), "transform")
        for s in range(4):
            torch.testing.assert_close(af[s], ref_af[s], atol=1e-5, rtol=1e-4)
        of = nets.of(src, tgt).flow
        ref_of = ref_decoder(files["position.pth"], ref_resnet18(files["position_encoder.pth"], pair), "position")
        for s in range(4):  # project flow is (du, dv), the reference's (dv, du)
            torch.testing.assert_close(of[s], ref_of[s][:, [1, 0]], atol=1e-4, rtol=1e-4)
        # the registered source is the same image either way
        from recon.geometry import warp_by_flow

        assert ref_of[0].abs().mean() > 1.0  # non-trivial flow
        torch.testing.assert_close(warp_by_flow(src, of[0]), ref_spatial_transformer(src, ref_of[0]),
                                   atol=1e-4, rtol=1e-4)


def test_reference_roundtrip_equals_hand_mapped_networks(ref_folder):
    folder, _, original = ref_folder
    nets, _ = load_networks(folder)
    x, y = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        for a, b in zip(nets.depth(x).disp, original.depth(x).disp):
            assert torch.equal(a, b)
        assert torch.equal(nets.pose(x, y).translation, original.pose(x, y).translation)
        for a, b in zip(nets.of(x, y).flow, original.of(x, y).flow):
            assert torch.equal(a, b)


def test_monodepth2_folder_loads_without_af_of(tmp_path, ref_folder):
    _, files, original = ref_folder
    md2 = {k: v for k, v in files.items() if k in ("encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth")}
    nets, info = load_networks(write_folder(md2, tmp_path / "md2"), pose_scale=0.01)
    assert nets.af is None and nets.of is None and info["net_config"]["pose_scale"] == 0.01
    x, y = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(nets.pose(x, y).axis_angle, 10 * original.pose(x, y).axis_angle)


def test_partial_checkpoint_names_missing_tensor(tmp_path, ref_folder):
    _, files, _ = ref_folder
    broken = {k: dict(v) for k, v in files.items()}
    del broken["depth.pth"]["decoder.12.conv.weight"]
    with pytest.raises(ReconError, match=r"depth\.pth: missing decoder\.12\.conv\.weight; is this a Monodepth2"):
        load_networks(write_folder(broken, tmp_path / "partial"))
    only = {k: v for k, v in files.items() if k != "pose.pth"}
    with pytest.raises(ReconError, match=r"missing pose\.pth"):
        load_networks(write_folder(only, tmp_path / "nopose"))
    half = {k: v for k, v in files.items() if k != "position.pth"}
    with pytest.raises(ReconError, match=r"position_encoder\.pth but not position\.pth"):
        load_networks(write_folder(half, tmp_path / "half"))


def test_wrong_architecture_names_mismatched_shapes(tmp_path, ref_folder):
    _, files, _ = ref_folder
    r50 = Networks(NetConfig(num_layers=50, width=0.25, use_af=False, use_of=False))
    mixed = {k: dict(v) for k, v in files.items()}
    mixed["encoder.pth"] = {**{"encoder." + k: v for k, v in r50.depth.encoder.state_dict().items()},
                            "height": 64, "width": 64, "use_stereo": False}
    folder = write_folder(mixed, tmp_path / "mixed")
    # detected as ResNet-50 from encoder.pth: the ResNet-18 decoder's input channels do not fit
    with pytest.raises(ReconError, match=r"depth\.pth: decoder\.0\.conv\.conv\.weight has shape \(64, 128, 3, 3\), "
                                         r"the network needs \(64, 512, 3, 3\)"):
        load_networks(folder)
    # insisting on ResNet-18: the encoder's tensors are named
    with pytest.raises(ReconError, match=r"encoder\.pth: encoder\.layer1\.0\.conv1\.weight has shape \(16, 16, 1, 1\), "
                                         r"the network needs \(16, 16, 3, 3\)"):
        load_networks(folder, num_layers=18)


def test_project_checkpoint_roundtrip(tmp_path):
    nets = random_networks(NetConfig(width=0.25, use_affine=True), seed=3)
    opt = torch.optim.Adam(nets.depth.parameters(), lr=1e-4)
    path = save_checkpoint(tmp_path / "run" / "model.ckpt", nets, {"lr": 1e-4}, step=7, optimizer=opt.state_dict())
    assert sorted(p.name for p in path.parent.iterdir()) == ["model.ckpt"]  # no temp file left
    raw = safe_load(path)
    assert raw["format"] == "recon-checkpoint" and raw["version"] == 1
    assert set(raw["networks"]) == {"depth", "pose", "af", "of", "affine"}
    loaded, info = load_networks(path)
    assert info["source"] == "project" and info["step"] == 7 and info["config"] == {"lr": 1e-4}
    assert "state" in info["optimizer"]
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(loaded.depth(x).disp[0], nets.depth(x).disp[0])
        assert torch.equal(loaded.affine(x, x).a, nets.affine(x, x).a)


def test_pose_rotation_scale_is_kept_by_checkpoints_and_absent_in_old_ones(tmp_path):
    nets = random_networks(NetConfig(width=0.25, use_af=False, use_of=False, pose_scale=0.01,
                                     pose_rotation_scale=0.1))
    path = save_checkpoint(tmp_path / "a.ckpt", nets, {})
    loaded, info = load_networks(path)
    assert info["net_config"]["pose_rotation_scale"] == 0.1 and loaded.pose.decoder.rotation_scale == 0.1
    x, y = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(loaded.pose(x, y).axis_angle, nets.pose(x, y).axis_angle)
    ckpt = safe_load(path)  # a checkpoint from before the field existed: the references' one scale
    del ckpt["net_config"]["pose_rotation_scale"]
    torch.save(ckpt, tmp_path / "old.ckpt")
    old, _ = load_networks(tmp_path / "old.ckpt")
    assert old.pose.decoder.rotation_scale is None


def test_project_checkpoint_mismatch_is_named(tmp_path):
    nets = random_networks(NetConfig(width=0.25, use_af=False, use_of=False))
    path = save_checkpoint(tmp_path / "a.ckpt", nets, {})
    ckpt = safe_load(path)
    ckpt["net_config"]["width"] = 0.5
    torch.save(ckpt, tmp_path / "b.ckpt")
    with pytest.raises(ReconError, match=r"\[depth\]: encoder\.conv1\.weight has shape \(16, 3, 7, 7\), the network "
                                         r"needs \(32, 3, 7, 7\)"):
        load_networks(tmp_path / "b.ckpt")
    del ckpt["networks"]["pose"]
    ckpt["net_config"]["width"] = 0.25
    torch.save(ckpt, tmp_path / "c.ckpt")
    with pytest.raises(ReconError, match="no weights for it"):
        load_networks(tmp_path / "c.ckpt")


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


def test_malicious_pickle_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pth"
    torch.save({"format": "recon-checkpoint", "payload": _Evil(str(marker))}, evil)
    img = tmp_path / "x.png"
    import cv2
    import numpy as np

    cv2.imwrite(str(img), np.zeros((64, 64, 3), np.uint8))
    rc = main(["predict", "--weights", str(evil), "--input", str(img), "--out", str(tmp_path / "o"), "--no-progress"])
    assert rc == 2
    assert not marker.exists()
    with pytest.raises(ReconError, match="refused to load"):
        safe_load(evil)
    assert not marker.exists()
    # the file really is malicious: an unsafe load runs the payload
    torch.load(evil, weights_only=False)
    assert marker.exists()


def test_safe_load_errors(tmp_path):
    with pytest.raises(ReconError, match="not found"):
        safe_load(tmp_path / "none.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint at all")
    with pytest.raises(ReconError, match="not a readable PyTorch checkpoint"):
        safe_load(tmp_path / "junk.pth")
    torch.save({"encoder.conv1.weight": torch.zeros(1)}, tmp_path / "encoder.pth")
    with pytest.raises(ReconError, match="single reference state dict; pass the folder"):
        load_networks(tmp_path / "encoder.pth")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReconError, match="no encoder.pth"):
        load_networks(tmp_path / "empty")


def test_imagenet_init_repeats_conv1(tmp_path):
    from nets import ResNetEncoder

    torch.manual_seed(0)
    tv = {**ResNetEncoder(18).state_dict(), "fc.weight": torch.randn(1000, 512), "fc.bias": torch.randn(1000)}
    for k in [k for k in tv if k.endswith("num_batches_tracked")]:
        del tv[k]  # some published files lack the counters
    state = imagenet_state_for_encoder(tv, 2)
    assert "fc.weight" not in state
    w = tv["conv1.weight"]
    torch.testing.assert_close(state["conv1.weight"], torch.cat([w, w], 1) / 2)
    torch.save(tv, tmp_path / "resnet18.pth")
    nets = Networks(NetConfig(use_af=False, use_of=False))
    init_from_imagenet(nets, tmp_path / "resnet18.pth")
    assert torch.equal(nets.depth.encoder.layer3[0].conv1.weight, tv["layer3.0.conv1.weight"])
    torch.testing.assert_close(nets.pose.encoder.conv1.weight[:, 3:], w / 2)
    with pytest.raises(ReconError, match="width 0.25: ImageNet weights exist only for width 1.0"):
        init_from_imagenet(Networks(NetConfig(width=0.25)), tmp_path / "resnet18.pth")


def test_imagenet_offline_error(monkeypatch):
    def offline(*args, **kwargs):
        raise urllib.error.URLError("no network")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)
    with pytest.raises(ReconError, match=r"resnet18-f37072fd\.pth: could not download .* pass it with --imagenet PATH"):
        init_from_imagenet(Networks(NetConfig(use_af=False, use_of=False)))
