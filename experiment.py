"""`navctl experiment`: the paper's experiments (Section IV-B to IV-D) on
scenes A, B and C as one written-down protocol that anyone can rerun.

Every run is a folder `ROOT/<name>` trained with the distributed trainer
(`navctl train --actors N`), resumable across sessions (checkpoints every
5,000 steps and on Ctrl-C; `run` picks up where a folder stopped), followed by
the final 100-episode test per scene it is judged on (`navctl eval`), written
as `test-<scene>.json` beside it. A run is done when both exist.

The protocol:
- main (Fig. 5, Fig. 6, Table II): sac, drq, adrq, taradrq, htaradrq on each
  of A, B and C; 3 seeds for htaradrq and drq on A, 1 elsewhere;
- ablation (Table III): the four rows that are none of the five algorithms,
  on A (hierarchical alone on DrQ, + recurrence, + recurrence + attention,
  + averaged);
- beyond the paper: one htaradrq trained on A+B+C together (actors spread
  over the scenes) and tested on each; the A-trained htaradrq tested on A
  layouts it never saw (layout seeds 1-3).
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

ALGOS = ("sac", "drq", "adrq", "taradrq", "htaradrq")
SCENES = ("A", "B", "C")
# Table III: (hierarchical, recurrence, attention, averaged) -> switch spec
TABLE_III = {
    (False, False, False, False): "drq",
    (True, False, False, False): "augment+hierarchical",
    (True, True, False, False): "augment+hierarchical+recurrent",
    (True, True, True, False): "augment+hierarchical+recurrent+attention",
    (True, False, False, True): "augment+hierarchical+averaged",
    (True, True, True, True): "htaradrq",
}
UNSEEN_LAYOUTS = (1, 2, 3)
TEST_EPISODES = 100


@dataclass(frozen=True)
class RunSpec:
    name: str
    algo: str           # an algorithm name or a switch spec
    env: str            # the scene(s) it trains on, "A,B,C" for the joint run
    seed: int
    group: str          # main, ablation or joint

    @property
    def tests(self) -> list[tuple[str, int]]:
        """(scene, layout seed) of its final tests."""
        scenes = [(s, 0) for s in self.env.split(",")]
        if self.group == "main" and self.algo == "htaradrq" and self.env == "A" and self.seed == 0:
            scenes += [("A", k) for k in UNSEEN_LAYOUTS]
        return scenes


def _slug(algo: str) -> str:
    return algo.replace("augment+", "").replace("+", "-")


def protocol() -> list[RunSpec]:
    runs = []
    for env in SCENES:
        for algo in ALGOS:
            seeds = (0, 1, 2) if env == "A" and algo in ("htaradrq", "drq") else (0,)
            runs += [RunSpec(f"{algo}-{env}-s{s}", algo, env, s, "main") for s in seeds]
    runs += [RunSpec(f"{_slug(spec)}-A-s0", spec, "A", 0, "ablation") for spec in TABLE_III.values()
             if spec not in ALGOS]
    runs.append(RunSpec("htaradrq-ABC-s0", "htaradrq", "A,B,C", 0, "joint"))
    return runs


def test_file(run: Path, scene: str, layout: int) -> Path:
    return run / (f"test-{scene}.json" if layout == 0 else f"test-{scene}-layout{layout}.json")


def _latest(folder: Path) -> str:
    latest = folder / "checkpoints" / "latest"
    return latest.read_text().strip() if latest.is_file() else ""


def _tested(folder: Path, scene: str, layout: int) -> bool:
    """A final test exists and is of the newest checkpoint (a larger budget
    makes the old tests stale)."""
    out = test_file(folder, scene, layout)
    return out.is_file() and Path(json.loads(out.read_text())["checkpoint"]).name == _latest(folder)


def progress(root: Path, spec: RunSpec) -> dict:
    """Env steps trained (from the newest checkpoint) and the current tests."""
    folder = root / spec.name
    steps = 0
    if _latest(folder):
        steps = int(json.loads((folder / "checkpoints" / _latest(folder) / "state.json").read_text())["step"])
    done = [f"{s}{'' if k == 0 else f'/L{k}'}" for s, k in spec.tests if _tested(folder, s, k)]
    return {**asdict(spec), "steps": steps, "tests_done": done, "complete": len(done) == len(spec.tests)}


def _navctl(*args: str) -> int:
    return subprocess.call([sys.executable, "-m", "navctl.cli", *args])


def run_one(root: Path, spec: RunSpec, budget: int, actors: int, episodes: int = TEST_EPISODES, log=print) -> bool:
    """Train (or resume) to the budget, then the final tests; False if stopped early."""
    folder = root / spec.name
    state = progress(root, spec)
    if state["steps"] < budget:
        resume = ["--resume"] if state["steps"] > 0 else ["--algo", spec.algo, "--env", spec.env, "--preset", "cpu",
                                                           "--seed", str(spec.seed)]
        log(f"{spec.name}: training from {state['steps']} to {budget} env steps")
        rc = _navctl("train", *resume, "--steps", str(budget), "--actors", str(actors), "--out", str(folder))
        if rc != 0 or progress(root, spec)["steps"] < budget:
            log(f"{spec.name}: stopped at {progress(root, spec)['steps']} steps (exit {rc}); run again to continue")
            return False
    for scene, layout in spec.tests:
        out = test_file(folder, scene, layout)
        if not _tested(folder, scene, layout):
            log(f"{spec.name}: final test on {scene} (layout {layout}), {episodes} episodes")
            if _navctl("eval", "-c", str(folder), "--env", scene, "--layout-seed", str(layout), "--episodes",
                       str(episodes), "--seed", "0", "--out", str(out)) != 0:
                return False
    return True
