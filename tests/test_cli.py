"""The `navctl` console script as a user types it (real subprocesses)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from navctl.common.evaluation import wilson_interval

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
    lo, hi = wilson_interval(round(5 * r["success_rate"]), 5)
    assert f"success {r['success_rate']:.0%} (95 % interval {lo:.0%}-{hi:.0%})" in proc.stdout
    assert r["success_rate"] + r["collision_rate"] + r["timeout_rate"] == pytest.approx(1.0)


def test_bench_env_writes_figures(tmp_path):
    out = tmp_path / "bench.json"
    proc = navctl("bench", "env", "--scenes", "A", "--steps", "30", "--out", str(out))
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


# The learner before its exact speed-ups, the baseline docs/performance.md
# measures against: a tree from before common/ had its rooms.
BEFORE_SPEED_UPS = "825bce9^"


def test_bench_learner_writes_update_rates_beside_the_code_before_the_speed_ups(tmp_path):
    """--against runs another checkout's update in a worker of its own, rounds
    interleaved, even one whose modules lived elsewhere (this checkout itself
    where there is no history to take that tree from); --dtype measures the
    encoder in each dtype side by side."""
    root = Path(__file__).resolve().parent.parent
    tree = root
    if subprocess.run(["git", "-C", str(root), "rev-parse", "--verify", "-q", BEFORE_SPEED_UPS],
                      capture_output=True).returncode == 0:
        tree = tmp_path / "before"
        tree.mkdir()
        archive = subprocess.run(["git", "-C", str(root), "archive", BEFORE_SPEED_UPS], capture_output=True,
                                 check=True)
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive.stdout, check=True)
    out = tmp_path / "learner.json"
    proc = navctl("bench", "learner", "--preset", "cpu", "--algo", "htaradrq", "--against", str(tree),
                  "--dtype", "float32,bfloat16", "--seconds", "0.5", "--rounds", "1", "--threads", "1",
                  "--out", str(out))
    assert "sub-policy updates/s" in proc.stdout and "batch 32, 36x64" in proc.stdout
    assert "speed-up over baseline" in proc.stdout
    rows = {r["variant"]: r for r in json.loads(out.read_text())["results"]}
    assert set(rows) == {"paper+float32", "paper+bfloat16", "baseline"}
    paper, baseline = rows["paper+float32"], rows["baseline"]
    assert paper["sub_updates_per_s"] > 0 and paper["master_updates_per_s"] > 0 and paper["averaged_k"] == 5
    assert paper["encoder_dtype"] == "float32" and rows["paper+bfloat16"]["encoder_dtype"] == "bfloat16"
    assert baseline["tree"] == str(tree) and baseline["sub_updates_per_s"] > 0
    assert paper["speedup_against"] == "baseline" and paper["sub_speedup"] == pytest.approx(
        paper["sub_updates_per_s"] / baseline["sub_updates_per_s"])
    refused = navctl("bench", "learner", "--dtype", "float16", check=False)
    assert refused.returncode == 2 and "net.encoder_dtype must be one of float32, bfloat16" in refused.stderr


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
    """The listings give each command's whole summary, one sentence joined
    from the docstring's wrapped lines and wrapped to the terminal, not cut."""
    def listing(*group: str) -> str:
        proc = subprocess.run([NAVCTL, *group, "--help"], capture_output=True, text=True, timeout=60,
                              env={**os.environ, "COLUMNS": "80"})
        assert proc.returncode == 0, proc.stderr
        return " ".join(proc.stdout.split())

    assert ("train Train one algorithm: a learner and N local actor processes over a loopback Zenoh bus (no "
            "router), or with --serial the one-process loop. env" in listing())
    assert "rates (Figure 6), flight steps" in listing()
    assert "fly The whole chain on this machine: simulated sensors -> bus -> pilot -> bus -> bridge -> MAVLink" in \
        listing("deploy")
    assert "each logging to ROOT/NAME.log" in listing("experiment", "run")
    assert "(Figure 5)" in listing("plot") and "(Figures 7-9)" in listing("plot")


def test_every_help_text_shows_every_option_whole_at_80_columns():
    """No option name, choice list or default is cut off in a narrow
    terminal (typer's rich tables cut them with an ellipsis)."""
    import typer

    from navctl.cli import app

    def walk(cmd, path: tuple[str, ...]):
        yield path, cmd
        for name, sub in getattr(cmd, "commands", {}).items():
            yield from walk(sub, (*path, name))

    seen = 0
    for path, cmd in walk(typer.main.get_command(app), ("navctl",)):
        ctx = cmd.context_class(cmd, info_name=" ".join(path), terminal_width=80, max_content_width=80)
        text = cmd.get_help(ctx)
        assert "\u2026" not in text and max(map(len, text.splitlines())) <= 80, (path, text)
        for param in cmd.params:
            for opt in (*param.opts, *param.secondary_opts):
                assert opt in text or isinstance(param, typer.core.TyperArgument), (path, opt)
        seen += 1
    assert seen > 40


