"""The training extension points (``pipelines.sources``): a registered motion source replaces
PoseNet in the objective, unknown names and contradicting stages are refused by name."""

from __future__ import annotations

import pytest
import torch

from pipelines import sources
from pipelines.train_config import load_train_config
from recon.errors import ReconError


@pytest.fixture
def still():
    """A motion source that says the camera did not move, counting its calls."""
    calls = []

    def motion(batch, o, depth0):
        calls.append(o)
        return torch.eye(4).expand(len(batch), 4, 4).clone()

    sources.register_motion("still", sources.MotionSource(motion))
    yield calls
    sources.MOTION_SOURCES.pop("still", None)


def test_unknown_sources_are_refused_with_the_choices():
    with pytest.raises(ReconError, match=r"method.motion 'nope': choose posenet"):
        load_train_config(None, ["method.motion=nope"])
    with pytest.raises(ReconError, match=r"method.appearance 'nope': choose afnet"):
        load_train_config(None, ["method.appearance=nope"])


def test_a_stage_may_not_train_what_a_source_replaces(still):
    with pytest.raises(ReconError, match="drop 'pose'"):
        load_train_config(None, ["method.motion=still"])  # the default stage 2 trains pose
    cfg = load_train_config(None, ["method.motion=still", "stages.1.train=[depth,af]"])
    assert cfg.method.motion == "still"


def test_a_plugin_module_that_is_missing_is_named():
    with pytest.raises(ReconError, match="cannot import 'no_such_plugin_module'"):
        load_train_config(None, ["plugins=[no_such_plugin_module]"])


def test_the_registered_motion_replaces_posenet(still):
    from nets import NetConfig, Networks
    from pipelines.objective import TrainModel
    from pipelines.train_config import MethodConfig
    from recon.geometry import intrinsics_pyramid
    from recon.losses import LossWeights
    from recon.training.batch import Batch

    torch.manual_seed(0)
    nets = Networks(NetConfig(num_layers=18, width=0.125, use_af=False, use_of=False))
    called = []
    nets.pose.register_forward_hook(lambda *a: called.append(1))
    method = MethodConfig(use_af=False, use_cm=False, use_visibility=False, use_rs=False, use_ax=False,
                          motion="still")
    model = TrainModel(nets, method, LossWeights())
    B, H, W = 2, 64, 64
    img = {o: torch.rand(B, 3, H, W) for o in (0, -1, 1)}
    K = torch.tensor([[0.82 * W, 0, W / 2], [0, 1.02 * H, H / 2], [0, 0, 1.0]])
    Ks = torch.stack(intrinsics_pyramid(K, 4))[None].expand(B, -1, -1, -1)
    batch = Batch(images=img, images_aug=img, K=Ks)
    out = model(batch, objective="full", trainable=("depth",))
    assert sorted(set(still)) == [-1, 1] and not called and torch.isfinite(out["losses"]["total"])
