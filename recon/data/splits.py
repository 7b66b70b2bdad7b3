"""Split files in the reference's format: one sample per line, ``dataset3/keyframe4 390 l``.

Fields: the keyframe folder relative to the SCARED root, the frame index as in the PNG name
(``0000000390.png``), and the camera side ``l`` / ``r``. Files of the reference are accepted
unchanged; blank lines and ``#`` comments are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from recon.errors import ReconError
from recon.io import write_text_atomic


@dataclass(frozen=True)
class SplitEntry:
    folder: str
    frame_id: int
    side: str = "l"
    line_no: int = field(default=0, compare=False)  # 1-based line in the file read (0: not from a file)

    def line(self) -> str:
        return f"{self.folder} {self.frame_id} {self.side}"


def read_split(path: str | Path) -> list[SplitEntry]:
    """Parse a split file; ReconError naming the file and line on malformed input."""
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: split file not found; check the path")
    entries = []
    for n, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) not in (2, 3) or not parts[1].lstrip("-").isdigit() or \
                (len(parts) == 3 and parts[2] not in ("l", "r")):
            raise ReconError(f"{path}:{n}: malformed split line {raw.strip()!r}; expected "
                             "'FOLDER FRAME SIDE' like 'dataset3/keyframe4 390 l'")
        entries.append(SplitEntry(parts[0], int(parts[1]), parts[2] if len(parts) == 3 else "l", line_no=n))
    if not entries:
        raise ReconError(f"{path}: split file has no entries; add lines like 'dataset3/keyframe4 390 l'")
    return entries


def write_split(path: str | Path, entries: list[SplitEntry]) -> Path:
    """Write entries in the reference format (atomically)."""

    return write_text_atomic(path, "".join(e.line() + "\n" for e in entries))
