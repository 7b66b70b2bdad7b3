"""Progress bars: one rule for every command. A bar is drawn when the user asked for one
(``--progress``, the default) and stderr is a terminal; a log file or a pipe gets none."""

from __future__ import annotations

import sys

from tqdm import tqdm


def progress_bar(iterable=None, *, enabled: bool = True, **kwargs) -> tqdm:
    """``tqdm`` on stderr, off unless ``enabled`` and stderr is a terminal (tqdm's ``disable=None``)."""
    kwargs.setdefault("file", sys.stderr)
    kwargs.setdefault("dynamic_ncols", True)
    return tqdm(iterable, disable=None if enabled else True, **kwargs)
