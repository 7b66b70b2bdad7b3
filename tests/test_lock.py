"""One writer per output (``recon.lock``): a second live process gets a one-line error naming the
holder's pid, with exit status 2 and nothing written; a lock left by a killed process is taken
over and said so; run, predict and synth all take it."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from recon.cli import main
from recon.errors import ReconError
from recon.lock import FolderLock, output_lock
from recon.checkpoints import DEMO_WEIGHTS
from recon.synth import SynthConfig, generate

HOLD = """
import sys, time
from recon.lock import FolderLock, output_lock
lock = (FolderLock(sys.argv[1], sys.argv[3]) if sys.argv[2] == "folder" else output_lock(sys.argv[1], sys.argv[3]))
lock.acquire()
print("held", flush=True)
time.sleep(60)
"""


@pytest.fixture
def holder():
    """Start a process holding a lock; yields a function (path, kind, command) -> Popen."""
    procs = []

    def start(path: Path, kind: str, command: str) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, "-c", HOLD, str(path), kind, command], stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "held"
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.kill()
        p.wait()


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    return generate(SynthConfig(frames=3, width=64, height=64, seed=2), tmp_path_factory.mktemp("lk") / "s",
                    progress=False)


def test_a_live_holder_is_named(tmp_path, holder):
    p = holder(tmp_path, "folder", "recon run")
    with pytest.raises(ReconError, match=rf"another recon run \(pid {p.pid}\)"):
        FolderLock(tmp_path, "recon run").acquire()


def test_a_killed_holder_is_taken_over(tmp_path, holder):
    p = holder(tmp_path, "folder", "recon run")
    p.kill()
    p.wait()
    lock = FolderLock(tmp_path, "recon run").acquire()
    try:
        assert lock.took_over == p.pid and f"pid {p.pid}" in lock.notice()
    finally:
        lock.release()
    assert not (tmp_path / ".lock").exists()


def test_released_lock_is_free_again(tmp_path):
    with FolderLock(tmp_path, "a"):
        pass
    with FolderLock(tmp_path, "b") as again:
        assert again.took_over is None


def test_second_run_on_one_out_is_refused(seq, tmp_path, holder, capfd):
    out = tmp_path / "out"
    out.mkdir()
    p = holder(out, "folder", "recon run")
    code = main(["run", "--sequence", str(seq), "--no-progress", "--no-recording", "--depth-source", "gt",
                 "--pose-source", "gt", "--out", str(out)])
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"pid {p.pid}" in err[0] and str(out) in err[0]
    assert sorted(x.name for x in out.iterdir()) == [".lock"]  # nothing written beside the holder's lock


def test_second_synth_on_one_out_is_refused(tmp_path, holder, capfd):
    out = tmp_path / "clip"
    p = holder(out, "output", "recon synth")
    code = main(["synth", "--out", str(out), "--frames", "2", "--size", "64x64", "--no-progress"])
    err = capfd.readouterr().err
    assert code == 2 and f"another recon synth (pid {p.pid})" in err and not out.exists()


def test_second_predict_on_one_out_is_refused(seq, tmp_path, holder, capfd):
    out = tmp_path / "pred"
    p = holder(out, "output", "recon predict")
    code = main(["predict", "--weights", str(DEMO_WEIGHTS), "--input", str(seq / "image_02" / "data"),
                 "--out", str(out), "--no-progress"])
    err = capfd.readouterr().err
    assert code == 2 and f"pid {p.pid}" in err and not out.exists()


def test_run_after_a_killed_run_says_it_took_over(seq, tmp_path, holder, capfd):
    out = tmp_path / "out"
    out.mkdir()
    p = holder(out, "folder", "recon run")
    p.kill()
    p.wait()
    time.sleep(0.05)
    code = main(["run", "--sequence", str(seq), "--no-progress", "--no-recording", "--depth-source", "gt",
                 "--pose-source", "gt", "--out", str(out)])
    text = capfd.readouterr()
    assert code == 0 and f"took over the lock left by a killed process (pid {p.pid})" in text.out + text.err
    assert (out / "mesh.ply").is_file() and not (out / ".lock").exists()


def test_output_lock_sits_beside_the_output(tmp_path):
    lock = output_lock(tmp_path / "x" / "clip", "recon synth").acquire()
    try:
        assert lock.path == tmp_path / "x" / ".clip.lock" and lock.path.is_file()
    finally:
        lock.release()
