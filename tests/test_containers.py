"""The container files: Kubernetes manifests valid against Kubernetes'
schemas, every navctl command line in them and in the compose file one that
navctl's own command line accepts, the image's build context free of what a
checkout grows, and the learner resuming when its container restarts."""

from __future__ import annotations

import copy
import signal
import subprocess
from pathlib import Path

import pytest
import typer
import yaml
from test_cli import NAVCTL
from test_distributed import TINY_SETS

from navctl.cli import app

ROOT = Path(__file__).resolve().parent.parent
K8S = sorted((ROOT / "docker" / "k8s").glob("*.yaml"))
COMPOSE = ROOT / "docker" / "compose.yaml"


def parse(args: list[str]):
    """Parse `navctl ARGS` as the command line would, running nothing: the
    leaf command's context, or the CLI's usage error."""
    cmd, ctx, rest, name = typer.main.get_command(app), None, list(args), "navctl"
    while True:
        ctx = cmd.make_context(name, rest, parent=ctx)
        if not hasattr(cmd, "commands"):
            return ctx
        name, cmd, rest = cmd.resolve_command(ctx, [*ctx._protected_args, *ctx.args])


def k8s_documents() -> list[dict]:
    return [d for f in K8S for d in yaml.safe_load_all(f.read_text()) if d]


def command_lines() -> list[tuple[str, list[str]]]:
    """(where, navctl arguments) of every container in compose and k8s."""
    lines = [(f"compose {name}", svc["command"]) for name, svc in yaml.safe_load(COMPOSE.read_text())["services"].items()]
    for doc in k8s_documents():
        for c in doc.get("spec", {}).get("template", {}).get("spec", {}).get("containers", []):
            lines.append((f"k8s {doc['metadata']['name']}/{c['name']}", c["args"]))
    return lines


def test_kubernetes_manifests_are_valid_and_complete():
    import kubernetes_validate

    docs = k8s_documents()
    kinds = {(d["kind"], d["metadata"]["name"]) for d in docs}
    assert {("Service", "navctl-router"), ("Deployment", "navctl-router"), ("Deployment", "navctl-learner"),
            ("PersistentVolumeClaim", "navctl-runs"), ("Deployment", "navctl-actors")} <= kinds
    for doc in docs:
        kubernetes_validate.validate(doc, "1.30.0", strict=True)
    broken = copy.deepcopy(next(d for d in docs if d["kind"] == "Deployment"))
    broken["spec"]["replicas"] = "two"
    with pytest.raises(kubernetes_validate.ValidationError):   # the validator does refuse
        kubernetes_validate.validate(broken, "1.30.0", strict=True)
    learner = next(d for d in docs if d["metadata"]["name"] == "navctl-learner")["spec"]["template"]["spec"]
    mounts = {m["name"]: m["mountPath"] for m in learner["containers"][0]["volumeMounts"]}
    assert mounts["runs"] == "/data/runs" and {"persistentVolumeClaim": {"claimName": "navctl-runs"}}.items() <= \
        next(v for v in learner["volumes"] if v["name"] == "runs").items()


def test_every_container_command_line_is_one_navctl_accepts():
    lines = command_lines()
    assert len(lines) >= 7
    for where, args in lines:
        ctx = parse(args)
        if ctx.command.name == "up":   # a restarted learner container resumes its run
            assert ctx.params["resume_if_any"], where
    with pytest.raises(Exception, match="No such option"):   # and the parser does refuse
        parse(["learner", "up", "--run", "r", "--out", "x", "--resume-if-exists"])


def test_the_image_build_context_leaves_out_what_a_checkout_grows():
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".git", ".venv", "runs"} <= set(ignored)
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert "ARG BASE" in dockerfile and "FROM ${BASE}" in dockerfile
    assert not any(line.startswith("ENV") and "OMP_NUM_THREADS" in line for line in dockerfile.splitlines())
    assert "pip install -e" not in dockerfile   # models come as package data of a regular install
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    assert all(s.get("build") and s.get("image") == "navctl" for s in services.values())


def test_a_restarted_learner_resumes_its_run_and_a_fresh_one_starts(tmp_path):
    """`learner up --resume-if-any` on an empty folder starts the run; stopped
    (as a container is, with a signal) and started again, it resumes."""
    from navctl.common.wire.bus import free_tcp_endpoint

    out = tmp_path / "run"
    for turn in ("started", "resumed"):
        proc = subprocess.Popen([NAVCTL, "learner", "up", "--run", "c", "--out", str(out), "--resume-if-any",
                                 "--listen", free_tcp_endpoint(), *TINY_SETS], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if " up, listening on " in line:
                break
        proc.send_signal(signal.SIGTERM)
        rest = proc.communicate(timeout=60)[0]
        assert proc.returncode == 0, "".join(lines) + rest
        said = "".join(lines) + rest
        assert ("resumed" in said) == (turn == "resumed") and "checkpoint at step 0" in said, said
