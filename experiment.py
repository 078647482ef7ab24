"""`navctl experiment`: the paper's experiments (Section IV-B to IV-D) on
scenes A, B and C as one written-down protocol that anyone can rerun.

Every run is a folder `ROOT/<name>` trained with the distributed trainer
(`navctl train --actors N`), resumable across sittings and machines (checkpoints every
5,000 steps and on Ctrl-C; `run` picks up where a folder stopped), followed by
the final 100-episode test per scene it is judged on (`navctl eval`), written
as `test-<scene>.json` beside it. A run is done when both exist. Run folders
stay on the machine that trained them; the report's `results.json`, kept in
git, is the record of every finished run (see `recorded`); an unfinished
run moves to another machine as its folder, copied, and `run` resumes it
there.

The protocol:
- main (Fig. 5, Fig. 6, Table II): sac, drq, adrq, taradrq, htaradrq on each
  of A, B and C; 3 seeds for htaradrq and drq on A, 1 elsewhere;
- ablation (Table III): the four rows that are none of the five algorithms,
  on A (hierarchical alone on DrQ, + recurrence, + recurrence + attention,
  + averaged);
- baselines: random and greedy flown on the same test episodes (nothing to
  train; greedy also on the unseen layouts);
- beyond the paper: one htaradrq trained on A+B+C together (actors spread
  over the scenes) and tested on each; the A-trained htaradrq tested on A
  layouts it never saw (layout seeds 1-3).

A second protocol, `hard`, asks whether the paper's ordering shows where the
scenes are not at the ceiling: on A-hard and B-hard, drq, htaradrq and its
best measured variant with 3 seeds each, sac, taradrq and the variant at
the others' update count with one, the baselines, every run trained serially
(one process, `--jobs` runs several) at a replay ratio of 0.25; its report
(navctl.claims) gives every success with a 95 % interval and a verdict on
each claim of the paper it can test.
"""

from __future__ import annotations

import json
import queue
import shutil
import signal
import subprocess
import sys
import threading
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from navctl.common import runfolder
from navctl.common.algorithm import config
from navctl.common.files import write_atomic

ALGOS = tuple(config.ALGOS)
BASELINES = ("random", "greedy")
SCENES = ("A", "B", "C")


def _spec(sw: config.Switches) -> str:
    """A Table III row as `navctl train --algo` takes it, the switches in the
    table's column order (the run names derive from it)."""
    return sw.name if sw.name in config.ALGOS else \
        "+".join(["augment", *(c for c in config.TABLE_III_COLUMNS if getattr(sw, c))])


# Table III: its columns' flags -> the row's switch spec
TABLE_III = {tuple(getattr(sw, c) for c in config.TABLE_III_COLUMNS): _spec(sw) for sw in config.TABLE_III.values()}
ABLATION_SCENES = ("A", "B")
UNSEEN_LAYOUTS = (1, 2, 3)
TEST_EPISODES = 100


@dataclass(frozen=True)
class RunSpec:
    name: str
    algo: str           # an algorithm name or a switch spec
    env: str            # the scene(s) it trains on, "A,B,C" for the joint run
    seed: int
    group: str          # main, ablation, joint or baseline
    variant: str = ""   # one of VARIANTS; "": the algorithm as the paper has it
    protocol: str = "paper"

    @property
    def label(self) -> str:
        """What the run's report groups it under: its algorithm, or its variant of it."""
        return _label(self.algo, self.variant)

    @property
    def trains(self) -> bool:
        return self.group != "baseline"

    @property
    def scenes(self) -> list[str]:
        return self.env.split(",")

    @property
    def tests(self) -> list[tuple[str, int]]:
        """(scene, layout seed) of its final tests."""
        scenes = [(s, 0) for s in self.scenes]
        if self.env == "A" and self.seed == 0 and (self.group, self.algo) in (("main", "htaradrq"),
                                                                               ("baseline", "greedy")):
            scenes += [("A", k) for k in UNSEEN_LAYOUTS]
        return scenes


def _label(algo: str, variant: str) -> str:
    return f"{algo}-{variant}" if variant else algo


def _slug(algo: str) -> str:
    return algo.replace("augment+", "").replace("+", "-")


def _paper_runs() -> list[RunSpec]:
    runs = []
    for env in SCENES:
        for algo in ALGOS:
            seeds = (0, 1, 2) if env == "A" and algo in ("htaradrq", "drq") else (0,)
            runs += [RunSpec(f"{algo}-{env}-s{s}", algo, env, s, "main") for s in seeds]
    # Table III's four other rows on A and on B, where DrQ and HTARADrQ part
    runs += [RunSpec(f"{_slug(spec)}-{env}-s0", spec, env, 0, "ablation") for env in ABLATION_SCENES
             for spec in TABLE_III.values() if spec not in ALGOS]
    runs.append(RunSpec("htaradrq-ABC-s0", "htaradrq", "A,B,C", 0, "joint"))
    runs += [RunSpec(f"{policy}-{env}", policy, env, 0, "baseline") for policy in BASELINES for env in SCENES]
    return runs


