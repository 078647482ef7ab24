"""Files written so that a kill in the middle never leaves part of one."""

from __future__ import annotations

import os
from pathlib import Path


def write_atomic(path: Path, text: str) -> None:
    """`path` holds the old text or the new, never part of one: files that a
    later command reads (a run's metadata, a final test, the experiment's
    record) survive a kill in the middle of the write."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
