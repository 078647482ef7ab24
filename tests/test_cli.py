"""The `navctl` console script as a user types it (real subprocesses)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

NAVCTL = shutil.which("navctl") or str(Path(sys.executable).with_name("navctl"))


def navctl(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([NAVCTL, *args], capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_env_list_json_names_every_scene():
    out = json.loads(navctl("env", "list", "--json").stdout)
    ids = {s["key"]: s["id"] for s in out["scenes"]}
    assert ids["A"] == "navctl/ObstacleCourse-v0" and ids["B"] == "navctl/Corridor-v0"
    assert ids["C"] == "navctl/PowerPlant-v0"
    assert out["defaults"]["height"] == 144 and out["defaults"]["width"] == 256
    table = navctl("env", "list").stdout
    assert "PowerPlant" in table and "yaw rate +-60 deg/s" in table


def test_env_show_writes_a_png(tmp_path):
    out = tmp_path / "b.png"
    navctl("env", "show", "--env", "B", "--out", str(out), "--height", "36", "--width", "64")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_env_rollout_prints_rates_and_writes_json(tmp_path):
    out = tmp_path / "r.json"
    proc = navctl("env", "rollout", "--env", "A", "--policy", "greedy", "--episodes", "5",
                  "--height", "36", "--width", "64", "--out", str(out))
    assert "success" in proc.stdout and "collision" in proc.stdout
    r = json.loads(out.read_text())
    assert r["episodes"] == 5 and r["policy"] == "greedy"
    assert r["success_rate"] + r["collision_rate"] + r["timeout_rate"] == pytest.approx(1.0)


def test_bench_env_writes_figures(tmp_path):
    out = tmp_path / "bench.json"
    proc = navctl("bench", "env", "--scenes", "A", "--steps", "30", "--json", str(out))
    assert "ratio" in proc.stdout
    report = json.loads(out.read_text())
    sizes = {(r["height"], r["width"]) for r in report["results"]}
    assert sizes == {(144, 256), (36, 64)}
    for r in report["results"]:   # figures only, no speed asserted: the machine may be busy
        assert r["env_steps_per_s"] > 0 and r["bare_render_ms"] > 0 and r["steps"] >= 30
        assert r["renders"] == r["steps"] + r["episodes"] + 1   # every pose the env rendered, resets included
        assert r["overhead_ratio"] == pytest.approx(r["step_ms"] * r["steps"] / (r["bare_render_ms"] * r["renders"]))


@pytest.mark.parametrize("args,message", [
    (("env", "rollout", "--env", "Q", "--episodes", "1"), "unknown scene 'Q'"),
    (("env", "rollout", "--env", "A", "--policy", "oracle", "--height", "36", "--width", "64"),
     "unknown baseline policy"),
    (("actors", "--n", "1", "--run", "r", "--connect", "garbage"), "Endpoints must be of the form"),
    (("actors", "--n", "2", "--run", "r", "--env", "A,B,C"), "2 actor(s) cannot fly 3 scenes"),
])
def test_bad_arguments_exit_2_with_a_clear_message(args, message):
    proc = navctl(*args, check=False)
    assert proc.returncode == 2 and message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_train_refuses_fewer_actors_than_scenes_before_any_work(tmp_path):
    """Actor i flies scene i mod 3: two actors on A,B,C would never fly C."""
    out = tmp_path / "joint"
    proc = navctl("train", "--env", "A,B,C", "--actors", "2", "--out", str(out), check=False)
    assert proc.returncode == 2 and "cannot fly 3 scenes" in proc.stderr and not out.exists()


@pytest.mark.parametrize("args", [
    ("zenoh-config", "--role", "actor", "--out", "{blocked}/actor.json5"),
    ("train", "--set", "total_steps=10", "--out", "{blocked}/run"),
    ("export", "-c", "models/htaradrq-A-cpu", "--onnx", "{blocked}/policy.onnx"),
])
def test_a_path_that_cannot_be_written_exits_2_naming_it(tmp_path, args):
    """Under a regular file no folder can be made: one line names the path."""
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    root = Path(__file__).resolve().parent.parent
    proc = navctl(*(str(root / a) if a.startswith("models/") else a.format(blocked=blocked) for a in args),
                  check=False)
    assert proc.returncode == 2 and str(blocked) in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_bench_learner_writes_update_rates(tmp_path):
    out = tmp_path / "learner.json"
    proc = navctl("bench", "learner", "--preset", "cpu", "--algo", "htaradrq", "--seconds", "1", "--json", str(out))
    assert "sub-policy updates/s" in proc.stdout and "batch 32, 36x64" in proc.stdout
    row = json.loads(out.read_text())["results"][0]
    assert row["sub_updates_per_s"] > 0 and row["master_updates_per_s"] > 0 and row["averaged_k"] == 5


def test_plot_bars_takes_labels(tmp_path):
    greedy = tmp_path / "greedy.json"
    navctl("env", "rollout", "--env", "open", "--episodes", "2", "--height", "16", "--width", "24",
           "--out", str(greedy))
    png = tmp_path / "bars.png"
    navctl("plot", "bars", str(greedy), str(greedy), "--label", "one", "--label", "two", "--out", str(png))
    assert png.read_bytes()[:4] == b"\x89PNG"
    proc = navctl("plot", "bars", str(greedy), "--label", "one", "--label", "two", "--out", str(png), check=False)
    assert proc.returncode == 2 and "2 --label for 1 files" in proc.stderr


def test_help_lists_every_command_with_its_summary_unbroken():
    """The listings join a docstring's wrapped lines (typer's rich markup kept
    them, and every summary broke mid-sentence)."""
    def listing(*group: str) -> list[str]:
        proc = subprocess.run([NAVCTL, *group, "--help"], capture_output=True, text=True, timeout=60,
                              env={**os.environ, "COLUMNS": "200"})
        assert proc.returncode == 0, proc.stderr
        return proc.stdout.splitlines()

    assert any("train " in line and "local actor processes over a loopback Zenoh bus (no router)" in line
               for line in listing())
    assert any("fly " in line and "simulated sensors -> bus -> pilot -> bus -> bridge -> MAVLink" in line
               for line in listing("deploy"))
    assert any("each logging to ROOT/NAME.log" in line for line in listing("experiment", "run"))