# Named variants a protocol may train, as `navctl train` arguments (after the
# protocol's own, so theirs win). fast-shared: the fast variant (one augmented
# view each, one target trunk, bfloat16 encoder) with every sub-policy learning
# from all transitions, the best HTARADrQ measured on B at a ratio of 0.25
# (docs/results.md, "What the master's choices cost on B"). fast-shared-x3: the
# same with three times the updates, so each of its M = 3 sub-policies is
# updated as often per env step as DrQ's one network at the harder protocol's
# 0.25: at the same total it was starved (docs/results.md, "The harder levels").
# fast-shared-x3-m1: that with one master update per master decision
# (`master_ratio=1`) instead of Table I's 30 per episode end, which on these
# scenes' short episodes take most of a run's time (docs/performance.md,
# "The master's schedule"): it learned as fast-shared-x3 did on B at a ninth
# of the master's updates, so it is the variant with three seeds.
_FAST_SHARED = ("--variant", "fast", "--set", "shared_sub_replay=true")
VARIANTS = {"fast-shared": _FAST_SHARED,
            "fast-shared-x3": (*_FAST_SHARED, "--set", "replay_ratio=0.75"),
            "fast-shared-x3-m1": (*_FAST_SHARED, "--set", "replay_ratio=0.75", "--set", "master_ratio=1")}
HARD_SCENES = ("A-hard", "B-hard")


def _hard_runs() -> list[RunSpec]:
    runs = []
    for env in HARD_SCENES:
        for algo, variant, seeds in (("drq", "", 3), ("htaradrq", "", 3), ("htaradrq", "fast-shared-x3-m1", 3),
                                     ("htaradrq", "fast-shared", 1), ("htaradrq", "fast-shared-x3", 1),
                                     ("sac", "", 1), ("taradrq", "", 1)):
            runs += [RunSpec(f"{_label(algo, variant)}-{env}-s{s}", algo, env, s, "main", variant, "hard")
                     for s in range(seeds)]
        runs += [RunSpec(f"{policy}-{env}", policy, env, 0, "baseline", protocol="hard") for policy in BASELINES]
    return runs


@dataclass(frozen=True)
class Protocol:
    """A written-down set of runs and how every one of them trains."""

    name: str
    runs: Callable[[], list[RunSpec]]
    budget: int                     # env steps per run, as stated in its report
    serial: bool                    # each run one `navctl train --serial` process; else a learner and actors
    settings: tuple[str, ...] = ()  # `--set KEY=VALUE` every run trains with

    def new_run(self, spec: RunSpec) -> list[str]:
        """What `navctl train` takes to start the run (a resumed run keeps its
        own): the protocol's settings, then the variant's, which win where both
        set a key (the last --set of a key counts)."""
        sets = [a for kv in self.settings for a in ("--set", kv)]
        return ["--algo", spec.algo, "--env", spec.env, "--preset", "cpu", "--seed", str(spec.seed),
                *sets, *VARIANTS.get(spec.variant, ())]

    def mode(self, spec: RunSpec, actors: int) -> list[str]:
        """How `navctl train` runs it: one process, or at least one actor per scene."""
        return ["--serial"] if self.serial else ["--actors", str(max(actors, len(spec.scenes)))]


PROTOCOLS = {p.name: p for p in (
    Protocol("paper", _paper_runs, 100_000, serial=False),
    # ratio 0.25: the fastest measured way to a good policy on few cores (docs/performance.md)
    Protocol("hard", _hard_runs, 60_000, serial=True, settings=("replay_ratio=0.25",)),
)}


def protocol(name: str = "paper") -> list[RunSpec]:
    """The runs of a protocol (paper or hard)."""
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; known: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name].runs()


def find_run(name: str) -> RunSpec | None:
    """A run of any protocol, by name (names never repeat across protocols)."""
    return next((r for p in PROTOCOLS for r in protocol(p) if r.name == name), None)


def test_file(run: Path, scene: str, layout: int) -> Path:
    return run / (f"test-{scene}.json" if layout == 0 else f"test-{scene}-layout{layout}.json")


def _tested(folder: Path, scene: str, layout: int) -> bool:
    """A final test exists and is of the newest checkpoint (a larger budget
    makes the old tests stale); a baseline's has no checkpoint. A file that
    is no test's JSON is not a test: `run` flies it again over it."""
    try:
        doc = json.loads(test_file(folder, scene, layout).read_text())
    except (OSError, ValueError):   # absent, unreadable, not JSON
        return False
    latest = runfolder.latest_checkpoint(folder)
    return isinstance(doc, dict) and Path(doc.get("checkpoint", "")).name == (latest.name if latest else "")


def progress(root: Path, spec: RunSpec) -> dict:
    """Env steps trained (from the newest checkpoint) and the current tests."""
    folder = root / spec.name
    steps = runfolder.trained_steps(folder)
    done = [f"{s}{'' if k == 0 else f'/L{k}'}" for s, k in spec.tests if _tested(folder, s, k)]
    return {**asdict(spec), "steps": steps, "tests_done": done, "complete": len(done) == len(spec.tests)}


