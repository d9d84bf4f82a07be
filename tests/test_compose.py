"""docker-compose.yml and the Dockerfile, checked statically (no Docker engine here):
every service command is a real invocation of our CLIs with flags they accept, the
router image is pinned to our Zenoh wheel, and the image's entry points exist."""

import importlib
import importlib.metadata
import json
import re
import shutil
import subprocess
import sys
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
    assert {"router/router.json5", "planner/ca.pem", "planner/planner.key", "agent-1/agent-1.password"} <= named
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


def agent_argv(service: str = "agent-0", compose: dict = COMPOSE) -> tuple[list[str], list[str]]:
    """An agent's torchrun flags, and the hp-worker argv torchrun runs (`-m agent_worker ...`)."""
    argv = [interpolate(a) for a in compose["services"][service]["command"]]
    assert argv[:2] == ["hp-worker", "torchrun"]  # torchrun, ending with exit 0 at a closed rendezvous
    cut = argv.index("-m")
    assert argv[cut + 1] == "agent_worker"
    return argv[2:cut], ["hp-worker", *argv[cut + 2 :]]


def test_agents_form_one_training_group_through_torchrun_and_the_rendezvous_service():
    from torch.distributed.run import get_args_parser

    torchrun_flags, _ = agent_argv()
    parsed = get_args_parser().parse_args([*torchrun_flags, "-m", "agent_worker"])  # raises SystemExit on a bad flag
    assert (parsed.nnodes, parsed.nproc_per_node, parsed.rdzv_backend) == ("2", "1", "c10d")
    assert parsed.rdzv_endpoint == "rendezvous:29400" and "is_host=false" in parsed.rdzv_conf
    rendezvous = [interpolate(a) for a in COMPOSE["services"]["rendezvous"]["command"]]
    assert rendezvous[:2] == ["hp-worker", "rendezvous"] and rendezvous[rendezvous.index("--port") + 1] == "29400"
    for agent in ("agent-0", "agent-1"):
        assert "rendezvous" in COMPOSE["services"][agent]["depends_on"]
        assert COMPOSE["services"][agent]["restart"] == "on-failure"  # a finished agent stays down
        # without it a restarted group can read a lost member's address from torchrun's kept store
        assert COMPOSE["services"][agent]["environment"]["TORCH_DISABLE_SHARE_RDZV_TCP_STORE"] == "1"


@pytest.mark.parametrize("service", ["planner", "agent-0", "agent-1"])
def test_service_commands_parse_with_our_clis(service):
    spec = COMPOSE["services"][service]
    argv = agent_argv(service)[1] if service.startswith("agent") else [interpolate(a) for a in spec["command"]]
    program, args = argv[0], argv[1:]
    assert program in SCRIPTS, f"{program} is not a console script of ours"
    module, func = SCRIPTS[program].split(":")
    assert callable(getattr(importlib.import_module(module), func))
    config = importlib.import_module(PARSERS[program]).parse_args(args)  # raises SystemExit on a bad flag
    connect = getattr(config, "connect", None) or getattr(getattr(config, "zenoh", None), "connect", None)
    assert connect == ["tls/router:7447"]
    assert "router" in waits_for(service)
    security = config.security if service.startswith("agent") else config.zenoh.security
    identity = service  # each agent's identity is its service's name, which is its worker id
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
    assert waits_for("agent-0") == waits_for("agent-1") == {"planner", "rendezvous", "router", "pki"}
    planner_check = [interpolate(a) for a in COMPOSE["services"]["planner"]["healthcheck"]["test"]]
    assert planner_check[:3] == ["CMD", "hp-query", "--status"] and "tls/router:7447" in planner_check


def test_bad_flag_is_rejected_by_the_parser():
    with pytest.raises(SystemExit):
        importlib.import_module("agent_worker.__main__").parse_args(["--no-such-flag"])


def test_dockerfile_installs_the_project_and_copies_every_package():
    text = (ROOT / "Dockerfile").read_text()
    for package in ("protocol", "hp_common", "planner_service", "agent_worker", "launcher", "presets"):
        assert f"COPY {package} ./{package}" in text
    assert "pip install torch==2.13.0" in text and "pip install --no-deps ." in text
    # the CPU wheel by default: PyPI's torch is the CUDA build, a 5.9 GB image
    assert "ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu" in text
    volumes = {v.split(":")[1] for s in ("planner", "agent-0", "agent-1") for v in COMPOSE["services"][s]["volumes"]}
    assert volumes == {"/data", "/runs", "/pki/planner", "/pki/agent-0", "/pki/agent-1"}
    # a fresh run volume takes /runs's owner and mode: the hp-agent group, which every agent's user is in
    assert "chown hp-agent:hp-agent /runs" in text and "chmod 770 /runs" in text
    assert {COMPOSE["services"][s]["user"].split(":")[1] for s in ("agent-0", "agent-1")} == {"10002"}


