"""The paper's experiment protocol: what it contains, and one tiny run
trained, resumed and tested through `navctl experiment`."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from navctl.common.threads import available_cores
from navctl.experiment import TABLE_III, _cell, protocol
from test_cli import navctl


def test_the_protocol_holds_the_papers_runs():
    runs = {r.name: r for r in protocol()}
    assert len(runs) == len(protocol()), "run names are unique"
    for algo in ("sac", "drq", "adrq", "taradrq", "htaradrq"):
        for env in "ABC":
            assert f"{algo}-{env}-s0" in runs
    assert {"htaradrq-A-s1", "htaradrq-A-s2", "drq-A-s1", "drq-A-s2"} <= set(runs)
    for scene in "AB":  # Table III on A (the paper's minimum) and B
        ablation = {r.algo for r in runs.values() if r.group == "ablation" and r.env == scene} | {"drq", "htaradrq"}
        assert ablation == set(TABLE_III.values()) and len(TABLE_III) == 6
    assert runs["hierarchical-B-s0"].tests == [("B", 0)]
    joint = runs["htaradrq-ABC-s0"]
    assert joint.env == "A,B,C" and [s for s, _ in joint.tests] == ["A", "B", "C"]
    assert runs["htaradrq-A-s0"].tests == [("A", 0), ("A", 1), ("A", 2), ("A", 3)]  # unseen layouts
    baselines = [r for r in runs.values() if r.group == "baseline"]
    assert {(r.algo, r.env) for r in baselines} == {(p, e) for p in ("random", "greedy") for e in "ABC"}
    assert not any(r.trains for r in baselines) and runs["greedy-A"].tests == runs["htaradrq-A-s0"].tests


def test_the_hard_protocol_holds_its_runs_and_trains_each_serially_at_a_quarter_ratio():
    from navctl.experiment import PROTOCOLS, find_run

    runs = {r.name: r for r in protocol("hard")}
    assert len(runs) == len(protocol("hard")) and not set(runs) & {r.name for r in protocol()}, "names never repeat"
    for env in ("A-hard", "B-hard"):
        for label, seeds in (("drq", 3), ("htaradrq", 3), ("htaradrq-fast-shared-x3-m1", 3),
                             ("htaradrq-fast-shared", 1), ("htaradrq-fast-shared-x3", 1), ("sac", 1), ("taradrq", 1)):
            assert [r.seed for r in runs.values() if r.label == label and r.env == env] == list(range(seeds))
        assert {f"greedy-{env}", f"random-{env}"} <= set(runs) and runs[f"greedy-{env}"].tests == [(env, 0)]
    hard, spec = PROTOCOLS["hard"], runs["htaradrq-fast-shared-x3-m1-B-hard-s2"]
    assert spec.algo == "htaradrq" and find_run(spec.name) == spec and find_run("sac-B-s0").protocol == "paper"
    assert hard.new_run(spec) == ["--algo", "htaradrq", "--env", "B-hard", "--preset", "cpu", "--seed", "2",
                                  "--set", "replay_ratio=0.25", "--variant", "fast", "--set", "shared_sub_replay=true",
                                  "--set", "replay_ratio=0.75", "--set", "master_ratio=1"]   # the variant's ratio wins
    assert hard.mode(spec, actors=2) == ["--serial"] and PROTOCOLS["paper"].mode(spec, actors=2) == ["--actors", "2"]
    with pytest.raises(ValueError, match="unknown protocol 'easy'; known: paper, hard"):
        protocol("easy")


def test_hard_runs_train_serially_and_report_intervals_and_verdicts(tmp_path):
    """Two tiny runs of the harder protocol, two at a time: each is one
    `navctl train --serial` process (its variant and ratio on its start-up
    line), and the report pools, bounds and judges what finished."""
    root, out = tmp_path / "hard", tmp_path / "r"
    navctl("experiment", "run", "--protocol", "hard", "--root", str(root), "--jobs", "2", "--budget", "300",
           "--test-episodes", "4", "--only", "htaradrq-fast-shared-x3-m1-B-hard-s0,drq-B-hard-s0,greedy-B-hard")
    log = (root / "htaradrq-fast-shared-x3-m1-B-hard-s0.log").read_text()
    threads = max(1, available_cores() // 2)     # no actors beside a serial run
    assert "train htaradrq on B-hard (cpu preset, fast variant" in log and "replay ratio 0.75, master ratio 1)" in log
    assert "train drq on B-hard (cpu preset, paper variant" in (root / "drq-B-hard-s0.log").read_text() and \
        "replay ratio 0.25" in (root / "drq-B-hard-s0.log").read_text()
    assert f"serial: {threads} torch thread(s) (--threads)" in log and "actor process" not in log
    assert json.loads((root / "htaradrq-fast-shared-x3-m1-B-hard-s0" / "config.json").read_text())["shared_sub_replay"]
    navctl("experiment", "report", "--protocol", "hard", "--root", str(root), "--budget", "300", "--out", str(out))
    text = (out / "report.md").read_text()
    tests = {n: json.loads((root / n / "test-B-hard.json").read_text())
             for n in ("drq-B-hard-s0", "htaradrq-fast-shared-x3-m1-B-hard-s0", "greedy-B-hard")}
    from navctl.common.evaluation import difference_interval, wilson_interval

    drq = tests["drq-B-hard-s0"]
    k = round(drq["success_rate"] * 4)
    lo, hi = wilson_interval(k, 4)
    assert f"| drq | - | {100 * k / 4:.0f} % ({100 * lo:.0f}-{100 * hi:.0f}) [1 of 3 seeds] |" in text
    assert len(drq["crash_steps"]) == round(drq["collision_rate"] * 4)
    fast = round(tests["htaradrq-fast-shared-x3-m1-B-hard-s0"]["success_rate"] * 4)
    lo, hi = difference_interval(fast, 4, k, 4)
    row = next(line for line in text.splitlines() if "fast-shared-x3-m1 above DrQ" in line)
    assert row.endswith(f"| not yet run | {100 * (fast - k) / 4:+.0f} points ({100 * lo:+.0f} to {100 * hi:+.0f}): "
                        "**cannot be decided at this budget** |"), row   # four episodes decide nothing
    assert "| HTARADrQ succeeds more often than DrQ | not yet run | not yet run |" in text
    record = json.loads((out / "results.json").read_text())
    assert record["protocol"] == "hard" and record["tests"]["drq-B-hard-s0"]["B-hard/0"]["crash_steps"] == \
        drq["crash_steps"]
    # the record names each tested checkpoint within the root, not by this machine's path to it
    assert Path(drq["checkpoint"]).is_absolute() and record["tests"]["drq-B-hard-s0"]["B-hard/0"]["checkpoint"] == \
        f"drq-B-hard-s0/checkpoints/{Path(drq['checkpoint']).name}"
    # the record is the hard protocol's: the paper's report never writes over it, nor reads it
    bad = navctl("experiment", "report", "--root", str(root), "--budget", "300", "--out", str(out), check=False)
    assert bad.returncode == 2 and "of the 'hard' protocol, not 'paper'" in bad.stderr
    assert json.loads((out / "results.json").read_text()) == record
    # a fresh machine reports the same from the record alone
    navctl("experiment", "report", "--protocol", "hard", "--root", str(tmp_path / "fresh"), "--budget", "300",
           "--out", str(out))
    again = (out / "report.md").read_text()
    assert again.split("## Success")[1].split("Not finished")[0] == text.split("## Success")[1].split("Not finished")[0]


def test_claims_hold_fail_or_stay_open_by_where_the_interval_lies():
    from navctl.claims import CLAIMS, HOLDS, OPPOSITE, UNDECIDED, Pooled, judge

    success, crash = CLAIMS[0], next(c for c in CLAIMS if c.measure == "crash steps")
    many, few = Pooled([0.9, 0.8, 0.85], 255, 300, [], 3), Pooled([0.7, 0.7, 0.75], 215, 300, [], 3)
    assert judge(success, many, few)[1] == HOLDS and judge(success, few, many)[1] == OPPOSITE
    assert judge(success, many, Pooled([0.84], 84, 100, [], 1))[1] == UNDECIDED
    assert judge(success, many, None) == ("-", "not yet run")
    long, short = Pooled([0.5], 50, 100, [40, 44, 52, 60] * 10, 1), Pooled([0.5], 50, 100, [10, 14, 12, 16] * 10, 1)
    diff, said = judge(crash, long, short)
    assert said == HOLDS and diff.startswith("+36.0 steps (")
    assert "cannot be decided" in judge(crash, long, Pooled([1.0], 100, 100, [], 1))[1]


def test_table_cells_tell_untested_from_never_crashed_and_name_missing_seeds():
    assert _cell((None, 0, 1), 81, False) == "- (81)"                   # not tested yet
    assert _cell((None, 1, 1), 81, False) == "no crash (81)"            # tested, no collision episode
    assert _cell((12.44, 1, 3), None, False) == "12.4 [1 of 3 seeds]"
    assert _cell((0.97, 3, 3), 72, True) == "97 % (72 %)"


def test_fig5_averages_seeds_that_evaluated_near_not_at_the_same_steps():
    """Distributed runs evaluate at 5,024 in one seed and 5,056 in another
    (and once more at each resume): the seeds' mean must still be drawn."""
    import numpy as np

    from navctl.common.figures import seed_spread

    a = [(5024, 0.5), (10048, 0.9), (15008, 1.0)]
    b = [(5056, 0.7), (9984, 0.7), (12000, 0.8), (15040, 0.9)]
    steps, mean, low, high = seed_spread([a, b])
    assert steps[0] == 5056 and steps[-1] == 15008 and len(steps) == 5  # the range both cover
    at_10048 = list(steps).index(10048)
    b_there = 0.7 + (10048 - 9984) / (12000 - 9984) * 0.1
    assert np.isclose(mean[at_10048], (0.9 + b_there) / 2) and np.isclose(high[at_10048], 0.9)
    assert np.all(low <= mean) and np.all(mean <= high)
    steps, mean, _, _ = seed_spread([a])
    assert list(steps) == [5024, 10048, 15008] and list(mean) == [0.5, 0.9, 1.0]  # one run: its own points
    assert len(seed_spread([a, []])[0]) == 0 and len(seed_spread([a, [(20000, 1.0)]])[0]) == 0


