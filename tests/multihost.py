"""Separate network hosts on one machine, for tests: Linux network namespaces on one bridge.

`Hosts` makes hosts a, b, c, ... (namespaces `<tag>-a`, ...), each with loopback up and one interface, `hp0`, at
10.233.0.<n>/24, wired by a veth pair to a bridge that lives in a namespace of its own (`<tag>-sw`, the
"switch"). Nothing is added to the machine's own network namespace: the test range exists only inside these
namespaces, and the switch's fresh netfilter (ACCEPT, per namespace) forwards between them whatever the
machine's own firewall does to bridged traffic. `cut(host)` / `mend(host)` take a host's cable out and
put it back (its switch-side veth down/up): a partition with no RST, as a pulled cable or a dead switch port.

Every name starts with `hpmh<pid in hex>n<count>`, the creating process and its count of `Hosts`: `sweep_stale()` removes what a run that died
left behind (its pid no longer alive), never another live run's. `close()` kills every process started on
these hosts (by the pids `ip netns pids` lists, i.e. only processes inside our own namespaces) and deletes
the namespaces, which takes their veths and the bridge with them.

Also a CLI, for a look by hand: `python -m tests.multihost up` (prints the hosts and waits; Ctrl-C tears down),
`python -m tests.multihost sweep`."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

PREFIX = "hpmh"
SUBNET = "10.233.0"
IFNAME = "hp0"  # every host's interface to the switch: GLOO_SOCKET_IFNAME on each host
ROOT = Path(__file__).resolve().parent.parent


def unavailable_reason() -> str | None:
    """Why this machine cannot make hosts, or None."""
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root (ip netns add, veth pairs and a bridge)"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    probe = f"{PREFIX}probe{os.getpid():x}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, check=False)
    if made.returncode != 0:
        return f"`ip netns add` fails here: {made.stderr.strip()}"
    try:
        veth = subprocess.run(
            ["ip", "-n", probe, "link", "add", "v0", "type", "veth", "peer", "name", "v1"],
            capture_output=True,
            text=True,
            check=False,
        )
        if veth.returncode != 0:
            return f"veth pairs are not available: {veth.stderr.strip()}"
        bridge = subprocess.run(
            ["ip", "-n", probe, "link", "add", "br0", "type", "bridge"], capture_output=True, text=True, check=False
        )
        if bridge.returncode != 0:
            return f"Linux bridges are not available: {bridge.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True, check=False)
    return None


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if check and proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip()}")
    return proc


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _namespaces() -> list[str]:
    return [line.split()[0] for line in _ip("netns", "list", check=False).stdout.splitlines() if line.strip()]


def _kill_namespace_processes(ns: str) -> None:
    pids = [int(p) for p in _ip("netns", "pids", ns, check=False).stdout.split()]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def sweep_stale() -> list[str]:
    """Deletes the namespaces (and so their links) of earlier runs whose process is gone; returns their names."""
    swept = []
    for ns in _namespaces():
        found = re.fullmatch(rf"{PREFIX}([0-9a-f]+)n\d+-\w+", ns)
        if found and not _pid_alive(int(found.group(1), 16)):
            _kill_namespace_processes(ns)
            _ip("netns", "del", ns, check=False)
            swept.append(ns)
    return swept


_made = 0  # Hosts made by this process: the n<count> in their tag


@dataclass(frozen=True)
class Host:
    name: str  # a, b, c ...
    ns: str  # its network namespace
    address: str  # its address on the switch
    switch_port: str  # the switch-side end of its veth (what cut() takes down)


class Hosts:
    """`count` hosts on one switch. Use as a context manager, or call close() (idempotent)."""

    def __init__(self, count: int = 3, tag: str | None = None) -> None:
        global _made
        _made += 1
        self.tag = tag or f"{PREFIX}{os.getpid():x}n{_made}"
        self.switch = f"{self.tag}-sw"
        self.hosts: dict[str, Host] = {}
        self._procs: list[subprocess.Popen] = []
        self._closed = False
        try:
            self._build(count)
        except BaseException:
            self.close()
            raise

    def _build(self, count: int) -> None:
        _ip("netns", "add", self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for i in range(count):
            name = "abcdefgh"[i]
            ns, port, address = f"{self.tag}-{name}", f"port-{name}", f"{SUBNET}.{i + 1}"
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", self.switch, "link", "add", port, "type", "veth", "peer", "name", IFNAME, "netns", ns)
            _ip("-n", self.switch, "link", "set", port, "master", "br0")
            _ip("-n", self.switch, "link", "set", port, "up")
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", IFNAME)
            _ip("-n", ns, "link", "set", IFNAME, "up")
            self.hosts[name] = Host(name, ns, address, port)

    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    def __enter__(self) -> Hosts:  # noqa: PYI034 (not subclassed)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def env(self, **extra: str) -> dict[str, str]:
        """This checkout's python path for a process on one of the hosts."""
        return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1", **extra}

    def popen(self, host: str, argv: list[str], log: Path, **env: str) -> subprocess.Popen:
        """`argv` run on `host` (ip netns exec: the process is argv itself, in that namespace), output to `log`."""
        with open(log, "ab") as out:  # the child keeps its own copy of the descriptor
            proc = subprocess.Popen(
                ["ip", "netns", "exec", self.hosts[host].ns, *argv],
                env=self.env(**env),
                stdout=out,
                stderr=subprocess.STDOUT,
                cwd=ROOT,
            )
        self._procs.append(proc)
        return proc

    def run(self, host: str, argv: list[str], timeout_s: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["ip", "netns", "exec", self.hosts[host].ns, *argv],
            env=self.env(),
            capture_output=True,
            text=True,
            timeout=timeout_s,
            cwd=ROOT,
            check=False,
        )

    def cut(self, host: str) -> None:
        _ip("-n", self.switch, "link", "set", self.hosts[host].switch_port, "down")

    def mend(self, host: str) -> None:
        _ip("-n", self.switch, "link", "set", self.hosts[host].switch_port, "up")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for proc in self._procs:
            if proc.poll() is None:
                proc.kill()
        for proc in self._procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        names = [h.ns for h in self.hosts.values()] + [self.switch]
        for ns in names:
            if ns in _namespaces():
                _kill_namespace_processes(ns)  # anything a test's processes started in turn
                _ip("netns", "del", ns, check=False)


