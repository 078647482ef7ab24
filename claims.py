"""The harder protocol's report (`navctl experiment report --protocol hard`):
every policy's test success on A-hard and B-hard with its 95 % interval, and
for each claim of the paper these runs can test, whether it holds, does not
hold, or cannot be decided at this budget.

Seeds are pooled: a policy's success is its successes over all its seeds'
test episodes (3 x 100 for the policies with three seeds), so the interval
is that of the episodes and does not include how much seeds differ; each
seed's figure stands beside it, so a reader sees that spread too. A claim
"X above Y" holds where the 95 % interval of X's figure less Y's lies above
zero, does not hold where it lies below (the opposite order, with the same
confidence), and cannot be decided where it straddles zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from navctl.common.evaluation import difference_interval, mean_difference_interval, wilson_interval
from navctl.common.files import write_atomic
from navctl.experiment import (BASELINES, HARD_SCENES, PROTOCOLS, TEST_EPISODES, VARIANTS, Gathered, fig5_groups,
                               finished, gather)


@dataclass(frozen=True)
class Claim:
    """A claim that `better` lies above `worse` in `measure`: success (the
    test's success rate) or crash steps (Table II: flight steps of the
    episodes that crash, longer meaning the policy avoids obstacles longer)."""

    where: str
    text: str
    better: str
    worse: str
    measure: str = "success"


CLAIMS = (
    Claim("Fig. 5, Table III", "HTARADrQ succeeds more often than DrQ", "htaradrq", "drq"),
    Claim("Fig. 5, Table III", "the hierarchy adds: HTARADrQ above TARADrQ", "htaradrq", "taradrq"),
    Claim("Fig. 5, Table III", "recurrence, attention and averaging add: TARADrQ above DrQ", "taradrq", "drq"),
    Claim("Fig. 5", "augmentation adds: DrQ above SAC", "drq", "sac"),
    Claim("Table II", "HTARADrQ's crashing episodes fly longer than DrQ's", "htaradrq", "drq", "crash steps"),
    Claim("Table II", "HTARADrQ's crashing episodes fly longer than TARADrQ's", "htaradrq", "taradrq",
          "crash steps"),
    Claim("Table II", "DrQ's crashing episodes fly longer than SAC's", "drq", "sac", "crash steps"),
    Claim("navctl", "fast-shared above the paper's HTARADrQ (the same updates)", "htaradrq-fast-shared", "htaradrq"),
    Claim("navctl", "fast-shared above DrQ (the same updates)", "htaradrq-fast-shared", "drq"),
    Claim("navctl", "three times the updates pay: fast-shared-x3 above fast-shared", "htaradrq-fast-shared-x3",
          "htaradrq-fast-shared"),
    Claim("navctl", "Table I's master schedule pays: fast-shared-x3 above fast-shared-x3-m1",
          "htaradrq-fast-shared-x3", "htaradrq-fast-shared-x3-m1"),
    Claim("navctl", "fast-shared-x3-m1 above DrQ (each sub-policy updated as DrQ is)", "htaradrq-fast-shared-x3-m1",
          "drq"),
    Claim("navctl", "fast-shared-x3-m1 above the paper's HTARADrQ", "htaradrq-fast-shared-x3-m1", "htaradrq"),
)

HOLDS, OPPOSITE, UNDECIDED = "holds", "does not hold (the opposite order)", "cannot be decided at this budget"


def verdict(interval: tuple[float, float]) -> str:
    """What a 95 % interval of "better less worse" says of the claim."""
    lo, hi = interval
    return HOLDS if lo > 0 else OPPOSITE if hi < 0 else UNDECIDED


@dataclass
class Pooled:
    """One policy on one scene: its finished seeds' tests taken together."""

    seeds: list[float]         # each seed's success rate
    successes: int
    episodes: int
    crash_steps: list[float]   # every crash's flight steps, all seeds
    planned: int               # seeds the protocol gives it

    @property
    def rate(self) -> float:
        return self.successes / self.episodes


def pooled(g: Gathered, budget: int, label: str, scene: str) -> Pooled | None:
    """`label`'s finished runs on `scene` pooled; None: none finished yet."""
    planned = [r for r in g.runs if r.label == label and r.env == scene]
    docs = [g.tests[r.name][(scene, 0)] for r in planned
            if finished(g.state[r.name], budget) and (scene, 0) in g.tests[r.name]]
    if not docs:
        return None
    successes = sum(round(d["success_rate"] * d["episodes"]) for d in docs)
    return Pooled([d["success_rate"] for d in docs], successes, sum(d["episodes"] for d in docs),
                  [s for d in docs for s in d.get("crash_steps", [])], len(planned))


