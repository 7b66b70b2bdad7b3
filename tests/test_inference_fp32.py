"""Predictor's fp32 path runs the inference copy (BatchNorm folded, channels_last, scale-0 head
only): its outputs are the networks' own, as they are, up to float rounding."""

import torch

from nets import NetConfig, Networks
from recon.geometry import disp_to_depth, pose_vec_to_matrix
from recon.inference import Predictor


def test_fp32_predictor_gives_the_networks_outputs():
    torch.manual_seed(0)
    nets = Networks(NetConfig(width=0.25, use_af=False, use_of=False)).eval()
    with torch.no_grad():  # non-trivial BatchNorm statistics, so folding has work to do
        for m in nets.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.1, 0.1)
    x, y = torch.rand(3, 3, 64, 96), torch.rand(3, 3, 64, 96)
    p = Predictor(nets, "cpu", "fp32", batch_size=2)
    with torch.no_grad():
        disp = nets.depth(x).disp[0]
        pose = nets.pose(x, y)
    torch.testing.assert_close(p.disparity(x), disp, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(p.depth(x), disp_to_depth(disp)[1], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(p.relative_poses(x, y), pose_vec_to_matrix(pose.axis_angle.double(), pose.translation.double()),
                               rtol=1e-5, atol=1e-6)
    # the copy is not the networks themselves: training them later is not affected, and vice versa
    assert all(m.training is False for m in nets.modules()) and p._nets["depth"] is not nets.depth
