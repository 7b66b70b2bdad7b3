"""Full disks (#28 item 2): a write the system refuses ends every command with one line naming the
file and what it was, exit status 2, nothing half-published, and a training run resumable from its
last good checkpoint.

The failure is injected where the kernel reports it: ``open`` is patched so that the file chosen
gets a handle whose ``write`` raises ``OSError(ENOSPC)`` (what ``write(2)`` says on a full disk),
and every write site a command has is found by first recording which files it opens for writing.
Tiny inputs throughout (64x48 frames, a handful of frames, a width-0.25 network).
"""

from __future__ import annotations

import builtins
import errno
import hashlib
import io
import os
import re
from pathlib import Path

import pytest
import torch

from data_fixtures import tiny_train_overrides, tiny_train_sequence
from recon.cli import main
from recon.io import DISK_ERRORS, WriteError, is_atomic_temp, replace_together, write_failure, writing
from recon.lock import MARKER

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
W, H, N = 64, 48, 5
MESSAGE = re.compile(r"^(recon \w+): error: no space left on device while writing (\S+) \((.+?)\); (.+)$")


# --------------------------------------------------------------------------- injecting the failure
class _RefusingFile:
    """An open file whose writes fail as on a full disk (the rest is the real file)."""

    def __init__(self, f, err: int):
        self._f, self._err = f, err

    def write(self, data):
        raise OSError(self._err, os.strerror(self._err))

    def writelines(self, lines):
        raise OSError(self._err, os.strerror(self._err))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def final_name(path: Path) -> str:
    """``mesh.ply`` for ``mesh.ply`` and for its atomic temporary ``.mesh.ply.ab12cd34.ply``."""
    name = Path(path).name
    if is_atomic_temp(name):
        return re.fullmatch(r"\.(.+)\.[A-Za-z0-9_]{8}(\.[^.]*)?", name).group(1)
    return name


def _writing_mode(file, mode: str) -> bool:
    return not isinstance(file, int) and any(c in mode for c in "wax+")


def record_writes(monkeypatch, root: Path) -> list[Path]:
    """Every file under ``root`` opened for writing, in order (Python's open: every writer of recon)."""
    real, seen = io.open, []

    def fake(file, mode="r", *a, **k):
        if _writing_mode(file, mode) and Path(os.path.abspath(file)).is_relative_to(root) and not os.path.isdir(file):
            seen.append(Path(os.path.abspath(file)))  # (an O_TMPFILE probe opens its folder)
        return real(file, mode, *a, **k)

    monkeypatch.setattr(builtins, "open", fake)
    monkeypatch.setattr(io, "open", fake)
    return seen


def refuse_writes(monkeypatch, name: str, nth: int = 1, err: int = errno.ENOSPC) -> dict:
    """The ``nth`` opening for writing of a file whose final name is ``name`` (or whose path ends
    with it) gets a handle that refuses every write with ``err``. Returns {"hits": openings}."""
    real, state = io.open, {"hits": 0}

    def fake(file, mode="r", *a, **k):
        f = real(file, mode, *a, **k)
        if _writing_mode(file, mode):
            p = Path(file)
            if name in (final_name(p), f"{p.parent.name}/{final_name(p)}") or p.as_posix().endswith("/" + name):
                state["hits"] += 1
                if state["hits"] == nth:
                    return _RefusingFile(f, err)
        return f

    monkeypatch.setattr(builtins, "open", fake)
    monkeypatch.setattr(io, "open", fake)
    return state


def snapshot(folder: Path) -> dict[str, str]:
    """Relative path -> SHA-256 of every file under ``folder`` (hidden ones too)."""
    if not folder.exists():
        return {}
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error_line(err: str, command: str, out: Path, name: str) -> re.Match:
    """The CLI's stderr is one error line naming a path under ``out`` that ends with ``name`` (the
    command's notices, if any, are lines of their own)."""
    lines = [line for line in err.splitlines() if line.strip() and not re.match(r"(recon \w+: )?NOTICE: ", line)]
    assert len(lines) == 1, err
    m = MESSAGE.match(lines[0])
    assert m is not None, lines[0]
    assert m.group(1) == command
    assert m.group(2).startswith(out.as_posix()) and m.group(2).endswith(name), m.group(2)
    return m


