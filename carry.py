"""Carrying an unfinished run to another machine, in git.

A run folder holds a checkpoint per 5,000 steps and the whole replay, and it
stays on the machine that trained it. Where a machine is lent for a few
hours and the next session gets a new one, a run longer than one session
would start from 0 every time. A pack is the least of a run folder that
`navctl train --resume` needs: its config, run.json, metrics.jsonl (the
evaluation curve so far) and the newest checkpoint with its replay, as one
xz-compressed tar, with a manifest beside it (steps, checkpoint, SHA-256):

    CARRY/<name>.tar.xz     the files, paths relative to the run folder
    CARRY/<name>.json       the manifest, read without opening the archive

`navctl experiment pack` writes them for every unfinished run; `navctl
experiment run` unpacks one into ROOT/<name> before training it, where that
folder holds no checkpoint yet. An archive is checked against its manifest
before anything is written, and unpacked into a temporary folder that is
renamed into place once complete, so a damaged pack costs nothing here.
"""

from __future__ import annotations

import hashlib
import json
import lzma
import os
import re
import shutil
import tarfile
from pathlib import Path

from navctl.clikit import write_atomic

FORMAT = 1
RUN_FILES = ("config.json", "run.json", "metrics.jsonl")   # beside checkpoints/ (metrics: absent before any)
_SHA256 = re.compile(r"[0-9a-f]{64}")


class CarryError(ValueError):
    """A pack that cannot be made or used, with the reason in words."""


def archive_of(carry: Path, name: str) -> Path:
    return carry / f"{name}.tar.xz"


def manifest_of(carry: Path, name: str) -> Path:
    return carry / f"{name}.json"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _newest(folder: Path) -> tuple[str, int]:
    """The newest checkpoint's name and step; CarryError if there is none."""
    try:
        name = (folder / "checkpoints" / "latest").read_text().strip()
        step = json.loads((folder / "checkpoints" / name / "state.json").read_text())["step"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CarryError(f"{folder} holds no readable checkpoint: {e}") from None
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise CarryError(f"{folder}: the newest checkpoint's step is {step!r}")
    return name, step


def pack(folder: Path, carry: Path, preset: int = 6) -> dict:
    """Write `folder`'s pack into `carry` and return its manifest. CarryError
    for a folder without a resumable checkpoint (one whose replay is not in
    it). Pack a run that is not training: its learner deletes the replay of
    the previous checkpoint once it has written the next."""
    from navctl.learner.replay import REPLAY_FILE

    name = folder.name
    ck, steps = _newest(folder)
    if not (folder / "checkpoints" / ck / REPLAY_FILE).is_file():
        raise CarryError(f"{folder}/checkpoints/{ck} has no {REPLAY_FILE}: it cannot be resumed, so not carried")
    members = [f for f in RUN_FILES if (folder / f).is_file()] + ["checkpoints/latest", f"checkpoints/{ck}"]
    carry.mkdir(parents=True, exist_ok=True)
    archive = archive_of(carry, name)
    tmp = archive.with_name(archive.name + ".tmp")
    try:
        with tarfile.open(tmp, "w:xz", preset=preset) as tar:
            for member in members:
                tar.add(folder / member, arcname=member)
    except (OSError, lzma.LZMAError) as e:
        tmp.unlink(missing_ok=True)
        raise CarryError(f"packing {folder} failed (is it still training?): {e}") from None
    os.replace(tmp, archive)
    doc = {"format": FORMAT, "name": name, "steps": steps, "checkpoint": ck, "archive": archive.name,
           "bytes": archive.stat().st_size, "sha256": _sha256(archive)}
    write_atomic(manifest_of(carry, name), json.dumps(doc, indent=2) + "\n")
    return doc


def manifest(carry: Path, name: str) -> dict | None:
    """The manifest of run `name`'s pack; None where there is none.
    CarryError for one that is not a manifest of this format and run."""
    path = manifest_of(carry, name)
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CarryError(f"{path} is unreadable: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CarryError(f"{path} is not a pack manifest of format {FORMAT}")
    steps = doc.get("steps")
    if doc.get("name") != name or isinstance(steps, bool) or not isinstance(steps, int) or steps < 0 or \
            not isinstance(doc.get("sha256"), str) or not _SHA256.fullmatch(doc["sha256"]) or \
            not re.fullmatch(r"step_\d+", str(doc.get("checkpoint"))):
        raise CarryError(f"{path}: its name, steps, checkpoint or sha256 is not what a pack of {name} has")
    return doc


def _check_members(tar: tarfile.TarFile, ck: str, what: str) -> None:
    """Only the files a pack holds: no path outside the run folder, no links
    or devices (tarfile's 'data' filter refuses those too; this names the
    member and refuses the whole pack before anything is written)."""
    allowed = {*RUN_FILES, "checkpoints", "checkpoints/latest", f"checkpoints/{ck}"}
    for m in tar.getmembers():
        inside = m.name in allowed or (m.name.startswith(f"checkpoints/{ck}/") and m.name.count("/") == 2)
        if not inside or not (m.isfile() or m.isdir()):
            raise CarryError(f"{what} holds {m.name!r}, which is no file of a pack")


def unpack(carry: Path, name: str, folder: Path) -> int:
    """Unpack run `name`'s pack into `folder` (which must hold no checkpoint)
    and return its steps. CarryError, with `folder` as it was, for an
    archive that does not match its manifest or holds anything else."""
    doc = manifest(carry, name)
    if doc is None:
        raise CarryError(f"no pack of {name} in {carry}")
    archive = archive_of(carry, name)
    if not archive.is_file() or _sha256(archive) != doc["sha256"]:
        raise CarryError(f"{archive} is missing or not the archive its manifest describes (SHA-256 differs)")
    if (folder / "checkpoints" / "latest").is_file():
        raise CarryError(f"{folder} holds a checkpoint: move it away to resume from the pack")
    tmp = folder.with_name(f".unpack-{name}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        with tarfile.open(archive, "r:xz") as tar:
            _check_members(tar, doc["checkpoint"], str(archive))
            # the 'data' filter (Python 3.10.12+, 3.11.4+) as well where there is one
            tar.extractall(tmp, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
        if _newest(tmp) != (doc["checkpoint"], doc["steps"]):
            raise CarryError(f"{archive} holds another checkpoint than its manifest names")
    except (OSError, tarfile.TarError, lzma.LZMAError, EOFError) as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise CarryError(f"{archive} is unreadable: {e}") from None
    except CarryError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(folder, ignore_errors=True)   # no checkpoint in it (checked above): nothing to resume lost
    os.replace(tmp, folder)
    return doc["steps"]


def discard(carry: Path, name: str) -> bool:
    """Remove run `name`'s pack (the run finished); True if there was one."""
    found = False
    for path in (archive_of(carry, name), manifest_of(carry, name)):
        if path.is_file():
            path.unlink()
            found = True
    return found