def test_fig5_averages_finished_seeds_and_draws_unfinished_ones_apart(tmp_path):
    """A seed that has just started must not cut its algorithm's mean down
    to its few steps: finished runs are averaged, the others drawn alone."""
    from navctl.experiment import fig5_groups, protocol

    runs = [r for r in protocol() if r.name in ("htaradrq-A-s0", "htaradrq-A-s1", "htaradrq-A-s2", "drq-A-s0")]
    done = {"complete": True, "group": "main", "steps": 1000}
    state = {"htaradrq-A-s0": done, "drq-A-s0": done, "htaradrq-A-s1": {**done, "complete": False, "steps": 600},
             "htaradrq-A-s2": {**done, "complete": False, "steps": 0}}
    full, started = [(500, 0.4), (1000, 0.9)], [(500, 0.2)]
    curves = {"htaradrq-A-s0": full, "drq-A-s0": full, "htaradrq-A-s1": started, "htaradrq-A-s2": None}
    groups, partial = fig5_groups(runs, state, curves, budget=1000)
    assert groups == {"htaradrq": [full], "drq": [full]}
    assert partial == {"htaradrq-A-s1 (600 steps, unfinished)": started}
    # at a larger budget nothing is finished: every run with a curve is drawn alone
    groups, partial = fig5_groups(runs, state, curves, budget=2000)
    assert groups == {} and len(partial) == 3
    from navctl.common.figures import curves_figure

    curves_figure(groups, tmp_path / "f.png", "success", "t", {"greedy": 0.3}, partial)
    assert (tmp_path / "f.png").stat().st_size > 10_000