# --------------------------------------------------------------------------- the one formula
def test_refused_writes_read_as_one_line_per_errno(tmp_path):
    path = tmp_path / "out" / "mesh.ply"
    expected = {
        errno.ENOSPC: "no space left on device while writing {p} (the mesh); free space or choose another --out",
        errno.EDQUOT: "disk quota exceeded while writing {p} (the mesh); free space within the quota or choose another --out",
        errno.EROFS: "read-only file system while writing {p} (the mesh); make it writable or choose another --out",
        errno.EACCES: "permission denied while writing {p} (the mesh); check the folder's permissions or choose another --out",
        errno.EIO: "input/output error while writing {p} (the mesh); check the disk or choose another --out",
    }
    for code, text in expected.items():
        with pytest.raises(WriteError) as info:
            with writing(path, "the mesh"):
                raise OSError(code, os.strerror(code))
        assert str(info.value) == text.format(p=path.as_posix())
        assert info.value.errno == code and info.value.exit_code == 2 and info.value.path == path
    assert write_failure(OSError(errno.ENOENT, "gone"), path, "the mesh") is None
    with pytest.raises(FileNotFoundError):  # not the user's disk: a bug keeps its own exception
        with writing(path, "the mesh"):
            raise FileNotFoundError(errno.ENOENT, "gone")
    assert set(expected) <= set(DISK_ERRORS)


