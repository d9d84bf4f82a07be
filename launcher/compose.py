"""The compose file for a training group of N agents, written from docker-compose.yml.

docker-compose.yml declares each agent as a service of its own (agent-0, agent-1), because each has its own
identity and volumes, which `--scale`d replicas cannot have. This writes the same stack for N agents: agent-i
is agent-0 with its worker id, identity, volumes and user made agent-i's, every agent's torchrun waits for N
members (--nnodes, and a rendezvous id of its own), the pki service issues and hands out N agent identities,
and the router's access control admits each to its own worker keys only.

    python -m launcher.compose --agents 4 > docker-compose.agents.yml
    docker compose -f docker-compose.agents.yml up --build
"""

from __future__ import annotations

import copy
import re
import sys
from dataclasses import dataclass
from pathlib import Path

try:
    import yaml  # PyYAML: in the dev extra (pyproject.toml); the services themselves never need it
except ImportError:  # pragma: no cover - a checkout without the dev extra
    yaml = None

MODEL_AGENT = "agent-0"  # the service of docker-compose.yml every agent is made from
AGENT_SERVICE = re.compile(r"agent-\d+")
RUNS_MOUNT = "/runs"


@dataclass
class ComposeConfig:
    """Write the compose stack with a training group of N agents to stdout."""

    agents: int = 2
    """Agents in the training group: services agent-0 ... agent-<N-1>, one identity and run volume each."""
    template: Path = Path(__file__).resolve().parents[1] / "docker-compose.yml"
    """The compose file whose agent-0 service every agent is made from (its comments explain each setting)."""


def agent_services(compose: dict) -> list[str]:
    """The names of the agent services (agent-<i>), in order of i."""
    return sorted((s for s in compose["services"] if AGENT_SERVICE.fullmatch(s)), key=lambda s: int(s[6:]))


def runs_volume(i: int, n: int) -> str:
    """agent-i's run volume in a group of n: a group of another size cannot resume its checkpoints (the worker
    refuses them), so it gets volumes of its own."""
    return f"runs-agent-{i}-of-{n}"


def flag_values(argv: list, flag: str) -> tuple[int, int]:
    """Where the values of `flag` are in argv: [start, end)."""
    start = argv.index(flag) + 1
    end = start
    while end < len(argv) and not str(argv[end]).startswith("--"):
        end += 1
    return start, end


def _rename(value, i: int):
    """agent-0 -> agent-<i> in every string of a service (its worker id, identity, paths, volume names)."""
    if isinstance(value, str):
        return re.sub(r"agent-0(?!\d)", f"agent-{i}", value)
    if isinstance(value, list):
        return [_rename(v, i) for v in value]
    if isinstance(value, dict):
        return {_rename(k, i): _rename(v, i) for k, v in value.items()}
    return value


def _agent_uid(model: dict) -> tuple[int, str]:
    uid, _, gid = str(model["user"]).partition(":")
    return int(uid), gid


def agents_compose(template: dict, agents: int) -> dict:
    """`template` (docker-compose.yml, parsed) with `agents` agent services made from its agent-0."""
    if agents < 1:
        raise ValueError(f"a training group has at least 1 agent, got {agents}")
    # the x-* blocks are merged into the services already (YAML anchors); the file written has none
    compose = {k: copy.deepcopy(v) for k, v in template.items() if not k.startswith("x-")}
    services = compose["services"]
    model = services[MODEL_AGENT]
    base_uid, gid = _agent_uid(model)
    old = agent_services(compose)
    old_volumes = {v.split(":")[0] for s in old for v in services[s]["volumes"]}
    for name in old:
        del services[name]
    for volume in old_volumes:
        compose["volumes"].pop(volume, None)
    pki = services["pki"]
    pki["volumes"] = [v for v in pki["volumes"] if v.split(":")[0] not in old_volumes]
    argv = pki["command"]
    start, end = flag_values(argv, "--worker-identities")
    argv[start:end] = [f"agent-{i}" for i in range(agents)]
    start, end = flag_values(argv, "--owners")
    owners = [o for o in argv[start:end] if not AGENT_SERVICE.fullmatch(o.partition(":")[0])]
    argv[start:end] = owners + [f"agent-{i}:{base_uid + i}" for i in range(agents)]
    for i in range(agents):
        agent = _rename(model, i)
        agent["user"] = f"{base_uid + i}:{gid}"
        agent["volumes"] = [
            f"{runs_volume(i, agents)}:{RUNS_MOUNT}" if v.split(":")[1] == RUNS_MOUNT else v for v in agent["volumes"]
        ]
        command = agent["command"]
        for k, arg in enumerate(command):
            if str(arg).startswith("--nnodes="):
                command[k] = f"--nnodes={agents}"
            elif str(arg).startswith("--rdzv-id="):
                # a group id per size: the rendezvous service may still hold the round of a group of another size
                command[k] = re.sub(r"-\d+\}$", f"-{agents}}}", str(arg))
        services[f"agent-{i}"] = agent
        pki["volumes"].append(f"pki-agent-{i}:/pki/agent-{i}")
        compose["volumes"][runs_volume(i, agents)] = None
        compose["volumes"][f"pki-agent-{i}"] = None
    return compose


def render(compose: dict, agents: int) -> str:
    header = (
        f"# Generated by `python -m launcher.compose --agents {agents}` from docker-compose.yml, whose comments\n"
        f"# explain each setting: the same stack with a training group of {agents} agents. Write it again rather\n"
        f"# than editing it. Start it with: docker compose -f THIS_FILE up --build\n"
    )
    return header + yaml.safe_dump(compose, sort_keys=False, width=120)


def main() -> None:
    import tyro

    config = tyro.cli(ComposeConfig, prog="python -m launcher.compose")
    if yaml is None:
        print("launcher.compose: reading docker-compose.yml needs PyYAML: pip install pyyaml", file=sys.stderr)
        sys.exit(2)
    try:
        compose = agents_compose(yaml.safe_load(config.template.read_text()), config.agents)
    except (OSError, ValueError, KeyError) as e:
        print(f"launcher.compose: {e}", file=sys.stderr)
        sys.exit(2)
    sys.stdout.write(render(compose, config.agents))


if __name__ == "__main__":
    main()
