"""Inference engines (recon.engines, Predictor(engine=...), --engine): each installed engine's outputs
against PyTorch fp32 within its tolerance, the fallback to PyTorch (package missing, export failing),
the auto choice (never an engine beyond the tolerance; cached per CPU and weights) and the cache key.
Engine tests skip when the package is not installed (CI may not have it); no timing assertions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nets import NetConfig, Networks
from recon import engines as E
from recon.cli import main
from recon.inference import Predictor

W, H = 96, 64


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RECON_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    n = Networks(NetConfig(width=0.25, use_af=False, use_of=False)).eval()
    with torch.no_grad():
        n.depth.decoder.heads[0].bias.fill_(-4.0)  # disparity ~0.02: depth far from the range's ends
    return n


def _frames(n: int, seed: int) -> torch.Tensor:
    """Smooth frames (low-frequency colour patterns, as endoscopy is), (n, 3, H, W) in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(n, 3, H // 16, W // 16, generator=g)
    return torch.nn.functional.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False)


def _depth(disp: torch.Tensor) -> np.ndarray:
    """Depth from sigmoid disparity by the reference formula (min 0.1, max 150), float64."""
    d = disp.double().numpy()
    return 1 / (1 / 150 + (1 / 0.1 - 1 / 150) * d)


def _abs_rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.abs(a - b) / b))


# --------------------------------------------------------------------------- engines against fp32
TOLERANCE = {"onnxruntime": 1e-4, "openvino": 1e-4, "openvino-int8": 0.03}  # depth Abs Rel; int8 is explicit-only


@pytest.mark.parametrize("variant", ["onnxruntime", "openvino", "openvino-int8"])
def test_engine_matches_fp32_within_its_tolerance(nets, variant):
    for package in E.PACKAGES[variant]:
        pytest.importorskip(package)
    x, y = _frames(5, 1), _frames(5, 2)
    ref = Predictor(nets, "cpu", "fp32", batch_size=3)
    p = Predictor(nets, "cpu", "fp32", batch_size=3, engine=variant, calibration=_frames(8, 3))
    d, d32 = p.disparity(x), ref.disparity(x)  # batches of 3 and 2: the engine takes both sizes
    assert p.engine_decisions["depth"].variant == variant, p.notices
    assert d.shape == d32.shape == (5, 1, H, W) and d.dtype == torch.float32
    assert _abs_rel(_depth(d), _depth(d32)) < TOLERANCE[variant]
    T, T32 = p.relative_poses(x, y), ref.relative_poses(x, y)
    assert p.engine_decisions["pose"].variant == variant
    assert T.shape == (5, 4, 4) and T.dtype == torch.float64
    if variant != "openvino-int8":  # int8 pose vectors measured 3-21 % off: explicit-only, not checked tighter
        t, t32 = T[:, :3, 3].numpy(), T32[:, :3, 3].numpy()
        assert np.linalg.norm(t - t32) <= 1e-3 * np.linalg.norm(t32)
        np.testing.assert_allclose(T[:, :3, :3].numpy(), T32[:, :3, :3].numpy(), atol=1e-6)
    assert any(variant in n for n in p.notices)


# --------------------------------------------------------------------------- fallbacks
def test_missing_package_falls_back_to_pytorch_with_a_notice(nets, monkeypatch):
    real = E.missing_packages
    monkeypatch.setattr(E, "missing_packages", lambda v: ["openvino"] if v.startswith("openvino") else real(v))
    x = _frames(2, 1)
    p = Predictor(nets, "cpu", "fp32", engine="openvino")
    d = p.disparity(x)
    torch.testing.assert_close(d, Predictor(nets, "cpu", "fp32").disparity(x), rtol=0, atol=0)
    assert p.engine_decisions["depth"].variant == "torch"
    assert "openvino not installed" in p.engine_decisions["depth"].reason
    assert any("runs on torch" in n and "not installed" in n for n in p.notices)