def finished(row: dict, budget: int) -> bool:
    """A `progress` row is trained to the budget (a baseline has nothing to train) and tested."""
    return row["complete"] and (row["group"] == "baseline" or row["steps"] >= budget)


@dataclass
class Launcher:
    """How the protocol starts its `navctl train` / `navctl eval` children.

    A stop (the parent's Ctrl-C or SIGTERM sets `stop`) reaches each child as
    one SIGINT, on which it checkpoints and exits; the parent waits for that.
    (Left to `subprocess.call`, an interrupt of the parent kills the child,
    possibly in the middle of writing its checkpoint.)"""

    actors: int = 2
    episodes: int = TEST_EPISODES      # final test episodes per scene
    threads: int | None = None         # every learner's torch threads per update thread (None: train's default)
    share: int | None = None           # with several jobs: each learner's cores, split between its update threads
    stop: threading.Event = field(default_factory=threading.Event)

    def __call__(self, *args: str, log_file: Path | None = None) -> int:
        if self.stop.is_set():
            return 130
        with open(log_file, "a") if log_file else nullcontext() as out:
            child = subprocess.Popen([sys.executable, "-m", "navctl.cli", *args], stdout=out,
                                     stderr=subprocess.STDOUT if out else None)
            interrupted = False
            while True:
                try:
                    return child.wait(timeout=0.5)
                except subprocess.TimeoutExpired:
                    if self.stop.is_set() and not interrupted:
                        child.send_signal(signal.SIGINT)
                        interrupted = True


def stop_after(stop: threading.Event, hours: float, log=print) -> threading.Timer:
    """Set `stop` once `hours` of wall-clock time have passed: every run then
    checkpoints and stops as on Ctrl-C, so a batch job with a time limit (or a
    session on a shared machine) ends with everything resumable."""
    def expire() -> None:
        log(f"time limit of {hours:g} h reached: every run checkpoints and stops")
        stop.set()

    timer = threading.Timer(hours * 3600.0, expire)
    timer.daemon = True
    timer.start()
    return timer


def run_one(root: Path, spec: RunSpec, budget: int, launch: Launcher, log=print,
            log_file: Path | None = None) -> bool:
    """Train (or resume) to the budget, then the final tests; False if stopped early."""
    folder = root / spec.name
    state = progress(root, spec)
    if spec.trains and state["steps"] < budget:
        how = PROTOCOLS[spec.protocol]
        start = ["--resume"] if state["steps"] > 0 else how.new_run(spec)
        n = launch.threads if launch.share is None else _learner_threads(launch.share, spec, how)
        threads = [] if n is None else ["--threads", str(n)]
        log(f"{spec.name}: training from {state['steps']} to {budget} env steps")
        rc = launch("train", *start, *how.mode(spec, launch.actors), "--steps", str(budget), *threads,
                    "--out", str(folder), log_file=log_file)
        if rc != 0 or progress(root, spec)["steps"] < budget:
            log(f"{spec.name}: stopped at {progress(root, spec)['steps']} steps (exit {rc}); run again to continue "
                "(here, or on another machine with the folder copied there)")
            return False
    for scene, layout in spec.tests:
        out = test_file(folder, scene, layout)
        if not _tested(folder, scene, layout):
            log(f"{spec.name}: final test on {scene} (layout {layout}), {launch.episodes} episodes")
            folder.mkdir(parents=True, exist_ok=True)
            flown = ["eval", "-c", str(folder)] if spec.trains else \
                ["env", "rollout", "--policy", spec.algo, "--height", "36", "--width", "64"]  # the cpu preset's
            if launch(*flown, "--env", scene, "--layout-seed", str(layout), "--episodes", str(launch.episodes),
                      "--seed", "0", "--out", str(out), log_file=log_file) != 0:
                return False
    log(f"{spec.name}: done")
    return True


