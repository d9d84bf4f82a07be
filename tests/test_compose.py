"""docker-compose.yml and the Dockerfile, checked statically (no Docker engine here):
every service command is a real invocation of our CLIs with flags they accept, the
router image is pinned to our Zenoh wheel, and the image's entry points exist."""

import importlib
import importlib.metadata
import json
import re
import tomllib
from pathlib import Path

import pytest
import yaml
from packaging.specifiers import SpecifierSet
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
PARSERS = {"hp-worker": "agent_worker.__main__", "hp-planner": "planner_service.__main__"}


def interpolate(value: str) -> str:
    """Compose's ${VAR:-default} with no variables set."""
    return re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: m.group(2), str(value))


def test_router_pinned_to_our_zenoh_version_with_multicast_off():
    router = COMPOSE["services"]["router"]
    # The router image is a release our pyproject accepts, of the same minor as the installed wheel
    # (Zenoh keeps its wire protocol within a minor); pyproject allows any 1.10.x.
    image, tag = router["image"].split(":")
    assert image == "eclipse/zenoh"
    pinned = next(
        d
        for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
        if d.startswith("eclipse-zenoh")
    )
    assert Version(tag) in SpecifierSet(pinned.removeprefix("eclipse-zenoh")), (tag, pinned)
    assert Version(tag).release[:2] == Version(importlib.metadata.version("eclipse-zenoh")).release[:2]
    assert "--no-multicast-scouting" in router["command"]
    cmd = router["command"]
    assert cmd[cmd.index("-l") + 1] == "tls/0.0.0.0:7447" and cmd[cmd.index("-c") + 1] == "/pki/router/router.json5"
    # healthy when a socket listens on the port it is told to listen on (hex, as /proc/net/tcp writes it)
    check = router["healthcheck"]["test"][1]
    assert int(re.search(r":([0-9A-F]{4}) ", check).group(1), 16) == int(cmd[cmd.index("-l") + 1].rsplit(":", 1)[1])
    # the host publishes the router on its loopback only, unless told otherwise
    assert [interpolate(p) for p in router["ports"]] == ["127.0.0.1:7447:7447"]


def test_the_pki_service_makes_every_file_the_others_name_and_a_router_config_zenoh_loads(tmp_path):
    """Run the pki service's command into a directory, as the `pki` volume: every /pki/... path in the
    compose file exists there, and the router's configuration is TLS + passwords + the access control."""
    import zenoh

    from launcher.certs import PkiConfig, write_fabric_pki

    argv = [interpolate(a) for a in COMPOSE["services"]["pki"]["command"]]
    assert argv[:3] == ["python", "-m", "launcher.certs"]
    import tyro

    config = tyro.cli(PkiConfig, args=argv[3:])
    assert config.out == Path("/pki")
    config.out = tmp_path
    write_fabric_pki(config, log=lambda msg: None)
    named = set(re.findall(r"/pki/([\w.-]+/[\w.-]+)", (ROOT / "docker-compose.yml").read_text()))
    assert {"router/router.json5", "planner/ca.pem", "planner/planner.key", "agent/agent.password"} <= named
    assert all((tmp_path / name).is_file() for name in named), sorted(n for n in named if not (tmp_path / n).is_file())
    router = json.loads((tmp_path / "router" / "router.json5").read_text())
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    assert router["transport"]["link"]["tls"]["close_link_on_expiration"] is True
    # paths as the router's container sees its volume
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/pki/router/users.txt"
    assert router["access_control"]["default_permission"] == "deny"
    assert router["transport"]["link"]["rx"]["max_message_size"] < 2 * 2**20  # not Zenoh's 1 GiB
    zenoh.Config.from_file(str(tmp_path / "router" / "router.json5"))  # raises on a key zenoh does not know
    before = {p: p.read_bytes() for p in tmp_path.glob("*/*.pem")}
    write_fabric_pki(config, log=lambda msg: None)  # a restarted stack keeps its identities
    assert {p: p.read_bytes() for p in tmp_path.glob("*/*.pem")} == before