@pytest.mark.parametrize("engine", ["onnxruntime", "auto"])
def test_failing_export_falls_back_to_pytorch(nets, monkeypatch, engine):
    def broken(*args, **kwargs):
        raise RuntimeError("exporter exploded")

    monkeypatch.setattr(E, "export_onnx", broken)
    monkeypatch.setattr(E, "missing_packages", lambda v: [])  # even with the package present
    x = _frames(2, 1)
    p = Predictor(nets, "cpu", "fp32", engine=engine)
    d = p.disparity(x)
    if engine == "auto":
        failures = {m.variant: m.failure for m in p.engine_decisions["depth"].measured}
        assert "exporter exploded" in failures["onnxruntime"] and "exporter exploded" in failures["openvino"]
    else:
        assert "exporter exploded" in p.notices[0] and "running PyTorch" in p.notices[0]
    assert p.engine_decisions["depth"].variant == "torch"
    torch.testing.assert_close(d, Predictor(nets, "cpu", "fp32").disparity(x), rtol=0, atol=0)


def test_auto_without_engines_is_pytorch_unmeasured(nets, monkeypatch, cache):
    monkeypatch.setattr(E, "missing_packages", lambda v: [] if v == "torch" else ["openvino"])
    monkeypatch.setattr(E, "measure", lambda *a, **k: pytest.fail("nothing to measure"))
    p = Predictor(nets, "cpu", "fp32", engine="auto")
    p.disparity(_frames(2, 1))
    assert p.engine_decisions["depth"].variant == "torch" and "no other engine installed" in p.notices[0]
    assert not cache.exists() or not list(cache.rglob("*"))  # nothing exported or cached


def test_torch_engine_decides_nothing(nets):
    p = Predictor(nets, "cpu", "fp32", engine="torch")
    p.disparity(_frames(1, 1))
    assert p.engine_decisions == {} and p.notices == []  # torch: nothing decided, nothing said


# --------------------------------------------------------------------------- auto: gate and cache
def _fake_engine(nets, factor: float):
    """A runner returning fp32 outputs times ``factor``, computed ahead (so it costs nothing per call)."""
    fp32 = Predictor(nets, "cpu", "fp32")
    table: dict = {}

    def build(self, variant, name, inputs):
        with torch.inference_mode():
            if name == "depth":
                out = (fp32._run("depth", *inputs) * factor,)
            else:
                out = tuple(o * factor for o in fp32._run("pose", *inputs))
        table[name] = out
        return lambda *x: table[name]

    return build


def test_auto_never_picks_an_engine_beyond_the_tolerance(nets, monkeypatch):
    # a free engine whose disparity is 2 % off: far faster than PyTorch, and never chosen
    monkeypatch.setattr(Predictor, "_build", _fake_engine(nets, 1.02))
    monkeypatch.setattr(E, "missing_packages", lambda v: [])
    p = Predictor(nets, "cpu", "fp32", engine="auto")
    p.disparity(_frames(2, 1))
    decision = p.engine_decisions["depth"]
    assert decision.variant == "torch" and decision.reason.startswith("measured")
    errors = {m.variant: m.error for m in decision.measured}
    assert errors["openvino"] > E.MAX_ABS_REL and errors["onnxruntime"] > E.MAX_ABS_REL


def test_auto_picks_a_faster_engine_within_the_tolerance_and_caches_it(nets, monkeypatch, cache):
    monkeypatch.setattr(Predictor, "_build", _fake_engine(nets, 1.0001))  # 0.01 %: within 0.5 %
    monkeypatch.setattr(E, "missing_packages", lambda v: [])
    p = Predictor(nets, "cpu", "fp32", engine="auto")
    p.disparity(_frames(2, 1))
    first = p.engine_decisions["depth"]
    assert first.variant in E.AUTO_VARIANTS and first.reason.startswith("measured")
    assert "openvino-int8" not in {m.variant for m in first.measured}  # int8 is never an auto candidate
    assert len(list(cache.glob("engines/choice-*.json"))) == 1

    def no_measuring(*a, **k):
        raise AssertionError("measured again despite a cached choice")

    monkeypatch.setattr(E, "measure", no_measuring)
    again = Predictor(nets, "cpu", "fp32", engine="auto")
    again.disparity(_frames(2, 5))
    assert again.engine_decisions["depth"].variant == first.variant
    assert again.engine_decisions["depth"].reason == "cached choice"
    # other weights: not the cached choice (measured anew)
    other = Networks(NetConfig(width=0.25, use_af=False, use_of=False)).eval()
    with pytest.raises(AssertionError, match="measured again"):
        Predictor(other, "cpu", "fp32", engine="auto").disparity(_frames(2, 1))