def test_fig5_shades_each_spread_in_its_own_mean_s_colour():
    """Matplotlib gives fills a colour cycle of their own: unset, the second
    group's band came out in the first group's colour (it did in Fig. 5)."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgb

    from navctl.common.figures import draw_curves

    two_seeds = [[(0, 0.1), (10, 0.5)], [(0, 0.3), (10, 0.9)]]
    fig, ax = plt.subplots()
    draw_curves(ax, {"adrq": [two_seeds[0]], "drq": two_seeds, "htaradrq": two_seeds})
    lines = {line.get_label().split(" ")[0]: to_rgb(line.get_color()) for line in ax.get_lines()}
    bands = [tuple(band.get_facecolor()[0][:3]) for band in ax.collections]
    plt.close(fig)
    assert len(set(lines.values())) == 3 and len(bands) == 2        # one band per group of several seeds
    assert bands == [lines["drq"], lines["htaradrq"]]


def test_runs_train_two_at_a_time_resume_to_a_larger_budget_and_write_their_tests(tmp_path):
    root, kept = tmp_path / "paper", tmp_path / "r" / "results.json"   # the report's record, written below
    args = ["experiment", "run", "--root", str(root), "--actors", "1", "--test-episodes", "3", "--record", str(kept)]
    navctl(*args, "--only", "sac-B-s0,sac-C-s0,greedy-B", "--jobs", "2", "--budget", "300")
    plan = {r["name"]: r for r in json.loads(navctl("experiment", "plan", "--root", str(root), "--record", str(kept),
                                                    "--json").stdout)["runs"]}
    for name, scene in (("sac-B-s0", "B"), ("sac-C-s0", "C")):
        assert plan[name]["steps"] >= 300 and plan[name]["tests_done"] == [scene] and plan[name]["complete"]
        log = (root / f"{name}.log").read_text()    # with --jobs each run logs to its own file
        # an equal share of the cores left after both jobs' actor and evaluator
        threads = max(1, (available_cores() - 2 * 2) // 2)
        assert f"train sac on {scene}" in log and f"learner: {threads} torch thread(s) (--threads)" in log
    assert plan["greedy-B"]["complete"] and plan["greedy-B"]["steps"] == 0      # a baseline: tested, not trained
    greedy = json.loads((root / "greedy-B" / "test-B.json").read_text())
    assert greedy["policy"] == "greedy" and greedy["episodes"] == 3 and greedy["seed"] == 0
    row = plan["sac-B-s0"]
    args += ["--only", "sac-B-s0"]
    test = json.loads((root / "sac-B-s0" / "test-B.json").read_text())
    assert test["episodes"] == 3 and test["algo"] == "sac" and test["env"] == "B"
    first = row["steps"]        # actors overshoot a budget by what is in flight
    resumed = navctl(*args, "--budget", str(first + 300), "--threads", "1").stdout   # resumes, does not restart
    assert "train sac on B" in resumed and " on A " not in resumed, "resumed on its own scene"
    assert "learner: 1 torch thread(s) (--threads)" in resumed, "--threads reaches the run's learner"
    row = next(r for r in json.loads(navctl("experiment", "plan", "--root", str(root), "--record", str(kept),
                                            "--json").stdout)["runs"] if r["name"] == "sac-B-s0")
    assert row["steps"] >= first + 300 and row["tests_done"] == ["B"]
    retested = json.loads((root / "sac-B-s0" / "test-B.json").read_text())["checkpoint"]
    assert retested != test["checkpoint"], "a larger budget makes the old test stale"
    with open(root / "sac-B-s0" / "metrics.jsonl", "a") as f:  # runs this short reach no 5,000-step evaluation
        for step, success in ((first, 0.25), (first + 300, 0.5)):
            f.write(json.dumps({"kind": "eval", "step": step, "success_rate": success}) + "\n")
    navctl("experiment", "report", "--root", str(root), "--budget", str(first + 300), "--out", str(tmp_path / "r"))
    assert (tmp_path / "r" / "curves-B.png").is_file() and not (tmp_path / "r" / "curves-A.png").exists()
    # ship: the best of the newest checkpoints on validation episodes, exported and tested
    model = tmp_path / "models" / "sac-B"
    navctl("experiment", "ship", "--root", str(root), "--run", "sac-B-s0", "--out", str(model), "--candidates", "2",
           "--episodes", "3")
    record = json.loads((model / "EVAL.json").read_text())
    assert record["algo"] == "sac" and record["env"] == "B" and record["episodes"] == 3
    assert len(record["selected"]["validation_success"]) == 2 and record["selected"]["validation_seed"] != 0
    assert sorted(f.name for f in model.rglob("*") if f.is_file()) == ["EVAL.json", "latest", "networks.safetensors",
                                                                        "state.json"]  # policy only
    retest = json.loads(navctl("eval", "-c", str(model), "--env", "B", "--episodes", "3", "--seed", "0",
                               "--json").stdout)
    assert retest["success_rate"] == record["success_rate"], "EVAL.json is what navctl eval measures"
    refused = navctl("experiment", "ship", "--root", str(root), "--run", "sac-B-s0", "--out", str(tmp_path),
                     check=False)                                             # never over a folder of other things
    assert refused.returncode == 2 and "other than a shipped model" in refused.stderr and (root / "sac-B-s0").is_dir()
    text = (tmp_path / "r" / "report.md").read_text()
    assert "| sac | - (37) | " in text or "| sac | - (37) |" in text     # no crash on A: not trained there
    assert (tmp_path / "r" / "outcomes.png").stat().st_size > 1000
    not_finished = text.split("Not finished")[1]
    assert "sac-B-s0" not in not_finished and "greedy-B" not in not_finished and "greedy-A" in not_finished
    crash = greedy["mean_collision_steps"]
    assert f"| greedy | - | {'no crash' if crash is None else f'{crash:.1f}'} | - |" in text   # Table II, no paper row
    bad = navctl("experiment", "run", "--root", str(root), "--only", "nope-A-s0", check=False)
    assert bad.returncode == 2 and "not in the paper protocol: nope-A-s0" in bad.stderr
    _a_new_machine_reports_and_runs_from_the_record(tmp_path, kept, first + 300, text)


def _a_new_machine_reports_and_runs_from_the_record(tmp_path, record, budget: int, text: str) -> None:
    """A machine without the run folders (a fresh clone): the report keeps
    every run the record holds, `plan` shows them, and `run` does not train
    a finished one again unless --only names it."""
    fresh = tmp_path / "fresh"
    doc = json.loads(record.read_text())
    assert doc["curves"]["sac-B-s0"][-1] == [budget, 0.5] and doc["curves"]["sac-C-s0"] == []
    navctl("experiment", "report", "--root", str(fresh), "--budget", str(budget), "--out", str(record.parent))
    again = (record.parent / "report.md").read_text()
    assert again.split("## Table II")[1].split("## Beyond")[0] == text.split("## Table II")[1].split("## Beyond")[0]
    assert "Taken from the record" in again and "sac-B-s0" in again.split("Taken from the record")[1]
    assert "not on record" not in again and json.loads(record.read_text())["curves"] == doc["curves"]
    # a record from before curves were kept: Fig. 5 is not redrawn without them, and the report says so
    figure = (record.parent / "curves-B.png").read_bytes()
    record.write_text(json.dumps({k: v for k, v in doc.items() if k != "curves"}))
    navctl("experiment", "report", "--root", str(fresh), "--budget", str(budget), "--out", str(record.parent))
    assert (record.parent / "curves-B.png").read_bytes() == figure
    assert "sac-B-s0 are not on record, so this figure is the one an earlier report drew" in \
        (record.parent / "report.md").read_text()
    plan = {r["name"]: r for r in json.loads(navctl("experiment", "plan", "--root", str(fresh), "--budget", str(budget),
                                                    "--record", str(record), "--json").stdout)["runs"]}
    assert plan["sac-B-s0"]["complete"] and plan["sac-B-s0"]["source"] == str(record)
    assert plan["greedy-A"]["source"] == str(fresh) and not plan["greedy-A"]["complete"]
    out = navctl("experiment", "run", "--root", str(fresh), "--group", "baseline", "--budget", str(budget),
                 "--record", str(record), "--test-episodes", "2").stdout
    assert "greedy-B: finished on the record" in out and not (fresh / "greedy-B").exists()
    assert json.loads((fresh / "random-B" / "test-B.json").read_text())["episodes"] == 2
    out = navctl("experiment", "run", "--root", str(fresh), "--only", "random-C, greedy-B,random-C", "--budget",
                 str(budget), "--record", str(record), "--test-episodes", "1").stdout   # --only names it: rerun
    assert out.index("random-C: done") < out.index("greedy-B: final test") and out.count("random-C: done") == 1
    assert json.loads((fresh / "greedy-B" / "test-B.json").read_text())["episodes"] == 1


@pytest.mark.parametrize("damage", ["not json", "another protocol", "wrong budget", "nan", "infinite",
                                    "unknown run"])
def test_a_damaged_record_stops_the_report_and_is_left_as_it_was(tmp_path, damage):
    out = tmp_path / "r"
    out.mkdir()
    good = {"budget": 500, "runs": [{"name": "greedy-B", "algo": "greedy", "env": "B", "seed": 0,
                                     "group": "baseline", "steps": 0, "tests_done": ["B"], "complete": True}],
            "tests": {"greedy-B": {"B/0": {"success_rate": 0.1, "collision_rate": 0.9, "timeout_rate": 0.0,
                                             "mean_collision_steps": 12.5}}}}
    text = {"not json": '{"budget": 500, "runs": [',
            "another protocol": json.dumps({**good, "protocol": "hard"}),
            "wrong budget": json.dumps({**good, "budget": 100}),
            "nan": json.dumps(good).replace("0.1", "NaN"),
            "infinite": json.dumps(good).replace("12.5", "Infinity"),
            "unknown run": json.dumps(good).replace('"greedy-B", "algo"', '"greedy-Z", "algo"')}[damage]
    (out / "results.json").write_text(text)
    commands = [["report", "--out", str(out)], ["plan", "--record", str(out / "results.json")],
                ["run", "--group", "baseline", "--record", str(out / "results.json")]]
    for cmd in commands[:1] if damage == "wrong budget" else commands:   # plan and run weigh steps, not budgets
        bad = navctl("experiment", *cmd, "--root", str(tmp_path / "paper"), "--budget", "500", check=False)
        assert bad.returncode == 2 and "is not a report's record" in bad.stderr
    assert (out / "results.json").read_text() == text and sorted(p.name for p in out.iterdir()) == ["results.json"]
    if damage == "nan":  # and the good record is taken: a run this machine has not, reported from the record,
        dropped = {"name": "dropped-B-s0", "algo": "drq", "env": "B", "seed": 0, "group": "main", "steps": 0,
                   "tests_done": [], "complete": False}    # beside a run the protocol planned once, never started
        (out / "results.json").write_text(json.dumps({**good, "runs": good["runs"] + [dropped]}))
        navctl("experiment", "report", "--out", str(out), "--root", str(tmp_path / "paper"), "--budget", "500")
        assert "| greedy | - | 12.5 | - |" in (out / "report.md").read_text()


def test_a_torn_final_test_is_flown_again_not_trusted_or_fatal(tmp_path):
    """A test file cut short by a kill (written atomically now, but older
    ones or another tool's) is no test: plan shows it missing, run flies it
    over it, report goes on."""
    root, record = tmp_path / "paper", tmp_path / "r" / "results.json"
    (root / "greedy-B").mkdir(parents=True)
    (root / "greedy-B" / "test-B.json").write_text('{"checkpoint": "", "success_ra')
    plan = {r["name"]: r for r in json.loads(navctl("experiment", "plan", "--root", str(root), "--record",
                                                    str(record), "--json").stdout)["runs"]}
    assert not plan["greedy-B"]["complete"]
    navctl("experiment", "report", "--root", str(root), "--budget", "500", "--out", str(record.parent))
    navctl("experiment", "run", "--root", str(root), "--only", "greedy-B", "--record", str(record),
           "--test-episodes", "1")
    test = json.loads((root / "greedy-B" / "test-B.json").read_text())
    assert test["episodes"] == 1 and test["policy"] == "greedy"
    assert not list(root.rglob("*.tmp")), "the atomic write leaves no temporary file"


def test_report_draws_attention_and_fills_tables_from_tested_runs(tmp_path):
    """A tested htaradrq run (the shipped A policy, tested for real on 3
    episodes) fills its cells and gets its attention figures."""
    import shutil
    from pathlib import Path

    model = Path(__file__).resolve().parent.parent / "models" / "htaradrq-A-cpu"
    run = tmp_path / "paper" / "htaradrq-A-s0"
    shutil.copytree(model, run)
    navctl("eval", "-c", str(run), "--env", "A", "--episodes", "3", "--seed", "0", "--out", str(run / "test-A.json"))
    navctl("experiment", "report", "--root", str(tmp_path / "paper"), "--budget", "60000", "--out",
           str(tmp_path / "r"))
    text = (tmp_path / "r" / "report.md").read_text()
    success = json.loads((run / "test-A.json").read_text())["success_rate"]
    # one of htaradrq's three seeds on A: the cell says so
    assert f"| ✓ | ✓ | ✓ | ✓ | {100 * success:.0f} % [1 of 3 seeds] (87 %) |" in text
    test = json.loads((run / "test-A.json").read_text())
    rates = " / ".join(f"{100 * test[k]:.0f}" for k in ("success_rate", "collision_rate", "timeout_rate"))
    assert f"| htaradrq | {rates} % [1 of 3 seeds] | - | - |" in text.split("## Fig. 6 in numbers")[1]
    for moment in ("straight", "turn", "near"):
        assert (tmp_path / "r" / f"attention-A-{moment}.png").stat().st_size > 1000
    assert "htaradrq-A-s0 (100,000 steps)" in text.split("Not finished")[1], "its unseen-layout tests are missing"


@pytest.mark.parametrize("how", ["sigint", "hours"])
def test_a_stop_reaches_the_trainer_which_checkpoints_before_the_protocol_exits(tmp_path, how):
    """SIGINT to `navctl experiment run` alone (not its process group, and
    taken by one of its threads other than the main one, as the kernel may
    hand it), or its `--hours` running out: the training child gets one
    SIGINT, checkpoints, and the parent exits 1 saying so."""
    import signal
    import subprocess
    import time

    from conftest import signal_another_thread
    from test_cli import NAVCTL

    root = tmp_path / "paper"
    apart = ["--record", str(tmp_path / "r.json")]   # not the repository's record
    # 36 s: after the trainer has started (the SIGINT case shows it running within ~15 s on 2 cores)
    limit = ["--hours", "0.01"] if how == "hours" else []
    proc = subprocess.Popen([NAVCTL, "experiment", "run", "--root", str(root), "--only", "sac-A-s0", "--actors", "1",
                             "--budget", "1000000", *apart, *limit], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        metrics = root / "sac-A-s0" / "metrics.jsonl"
        while time.monotonic() < deadline and not (metrics.is_file() and metrics.stat().st_size > 0):
            time.sleep(0.5)
        assert metrics.is_file(), "training never started"
        if how == "sigint":
            signal_another_thread(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, out
    assert "checkpoint at step" in out and "run again to continue" in out
    assert ("time limit of 0.01 h reached" in out) == (how == "hours"), out
    plan = json.loads(navctl("experiment", "plan", "--root", str(root), "--json", *apart).stdout)
    row = next(r for r in plan["runs"] if r["name"] == "sac-A-s0")
    assert row["steps"] > 0 and row["source"] == str(root)


def test_the_joint_run_trains_with_an_actor_per_scene(tmp_path):
    """`--actors 2` is the protocol's default; the A+B+C run needs three, or
    scene C is never flown in training."""
    from navctl.experiment import Launcher, run_one

    class Recording(Launcher):
        def __call__(self, *args: str, log_file=None) -> int:
            calls.append(args)
            return 130                                  # as if stopped at once

    calls: list[tuple[str, ...]] = []
    specs = {r.name: r for r in protocol()}
    for name in ("htaradrq-ABC-s0", "htaradrq-B-s0"):
        assert not run_one(tmp_path, specs[name], 1000, Recording(actors=2), log=lambda m: None)
    actors = [c[c.index("--actors") + 1] for c in calls]
    assert actors == ["3", "2"] and calls[0][calls[0].index("--env") + 1] == "A,B,C"
