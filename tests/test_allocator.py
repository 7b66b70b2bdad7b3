"""recon.allocator: after tuning, a large tensor freed and allocated again reuses its pages
(no page faults per batch); without it (RECON_MALLOC=default) every allocation faults anew."""

import os
import subprocess
import sys

import pytest

CHILD = r"""
import resource, torch
from recon.allocator import tune_for_large_tensors
tuned = tune_for_large_tensors()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def forward():  # six 48 MiB "activations", each allocated while the previous one is alive, as a network's
    x = torch.empty(48 << 18).fill_(1.0)  # 48 MiB: above glibc's largest dynamic mmap threshold (32 MiB)
    for _ in range(6):
        x = torch.empty(48 << 18).fill_(1.0)
forward()
before = faults()
for _ in range(3):
    forward()
print(tuned, faults() - before)
"""


def _faults(env_value: str | None) -> tuple[str, int]:
    env = {k: v for k, v in os.environ.items() if k != "RECON_MALLOC"}
    if env_value is not None:
        env["RECON_MALLOC"] = env_value
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, check=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__)))).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_reuses_large_blocks():
    tuned, faults_tuned = _faults(None)
    untouched, faults_default = _faults("default")
    if tuned != "True":
        pytest.skip("not glibc here")
    assert untouched == "False"
    pages = 3 * 7 * (48 << 20) // 4096  # what 21 fresh 48 MiB blocks fault in
    assert faults_default > 0.9 * pages  # the untuned allocator maps every block afresh
    assert faults_tuned < 0.5 * pages  # tuned, most blocks are reused (measured: 2 of 7 a pass fault)
