import subprocess
import sys

from recon.cli import COMMANDS


def test_help_lists_all_subcommands():
    out = subprocess.run([sys.executable, "-m", "recon", "--help"], capture_output=True, text=True, check=True).stdout
    for name in COMMANDS:
        assert name in out