def test_pick_rule():
    M = E.Measured
    results = {"torch": M("torch", 1.0, 0.0), "onnxruntime": M("onnxruntime", 0.5, 0.006),
               "openvino": M("openvino", 0.7, 0.004), "openvino-int8": M("openvino-int8", failure="x")}
    assert E.pick(results) == "openvino"  # the fastest within 0.5 %; onnxruntime is faster but 0.6 % off
    assert E.pick({**results, "openvino": M("openvino", 1.0, 0.0)}) == "torch"  # a tie: PyTorch
    assert E.pick({"torch": M("torch", 1.0, 0.0)}) == "torch"
    assert E.pick(results, tolerance=0.01) == "onnxruntime"


def test_output_error_against_hand_computed_values():
    ref = torch.tensor([0.01, 0.02]).view(2, 1, 1, 1)
    out = torch.tensor([0.011, 0.02]).view(2, 1, 1, 1)
    d_ref = 1 / (1 / 150 + (1 / 0.1 - 1 / 150) * np.array([0.01, 0.02]))
    d_out = 1 / (1 / 150 + (1 / 0.1 - 1 / 150) * np.array([0.011, 0.02]))
    assert E.output_error("depth", (out,), (ref,)) == pytest.approx(np.mean(np.abs(d_out - d_ref) / d_ref), rel=1e-5)
    a, t = torch.tensor([[3.0, 0, 0]]), torch.tensor([[0, 4.0, 0]])  # |ref| = 5
    assert E.output_error("pose", (a + torch.tensor([[0, 0, 0.5]]), t), (a, t)) == pytest.approx(0.1)


# --------------------------------------------------------------------------- cache keys
def test_cache_key_changes_with_what_the_choice_depends_on(nets):
    digest = E.network_digest(nets.depth)
    base = dict(cpu="CPU A | avx2", digest=digest, name="depth", shape=(8, 3, 128, 160), threads=2, torch_precision="fp32")
    key = E.choice_key(**base)
    assert key == E.choice_key(**base) and len(key) == 64
    for change in (dict(cpu="CPU B | avx2 avx512_bf16"), dict(digest="0" * 64), dict(name="pose"),
                   dict(shape=(1, 3, 128, 160)), dict(threads=1), dict(torch_precision="bf16")):
        assert E.choice_key(**{**base, **change}) != key, change


def test_network_digest_is_the_weights_content():
    torch.manual_seed(1)
    a = Networks(NetConfig(width=0.25, use_af=False, use_of=False))
    b = Networks(NetConfig(width=0.25, use_af=False, use_of=False))
    b.load_state_dict(a.state_dict())
    assert E.network_digest(a.depth) == E.network_digest(b.depth)  # same values, another object
    assert E.network_digest(a.depth) != E.network_digest(a.pose)
    with torch.no_grad():
        b.depth.decoder.heads[0].bias[0] += 1e-6
    assert E.network_digest(a.depth) != E.network_digest(b.depth)
    stem = E.model_stem(E.network_digest(a.depth), "depth", (160, 128))
    assert stem.startswith("depth-160x128-") and E.network_digest(a.depth)[:16] in stem