def agent_argv() -> tuple[list[str], list[str]]:
    """The agent's torchrun flags, and the hp-worker argv torchrun runs (`-m agent_worker ...`)."""
    argv = [interpolate(a) for a in COMPOSE["services"]["agent"]["command"]]
    assert argv[0] == "torchrun"
    cut = argv.index("-m")
    assert argv[cut + 1] == "agent_worker"
    return argv[1:cut], ["hp-worker", *argv[cut + 2 :]]


def test_agents_form_one_training_group_through_torchrun_and_the_rendezvous_service():
    from torch.distributed.run import get_args_parser

    torchrun_flags, _ = agent_argv()
    parsed = get_args_parser().parse_args([*torchrun_flags, "-m", "agent_worker"])  # raises SystemExit on a bad flag
    assert (parsed.nnodes, parsed.nproc_per_node, parsed.rdzv_backend) == ("2", "1", "c10d")
    assert parsed.rdzv_endpoint == "rendezvous:29400" and "is_host=false" in parsed.rdzv_conf
    rendezvous = [interpolate(a) for a in COMPOSE["services"]["rendezvous"]["command"]]
    assert rendezvous[:2] == ["hp-worker", "rendezvous"] and rendezvous[rendezvous.index("--port") + 1] == "29400"
    assert "rendezvous" in COMPOSE["services"]["agent"]["depends_on"]
    assert COMPOSE["services"]["agent"]["restart"] == "on-failure"  # a finished agent stays down
    # without it a restarted group can read a lost member's address from torchrun's kept store
    assert COMPOSE["services"]["agent"]["environment"]["TORCH_DISABLE_SHARE_RDZV_TCP_STORE"] == "1"


@pytest.mark.parametrize("service", ["planner", "agent"])
def test_service_commands_parse_with_our_clis(service):
    spec = COMPOSE["services"][service]
    argv = agent_argv()[1] if service == "agent" else [interpolate(a) for a in spec["command"]]
    program, args = argv[0], argv[1:]
    assert program in SCRIPTS, f"{program} is not a console script of ours"
    module, func = SCRIPTS[program].split(":")
    assert callable(getattr(importlib.import_module(module), func))
    config = importlib.import_module(PARSERS[program]).parse_args(args)  # raises SystemExit on a bad flag
    connect = getattr(config, "connect", None) or getattr(getattr(config, "zenoh", None), "connect", None)
    assert connect == ["tls/router:7447"]
    assert "router" in waits_for(service)
    security = config.security if service == "agent" else config.zenoh.security
    identity = "agent" if service == "agent" else "planner"
    d = Path("/pki") / identity
    assert (security.user, security.tls_ca, security.tls_cert, security.password_file) == (
        identity,
        d / "ca.pem",
        d / f"{identity}.pem",
        d / f"{identity}.password",
    )
    assert f"pki-{identity}:/pki/{identity}:ro" in spec["volumes"]


def waits_for(service: str) -> set[str]:
    """The services `service` waits for (healthy, or a one-shot job done) before it starts, transitively."""
    deps = COMPOSE["services"][service].get("depends_on", {})
    assert isinstance(deps, dict), f"{service}: depends_on without conditions waits for nothing"
    found = set()
    for dep, cond in deps.items():
        if cond == {"condition": "service_completed_successfully"}:  # a one-shot job (the pki)
            assert COMPOSE["services"][dep].get("restart") == "no", dep
        else:
            assert cond == {"condition": "service_healthy"}, f"{service} -> {dep}: {cond}"
            assert "healthcheck" in COMPOSE["services"][dep], f"{dep} has no healthcheck to wait for"
        found |= {dep} | waits_for(dep)
    return found


def test_agents_wait_for_a_planner_that_answers_and_a_rendezvous_that_accepts():
    assert waits_for("agent") == {"planner", "rendezvous", "router", "pki"}
    planner_check = [interpolate(a) for a in COMPOSE["services"]["planner"]["healthcheck"]["test"]]
    assert planner_check[:3] == ["CMD", "hp-query", "--status"] and "tls/router:7447" in planner_check


def test_bad_flag_is_rejected_by_the_parser():
    with pytest.raises(SystemExit):
        importlib.import_module("agent_worker.__main__").parse_args(["--no-such-flag"])


def test_agents_scale_without_colliding():
    agent = COMPOSE["services"]["agent"]
    argv = agent_argv()[1]
    assert argv[argv.index("--seed") + 1] == "-1"  # seed derived from the replica's worker id
    assert "container_name" not in agent and "ports" not in agent  # --scale agent=N must work
    assert "--run-dir" not in argv  # default run dir includes the worker id