def wait_listening(hosts: Hosts, host: str, port: int, timeout_s: float = 120) -> bool:
    """Whether something on `host` listens on TCP `port` within `timeout_s` (its /proc/net/tcp, no probe)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        out = hosts.run(host, ["cat", "/proc/net/tcp"], timeout_s=10).stdout
        if re.search(rf"^\s*\d+: [0-9A-F]+:{port:04X} [0-9A-F]+:0000 0A", out, re.MULTILINE):
            return True
        time.sleep(0.5)
    return False


PLANNER_PORT = 7447  # host a: the planner, the Zenoh router every other host's router meshes with
ROUTER_PORT = 7447  # hosts b, c: their own router, on their loopback, for their own workers
ROUTERS = ("router-b", "router-c")  # each worker host's router: a group identity to host a
WORKERS = ("b-member", "c-member", "b-lone", "c-lone")  # the worker ids the tests start, one identity each
CONTROLLER = "controller"  # hp-query asking for the planner's status
RENDEZVOUS_PORT = 29500  # host b: the training group's store (rank 0)
TORCHRUN_RENDEZVOUS_PORT = 29400  # host b: `hp-worker rendezvous`, where the members' torchrun meet
DELAY_PROXY_PORT = 7448  # host a: bench/delay_proxy.py, relaying to the planner's 7447 with a delay
TASK = "FetchReach-v4"
TINY_WORKER = [
    "--env",
    TASK,
    "--cycles",
    "2",
    "--updates",
    "2",
    "--batch-size",
    "16",
    "--test-episodes",
    "1",
    "--hidden",
    "16",
    "--buffer-size",
    "5000",
    "--no-tensorboard",
    "--no-progress",
    "--plan-timeout-s",
    "0.5",
]
TINY_PLANNER = [
    "--warmup-episodes",
    "4",
    "--min-train-steps",
    "20",
    "--qualify-factor",
    "0.5",
    "--trainer",
    "thread",
    "--status-log-interval-s",
    "2",
    "--repair-interval-s",
    "0.5",
]


class HpSystem:
    """The layout of docs/multi-host.md on `Hosts`: host a runs hp-planner as the Zenoh router; hosts b and c
    each run hp-router (loopback for their workers, meshed with a's) and one member of a training group of 2
    that meets on b's address. Each method starts one process and returns it; the argv are the documented
    commands, with the test's tiny settings."""

    def __init__(
        self, hosts: Hosts, work: Path, group_timeout_s: float = 60, secure: bool = False, delay_ms: float = 0.0
    ) -> None:
        self.hosts, self.work, self.group_timeout_s, self.secure = hosts, work, group_timeout_s, secure
        work.mkdir(parents=True, exist_ok=True)
        self.scheme = "tls" if secure else "tcp"
        self.planner_address = f"{self.scheme}/{hosts['a'].address}:{PLANNER_PORT}"
        # delay_ms > 0: every worker host's router dials a delay proxy on host a instead, which relays to the
        # planner with that one-way delay each way (the kernel here has no netem: bench/delay_proxy.py).
        self.delay_ms = delay_ms
        self.router_upstream = (
            f"{self.scheme}/{hosts['a'].address}:{DELAY_PROXY_PORT}" if delay_ms > 0 else self.planner_address
        )
        self.local_router = f"{self.scheme}/127.0.0.1:{ROUTER_PORT}"
        self.rendezvous = f"tcp://{hosts['b'].address}:{RENDEZVOUS_PORT}"
        self.members: dict[str, subprocess.Popen] = {}
        self.routers: dict[str, subprocess.Popen] = {}
        if secure:
            from launcher.certs import make_run_pki

            # One CA and an identity per process. Certificates of the servers (the planner on host a, each worker
            # host's router) are valid for every host's address and for loopback (each host's workers dial their
            # own router on 127.0.0.1). Host a sees each worker host's router as a group identity (it speaks for
            # any of that host's workers); a worker host's router sees host a as the planner.
            names = ("localhost", "127.0.0.1", *(h.address for h in hosts.hosts.values()))
            self.pki = make_run_pki(
                work / "pki",
                servers={"planner": names, **{r: names for r in ROUTERS}},
                clients=(*ROUTERS, *WORKERS, CONTROLLER),
            )

    def identity(self, name: str, router: bool = False) -> list[str]:
        """The secure-fabric flags of a process with identity `name` (a router also checks who connects)."""
        if not self.secure:  # a plain listener on host a's network address is fail-open: it must say so
            return ["--insecure"] if router and name == "planner" else []
        ident = self.pki.identities[name]
        flags = ["--tls-ca", str(self.pki.ca), "--tls-cert", str(ident.cert), "--tls-key", str(ident.key)]
        if router and name == "planner":
            flags += ["--users-file", str(self.pki.users_file), "--access-control", "--group-identities", *ROUTERS]
        elif router:  # a worker host's router: its own workers and controller, and host a (the planner) upstream
            flags += [
                "--users-file",
                str(self.pki.users_file),
                "--access-control",
                "--worker-identities",
                *WORKERS,
                "--controller-identities",
                CONTROLLER,
                "--upstream-planner-identity",
                "planner",
            ]
        if not router or name != "planner":  # a router that dials another authenticates like any session
            flags += ["--user", name, "--password-file", str(ident.password_file)]
        return flags

    def log(self, name: str) -> Path:
        return self.work / f"{name}.log"

    def planner_argv(self) -> list[str]:
        return [
            sys.executable,
            "-m",
            "planner_service",
            "--mode",
            "router",
            "--listen",
            self.planner_address,
            *self.identity("planner", router=True),
            *TINY_PLANNER,
        ]

    def router_argv(self, host: str) -> list[str]:
        return [
            sys.executable,
            "-m",
            "protocol.router",
            "--listen",
            self.local_router,
            "--connect",
            self.router_upstream,
            *self.identity(f"router-{host}", router=True),
        ]

    def delay_proxy_argv(self) -> list[str]:
        a = self.hosts["a"].address
        return [
            sys.executable,
            str(ROOT / "bench" / "delay_proxy.py"),
            "--listen",
            f"{a}:{DELAY_PROXY_PORT}",
            "--target",
            f"{a}:{PLANNER_PORT}",
            "--delay-ms",
            str(self.delay_ms),
        ]

    def rendezvous_argv(self) -> list[str]:
        """torchrun's meeting point on host b, on b's address (hp-worker rendezvous listens on 0.0.0.0 unless told)."""
        return [
            sys.executable,
            "-m",
            "agent_worker",
            "rendezvous",
            "--host",
            self.hosts["b"].address,
            "--port",
            str(TORCHRUN_RENDEZVOUS_PORT),
        ]

    def torchrun_argv(self, host: str, seed: int, epochs: int) -> list[str]:
        """A member on `host` started by torchrun, as docs/multi-host.md runs it: c10d rendezvous at host b's
        `hp-worker rendezvous`, and --local-addr this host's address (the address rank 0's torchrun gives the
        others for its store: without it, its host name, which need not resolve to an address they reach)."""
        return [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nnodes",
            "2",
            "--nproc-per-node",
            "1",
            "--rdzv-backend",
            "c10d",
            "--rdzv-endpoint",
            f"{self.hosts['b'].address}:{TORCHRUN_RENDEZVOUS_PORT}",
            "--rdzv-conf",
            "is_host=false",
            "--rdzv-id",
            "hp",
            "--max-restarts",
            "3",
            "--local-addr",
            self.hosts[host].address,
            "-m",
            "agent_worker",
            *self.member_worker_args(host, seed, epochs),
        ]

    def member_worker_args(self, host: str, seed: int, epochs: int) -> list[str]:
        """hp-worker's flags for the group member on `host`, however it is started (a fixed rank, torchrun)."""
        return [
            *TINY_WORKER,
            "--epochs",
            str(epochs),
            "--seed",
            str(seed),
            "--planner",
            "on",
            "--connect",
            self.local_router,
            *self.identity(f"{host}-member"),
            "--worker-id",
            f"{host}-member",
            "--run-dir",
            str(self.run_dir(host)),
            "--group-timeout-s",
            str(self.group_timeout_s),
        ]

    def member_argv(self, host: str, rank: int, epochs: int) -> list[str]:
        return [
            sys.executable,
            "-m",
            "agent_worker",
            *self.member_worker_args(host, rank, epochs),
            "--group-size",
            "2",
            "--group-rank",
            str(rank),
            "--group-rendezvous",
            self.rendezvous,
        ]

    def run_dir(self, host: str) -> Path:
        return self.work / f"run-{host}"

    def start_planner(self) -> subprocess.Popen:
        self.planner = self.hosts.popen("a", self.planner_argv(), self.log("planner"))
        return self.planner

    def start_router(self, host: str) -> subprocess.Popen:
        self.routers[host] = self.hosts.popen(host, self.router_argv(host), self.log(f"router-{host}"))
        return self.routers[host]

    def start_delay_proxy(self) -> subprocess.Popen:
        self.delay_proxy = self.hosts.popen("a", self.delay_proxy_argv(), self.log("delay-proxy"))
        return self.delay_proxy

    def start_rendezvous(self) -> subprocess.Popen:
        self.rendezvous_service = self.hosts.popen("b", self.rendezvous_argv(), self.log("rendezvous"))
        return self.rendezvous_service

    def start_torchrun_member(self, host: str, seed: int, epochs: int) -> subprocess.Popen:
        """torchrun on `host` (its agent; the member is its child). The store is the member's own, not the
        agent's (TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1): rank 0's then listens on its --local-addr alone."""
        self.members[host] = self.hosts.popen(
            host,
            self.torchrun_argv(host, seed, epochs),
            self.log(f"member-{host}"),
            GLOO_SOCKET_IFNAME=IFNAME,
            TORCH_DISABLE_SHARE_RDZV_TCP_STORE="1",
        )
        return self.members[host]

    def start_member(self, host: str, rank: int, epochs: int) -> subprocess.Popen:
        # gloo's own connections go out of the host's interface to the switch (GLOO_SOCKET_IFNAME).
        self.members[host] = self.hosts.popen(
            host, self.member_argv(host, rank, epochs), self.log(f"member-{host}"), GLOO_SOCKET_IFNAME=IFNAME
        )
        return self.members[host]

    def start_lone_worker(self, host: str, epochs: int) -> subprocess.Popen:
        """A worker of no group on `host` (`<host>-lone`): it trains on through a partition, so what it
        publishes while cut off is still there to be replayed when the link is back."""
        argv = [
            sys.executable,
            "-m",
            "agent_worker",
            *TINY_WORKER,
            "--epochs",
            str(epochs),
            "--seed",
            "7",
            "--planner",
            "on",
            "--connect",
            self.local_router,
            *self.identity(f"{host}-lone"),
            "--worker-id",
            f"{host}-lone",
            "--run-dir",
            str(self.run_dir(f"{host}-lone")),
        ]
        self.members[f"{host}-lone"] = self.hosts.popen(host, argv, self.log(f"lone-{host}"))
        return self.members[f"{host}-lone"]

    def start_all(self, epochs: int) -> None:
        self.start_fabric()
        self.start_member("b", 0, epochs)
        self.start_member("c", 1, epochs)

    def start_fabric(self) -> None:
        """The planner on host a (and the delay proxy, if any), then each worker host's router."""
        self.start_planner()
        if not wait_listening(self.hosts, "a", PLANNER_PORT):
            raise RuntimeError("the planner never listened: " + self.log("planner").read_text()[-2000:])
        if self.delay_ms > 0:
            self.start_delay_proxy()
            if not wait_listening(self.hosts, "a", DELAY_PROXY_PORT):
                raise RuntimeError("the delay proxy never listened: " + self.log("delay-proxy").read_text()[-2000:])
        for host in ("b", "c"):
            self.start_router(host)
        for host in ("b", "c"):
            if not wait_listening(self.hosts, host, ROUTER_PORT):
                raise RuntimeError(f"router {host} never listened: " + self.log(f"router-{host}").read_text()[-2000:])

    def status(self, via: str = "b", timeout_s: float = 5) -> dict | None:
        """The planner's status, asked from `via` through that host's own router (None: no answer)."""
        proc = self.hosts.run(
            via,
            [
                sys.executable,
                "-m",
                "protocol.query_cli",
                "--status",
                "--task",
                TASK,
                "--connect",
                self.local_router,
                *self.identity(CONTROLLER),
                "--timeout-s",
                str(timeout_s),
            ],
            timeout_s=timeout_s + 90,
        )
        if proc.returncode != 0:
            return None
        return json.loads(proc.stdout)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "sweep":
        print("swept:", sweep_stale())
        return
    reason = unavailable_reason()
    if reason:
        sys.exit(f"multihost: {reason}")
    sweep_stale()
    with Hosts(3) as hosts:
        for h in hosts.hosts.values():
            print(f"host {h.name}: ip netns exec {h.ns} ...  address {h.address} on {IFNAME}")
        print("Ctrl-C tears them down")
        try:
            signal.pause()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