# -- flags that would switch safety off ----------------------------------------

_BRIDGE = ["deploy", "bridge", "--vehicle", "v1", "--mavlink", "udpout:127.0.0.1:9"]
UNSAFE_FLAGS = [  # each once let a process start unsafe, divide by zero or flood
    (_BRIDGE + ["--max-speed", "nan"], "--max-speed must lie in [0, 3], got nan"),
    (_BRIDGE + ["--max-speed", "inf"], "--max-speed must lie in [0, 3], got inf"),
    (_BRIDGE + ["--max-speed", "50"], "--max-speed must lie in [0, 3]"),
    (_BRIDGE + ["--deadman", "nan"], "--deadman must lie in (0, 2]"),
    (_BRIDGE + ["--deadman", "inf"], "--deadman must lie in (0, 2]"),
    (_BRIDGE + ["--deadman", "-1"], "--deadman must lie in (0, 2]"),
    (_BRIDGE + ["--setpoint-hz", "nan"], "--setpoint-hz must lie in [10, 100]"),
    (_BRIDGE + ["--setpoint-hz", "inf"], "--setpoint-hz must lie in [10, 100]"),
    (_BRIDGE + ["--fence-radius", "nan"], "--fence-radius must lie in (0, 1000]"),
    (_BRIDGE + ["--fence-alt", "1e9"], "--fence-alt must lie in (0, 120]"),
    (_BRIDGE + ["--max-yaw-rate", "90"], "--max-yaw-rate must lie in (0, 60]"),
    (_BRIDGE + ["--failsafe-after", "nan"], "--failsafe-after must lie in (0, 30]"),
    (["deploy", "bridge", "--vehicle", "v1", "--mavlink", "udpout:127.0.0.1:0"], "a port in 1-65535"),
    (["deploy", "bridge", "--vehicle", "v1", "--mavlink", "/dev/navctl-no-such-tty"], "no such serial device"),
    (["deploy", "bridge", "--vehicle", "v1", "--mavlink", "carrier-pigeon"], "or a serial device"),
    (["deploy", "pilot", "-c", "x", "--vehicle", "v1", "--rate", "0"], "--rate must lie in (2, 50], got 0"),
    (["deploy", "pilot", "-c", "x", "--vehicle", "v1", "--rate", "-1"], "--rate must lie in (2, 50]"),
    (["deploy", "pilot", "-c", "x", "--vehicle", "v1", "--rate", "nan"], "--rate must lie in (2, 50]"),
    (["deploy", "sim-vehicle", "--vehicle", "v1", "--obs-hz", "0"], "--obs-hz must lie in (0, 100], got 0"),
    (["deploy", "sim-vehicle", "--vehicle", "v1", "--obs-hz", "inf"], "--obs-hz must lie in (0, 100]"),
    (["deploy", "sim-vehicle", "--vehicle", "v1", "--mavlink", "udpin:127.0.0.1:70000"], "a port in 1-65535"),
    (["deploy", "goal", "nan,3", "--vehicle", "v1"], "finite, within 10 km"),
    (["actors", "--n", "100000"], "--n must lie in [1, 128]"),
    (["train", "--out", "x", "--actors", "0"], "--actors must lie in [1, 128]"),
    (["learner", "up", "--out", "x", "--checkpoint-every", "nan"], "--checkpoint-every must lie in [1, 86400]"),
    (["status", "--wait", "inf"], "--wait must lie in [0.5, 600]"),
    (["train", "--out", "x", "--threads", "0"], "--threads must lie in [1, 1024]"),
    (["experiment", "run", "--hours", "nan"], "--hours must lie in (0, 10000]"),
    (["experiment", "run", "--protocol", "easy"], "unknown protocol 'easy'; known: paper, hard"),
    (["deploy", "sim-vehicle", "--vehicle", "v1", "--yaw", "nan"], "--yaw must lie in [-4, 4]"),
    (["deploy", "record", "--vehicle", "v1", "--out", "f.mcap", "--seconds", "nan"], "--seconds must lie in"),
]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("args,words", UNSAFE_FLAGS, ids=[" ".join(a[-2:]) for a, _ in UNSAFE_FLAGS])
def test_flags_that_would_switch_safety_off_are_refused_in_one_line(args, words):
    """Parsed by navctl's own command line in this process (a subprocess each
    would take minutes): exit 2, one line naming the flag and its range, and
    nothing started (a bridge that started would wait for MAVLink here)."""
    from typer.testing import CliRunner

    from navctl.cli import app

    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], result.stderr


def test_the_bridges_limits_hold_without_the_command_line():
    """A BridgeConfig built in code goes through the same hard limits."""
    from navctl.deploy.bridge import BridgeConfig

    for field, value in (("max_speed", float("nan")), ("deadman_s", float("inf")), ("setpoint_hz", 1e6),
                         ("max_clock_skew_s", -1.0)):
        with pytest.raises(ValueError, match=f"{field} must lie in"):
            BridgeConfig(**{field: value}).validate()
    BridgeConfig().validate()