def test_dockerfile_installs_the_project_and_copies_every_package():
    text = (ROOT / "Dockerfile").read_text()
    for package in ("protocol", "hp_common", "planner_service", "agent_worker", "launcher", "presets"):
        assert f"COPY {package} ./{package}" in text
    assert "pip install torch==2.13.0" in text and "pip install --no-deps ." in text
    # the CPU wheel by default: PyPI's torch is the CUDA build, a 5.9 GB image
    assert "ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu" in text
    volumes = {v.split(":")[1] for s in ("planner", "agent") for v in COMPOSE["services"][s]["volumes"]}
    assert volumes == {"/data", "/runs", "/pki/planner", "/pki/agent"}


def pki_volumes() -> dict[str, str]:
    """Each pki-* volume -> the identity directory the pki service writes into it."""
    mounts = dict(v.split(":")[:2] for v in COMPOSE["services"]["pki"]["volumes"])
    assert all(path.startswith("/pki/") for path in mounts.values()), mounts
    return {volume: path.removeprefix("/pki/") for volume, path in mounts.items()}


def test_each_service_mounts_only_its_own_identity_and_an_agent_cannot_read_the_planners_key(tmp_path):
    """The pki service's command writes into a directory per volume, as compose would; then, for every service,
    the files its volumes hold are all it can read: the agent reaches no key but its own."""
    import tyro

    from launcher.certs import PkiConfig, write_fabric_pki

    config = tyro.cli(PkiConfig, args=[interpolate(a) for a in COMPOSE["services"]["pki"]["command"]][3:])
    config.out = tmp_path
    write_fabric_pki(config, log=lambda msg: None)
    dirs = pki_volumes()
    assert set(dirs.values()) == {"ca", "router", "planner", "agent", "hp-query"}

    def readable(service: str) -> set[str]:
        found = set()
        for v in COMPOSE["services"][service].get("volumes", []):
            volume, _, rest = v.partition(":")
            if volume in dirs:
                assert rest.endswith(":ro"), f"{service} mounts {volume} writable"
                found |= {p.name for p in (tmp_path / dirs[volume]).iterdir()}
        return found

    agent, planner, router = readable("agent"), readable("planner"), readable("router")
    assert agent == {"ca.pem", "agent.pem", "agent.key", "agent.password"}
    assert planner == {"ca.pem", "planner.pem", "planner.key", "planner.password"}
    assert router == {"ca.pem", "router.pem", "router.key", "router.password", "users.txt", "router.json5"}
    assert readable("rendezvous") == set()
    assert not {"planner.key", "planner.password", "router.key", "users.txt", "ca.key"} & agent
    # nothing but the pki service mounts the CA's key
    assert [
        s for s, spec in COMPOSE["services"].items() if any(v.startswith("pki-ca:") for v in spec.get("volumes", []))
    ] == ["pki"]


def test_services_run_as_distinct_users_without_privileges():
    services = COMPOSE["services"]
    for name, spec in services.items():
        assert "no-new-privileges:true" in spec.get("security_opt", []), name
        assert spec.get("cap_drop") == ["ALL"], name
        assert not spec.get("privileged", False), name
    users = {name: spec.get("user") for name, spec in services.items()}
    assert users["pki"] == "0:0" and set(services["pki"]["cap_add"]) == {"CHOWN", "DAC_OVERRIDE", "FOWNER"}
    assert all("cap_add" not in spec for name, spec in services.items() if name != "pki")
    others = {n: u for n, u in users.items() if n != "pki"}
    assert None not in others.values() and not any(u.split(":")[0] == "0" for u in others.values()), others
    assert len(set(others.values())) == len(others), others
    # the pki service gives each identity's files to the user of the service that mounts them
    argv = [interpolate(a) for a in services["pki"]["command"]]
    owners = dict(o.split(":") for o in argv[argv.index("--owners") + 1 :])
    for name, spec in services.items():
        for v in spec.get("volumes", []):
            identity = pki_volumes().get(v.split(":")[0])
            if name != "pki" and identity is not None:
                assert owners[identity] == spec["user"].split(":")[0], (name, identity)