def test_exports_are_cached_by_the_weights(nets, cache):
    for package in E.PACKAGES["onnxruntime"]:
        pytest.importorskip(package)
    x = _frames(2, 1)
    Predictor(nets, "cpu", "fp32", engine="onnxruntime").disparity(x)
    files = sorted(p.name for p in (cache / "engines").glob("*.onnx"))
    assert files == [E.model_stem(E.network_digest(nets.depth), "depth", (W, H)) + ".onnx"]
    mtime = (cache / "engines" / files[0]).stat().st_mtime_ns
    Predictor(nets, "cpu", "fp32", engine="onnxruntime").disparity(x)  # reused, not exported again
    assert (cache / "engines" / files[0]).stat().st_mtime_ns == mtime


# --------------------------------------------------------------------------- the commands
@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("data")
    generate(SynthConfig(frames=6, width=W, height=H, seed=3), root / "synthetic" / "tiny", progress=False)
    return root


def _checkpoint(path: Path) -> Path:
    from recon.checkpoints import save_checkpoint

    torch.manual_seed(0)
    return save_checkpoint(path, Networks(NetConfig(width=0.25, use_af=False, use_of=False)),
                           {"data": {"width": W, "height": H}})


def test_run_records_and_says_the_engine(data_root, tmp_path, capsys, monkeypatch):
    real = E.missing_packages
    monkeypatch.setattr(E, "missing_packages", lambda v: ["onnxruntime"] if v == "onnxruntime" else real(v))
    out = tmp_path / "run"
    code = main(["run", "--sequence", "synthetic/tiny", "--data-root", str(data_root), "--out", str(out),
                 "--weights", str(_checkpoint(tmp_path / "w.ckpt")), "--no-progress", "--precision", "fp32",
                 "--engine", "onnxruntime", "--no-recording", "--tracking", "none", "--no-eval"])
    assert code == 0
    err = capsys.readouterr().err
    assert "NOTICE: engine onnxruntime: DepthNet at 96x64 runs on torch (onnxruntime not installed" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["engine"]["requested"] == "onnxruntime" and s["settings"]["engine"] == "onnxruntime"
    assert s["engine"]["depth"]["variant"] == "torch" and s["engine"]["pose"]["variant"] == "torch"
    assert any("not installed" in n for n in s["notices"])


def test_predict_engine_flag(data_root, tmp_path, capsys):
    for package in E.PACKAGES["openvino"]:
        pytest.importorskip(package)
    out = tmp_path / "pred"
    ckpt = _checkpoint(tmp_path / "w.ckpt")
    code = main(["predict", "--weights", str(ckpt), "--input", "synthetic/tiny", "--data-root", str(data_root),
                 "--out", str(out), "--precision", "fp32", "--engine", "openvino", "--no-progress"])
    assert code == 0
    s = json.loads((out / "predict.json").read_text())
    assert s["engine"]["requested"] == "openvino" and s["engine"]["depth"]["variant"] == "openvino"
    ref = tmp_path / "ref"
    assert main(["predict", "--weights", str(ckpt), "--input", "synthetic/tiny", "--data-root", str(data_root),
                 "--out", str(ref), "--precision", "fp32", "--no-progress"]) == 0
    assert _abs_rel(np.load(out / "depth.npy"), np.load(ref / "depth.npy")) < 1e-4
    assert "NOTICE: engine openvino: DepthNet at 96x64 runs on openvino" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["run", "predict"])
def test_bad_engine_exits_2(command, capsys):
    try:
        code = main([command, "--engine", "tensorrt"])
    except SystemExit as exc:
        code = exc.code
    assert code == 2 and "tensorrt" in capsys.readouterr().err


def test_the_cli_choices_are_the_predictors():
    import typing

    from pipelines.engine_option import ENGINE_NAMES
    from recon.inference import Engine

    assert set(ENGINE_NAMES) == set(typing.get_args(Engine)) and ENGINE_NAMES[0] == "torch"


def test_bad_engine_in_python_is_a_recon_error(nets):
    from recon.errors import ReconError

    with pytest.raises(ReconError, match="--engine tensorrt: unknown"):
        Predictor(nets, "cpu", "fp32", engine="tensorrt")