def pki_volumes(compose: dict = COMPOSE) -> dict[str, str]:
    """Each pki-* volume -> the identity directory the pki service writes into it."""
    mounts = dict(v.split(":")[:2] for v in compose["services"]["pki"]["volumes"])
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
    assert set(dirs.values()) == {"ca", "router", "planner", "agent-0", "agent-1", "hp-query"}

    def readable(service: str) -> set[str]:
        found = set()
        for v in COMPOSE["services"][service].get("volumes", []):
            volume, _, rest = v.partition(":")
            if volume in dirs:
                assert rest.endswith(":ro"), f"{service} mounts {volume} writable"
                found |= {p.name for p in (tmp_path / dirs[volume]).iterdir()}
        return found

    agent, planner, router = readable("agent-0"), readable("planner"), readable("router")
    assert agent == {"ca.pem", "agent-0.pem", "agent-0.key", "agent-0.password"}
    assert readable("agent-1") == {"ca.pem", "agent-1.pem", "agent-1.key", "agent-1.password"}
    assert planner == {"ca.pem", "planner.pem", "planner.key", "planner.password"}
    assert router == {"ca.pem", "router.pem", "router.key", "router.password", "users.txt", "router.json5"}
    assert readable("rendezvous") == set()
    assert not {"planner.key", "planner.password", "router.key", "users.txt", "ca.key", "agent-1.key"} & agent
    # nothing but the pki service mounts the CA's key
    assert [
        s for s, spec in COMPOSE["services"].items() if any(v.startswith("pki-ca:") for v in spec.get("volumes", []))
    ] == ["pki"]


def pki_owners(compose: dict) -> dict[str, str]:
    """The pki service's --owners: identity -> the uid its files are given to."""
    argv = [interpolate(a) for a in compose["services"]["pki"]["command"]]
    owners = {}
    for pair in argv[argv.index("--owners") + 1 :]:
        if pair.startswith("--"):
            break
        identity, uid = pair.split(":")
        owners[identity] = uid
    return owners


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
    owners = pki_owners(COMPOSE)
    for name, spec in services.items():
        for v in spec.get("volumes", []):
            identity = pki_volumes().get(v.split(":")[0])
            if name != "pki" and identity is not None:
                assert owners[identity] == spec["user"].split(":")[0], (name, identity)


# ---- one identity per agent, in this file and in the file written for N agents ----------------------------------
def agent_services(compose: dict) -> list[str]:
    """The services that run an agent worker (torchrun ... -m agent_worker)."""
    return [name for name, spec in compose["services"].items() if "agent_worker" in spec.get("command", [])]


def generated(agents: int) -> dict:
    from launcher.compose import agents_compose

    return agents_compose(yaml.safe_load((ROOT / "docker-compose.yml").read_text()), agents)


