"""docker-compose.yml run for real: build the image, `up` (one training group of 2 agents, agent-0 and agent-1,
on the secure fabric the compose file sets up), and check what a user relies on: each agent sees its own
identity only (agent-0 cannot read agent-1's key, nor the planner's), a client without the fabric's certificate
cannot connect, the agents get plans, a planner container killed and recreated resumes from its volume and loses
nothing the workers still hold (replayed from each agent's own replay key), an agent container restarted
resumes its own run directory, every agent finishes with exit code 0, and a torn `policy.pt` in one agent's
volume neither stops the group nor makes its container loop (the worker sets it aside and takes the group's
state); `down` exits 0.

Needs a Docker engine with compose v2. Where ../shared/tools/docker-here.sh exists (these project machines),
the test asks it for an engine and for the images the compose file names (the router's at the version the
file pins), and serves the CPU torch wheel to the build from its loopback wheel index. Where the environment
cannot run the stack (no engine, no compose plugin, a base image neither local nor pullable) the test is
skipped with the reason, except under CI (`CI=true`) with the helper present: there the stack is what is
being tested, and the test fails with the reason (`environment_outcome`). Marker: compose_live
(`pytest -m compose_live` runs only it; `-m 'not compose_live'` leaves it out; the unit tests of the decision
at the end of this file carry no marker).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from launcher.hp_run import free_port
from protocol.client import PlannerClient
from protocol.zenoh_config import FabricSecurity, ZenohSettings, make_zenoh_config

ROOT = Path(__file__).resolve().parents[1]
# Beside the repository (a checkout in /work/<name>), or the project machines' shared tools.
DOCKER_HERE_CANDIDATES = (
    ROOT.parent / "shared" / "tools" / "docker-here.sh",
    Path("/work/shared/tools/docker-here.sh"),
)
DOCKER_HERE = next((p for p in DOCKER_HERE_CANDIDATES if p.exists()), DOCKER_HERE_CANDIDATES[0])
WHEEL_INDEX_PORT = 8765  # fixed: the build argument is part of the layer cache's key
TASK = "FetchReach-v4"
EPOCHS = 6  # enough for both restarts to land mid-run (the agent restart lands at epoch 1-2)
AGENTS = ("agent-0", "agent-1")  # the compose file's training group


def environment_outcome(ci: str | None, helper_present: bool) -> str:
    """ "fail" or "skip": what an environment that cannot run the stack makes of this test. Under CI (`CI=true`,
    as CI services set it) with docker-here.sh present, the stack is what CI is there to run: a skip would
    leave it green without the stack having run."""
    return "fail" if (ci or "").strip().lower() == "true" and helper_present else "skip"


def environment_failure(reason: str) -> None:
    """Skips the test, or under CI with the helper fails it (environment_outcome), with the reason."""
    if environment_outcome(os.environ.get("CI"), DOCKER_HERE.exists()) == "fail":
        pytest.fail(
            f"CI=true and {DOCKER_HERE} is here, yet the environment cannot run the compose stack: {reason}",
            pytrace=False,
        )
    pytest.skip(reason)


def router_version(compose: dict) -> str:
    """The Zenoh version of the router image docker-compose.yml names (`eclipse/zenoh:<version>`)."""
    image = str(compose["services"]["router"]["image"])
    name, _, version = image.rpartition(":")
    if name != "eclipse/zenoh" or not version:
        raise ValueError(f"the router image {image!r} is not eclipse/zenoh:<version>")
    return version


def _run(argv: list[str], timeout: float, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=env)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(argv)} exited {p.returncode}:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def _engine_runs() -> bool:
    if shutil.which("docker") is None:
        return False
    try:
        return _run(["docker", "info"], 30, check=False).returncode == 0
    except subprocess.TimeoutExpired:
        return False


@pytest.fixture(scope="module")
def engine():
    """A running engine with compose v2; yields the extra index URL the build gets torch from."""
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    running_before = _engine_runs()
    if DOCKER_HERE.exists():
        # Also with an engine running: the helper makes only what is missing, the router's stand-in image of the
        # version the compose file pins (a bumped tag) included.
        version = router_version(compose)
        up = _run(["bash", str(DOCKER_HERE), "up", version], 1800, check=False)
        if up.returncode != 0 or not _engine_runs():
            environment_failure(
                f"`docker-here.sh up {version}` could not make an engine and the images "
                f"(exit {up.returncode}): {up.stderr[-800:]}"
            )
    elif not running_before:
        environment_failure("no Docker engine runs here (and no docker-here.sh to start one)")
    started_here = not running_before
    if _run(["docker", "compose", "version"], 30, check=False).returncode != 0:
        environment_failure("the docker CLI has no compose v2 plugin")
    for image in ("python:3.11-slim", compose["services"]["router"]["image"]):  # the base images: local, or pullable
        if (
            _run(["docker", "image", "inspect", image], 30, check=False).returncode != 0
            and _run(["docker", "pull", image], 600, check=False).returncode != 0
        ):
            environment_failure(f"{image} is neither on this engine nor pullable (no registry reachable?)")
    index = None
    if DOCKER_HERE.exists():  # no image registry nor PyTorch index here: the host's CPU wheel, served locally
        _run(["bash", str(DOCKER_HERE), "wheel-index", "up", str(WHEEL_INDEX_PORT), "torch==2.13.0"], 900)
        index = f"http://127.0.0.1:{WHEEL_INDEX_PORT}/simple"
    yield index
    if DOCKER_HERE.exists():
        _run(["bash", str(DOCKER_HERE), "wheel-index", "down", str(WHEEL_INDEX_PORT)], 60, check=False)
        if started_here:
            _run(["bash", str(DOCKER_HERE), "down"], 120, check=False)


class Stack:
    """`docker compose` of this repository's file, as one project with its own volumes and port."""

    def __init__(self, tmp: Path, index: str | None) -> None:
        self.project = f"hp-live-{os.getpid()}"
        self.port = free_port()
        files = ["-f", str(ROOT / "docker-compose.yml")]
        if index:  # the build reaches the host's loopback index only with host networking
            override = tmp / "build-override.yml"
            build = {"context": str(ROOT), "network": "host", "args": {"PIP_EXTRA_INDEX_URL": index}}
            ours = [
                name
                for name, spec in yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"].items()
                if "build" in spec
            ]  # every service built from our Dockerfile
            override.write_text(json.dumps({"services": {s: {"build": build} for s in ours}}))
            files += ["-f", str(override)]
        self.base = ["docker", "compose", "-p", self.project, *files]
        self.env = {
            **os.environ,
            "HP_ENV": TASK,
            "HP_EPOCHS": str(EPOCHS),
            "HP_CYCLES": "5",
            "HP_GROUP_ID": "live",
            "HP_WARMUP_EPISODES": "10",
            "HP_MIN_TRAIN_STEPS": "20",
            "HP_CHECKPOINT_EVERY": "50",
            "HP_ROUTER_PORT": str(self.port),
        }

    def __call__(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        return _run([*self.base, *args], timeout, env=self.env, check=check)

    def container(self, service: str) -> str:
        return f"{self.project}-{service}-1"

    def inspect(self, container: str, fmt: str) -> str:
        return _run(["docker", "inspect", "-f", fmt, container], 30).stdout.strip()

    def logs(self, *services: str) -> str:
        return self("logs", "--no-color", *services, check=False).stdout


def _wait(pred, timeout_s: float, what: str, stack: Stack, interval_s: float = 2.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(interval_s)
    tails = {s: stack.logs(s)[-2500:] for s in ("planner", *AGENTS)}
    raise AssertionError(
        f"timed out after {timeout_s:.0f} s waiting for {what}\n"
        + "\n".join(f"--- {s} ---\n{t}" for s, t in tails.items())
    )


@pytest.mark.compose_live
@pytest.mark.timeout(2400)
def test_compose_stack_trains_one_group_with_plans_and_survives_restarts(engine, tmp_path):
    stack = Stack(tmp_path, engine)
    if stack("build", timeout=1800, check=False).returncode != 0:
        stack("build", timeout=1800)  # once more: a download that failed half-way is not a defect of ours
    try:
        # `up -d` returns once the planner answers status and the rendezvous accepts: the healthchecks.
        stack("up", "-d", timeout=600)
        published = stack("port", "router", "7447").stdout.strip()
        assert published == f"127.0.0.1:{stack.port}", published  # loopback only unless HP_ROUTER_BIND says so

        # The fabric is secure: the host's client presents the hp-query identity the pki service made (in a
        # volume no running service mounts; copied out of the finished pki container).
        pki = tmp_path / "pki"
        _run(["docker", "cp", f"{stack.container('pki')}:/pki/hp-query", str(pki)], 60)
        settings = ZenohSettings(
            mode="client",
            connect=[f"tls/localhost:{stack.port}"],
            security=FabricSecurity(
                tls_ca=pki / "ca.pem",
                tls_cert=pki / "hp-query.pem",
                tls_key=pki / "hp-query.key",
                user="hp-query",
                password_file=pki / "hp-query.password",
            ),
        )
        # Each service sees its own identity only, as its own user: an agent cannot read another agent's key,
        # nor the planner's; it reads its own.
        for i, name in enumerate(AGENTS):
            agent, other = stack.container(name), AGENTS[1 - i]
            assert _run(["docker", "exec", agent, "id", "-u"], 30).stdout.strip() == str(10100 + i)
            assert _run(["docker", "exec", agent, "ls", "/pki"], 30).stdout.split() == [name]
            own = _run(["docker", "exec", agent, "cat", f"/pki/{name}/{name}.key"], 30)
            assert "PRIVATE KEY" in own.stdout
            for secret in (
                f"/pki/{other}/{other}.key",
                f"/pki/{other}/{other}.password",
                "/pki/planner/planner.key",
                "/pki/router/router.key",
                "/pki/ca/ca.key",
            ):
                assert _run(["docker", "exec", agent, "cat", secret], 30, check=False).returncode != 0, (name, secret)
        assert _run(["docker", "exec", stack.container("planner"), "ls", "/pki"], 30).stdout.split() == ["planner"]
        with pytest.raises(zenoh.ZError):  # and nothing else gets in
            zenoh.open(make_zenoh_config(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{stack.port}"])))
        with zenoh.open(make_zenoh_config(settings)) as session, PlannerClient(session, TASK) as client:

            def task_status() -> dict | None:
                st = client.status(timeout_s=3.0)
                return st and st["tasks"].get(TASK)

            t = _wait(
                lambda: (t := task_status()) and t["queries"].get("ok", 0) > 0 and t,
                900,
                "the agents' first plans",
                stack,
            )
            assert t["ready"] and t["groups"]["live"]["size"] == 2, t
            assert sorted(t["groups"]["live"]["members"].values()) == [0, 1]
            assert set(t["groups"]["live"]["members"]) == set(AGENTS), t  # each announces its own identity

            # The planner killed and recreated: it restores its volume's checkpoint, and the workers replay
            # what it had not saved.
            _wait(lambda: "checkpoint " + TASK in stack.logs("planner"), 300, "a planner checkpoint", stack)
            before = task_status()["episodes_received"]
            stack("kill", "planner")
            stack("rm", "-f", "planner")
            stack("up", "-d", "--no-deps", "planner", timeout=300)
            _wait(lambda: "restored " + TASK in stack.logs("planner"), 300, "the planner's restore", stack)
            t = _wait(
                lambda: (t := task_status()) and t["episodes_received"] >= before and t["missing"] == 0 and t,
                600,
                f">= {before} episodes and none missing after the restart",
                stack,
            )

            # One agent container restarted mid-run: the group re-forms and both resume their own runs.
            resumed_before = stack.logs(*AGENTS).count("resumed from")
            if stack.inspect(stack.container("agent-1"), "{{.State.Running}}") != "true":
                pytest.fail("agent-1 finished before it could be restarted: raise EPOCHS")
            _run(["docker", "restart", stack.container("agent-1")], 300)

        # Every agent finishes its epochs and exits 0 (restart: on-failure leaves it down).
        def exited() -> bool:
            return all(stack.inspect(stack.container(a), "{{.State.Status}}") == "exited" for a in AGENTS)

        _wait(exited, 1200, "both agents to finish", stack, interval_s=5)
        for a in AGENTS:
            assert stack.inspect(stack.container(a), "{{.State.ExitCode}}") == "0", stack.logs(*AGENTS)[-3000:]
        assert stack.logs(*AGENTS).count("resumed from") >= resumed_before + 2, stack.logs(*AGENTS)[-3000:]

        # Each agent kept one run directory (named by its worker id), with every epoch in its metrics exactly once.
        epochs_before = {}
        for a in AGENTS:
            out = tmp_path / a
            _run(["docker", "cp", f"{stack.container(a)}:/runs/runs", str(out)], 120)
            assert [d.name for d in out.iterdir()] == [f"{TASK}-on-{a}"]
            epochs = [
                json.loads(line)["epoch"]
                for line in (out / f"{TASK}-on-{a}" / "metrics.jsonl").read_text().splitlines()
            ]
            assert sorted(epochs) == list(range(min(epochs), min(epochs) + EPOCHS)), epochs
            epochs_before[a] = sorted(epochs)

        # A torn policy.pt in agent-1's volume, and the group asked for one epoch more: agent-1 sets its checkpoint
        # aside and takes the group's state from agent-0 (under torchrun an exit 4 would only be retried, by torchrun
        # and then by `restart: on-failure`); both finish the epoch and exit 0, and neither container restarted.
        policy = f"runs/{TASK}-on-agent-1/checkpoint/policy.pt"
        tear = f"import os; p = {policy!r}; n = os.path.getsize(p); os.truncate(p, n // 3); print(n)"
        stack("run", "--rm", "--no-deps", "agent-1", "python", "-c", tear, timeout=120)
        stack.env["HP_EPOCHS"] = str(EPOCHS + 1)
        # A group that finished closed its rendezvous (torchrun's shutdown); the same group id meets again only in
        # a fresh rendezvous store (docs/deploying.md).
        stack("restart", "rendezvous", timeout=120)
        stack("up", "-d", "--no-deps", *AGENTS, timeout=300)  # a changed command: both containers made anew
        _wait(exited, 900, "both agents to finish the added epoch", stack, interval_s=5)
        logs = stack.logs("agent-1")
        for a in AGENTS:
            state = stack.inspect(stack.container(a), "{{.State.ExitCode}} {{.RestartCount}}")
            assert state == "0 0", (a, state, stack.logs(a)[-3000:])
        assert f"the checkpoint cannot be used: /runs/{policy}" in logs or f"cannot be used: {policy}" in logs, logs[
            -3000:
        ]
        assert "takes the group's state from the member furthest along" in logs, logs[-3000:]
        aside = stack(
            "run", "--rm", "--no-deps", "agent-1", "ls", f"runs/{TASK}-on-agent-1", timeout=120
        ).stdout.split()
        assert any(name.startswith("checkpoint.corrupt-") for name in aside), aside
        for a in AGENTS:  # one epoch more each: agent-1 went on from agent-0's state, not from scratch
            out = tmp_path / f"{a}-after"
            _run(["docker", "cp", f"{stack.container(a)}:/runs/runs/{TASK}-on-{a}/metrics.jsonl", str(out)], 120)
            epochs = sorted(json.loads(line)["epoch"] for line in out.read_text().splitlines())
            assert epochs == [*epochs_before[a], epochs_before[a][-1] + 1], (a, epochs)
            epochs_before[a] = epochs

        # The group ended and closed its rendezvous: started into it again (no fresh rendezvous), each agent says so
        # and exits 0, and stays down (plain torchrun failed there at once, and `restart: on-failure` looped on it).
        stack.env["HP_EPOCHS"] = str(EPOCHS + 2)
        stack("up", "-d", "--no-deps", *AGENTS, timeout=300)
        _wait(exited, 300, "both agents to find the closed rendezvous", stack, interval_s=5)
        for a in AGENTS:
            state = stack.inspect(stack.container(a), "{{.State.ExitCode}} {{.RestartCount}}")
            logs = stack.logs(a)
            assert state == "0 0", (a, state, logs[-3000:])
            assert "the rendezvous of training group 'live' at rendezvous:29400 is closed" in logs, logs[-3000:]
            out = tmp_path / f"{a}-closed"
            _run(["docker", "cp", f"{stack.container(a)}:/runs/runs/{TASK}-on-{a}/metrics.jsonl", str(out)], 120)
            assert sorted(json.loads(line)["epoch"] for line in out.read_text().splitlines()) == epochs_before[a]
        down = stack("down", check=False, timeout=300)
        assert down.returncode == 0, down.stderr
    finally:
        stack("down", "-v", "--remove-orphans", "--timeout", "20", check=False, timeout=300)


# ---- the decision above, without Docker ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "ci, helper, outcome",
    [
        ("true", True, "fail"),
        ("TRUE", True, "fail"),
        (" true\n", True, "fail"),
        ("true", False, "skip"),  # CI elsewhere: no helper to make an engine, nothing to hold it to
        (None, True, "skip"),
        ("", True, "skip"),
        ("false", True, "skip"),
        ("1", True, "skip"),
        (None, False, "skip"),
    ],
)
def test_an_environment_that_cannot_run_the_stack_fails_only_under_ci_with_the_helper(ci, helper, outcome):
    assert environment_outcome(ci, helper) == outcome


@pytest.mark.parametrize("ci, outcome", [("true", pytest.fail.Exception), (None, pytest.skip.Exception)])
def test_environment_failure_fails_or_skips_with_the_reason(monkeypatch, tmp_path, ci, outcome):
    helper = tmp_path / "docker-here.sh"
    helper.write_text("#!/bin/sh\n")
    monkeypatch.setattr(sys.modules[__name__], "DOCKER_HERE", helper)
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    with pytest.raises(outcome, match="the docker CLI has no compose v2 plugin"):
        environment_failure("the docker CLI has no compose v2 plugin")


def test_the_helper_is_asked_for_the_router_version_the_compose_file_pins():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert router_version(compose) == compose["services"]["router"]["image"].split(":")[1]
    assert router_version({"services": {"router": {"image": "eclipse/zenoh:1.10.7"}}}) == "1.10.7"
    for image in ("eclipse/zenoh", "someone/zenoh:1.10.2", "eclipse/zenoh:"):
        with pytest.raises(ValueError, match="is not eclipse/zenoh:<version>"):
            router_version({"services": {"router": {"image": image}}})