def judge(claim: Claim, better: Pooled | None, worse: Pooled | None) -> tuple[str, str]:
    """(the difference with its interval, the verdict) of one claim on one scene."""
    if better is None or worse is None:
        return "-", "not yet run"
    if claim.measure == "success":
        lo, hi = difference_interval(better.successes, better.episodes, worse.successes, worse.episodes)
        d = round(100 * (better.rate - worse.rate))
        return f"{d:+d} point{'' if abs(d) == 1 else 's'} ({100 * lo:+.0f} to {100 * hi:+.0f})", verdict((lo, hi))
    interval = mean_difference_interval(better.crash_steps, worse.crash_steps)
    if interval is None:
        return "-", "cannot be decided (fewer than two crashes, or no crash steps on record)"
    diff = sum(better.crash_steps) / len(better.crash_steps) - sum(worse.crash_steps) / len(worse.crash_steps)
    return f"{diff:+.1f} steps ({interval[0]:+.1f} to {interval[1]:+.1f})", verdict(interval)


def _success_cell(p: Pooled | None) -> str:
    if p is None:
        return "-"
    lo, hi = wilson_interval(p.successes, p.episodes)
    seeds = "" if len(p.seeds) == 1 else " (seeds " + " / ".join(f"{100 * s:.0f}" for s in p.seeds) + ")"
    short = f" [{len(p.seeds)} of {p.planned} seeds]" if len(p.seeds) < p.planned else ""
    return f"{100 * p.rate:.0f} % ({100 * lo:.0f}-{100 * hi:.0f}){seeds}{short}"


def _crash_cell(p: Pooled | None) -> str:
    if p is None:
        return "-"
    if not p.crash_steps:
        return "no crash"
    return f"{sum(p.crash_steps) / len(p.crash_steps):.1f} ({len(p.crash_steps)} crashes)"


def hard_report(root: Path, out: Path, budget: int) -> dict:
    """`out/report.md` (success with intervals, crash steps, the claims'
    verdicts, Fig. 5's curves per scene) and `out/results.json`, its record."""
    from navctl.common.figures import curves_figure

    g = gather(root, out, "hard", budget)
    hard = PROTOCOLS["hard"]
    labels = list(dict.fromkeys(r.label for r in g.runs))
    table = {(label, s): pooled(g, budget, label, s) for label in labels for s in HARD_SCENES}
    flown = sorted({d["episodes"] for t in g.tests.values() for d in t.values()}) or [TEST_EPISODES]
    variants = "; ".join(f"{name}: `{' '.join(args)}`" for name, args in VARIANTS.items())
    lines = [f"# Results: the harder levels (`cpu` preset, budget {budget:,} env steps)", "",
             f"Every run trained by `navctl train --serial` at {', '.join(hard.settings)}, a variant with its own "
             f"arguments after these ({variants}); final test: "
             f"{' or '.join(map(str, flown))} episodes per scene with random start and goal (test seed 0, the same "
             "episodes for every policy). Success is "
             "pooled over the seeds finished, with its 95 % Wilson interval and each seed's own figure. "
             "A claim holds where the 95 % interval of the difference (Newcombe's score method for success, "
             "Welch's for crash steps) lies above zero, does not hold where it lies below, and cannot be decided "
             "where it straddles zero. Pooling counts episodes, not seeds: the interval does not include how "
             "much seeds differ.", ""]
    for scene in HARD_SCENES:
        main = [r for r in g.runs if r.group == "main" and r.env == scene]
        groups, partial = fig5_groups(main, g.state, g.curves, budget)
        if groups or partial:
            flat = {f"{p} (test)": table[p, scene].rate for p in BASELINES if table[p, scene]}
            curves_figure(groups, out / f"curves-{scene}.png", "success rate (40 episodes)",
                          f"evaluations during training, {scene} (budget {budget:,})", flat, partial)
        if (out / f"curves-{scene}.png").is_file():
            lines += [f"![curves {scene}](curves-{scene}.png)", ""]
    lines += ["## Success on the test episodes", "", "| policy | " + " | ".join(HARD_SCENES) + " |",
              "|---|" + "---|" * len(HARD_SCENES)]
    lines += [f"| {label} | " + " | ".join(_success_cell(table[label, s]) for s in HARD_SCENES) + " |"
              for label in labels]
    lines += ["", "## Table II: mean flight steps of the episodes that crash", "",
              "| policy | " + " | ".join(HARD_SCENES) + " |", "|---|" + "---|" * len(HARD_SCENES)]
    lines += [f"| {label} | " + " | ".join(_crash_cell(table[label, s]) for s in HARD_SCENES) + " |"
              for label in labels]
    lines += ["", "## The paper's claims", "", "| where | claim | " + " | ".join(HARD_SCENES) + " |",
              "|---|---|" + "---|" * len(HARD_SCENES)]
    for c in CLAIMS:
        cells = []
        for s in HARD_SCENES:
            diff, said = judge(c, table[c.better, s], table[c.worse, s])
            cells.append(f"{diff}: **{said}**" if diff != "-" else said)
        lines.append(f"| {c.where} | {c.text} | " + " | ".join(cells) + " |")
    lines += g.footer(root, budget)
    write_atomic(out / "report.md", "\n".join(lines))
    g.write_record(out, "hard", budget)
    return {"report": str(out / "report.md"), "missing": g.missing(budget)}