def flag(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


STACKS = {"docker-compose.yml": (lambda: COMPOSE, 2), "written for 3": (lambda: generated(3), 3)}


@pytest.fixture(params=list(STACKS))
def stack(request) -> tuple[dict, int]:
    make, agents = STACKS[request.param]
    return make(), agents


def test_each_agent_is_a_service_of_its_own_whose_identity_is_its_worker_id(stack):
    compose, size = stack
    agents = agent_services(compose)
    assert agents == [f"agent-{i}" for i in range(size)], agents
    rdzv_ids = set()
    for name in agents:
        torchrun, argv = agent_argv(name, compose)
        config = importlib.import_module("agent_worker.__main__").parse_args(argv[1:])
        d = Path("/pki") / name
        # its worker id (the ACL's key), its user name and its certificate are all its own name
        assert config.worker_id == config.security.user == name
        assert (config.security.tls_cert, config.security.tls_key, config.security.password_file) == (
            d / f"{name}.pem",
            d / f"{name}.key",
            d / f"{name}.password",
        )
        assert flag(argv, "--seed") == "-1"  # derived from the worker id: a seed of its own
        assert "--run-dir" not in argv  # runs/<env>-<planner>-<worker id>: its own, across restarts
        # ONE training group: every agent's torchrun waits for all of them at the same rendezvous
        from torch.distributed.run import get_args_parser

        parsed = get_args_parser().parse_args([*torchrun, "-m", "agent_worker"])
        assert parsed.nnodes == str(size) and parsed.rdzv_endpoint == "rendezvous:29400"
        rdzv_ids.add(parsed.rdzv_id)
        spec = compose["services"][name]
        assert "container_name" not in spec and "ports" not in spec
    assert len(rdzv_ids) == 1, rdzv_ids  # one group, with an id of its size's own
    assert rdzv_ids != {"hp"} and next(iter(rdzv_ids)).endswith(f"-{size}"), rdzv_ids


def test_no_two_agents_share_a_volume_a_user_or_a_user_name(stack):
    compose, size = stack
    agents = agent_services(compose)
    assert len(agents) == size >= 2
    volumes = {a: {v.split(":")[0] for v in compose["services"][a]["volumes"]} for a in agents}
    for a in agents:
        for b in agents:
            assert a == b or not volumes[a] & volumes[b], (a, b, volumes[a] & volumes[b])
    # each mounts exactly its own identity (read-only) and one run volume, of a group of this size
    dirs = pki_volumes(compose)
    for i, a in enumerate(agents):
        mounts = compose["services"][a]["volumes"]
        assert [m for m in mounts if m.split(":")[0] in dirs] == [f"pki-agent-{i}:/pki/{a}:ro"], mounts
        assert dirs[f"pki-agent-{i}"] == a
        assert [m for m in mounts if m.split(":")[1] == "/runs"] == [f"runs-agent-{i}-of-{size}:/runs"], mounts
    users = [compose["services"][a]["user"].split(":")[0] for a in agents]
    names = [agent_argv(a, compose)[1][agent_argv(a, compose)[1].index("--user") + 1] for a in agents]
    assert len(set(users)) == len(set(names)) == size, (users, names)
    # the pki service hands each agent's files to that agent's user
    owners = pki_owners(compose)
    assert [owners[a] for a in agents] == users


def test_the_router_admits_each_agent_to_its_own_worker_keys_only(stack, tmp_path):
    """The pki service's command run as compose runs it: each agent's certificate names it, and the router's
    access control gives it one subject (certificate AND user name) whose rules name its own worker id only:
    it may announce `workers/<itself>` and serve `replay/<itself>`, no other worker's keys."""
    import tyro
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    from launcher.certs import PkiConfig, write_fabric_pki

    compose, size = stack
    config = tyro.cli(PkiConfig, args=[interpolate(a) for a in compose["services"]["pki"]["command"]][3:])
    config.out = tmp_path
    write_fabric_pki(config, log=lambda msg: None)
    acl = json.loads((tmp_path / "router" / "router.json5").read_text())["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}
    policies = {s: p["rules"] for p in acl["policies"] for s in p["subjects"]}
    users = dict(line.split(":", 1) for line in (tmp_path / "router" / "users.txt").read_text().split())
    agents = agent_services(compose)
    assert len(agents) == size
    for name in agents:
        cert = x509.load_pem_x509_certificate((tmp_path / name / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert list(eku) == [ExtendedKeyUsageOID.CLIENT_AUTH]  # it cannot pose as the router
        assert users[name] == (tmp_path / name / f"{name}.password").read_text().strip()
        [subject] = [s for s in acl["subjects"] if name in s.get("cert_common_names", [])]
        assert subject == {"id": subject["id"], "cert_common_names": [name], "usernames": [name]}
        keys = {k for rid in policies[subject["id"]] for k in rules[rid]["key_exprs"]}
        workers_keys = {k for k in keys if "/workers/" in k or "/replay/" in k}
        assert workers_keys == {f"hp/*/workers/{name}", f"hp/*/replay/{name}"}, workers_keys
        assert not any("**" in k for k in keys), keys
    # and no identity the agents could share: every subject is one identity, every password another
    assert len(set(users.values())) == len(users)
    assert all(len(s["cert_common_names"]) == 1 for s in acl["subjects"])


def test_the_checked_in_file_is_the_generators_for_two_and_the_file_for_three_is_valid_compose(tmp_path):
    """docker-compose.yml is what `python -m launcher.compose --agents 2` writes (agent-1 cannot drift from
    agent-0), and the command writes a file for 3 that `docker compose config` accepts (where the CLI is)."""
    assert generated(2) == {k: v for k, v in COMPOSE.items() if not k.startswith("x-")}
    out = subprocess.run(
        [sys.executable, "-m", "launcher.compose", "--agents", "3"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert yaml.safe_load(out.stdout) == generated(3)
    assert set(agent_services(generated(3))) == {"agent-0", "agent-1", "agent-2"}
    bad = subprocess.run(
        [sys.executable, "-m", "launcher.compose", "--agents", "0"], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode == 2 and "at least 1 agent" in bad.stderr and "Traceback" not in bad.stderr
    path = tmp_path / "docker-compose.agents.yml"
    path.write_text(out.stdout)
    if (
        shutil.which("docker") is None
        or subprocess.run(["docker", "compose", "version"], capture_output=True).returncode
    ):
        pytest.skip("no docker compose CLI here to validate the file with (the checks above ran)")
    config = subprocess.run(
        ["docker", "compose", "-f", str(path), "config", "--format", "json"], capture_output=True, text=True, timeout=60
    )
    assert config.returncode == 0, config.stderr
    resolved = json.loads(config.stdout)
    assert set(resolved["services"]) >= {"agent-0", "agent-1", "agent-2", "pki", "router", "planner", "rendezvous"}