def _tree(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def test_replace_together_is_all_or_none_at_every_rename(tmp_path, monkeypatch):
    old = {"a.txt": "old a", "d/1.png": "old 1", "d/2.png": "old 2", "stale.txt": "old stale", "keep.txt": "user's"}
    new = {"a.txt": "new a", "d/1.png": "new 1", "b.txt": "new b"}
    real = os.replace
    k = 0
    while True:
        k += 1
        out, stage = tmp_path / f"out{k}", tmp_path / f"out{k}" / ".stage"
        _tree(out, old)
        _tree(stage, new)
        calls = {"n": 0}

        def failing(src, dst, _k=k):
            calls["n"] += 1
            if calls["n"] == _k:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(src, dst)

        monkeypatch.setattr(os, "replace", failing)
        moves = [(stage / n, out / n) for n in ("d", "a.txt", "b.txt")]
        try:
            replace_together(moves, [out / "stale.txt"], backup_dir=stage / ".previous")
        except OSError:
            monkeypatch.setattr(os, "replace", real)
            # out exactly as before; the staged entries still in the stage; no backup folder left
            assert snapshot(out) == {**{k2: hashlib.sha256(v.encode()).hexdigest() for k2, v in old.items()},
                                     **{f".stage/{k2}": hashlib.sha256(v.encode()).hexdigest() for k2, v in new.items()}}
            continue
        monkeypatch.setattr(os, "replace", real)
        break  # k is past the last rename: this time it succeeded
    assert k == 7  # 6 renames (3 backups: d, a.txt, stale.txt; 3 moves), each failed once in turn above
    assert {p: (out / p).read_text() for p in ("a.txt", "b.txt", "d/1.png", "keep.txt")} == \
        {"a.txt": "new a", "b.txt": "new b", "d/1.png": "new 1", "keep.txt": "user's"}
    assert not (out / "stale.txt").exists() and not (out / "d" / "2.png").exists()  # the old folder went whole
    assert sorted(p.name for p in stage.iterdir()) == []  # the backups are gone


def test_checkpoint_write_error_keeps_its_errno_and_the_previous_file(tmp_path, monkeypatch):
    import recon.checkpoints as C
    from nets import NetConfig, Networks

    nets = Networks(NetConfig(width=0.25, use_af=False, use_of=False))
    path = C.save_checkpoint(tmp_path / "latest.ckpt", nets, {"step": 1})
    before = path.read_bytes()
    refuse_writes(monkeypatch, "latest.ckpt")
    with pytest.raises(OSError) as info:  # torch.save alone raises RuntimeError("unexpected pos ...")
        C.save_checkpoint(path, nets, {"step": 2})
    assert info.value.errno == errno.ENOSPC
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["latest.ckpt"]


# --------------------------------------------------------------------------- recon run
@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    folder = tmp_path_factory.mktemp("disk") / "seq"
    generate(SynthConfig(frames=N, width=W, height=H, seed=5), folder, progress=False)
    return folder


def _run_args(sequence: Path, out: Path, *extra: str) -> list[str]:
    return ["run", "--sequence", str(sequence), "--out", str(out), "--depth-source", "gt", "--pose-source", "gt",
            "--voxel-size", "1", "--no-progress", *extra]


def _run_targets(sequence: Path, root: Path, monkeypatch) -> list[str]:
    """The files `recon run` writes (final names; one depth PNG of the middle stands for all)."""
    seen = record_writes(monkeypatch, root)
    assert main(_run_args(sequence, root / "probe")) == 0
    monkeypatch.undo()
    names = list(dict.fromkeys(final_name(p) for p in seen if p.parent.name != "depth"))
    pngs = sorted(p.name for p in seen if p.parent.name == "depth")
    assert len(pngs) == N and {"mesh.ply", "points.ply", "depth.npz", "recording.rrd", "trajectory.txt",
                               "mask.png", "config.yaml", "summary.json"} <= set(names), names
    return [f"depth/{pngs[N // 2]}", *names]


def test_run_refused_at_every_write_site_leaves_the_earlier_output(sequence, tmp_path, monkeypatch, capsys):
    out = tmp_path / "clip"
    assert main(_run_args(sequence, out)) == 0
    before = snapshot(out)
    assert "mesh.ply" in before and not any(k.startswith(".") for k in before if k != ".recon-output")
    targets = _run_targets(sequence, tmp_path, monkeypatch)
    capsys.readouterr()
    for name in targets:
        hits = refuse_writes(monkeypatch, name)
        code = main(_run_args(sequence, out))
        monkeypatch.undo()
        err = capsys.readouterr().err
        assert hits["hits"] >= 1, name
        assert code == 2, (name, err)
        m = one_error_line(err, "recon run", out, name)
        assert m.group(4) == "free space or choose another --out"
        assert snapshot(out) == before, name  # no staging folder, no lock, no new or changed file


def test_run_refused_on_the_sink_thread_and_into_a_new_folder(sequence, tmp_path, monkeypatch, capsys):
    out = tmp_path / "new" / "clip"
    refuse_writes(monkeypatch, "000002.png")
    code = main(_run_args(sequence, out, "--sink-queue", "2"))  # the depth writer on its own thread
    monkeypatch.undo()
    assert code == 2
    m = one_error_line(capsys.readouterr().err, "recon run", out, "depth/000002.png")
    assert m.group(3) == "a depth map" and ".recon-partial-" in m.group(2)
    assert not out.exists()  # the run made the folder and removed it again


def test_run_publish_failing_midway_keeps_the_earlier_output(sequence, tmp_path, monkeypatch, capsys):
    out = tmp_path / "clip"
    assert main(_run_args(sequence, out, "--no-recording")) == 0
    before = snapshot(out)
    real, calls = os.replace, {"n": 0}

    def failing(src, dst):
        if Path(dst).parent == out:  # a rename into place
            calls["n"] += 1
            if calls["n"] == 4:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", failing)
    code = main(_run_args(sequence, out))  # this one would add recording.rrd
    monkeypatch.undo()
    assert code == 2 and calls["n"] >= 4
    m = one_error_line(capsys.readouterr().err, "recon run", out, out.name)
    assert m.group(3) == "moving the outputs into place"
    assert snapshot(out) == before


# --------------------------------------------------------------------------- recon predict
@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> Path:
    from nets import NetConfig, Networks
    from recon.checkpoints import save_checkpoint

    torch.manual_seed(0)
    nets = Networks(NetConfig(width=0.25, use_af=False, use_of=False))
    return save_checkpoint(tmp_path_factory.mktemp("w") / "tiny.ckpt", nets, {"data": {"width": 64, "height": 64}})


def _predict_args(sequence: Path, weights: Path, out: Path) -> list[str]:
    return ["predict", "--weights", str(weights), "--input", str(sequence), "--out", str(out), "--size", "64x64",
            "--precision", "fp32", "--device", "cpu", "--png", "--no-progress"]


def test_predict_refused_at_every_write_site_leaves_the_earlier_output(sequence, tiny_weights, tmp_path,
                                                                        monkeypatch, capsys):
    out = tmp_path / "pred"
    assert main(_predict_args(sequence, tiny_weights, out)) == 0
    before = snapshot(out)
    seen = record_writes(monkeypatch, tmp_path)
    assert main(_predict_args(sequence, tiny_weights, tmp_path / "probe")) == 0
    monkeypatch.undo()
    names = list(dict.fromkeys(final_name(p).replace(".probe.", ".pred.") for p in seen if p.parent.name != "png"))
    assert {"disp.npy", "depth.npy", "poses.npy", "mask.png", "predict.json"} <= set(names), names
    capsys.readouterr()
    for name in ["png/" + sorted(p.name for p in seen if p.parent.name == "png")[2], *names]:
        refuse_writes(monkeypatch, name)
        code = main(_predict_args(sequence, tiny_weights, out))
        monkeypatch.undo()
        err = capsys.readouterr().err
        assert code == 2, (name, err)
        one_error_line(err, "recon predict", tmp_path, name)  # the lock file sits beside --out
        assert snapshot(out) == before, name
        assert sorted(p.name for p in tmp_path.iterdir()) == ["pred", "probe"], name  # no lock left beside it


def test_predict_reserves_its_arrays_so_a_full_disk_is_an_error_not_sigbus(sequence, tiny_weights, tmp_path,
                                                                          monkeypatch, capsys):
    out = tmp_path / "pred"

    def no_space(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", no_space)  # a disk without room for the disparity memmap
    assert main(_predict_args(sequence, tiny_weights, out)) == 2
    m = one_error_line(capsys.readouterr().err, "recon predict", out, "disp.npy")
    assert m.group(3) == "the disparities"
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == []  # nor its lock beside it


# --------------------------------------------------------------------------- recon train
@pytest.fixture(scope="module")
def train_seq(tmp_path_factory) -> Path:
    return tiny_train_sequence(tmp_path_factory, frames=8, seed=4)


def _train_args(train_seq: Path, out: Path, steps: int = 3, *extra: str) -> list[str]:
    return ["train", "--config", str(CONFIGS / "stage1.yaml"), "--out", str(out), "--no-progress",
            *tiny_train_overrides(train_seq, f"stages.0.max_steps={steps}", "checkpoint.every_steps=1", *extra)]


def _states(path: Path) -> dict[str, torch.Tensor]:
    from pipelines.train import load_network_states

    return load_network_states(path)


def test_train_checkpoint_refused_resumes_from_the_last_good_one(train_seq, tmp_path, monkeypatch, capsys):
    assert main(_train_args(train_seq, tmp_path / "full")) == 0
    run = tmp_path / "cut"
    refuse_writes(monkeypatch, "latest.ckpt", nth=2)  # the checkpoint of step 2
    code = main(_train_args(train_seq, run))
    monkeypatch.undo()
    assert code == 2
    m = one_error_line(capsys.readouterr().err, "recon train", run, "latest.ckpt")
    assert m.group(3) == "the checkpoint of step 2"
    assert m.group(4) == f"free space and continue with --resume {run.as_posix()}: latest.ckpt (step 1) is intact"
    from recon.checkpoints import safe_load

    assert safe_load(run / "latest.ckpt")["train_state"]["global_step"] == 1
    assert [p.name for p in run.iterdir() if p.name.startswith(".")] == [MARKER]  # no temp file, no lock
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    full, cut = _states(tmp_path / "full" / "final.ckpt"), _states(run / "final.ckpt")
    assert full.keys() == cut.keys()
    for k in full:
        assert torch.allclose(full[k], cut[k], atol=1e-6), k


def test_train_refused_at_every_write_site(train_seq, tmp_path, monkeypatch, capsys):
    seen = record_writes(monkeypatch, tmp_path)
    assert main(_train_args(train_seq, tmp_path / "probe", 2, "log.samples_every_steps=1")) == 0
    monkeypatch.undo()
    names = list(dict.fromkeys(final_name(p) for p in seen if p.parent.name != "samples"))
    samples = sorted(final_name(p) for p in seen if p.parent.name == "samples")
    assert {"config.yaml", "data.json", "provenance.json", "metrics.jsonl", "latest.ckpt", "final.ckpt"} <= set(names)
    capsys.readouterr()
    for i, name in enumerate([f"samples/{samples[0]}", *names]):
        run = tmp_path / f"run{i}"
        refuse_writes(monkeypatch, name)
        code = main(_train_args(train_seq, run, 2, "log.samples_every_steps=1"))
        monkeypatch.undo()
        err = capsys.readouterr().err
        assert code == 2, (name, err)
        one_error_line(err, "recon train", run, name)
        assert {p.name for p in run.glob(".*")} <= {MARKER}, name  # no temp file, no lock


# --------------------------------------------------------------------------- recon adapt
def _adapt_args(sequence: Path, out: Path) -> list[str]:
    return ["adapt", "--sequence", str(sequence), "--size", "64x64", "--out", str(out), "--adapt-steps", "2",
            "--adapt-holdout", "2", "--no-progress"]


@pytest.fixture()
def accepting_gate(monkeypatch, tmp_path):
    """Every adaptation passes the gate (whether it pays is test_adapt's business), one thread."""
    import pipelines.adapt as A

    monkeypatch.setattr(A, "gate", lambda *a: (True, "adapted weights used (test)"))
    monkeypatch.setenv(A.CACHE_ENV, str(tmp_path / "cache"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield A
    torch.set_num_threads(threads)


def test_adapt_refused_weights_leave_the_earlier_file(sequence, tmp_path, monkeypatch, capsys, accepting_gate):
    out = tmp_path / "w.ckpt"
    out.write_bytes(b"an earlier checkpoint")
    refuse_writes(monkeypatch, "w.ckpt")
    code = main(_adapt_args(sequence, out))
    monkeypatch.undo()
    assert code == 2
    captured = capsys.readouterr()
    m = one_error_line(captured.err, "recon adapt", out, "w.ckpt")
    assert m.group(3) == "the adapted weights"
    assert out.read_bytes() == b"an earlier checkpoint" and sorted(p.name for p in tmp_path.iterdir() if
                                                                   p.name != "cache") == ["w.ckpt"]


def test_adapt_cache_refused_is_a_notice(sequence, tmp_path, monkeypatch, capsys, accepting_gate):
    out = tmp_path / "w.ckpt"
    key_file = {"n": 0}
    real = io.open

    def fake(file, mode="r", *a, **k):
        f = real(file, mode, *a, **k)
        if _writing_mode(file, mode) and (tmp_path / "cache") in Path(file).parents:
            key_file["n"] += 1
            return _RefusingFile(f, errno.ENOSPC)
        return f

    monkeypatch.setattr(builtins, "open", fake)
    monkeypatch.setattr(io, "open", fake)
    code = main(_adapt_args(sequence, out))
    monkeypatch.undo()
    text = capsys.readouterr().out
    assert code == 0 and out.is_file() and key_file["n"] == 1
    assert "NOTICE: adaptation not cached: no space left on device while writing" in text
    assert not list((tmp_path / "cache" / "adapt").iterdir())


def test_run_adapt_refused_weights(sequence, tmp_path, monkeypatch, capsys, accepting_gate):
    out = tmp_path / "clip"
    refuse_writes(monkeypatch, "adapted.ckpt")
    code = main(["run", "--sequence", str(sequence), "--size", "64x64", "--out", str(out), "--no-progress",
                 "--no-recording", "--adapt", "--adapt-steps", "2", "--adapt-holdout", "2"])
    monkeypatch.undo()
    assert code == 2
    m = one_error_line(capsys.readouterr().err, "recon run", out, "adapted.ckpt")
    assert m.group(3) == "the adapted weights" and not out.exists()


# --------------------------------------------------------------------------- recon synth
def _synth_args(out: Path, *extra: str) -> list[str]:
    return ["synth", "--out", str(out), "--frames", "3", "--size", "64x48", "--no-progress", *extra]


def test_synth_refused_at_every_write_site_leaves_the_earlier_output(tmp_path, monkeypatch, capsys):
    out = tmp_path / "seq"
    assert main(_synth_args(out, "--seed", "1")) == 0
    before = snapshot(out)
    seen = record_writes(monkeypatch, tmp_path)
    assert main(_synth_args(tmp_path / "probe")) == 0
    monkeypatch.undo()
    names = list(dict.fromkeys(final_name(p).replace(".probe.", ".seq.") for p in seen))  # .probe.lock -> .seq.lock
    assert {"0000000002.png", "scene_points000001.tiff", "frame_data000001.json", "endoscope_calibration.yaml",
            "sequence.json"} <= set(names), names
    capsys.readouterr()
    for name in names:
        refuse_writes(monkeypatch, name)
        code = main(_synth_args(out, "--overwrite"))
        monkeypatch.undo()
        err = capsys.readouterr().err
        assert code == 2, (name, err)
        one_error_line(err, "recon synth", tmp_path, name)
        assert snapshot(out) == before, name
        assert sorted(p.name for p in tmp_path.iterdir()) == ["probe", "seq"], name  # no temp folder, no lock


def test_synth_writers_without_an_errno_are_diagnosed(tmp_path, monkeypatch, capsys):
    import open3d as o3d

    import recon.synth.writer as writer

    real_open = io.open

    def probe_refused(file, mode="r", *a, **k):
        f = real_open(file, mode, *a, **k)
        if not isinstance(file, int) or "w" not in mode:
            return f
        return _RefusingFile(f, errno.ENOSPC)  # os.fdopen(mkstemp fd): the probe's write, asked once the writer failed

    monkeypatch.setattr(builtins, "open", probe_refused)
    monkeypatch.setattr(io, "open", probe_refused)
    monkeypatch.setattr(o3d.io, "write_triangle_mesh", lambda *a, **k: False)
    code = main(_synth_args(tmp_path / "seq"))
    monkeypatch.undo()
    assert code == 2
    m = one_error_line(capsys.readouterr().err, "recon synth", tmp_path, "gt_mesh.ply")
    assert m.group(3) == "the GT mesh" and not (tmp_path / "seq").exists()

    class DroppingVideo:  # OpenCV's writer says nothing when its frames do not reach the disk
        def __init__(self, video):
            self.video = video

        def write(self, frame):
            pass

        def release(self):
            self.video.release()

    real_video = writer.open_video
    monkeypatch.setattr(writer, "open_video", lambda *a, **k: DroppingVideo(real_video(*a, **k)))
    monkeypatch.setattr(builtins, "open", probe_refused)
    monkeypatch.setattr(io, "open", probe_refused)
    code = main(_synth_args(tmp_path / "vid", "--format", "video"))
    monkeypatch.undo()
    assert code == 2
    m = one_error_line(capsys.readouterr().err, "recon synth", tmp_path, "clip.mp4")
    assert m.group(3) == "the video" and not (tmp_path / "vid").exists()