def _learner_threads(share: int, spec: RunSpec, how: Protocol) -> int:
    """`--threads` for a run whose learner has `share` torch threads: split
    between its update threads where it updates the master beside the
    sub-policies (navctl.common.threads), at least 1."""
    from navctl.common.threads import learner_update_threads

    hierarchical = config.switches_from(spec.algo).hierarchical and not how.serial
    return max(1, share // learner_update_threads(hierarchical))


def run_all(root: Path, specs: list[RunSpec], budget: int, launch: Launcher, jobs: int = 1, log=print) -> bool:
    """The runs in the order given, `jobs` at a time. With one job a run's
    output is this process's; with several, each run (its own learner and
    actors) writes `ROOT/<name>.log` and its learner gets an equal share of the
    cores left after every job's actors and evaluator (navctl.common.threads:
    each is a busy process, throttled or not; a serial run has none). Once a
    run stops early (a stop, a failure) no further run starts. True when
    every run finished."""
    if jobs > 1 and launch.threads is None:
        from navctl.common.threads import available_cores

        serial = all(PROTOCOLS[s.protocol].serial for s in specs)   # no actors or evaluator beside a serial run
        busy = 0 if serial else jobs * (launch.actors + 1)
        launch = replace(launch, share=max(1, (available_cores() - busy) // jobs))
    pending: "queue.Queue[RunSpec]" = queue.Queue()
    for spec in specs:
        pending.put(spec)
    failed = threading.Event()

    def worker() -> None:
        while not failed.is_set():
            try:
                spec = pending.get_nowait()
            except queue.Empty:
                return
            log_file = None
            if jobs > 1:
                root.mkdir(parents=True, exist_ok=True)
                log_file = root / f"{spec.name}.log"
                log(f"{spec.name}: output in {log_file}")
            try:
                if not run_one(root, spec, budget, launch, log, log_file):
                    failed.set()
            except BaseException:
                failed.set()
                raise

    workers = [threading.Thread(target=worker, name=f"job{i}") for i in range(max(1, min(jobs, len(specs))))]
    for w in workers:
        w.start()
    for w in workers:
        while w.is_alive():   # in slices: this thread runs a signal's handler (the stop) only when it wakes
            w.join(0.5)
    return not failed.is_set() and pending.empty()


# ---------------------------------------------------------------------------
# shipping a policy: model selection on episodes of its own

VALIDATION_SEED = 5_000_000  # apart from the test (seeds 0..), evaluations (10,000,000..) and training (random)
# A run trained on many layouts (`layouts=N`, layouts 0..N-1) is chosen on
# layouts of its scene it never flew and tested on others again, each layout
# `layout_episodes` times: first layout and count.
VALIDATION_LAYOUTS = (2000, 15)
TEST_LAYOUTS = (1000, 20)


def _shipped_from(folder: Path, name: str) -> tuple[dict, str]:
    """What a model's record says of the run it comes from: algo, variant,
    scene and seed, and how it was trained (a protocol's command, or for any
    other run folder the `navctl train` arguments that rebuild its config)."""
    from navctl.common.algorithm import checkpoint
    from navctl.common.algorithm.config import train_arguments, variant_of

    spec = find_run(name)
    if spec is not None:
        if not spec.trains or "," in spec.env:
            raise ValueError(f"{name!r} is not a single-scene training run of a protocol")
        mode = "serial" if PROTOCOLS[spec.protocol].serial else "distributed"
        return ({"algo": spec.algo, **({"variant": spec.variant} if spec.variant else {}), "env": spec.env,
                 "seed": spec.seed},
                f"navctl experiment run --protocol {spec.protocol} --only {name} ({mode}, cpu preset)")
    if not runfolder.holds_run(folder):
        raise ValueError(f"{name!r} is no run of a protocol, and {folder} holds no run")
    meta, cfg = runfolder.read(folder), checkpoint.config_of(folder)
    if "," in meta.env:
        raise ValueError(f"{folder} trained on several scenes ({meta.env}): ship a single-scene run")
    variant = variant_of(cfg)
    return ({"algo": cfg.algo.name, **({"variant": variant} if variant != "paper" else {}), "env": meta.env,
             "seed": meta.seed},
            " ".join(["navctl train", *(["--serial"] if meta.mode == "serial" else []), "--algo", cfg.algo.name,
                      "--env", meta.env, "--seed", str(meta.seed), *train_arguments(cfg),
                      "--steps", str(cfg.total_steps)]))


def ship(root: Path, name: str, out: Path, candidates: int = 5, episodes: int = TEST_EPISODES,
         layout_episodes: int = 10, log=print) -> dict:
    """The policy of run `name` (a protocol's, or any run folder under
    `root`) that goes into models/: the best of its newest `candidates`
    checkpoints on `episodes` validation episodes (so the choice never sees
    the test), exported policy-only to `out`, then tested on the protocol's
    test episodes (seed 0) with the figure in `out/EVAL.json`. A run trained
    on many layouts is chosen on VALIDATION_LAYOUTS instead, what it was
    trained for, and tested on TEST_LAYOUTS too (`unseen_layouts`)."""
    from navctl.common.algorithm import checkpoint
    from navctl.common.algorithm.agent import AgentPolicy
    from navctl.common.evaluation import run_episodes
    from navctl.common.sim.env import UAVNavEnv

    run, how = _shipped_from(root / name, name)
    cks = runfolder.checkpoints(root / name)[-candidates:]
    if not cks:
        raise ValueError(f"{root / name} has no checkpoints")
    cfg = checkpoint.config_of(cks[-1])
    unseen = cfg.layouts > 1
    if unseen and cfg.layouts > min(VALIDATION_LAYOUTS[0], TEST_LAYOUTS[0]):
        raise ValueError(f"{name} trained on layouts 0-{cfg.layouts - 1}, which hold the layouts it would be "
                         f"chosen and tested on ({VALIDATION_LAYOUTS[0]}.., {TEST_LAYOUTS[0]}..)")
    if out.exists() and any(out.iterdir()):
        if not (out / "EVAL.json").is_file():
            raise ValueError(f"{out} holds something other than a shipped model: choose another --out")
        shutil.rmtree(out / runfolder.CHECKPOINTS, ignore_errors=True)  # replacing a shipped model

    envs: list[UAVNavEnv] = []

    def on(first: int = 0, n: int = 1) -> UAVNavEnv:
        envs.append(UAVNavEnv(run["env"], layout_seed=first, layouts=n, **cfg.env_options()))
        return envs[-1]

    def fly(ck: Path, env: UAVNavEnv, n: int, seed: int):
        return run_episodes(env, AgentPolicy(checkpoint.load_agent(ck, seed=seed)), n, seed)

    env = on()
    chooser, n_choose = (on(*VALIDATION_LAYOUTS), VALIDATION_LAYOUTS[1] * layout_episodes) if unseen \
        else (env, episodes)
    validation = {}
    for ck in cks:
        r = fly(ck, chooser, n_choose, VALIDATION_SEED)
        validation[ck.name] = r.success_rate
        log(f"{name} {ck.name}: {r.success_rate:.0%} on {n_choose} validation episodes"
            + (f" (layouts {VALIDATION_LAYOUTS[0]}-{sum(VALIDATION_LAYOUTS) - 1})" if unseen else ""))
    best = max(cks, key=lambda ck: (validation[ck.name], ck.name))  # ties: the newer
    shipped = checkpoint.save_policy(best, out)
    test = fly(out, env, episodes, 0)
    steps = int(checkpoint.read_state(best)["step"])
    doc = {**run, "layout_seed": 0, **test.to_dict(), "trained": f"{how}, {steps:,} env steps",
           "selected": {"from": str(best), "validation_seed": VALIDATION_SEED, "validation_success": validation,
                        **({"validation_layouts": list(VALIDATION_LAYOUTS)} if unseen else {})},
           "command": f"navctl eval --checkpoint {out} --env {run['env']} --episodes {episodes} --seed 0"}
    doc.pop("outcomes", None)
    if unseen:
        first, n = TEST_LAYOUTS
        far = fly(out, on(first, n), n * layout_episodes, 0).to_dict()
        far.pop("outcomes", None)
        doc["unseen_layouts"] = {"layout_seed": first, "layouts": n, **far,
                                 "command": f"navctl eval --checkpoint {out} --env {run['env']} --layout-seed {first} "
                                            f"--layouts {n} --episodes {n * layout_episodes} --seed 0"}
        log(f"{name}: {far['success_rate']:.0%} on {n * layout_episodes} episodes of the unseen layouts "
            f"{first}-{first + n - 1}")
    for e in envs:
        e.close()
    write_atomic(out / "EVAL.json", json.dumps(doc, indent=2) + "\n")
    log(f"{name}: shipped {best.name} as {shipped}: {test.success_rate:.0%} on the {episodes} test episodes")
    return doc


# ---------------------------------------------------------------------------
# the report: figures and tables from whatever runs have finished

# the paper's numbers (Tables II and III, and HTARADrQ's success in IV-B)
PAPER_TABLE_II = {"sac": (37, 47, 69), "drq": (45, 59, 81), "adrq": (53, 72, 95), "taradrq": (66, 80, 104),
                  "htaradrq": (71, 88, 111)}
PAPER_TABLE_III = dict(zip(TABLE_III.values(), ((72, 71, 75), (74, 75, 78), (78, 77, 80), (82, 81, 84),
                                                (77, 79, 81), (87, 84, 88))))


RATES = ("success_rate", "collision_rate", "timeout_rate")   # a test's outcomes, Fig. 6's bars


def _tests(root: Path, spec: RunSpec) -> dict[tuple[str, int], dict]:
    """The run's current final tests, each naming its checkpoint relative to
    `root` (`<run>/checkpoints/step_N`): the record travels to machines where
    the root lives elsewhere, and a path of the machine that tested it would
    say nothing there."""
    folder = root / spec.name
    tests = {(s, k): json.loads(test_file(folder, s, k).read_text()) for s, k in spec.tests if _tested(folder, s, k)}
    for doc in tests.values():
        if doc.get("checkpoint"):
            doc["checkpoint"] = _relative(Path(doc["checkpoint"]), root)
    return tests


def _relative(path: Path, root: Path) -> str:
    try:
        return str(path.resolve().relative_to(root.resolve()))
    except ValueError:   # tested elsewhere than under root: kept as it was
        return str(path)


# ---------------------------------------------------------------------------
# the record: what a report stated, kept in git beside it
#
# Run folders hold checkpoints and replay (hundreds of MB a run) and stay on
# the machine that trained them; a new machine starts without them. The
# report's results.json is the record that travels: each run's progress,
# final tests and evaluation curve. A later report (or run) on a machine
# that lacks a folder takes the run from the record rather than losing it.

@dataclass
class Recorded:
    row: dict                                   # the run's `progress` row
    tests: dict[tuple[str, int], dict]          # (scene, layout) -> its test-*.json
    curve: list[tuple[int, float]] | None       # Fig. 5's evaluations; None: not on record


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value or abs(value) == float("inf"):
        raise ValueError(f"{what} is {value!r}, not a finite number")
    return value


def recorded(path: Path, budget: int | None = None, protocol_name: str | None = None) -> dict[str, Recorded]:
    """The runs a report wrote into `path` (its results.json), by name; {} if
    there is none. ValueError, naming what is wrong, for a file that is not
    such a record, or (given `budget`, `protocol_name`: a report about to
    rewrite it) is of another budget or protocol; a report never overwrites
    such a file. Without `budget` the rows still say how far each run got,
    which `finished` weighs against any budget. A record without a protocol
    is the paper's (the first kind there was). A row of a run the protocol
    no longer plans is refused unless it never started (skipped)."""
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, dict) or not isinstance(doc.get("runs"), list):
            raise ValueError("no list of runs")
        if budget is not None and doc.get("budget") != budget:
            raise ValueError(f"it is of a budget of {doc.get('budget')!r}, not {budget:,}: report at its budget "
                             "or to another --out")
        kind = doc.get("protocol", "paper")
        if kind not in PROTOCOLS or protocol_name not in (None, kind):
            raise ValueError(f"it is of the {kind!r} protocol, not {protocol_name!r}: report to another --out")
        planned = {r.name for r in protocol(kind)}
        out = {}
        for row in doc["runs"]:
            name = row.get("name") if isinstance(row, dict) else None
            if name not in planned and isinstance(row, dict) and row.get("steps") == 0 \
                    and row.get("tests_done") == [] and not doc.get("tests", {}).get(name):
                continue   # planned once and never started: the protocol has dropped it since
            if name not in planned:
                raise ValueError(f"run {name!r} is not in the protocol")
            _number(row.get("steps"), f"{name}'s steps")
            if not isinstance(row.get("tests_done"), list) or not isinstance(row.get("complete"), bool):
                raise ValueError(f"{name}'s row lacks tests_done / complete")
            tests = {}
            for key, test in doc.get("tests", {}).get(name, {}).items():
                scene, _, layout = key.partition("/")
                for k in RATES:
                    _number(test.get(k), f"{name}'s {k} on {key}")
                if test.get("mean_collision_steps", 0) is not None:   # Table II's; None: no crash
                    _number(test.get("mean_collision_steps"), f"{name}'s mean_collision_steps on {key}")
                if not isinstance(test.get("crash_steps", []), list):
                    raise ValueError(f"{name}'s crash_steps on {key} is not a list")
                for v in test.get("crash_steps", []):
                    _number(v, f"{name}'s crash_steps on {key}")
                tests[(scene, int(layout))] = test
            curve = doc.get("curves", {}).get(name)
            if curve is not None:
                curve = [(int(_number(s, f"{name}'s curve step")), float(_number(v, f"{name}'s curve value")))
                         for s, v in curve]
            out[name] = Recorded(row, tests, curve)
        return out
    except (ValueError, TypeError, AttributeError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise ValueError(f"{path} is not a report's record: {e}") from None


def standing(root: Path, spec: RunSpec, record: dict[str, Recorded]) -> tuple[dict, Recorded | None]:
    """How far a run got: its `progress` row here, or the record's where this
    machine's folder holds less (fewer steps, or as many and fewer tests),
    with that `Recorded` as the second item (None: the folder's)."""
    live, rec = progress(root, spec), record.get(spec.name)
    if rec is None or (live["steps"], len(live["tests_done"])) >= (rec.row["steps"], len(rec.row["tests_done"])):
        return live, None
    return rec.row, rec


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _cell(ours: tuple[float | None, int, int], paper: float | None, percent: bool) -> str:
    """`ours` is (mean, seeds tested, seeds planned): a mean over fewer seeds
    than the protocol's says so, so a one-seed figure never reads as three.
    A tested cell without a mean (Table II of runs that never crashed) reads
    "no crash", apart from "-", not tested."""
    mean, done, planned = ours
    fmt = (lambda v: f"{100 * v:.0f} %") if percent else (lambda v: f"{v:.1f}")
    if not done:
        mine = "-"
    else:
        mine = ("no crash" if mean is None else fmt(mean)) + (f" [{done} of {planned} seeds]" if done < planned else "")
    return mine if paper is None else f"{mine} ({paper}{' %' if percent else ''})"


def _outcomes_cell(docs: list[dict], planned: int) -> str:
    """Fig. 6's bars as figures, "97 / 3 / 0 %", mean over the seeds tested
    (said when fewer than planned, as `_cell` does); "-": not tested."""
    if not docs:
        return "-"
    rates = " / ".join(f"{100 * _mean([d[k] for d in docs]):.0f}" for k in RATES)
    return f"{rates} %" + (f" [{len(docs)} of {planned} seeds]" if len(docs) < planned else "")


def _attention(root: Path, out: Path, tests: dict, drawable: set[str]) -> list[str]:
    """Figs. 7-9: flying straight, turning and near an obstacle, drawn from
    each scene's tested htaradrq run (seed 0), on its first test episode;
    a run in the record alone (`drawable` lacks it) keeps the figures an
    earlier report drew from its checkpoint."""
    from navctl.common.algorithm import checkpoint
    from navctl.common.figures import MOMENTS, attention_moment
    from navctl.common.sim.env import UAVNavEnv

    lines = []
    for scene in SCENES:
        name = f"htaradrq-{scene}-s0"
        if (scene, 0) in tests[name] and name in drawable:
            agent = checkpoint.load_agent(root / name)
            env = UAVNavEnv(scene, **agent.cfg.env_options())
            for moment in MOMENTS:
                attention_moment(agent, env, 0, moment, out / f"attention-{scene}-{moment}.png")
            env.close()
        elif not all((out / f"attention-{scene}-{moment}.png").is_file() for moment in MOMENTS):
            continue
        lines += [" ".join(f"![{moment} {scene}](attention-{scene}-{moment}.png)" for moment in MOMENTS), ""]
    return lines


def _curve(folder: Path) -> list[tuple[int, float]] | None:
    from navctl.learner.metrics import eval_curve

    try:
        return eval_curve(folder)[1]
    except ValueError:  # not trained here
        return None


def fig5_groups(runs: list[RunSpec], state: dict[str, dict], curves: dict[str, list | None],
                budget: int) -> tuple[dict[str, list], dict[str, list]]:
    """Fig. 5's curves: those of finished runs by algorithm (their mean and
    spread are drawn), and each unfinished run's own, labelled with how far
    it got. A seed that has just started would otherwise cut its algorithm's
    mean down to the few steps every seed covers."""
    groups: dict[str, list] = {}
    partial: dict[str, list] = {}
    for r in runs:
        if not curves[r.name]:
            continue
        if finished(state[r.name], budget):
            groups.setdefault(r.label, []).append(curves[r.name])
        else:
            partial[f"{r.name} ({state[r.name]['steps']:,} steps, unfinished)"] = curves[r.name]
    return groups, partial


@dataclass
class Gathered:
    """Every run of a protocol as a report sees it: from its folder here, or
    from the previous report's record where this machine holds less of it."""

    runs: list[RunSpec]
    state: dict[str, dict]                           # name -> its `progress` row
    tests: dict[str, dict[tuple[str, int], dict]]    # name -> (scene, layout) -> test
    curves: dict[str, list | None]                   # name -> its evaluations
    from_record: list[str]

    def missing(self, budget: int) -> list[str]:
        return [n for n, st in self.state.items() if not finished(st, budget)]

    def footer(self, root: Path, budget: int) -> list[str]:
        """The report's last lines: what is not finished, what came from the record."""
        missing = self.missing(budget)
        got = [f"{n} ({self.state[n]['steps']:,} steps)" if self.state[n]["steps"] else n for n in missing]
        lines = ["", f"Not finished at this budget ({len(missing)} of {len(self.runs)}): " + (", ".join(got) or "none"),
                 ""]
        if self.from_record:
            lines += [f"Taken from the record (results.json), as {root} holds less of them: "
                      + ", ".join(self.from_record), ""]
        return lines

    def write_record(self, out: Path, protocol_name: str, budget: int) -> None:
        doc = {"protocol": protocol_name, "budget": budget, "runs": list(self.state.values()),
               "tests": {n: {f"{s}/{k}": d for (s, k), d in t.items()} for n, t in self.tests.items()},
               "curves": {n: c for n, c in self.curves.items() if c is not None}}
        write_atomic(out / "results.json", json.dumps(doc, indent=2) + "\n")


def gather(root: Path, out: Path, protocol_name: str, budget: int) -> Gathered:
    """The runs of a protocol for a report into `out` (see `Gathered`)."""
    runs = protocol(protocol_name)
    record = recorded(out / "results.json", budget, protocol_name)
    g = Gathered(runs, {}, {}, {}, [])
    for r in runs:
        g.state[r.name], rec = standing(root, r, record)
        if rec is None:
            g.tests[r.name], g.curves[r.name] = _tests(root, r), _curve(root / r.name)
        else:
            g.tests[r.name], g.curves[r.name] = rec.tests, rec.curve
            g.from_record.append(r.name)
    out.mkdir(parents=True, exist_ok=True)
    return g


def report(root: Path, out: Path, budget: int) -> dict:
    """Fig. 5 curves and Fig. 6 bars per scene, Tables II and III beside the
    paper's, unseen layouts and the joint run: `out/report.md` + figures +
    `out/results.json`. Runs not yet trained or tested are left out and named;
    a run this machine holds less of than the previous `out/results.json`
    recorded is taken from that record (see `recorded`)."""
    from navctl.common.figures import curves_figure, outcome_bars

    g = gather(root, out, "paper", budget)
    runs, state, tests, curves = g.runs, g.state, g.tests, g.curves
    lines = [f"# Results: the paper's experiments on A, B, C (`cpu` preset, budget {budget:,} env steps)", "",
             "Paper's numbers in parentheses where the rows match (AirSim scenes, 144x256 frames, their own "
             "training budget); ours: pybullet scenes, 36x64 frames, the distributed trainer, 100 test episodes "
             "per scene with random start and goal (the same episodes for every policy), mean over seeds (3 for "
             "htaradrq and drq on A, 1 elsewhere).", ""]
    bars, outcomes = [], {}
    compared = ("main", "baseline")
    for scene in SCENES:
        main = [r for r in runs if r.group == "main" and r.env == scene]
        groups, partial = fig5_groups(main, state, curves, budget)
        lost = [r.name for r in main if state[r.name]["steps"] > 0 and curves[r.name] is None]
        figure = out / f"curves-{scene}.png"
        keep = bool(lost) and figure.is_file()   # never redrawn with fewer runs than it was drawn from
        if groups and not keep:
            flat = {f"{p} (test)": tests[f"{p}-{scene}"][(scene, 0)]["success_rate"] for p in BASELINES
                    if (scene, 0) in tests[f"{p}-{scene}"]}
            curves_figure(groups, figure, "success rate (40 episodes)",
                          f"Fig. 5: evaluations during training, scene {scene} (budget {budget:,})", flat, partial)
        if figure.is_file():
            lines += [f"![curves {scene}]({figure.name})", ""]
        if lost:
            lines += [f"The evaluations of {', '.join(lost)} are not on record, so "
                      + ("this figure is the one an earlier report drew with them." if keep else
                         "they are not in this figure."), ""]
        for algo in BASELINES + ALGOS:
            planned = [r for r in runs if r.group in compared and r.env == scene and r.algo == algo]
            docs = [tests[r.name][(scene, 0)] for r in planned if (scene, 0) in tests[r.name]]
            outcomes[algo, scene] = (docs, len(planned))
            if docs:
                bars.append({"env": scene, "label": f"{algo} (n={len(docs)})",
                             **{k: _mean([d[k] for d in docs]) for k in RATES}})
    if bars:
        outcome_bars(bars, out / "outcomes.png", "Fig. 6: test episodes by outcome")
        lines += ["![outcomes](outcomes.png)", ""]
    lines += _attention(root, out, tests, {n for n in state if n not in g.from_record})

    def mean_of(algo: str, scene: str, key: str, group: str = "main") -> tuple[float | None, int, int]:
        planned = [r for r in runs if r.algo == algo and r.env == scene and r.group in (group, *compared)]
        vals = [tests[r.name][(scene, 0)][key] for r in planned if (scene, 0) in tests[r.name]]
        return _mean([v for v in vals if v is not None]), len(vals), len(planned)

    lines += ["## Fig. 6 in numbers: success / collision / timeout of the test episodes", "",
              "| algorithm | A | B | C |", "|---|---|---|---|"]
    for algo in BASELINES + ALGOS:
        lines.append(f"| {algo} | " + " | ".join(_outcomes_cell(*outcomes[algo, s]) for s in SCENES) + " |")
    lines += ["", "## Table II: flight steps of collision episodes", "", "| algorithm | A | B | C |", "|---|---|---|---|"]
    for algo in BASELINES + ALGOS:
        paper = PAPER_TABLE_II.get(algo, (None,) * len(SCENES))
        lines.append(f"| {algo} | " + " | ".join(_cell(mean_of(algo, s, "mean_collision_steps"), paper[i], False)
                                              for i, s in enumerate(SCENES)) + " |")
    lines += ["", "## Table III: success rate of the ablation rows", "",
              "| hierarchical | recurrence | attention | averaged | A | B | C |", "|---|---|---|---|---|---|---|"]
    for flags, spec in TABLE_III.items():
        marks = " | ".join("✓" if f else "-" for f in flags)
        lines.append(f"| {marks} | " + " | ".join(_cell(mean_of(spec, s, "success_rate", "ablation"),
                                                         PAPER_TABLE_III[spec][i], True)
                                                   for i, s in enumerate(SCENES)) + " |")
    lines += ["", "## Beyond the paper", "", "| policy | tested on | success | collision | timeout |", "|---|---|---|---|---|"]
    for r in runs:
        for (scene, layout), d in sorted(tests[r.name].items()):
            if layout or r.group == "joint":
                lines.append(f"| {r.name} | {scene}{f' layout {layout}' if layout else ''} | "
                             f"{100 * d['success_rate']:.0f} % | {100 * d['collision_rate']:.0f} % | "
                             f"{100 * d['timeout_rate']:.0f} % |")
    lines += g.footer(root, budget)
    write_atomic(out / "report.md", "\n".join(lines))
    g.write_record(out, "paper", budget)
    return {"report": str(out / "report.md"), "missing": g.missing(budget)}
