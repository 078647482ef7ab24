"""The shipped policies: where navctl finds them and what each achieved.

A model is a policy-only checkpoint folder with its `EVAL.json` (the test
figures `navctl experiment ship` measured). They are looked for in the
folder `$NAVCTL_MODELS` names, if set, then in the installed package's own
`models/` (package data: a `pip install .` carries them, as a checkout
does), so `navctl deploy fly` and `navctl models` need no path.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

ENV_VAR = "NAVCTL_MODELS"


def folders() -> list[Path]:
    """Where models are looked for, first match first."""
    import navctl

    own = Path(navctl.__file__).resolve().parent / "models"
    return ([Path(os.environ[ENV_VAR])] if os.environ.get(ENV_VAR) else []) + [own]


def shipped() -> list[dict[str, Any]]:
    """Every model found: name, folder and its EVAL.json's figures (a folder
    whose EVAL.json cannot be read is listed with the reason)."""
    seen, rows = set(), []
    for root in folders():
        for folder in sorted(p for p in root.glob("*") if (p / "checkpoints" / "latest").is_file()):
            if folder.name in seen:
                continue
            seen.add(folder.name)
            row: dict[str, Any] = {"name": folder.name, "path": str(folder)}
            try:
                doc = json.loads((folder / "EVAL.json").read_text())
                row.update({k: doc.get(k) for k in ("algo", "env", "episodes", "success_rate", "collision_rate",
                                                   "timeout_rate", "trained", "command")})
                if far := doc.get("unseen_layouts"):   # trained on many layouts: its test on others
                    row["unseen_layouts"] = {k: far.get(k) for k in ("layout_seed", "layouts", "episodes",
                                                                     "success_rate", "command")}
            except (OSError, ValueError) as e:
                row["error"] = f"no readable EVAL.json: {e}"
            rows.append(row)
    return rows


def for_scene(scene: str) -> Path | None:
    """The shipped policy of a scene that tested best (its EVAL.json's
    success; any algorithm or variant, a tie to the name first in order),
    else scene A's (the open arena has none of its own), else None."""
    rows = [r for r in shipped() if "error" not in r and isinstance(r.get("success_rate"), (int, float))]

    def best(key: str) -> Path | None:
        mine = sorted((r for r in rows if r.get("env") == key), key=lambda r: r["name"])
        return Path(max(mine, key=lambda r: r["success_rate"])["path"]) if mine else None

    return best(scene) or best("A")
