"""`hp-run`: the whole Hindsight Planner system on one machine (the embedded default).

Starts the planner service as the Zenoh router and N agent workers as separate processes
connected to it. By default the N workers are ONE training group: they train a single policy
together (torch.distributed, gloo, rendezvous on 127.0.0.1), so more workers learn faster;
`--independent` starts N separate learners instead (one policy each, as the seed studies did).
It shows one line per epoch of the group, and leaves everything in one run directory:

    <run_dir>/resolved_config.json  every setting of the three sections with its source, the git commit,
                                  library versions and CPU model (each worker-<i>/ and planner/ has its own)
    <run_dir>/planner/            planner log and per-task checkpoints
    <run_dir>/worker-<i>/         metrics.jsonl/.csv, worker.log, stdout.log, checkpoint, outbox (the
                                  published episodes, replayed after a restart; and
                                  metrics.superseded-<n>.jsonl: rows a restart wrote again)
    <run_dir>/learning_curves.png
    <run_dir>/summary.json        the last metrics of every worker, exit codes, restarts

hp-run supervises what it started. A planner that dies is restarted from its checkpoint, with
backoff. A worker that dies takes its group down with it (the others notice at once and stop
without touching their checkpoints); hp-run then restarts the whole group, which resumes from
the last checkpoint. An independent worker that dies is restarted alone. After `--max-restarts`
of either, hp-run stops and says what to run to resume. Ctrl-C or SIGTERM stops every process
cleanly: the workers agree on a cycle, finish it and checkpoint, then the planner checkpoints.

Its settings are three sections, each resolved as hp_common/settings.py says (built-in default < the env's
preset < --config < flags): [launcher] (LauncherConfig, below), [worker] (the worker's own WorkerConfig,
flags --worker.FLAG) and [planner] (the planner's own PlannerServiceConfig, --planner.FLAG). Each child is
told what a file or flag set; the presets it finds itself. A run dir resumed with other training-shaping
settings is refused unless --override.
"""

from __future__ import annotations

import json
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO

import tyro

from agent_worker.checkpoint import EXIT_CORRUPT_CHECKPOINT
from agent_worker.config import PlannerMode, WorkerConfig
from agent_worker.envs import EnvSpecError, make_env
from agent_worker.group import EXIT_GROUP_LOST
from agent_worker.metrics import read_metrics
from agent_worker.plots import plot_learning_curves
from hp_common import settings
from planner_service.config import PlannerServiceConfig
from protocol.zenoh_config import FabricSecurity


@dataclass
class LauncherConfig:
    """hp-run's own settings (the [launcher] table of a preset or config file); the workers' and the planner's are
    their programs' own config dataclasses."""

    workers: int = 2
    """Agent worker processes: one training group (one policy) unless --independent."""
    independent: bool = False
    """Run the workers as separate learners, one policy each, instead of one training group."""
    seed: int = 0
    """Worker i gets seed + i (its envs, exploration and replay sampling); the planner gets seed."""
    port: int = 7447
    """TCP port on 127.0.0.1 where the planner listens as the Zenoh router (0: pick a free one)."""
    run_dir: Path | None = None
    """Run directory (default runs/hp-<env>-<time>); a run dir with checkpoints resumes."""
    worker_args: str = ""
    """Escape hatch: extra hp-worker flags in one string (checked before anything starts; --worker.FLAG is the
    same)."""
    planner_args: str = ""
    """Escape hatch: extra hp-planner flags in one string (checked before anything starts; --planner.FLAG is the
    same)."""
    max_restarts: int = 3
    """Restarts of a dead planner, and of a dead worker's group (or of an independent worker), before giving up."""
    stop_timeout_s: float = 60.0
    """How long to wait for processes to checkpoint and exit before killing them."""
    secure: bool = False
    """Secure fabric: a throw-away CA and one identity per process for this run (<run_dir>/pki), mutual TLS,
    passwords and access control, each process allowed only its role (docs/security.md)."""
    config: Path | None = None
    """TOML file with [launcher], [worker] and [planner] tables over the env's preset (flags override it)."""
    print_config: bool = False
    """Print every resolved setting of the three sections with its source, and exit."""
    override: bool = False
    """Resume a run dir whose recorded training-shaping settings differ from these."""


# hp-run's short flags for the settings a user sets most, and the section flag each one is.
SHORT_FLAGS = {
    "--env": "--worker.env",
    "--epochs": "--worker.epochs",
    "--cycles": "--worker.cycles",
    "--planner": "--worker.planner",
    "--group-timeout-s": "--worker.group-timeout-s",
    "--k": "--planner.k",
    "--strategy": "--planner.strategy",
    "--warmup-episodes": "--planner.warmup-episodes",
}
# The learner's arithmetic and device: one flag for every worker and the planner's trainer (docs/hardware.md).
BOTH_FLAGS = frozenset({"--precision", "--device"})
# Settings hp-run gives each child itself (per worker, or from --seed, --port, --secure, --run-dir).
WORKER_OWNED = frozenset(
    {
        "seed",
        "connect",
        "worker_id",
        "run_dir",
        "progress",
        "group_size",
        "group_rank",
        "group_rendezvous",
        "group_id",
        "tls_ca",
        "tls_cert",
        "tls_key",
        "user",
        "password_file",
        "users_file",
        "access_control",
    }
)
PLANNER_OWNED = frozenset(
    {
        "mode",
        "listen",
        "connect",
        "checkpoint_dir",
        "seed",
        "tls_ca",
        "tls_cert",
        "tls_key",
        "user",
        "password_file",
        "users_file",
        "access_control",
    }
)
# What may differ when a run dir is resumed (besides the workers' and planner's own cosmetic settings).
LAUNCHER_COSMETIC = frozenset(
    {"port", "run_dir", "worker_args", "planner_args", "max_restarts", "stop_timeout_s", "secure"}
)
HP_RUN = "hp-run"  # the source of a value hp-run sets for its children


@dataclass
class RunConfig:
    """hp-run's resolved settings: its own, and the workers' and the planner's own config dataclasses, each with
    where every value came from."""

    launcher: settings.Resolved
    worker: settings.Resolved
    planner: settings.Resolved

    @property
    def sections(self) -> dict[str, settings.Resolved]:
        return {"launcher": self.launcher, "worker": self.worker, "planner": self.planner}

    @property
    def run(self) -> LauncherConfig:
        return self.launcher.config

    @property
    def env(self) -> str:
        return self.worker.config.env

    @property
    def planner_on(self) -> bool:
        return self.worker.config.planner is PlannerMode.ON


def split_sections(argv: list[str]) -> tuple[list[str], list[str], list[str]]:
    """hp-run's argv as (launcher, worker, planner) flags: `--worker.X` and `--planner.X` lose their prefix, the
    short flags (SHORT_FLAGS) go to their section, BOTH_FLAGS to the worker's and the planner's, and each flag
    takes the values that follow it."""
    out: dict[str, list[str]] = {"launcher": [], "worker": [], "planner": []}
    target = out["launcher"]
    pending_both: list[str] | None = None  # a BOTH_FLAGS flag whose value comes next
    for arg in argv:
        if pending_both is not None and not arg.startswith("--"):
            out["worker"].append(arg)
            out["planner"].append(arg)
            continue
        pending_both = None
        if arg.startswith("--"):
            name, eq, value = arg.partition("=")
            if name in BOTH_FLAGS:
                out["worker"].append(arg)
                out["planner"].append(arg)
                pending_both = [] if not eq else None
                continue
            name = SHORT_FLAGS.get(name, name)
            section, dot, rest = name[2:].partition(".")
            if dot and section in ("worker", "planner"):
                target = out[section]
                target.append(f"--{rest}{eq}{value}")
                continue
            target = out["launcher"]
            target.append(f"{name}{eq}{value}")
        else:
            target.append(arg)
    return out["launcher"], out["worker"], out["planner"]


def _check_not_owned(resolved: settings.Resolved, owned: frozenset[str], section: str) -> None:
    for key in sorted(owned):
        source = resolved.sources.get(key, settings.DEFAULT)
        if source.split(" ")[0] not in (settings.DEFAULT, settings.PRESET):
            raise settings.ConfigError(
                f"[{section}] {key} ({source}): hp-run sets it for each process itself "
                f"(--seed, --port, --run-dir, --secure); leave it out"
            )


def resolve_run(argv: list[str]) -> RunConfig:
    """hp-run's settings from its command line: for each section, built-in default < the env's preset < --config <
    flags, each section checked by its own program's parser before anything starts. Raises settings.ConfigError."""
    from agent_worker.__main__ import env_is_registered
    from agent_worker.__main__ import resolve_args as resolve_worker
    from planner_service.__main__ import resolve_args as resolve_planner

    launcher_argv, worker_argv, planner_argv = split_sections(join_repeated_flags(argv))
    config_file = settings.scan_flag(launcher_argv, "--config")
    file_data = settings.read_config_file(Path(config_file)) if config_file else None
    config_path = Path(config_file) if config_file else None
    env = settings.scan_flag(worker_argv, "--env") or (file_data or {}).get("worker", {}).get("env") or WorkerConfig.env
    presets = settings.load_presets(
        env_is_registered, {"launcher": LauncherConfig, "worker": WorkerConfig, "planner": PlannerServiceConfig}
    )

    def parse_launcher(args: list[str], default: LauncherConfig) -> LauncherConfig:
        return tyro.cli(
            LauncherConfig,
            prog="hp-run",
            args=args,
            default=default,
            description=DESCRIPTION,
            config=(tyro.conf.EnumChoicesFromValues,),
        )

    launcher = settings.resolve(
        LauncherConfig, "launcher", launcher_argv, parse_launcher, presets.get(env), config_path, file_data
    )
    # The escape hatches are flags of the sections like any other, after them (so they win), and checked the same.
    worker_argv += shlex.split(launcher.config.worker_args)
    planner_argv += shlex.split(launcher.config.planner_args)
    worker = resolve_worker(worker_argv, file_data, config_path)
    if worker.config.env != env:  # the presets of every section were picked for `env`
        raise settings.ConfigError(f"--worker-args sets the env ({worker.config.env}); give it as --env")
    planner = resolve_planner(planner_argv, file_data, config_path, env=env)
    _check_not_owned(worker, WORKER_OWNED, "worker")
    _check_not_owned(planner, PLANNER_OWNED, "planner")
    # hp-run's own choices for its children, where neither a preset, a file nor a flag made one.
    if worker.sources["planner"] == settings.DEFAULT:
        worker.config.planner, worker.sources["planner"] = PlannerMode.ON, HP_RUN
    worker.config.progress, worker.sources["progress"] = False, HP_RUN
    if planner.sources["trainer_priority"] == settings.DEFAULT:
        # The workers share this machine: at idle priority the planner's training would get no CPU while they train.
        planner.config.trainer_priority, planner.sources["trainer_priority"] = "normal", HP_RUN
    worker.config.seed, worker.sources["seed"] = launcher.config.seed, HP_RUN + " (--seed; worker i: + i)"
    planner.config.planner.seed, planner.sources["seed"] = launcher.config.seed, HP_RUN + " (--seed)"
    return RunConfig(launcher, worker, planner)


def to_flags(resolved: settings.Resolved, keys: list[str]) -> list[str]:
    """The flags that set `keys` of a resolved config to their values, as the program's parser reads them."""
    table = settings.keys_of(type(resolved.config))
    out: list[str] = []
    for key in keys:
        value = settings.get_path(resolved.config, table[key].path)
        flag = "--" + key.replace("_", "-")
        if isinstance(value, bool):
            out.append(flag if value else f"--no-{key.replace('_', '-')}")
        elif value is None:
            out += [flag, "None"]
        elif isinstance(value, list):
            out += [flag, *(str(settings.plain(v)) for v in value)]
        else:
            out += [flag, str(settings.plain(value))]
    return out


def _given(resolved: settings.Resolved, owned: frozenset[str]) -> list[str]:
    """The keys a child must be told: set by a file, a flag or hp-run (a preset or default it finds itself)."""
    return [
        k
        for k in settings.keys_of(type(resolved.config))
        if k not in owned
        and k not in settings.CONTROL_KEYS
        and k != "env"
        and resolved.sources.get(k, settings.DEFAULT).split(" ")[0] not in (settings.DEFAULT, settings.PRESET)
    ]


@dataclass(frozen=True)
class Fabric:
    """How this run's processes reach the planner: its endpoint and, on a secure fabric, the flags that
    carry each process's own credentials (one identity per worker, one for the status watcher)."""

    endpoint: str
    planner_flags: tuple[str, ...] = ()
    worker_flags: tuple[tuple[str, ...], ...] = ()
    watch_security: FabricSecurity = field(default_factory=FabricSecurity)

    def flags_of_worker(self, i: int) -> tuple[str, ...]:
        return self.worker_flags[i] if self.worker_flags else ()


def worker_id_of(i: int) -> str:
    return f"worker-{i}"


def make_fabric(c: RunConfig, run_dir: Path, port: int) -> Fabric:
    if not c.run.secure:
        return Fabric(f"tcp/127.0.0.1:{port}")
    from launcher.certs import make_run_pki
    from protocol.zenoh_config import PLANNER_IDENTITY, WATCH_IDENTITY

    workers = [worker_id_of(i) for i in range(c.run.workers)]
    pki = make_run_pki(run_dir / "pki", clients=(*workers, WATCH_IDENTITY))
    planner, watch = pki.identities[PLANNER_IDENTITY], pki.identities[WATCH_IDENTITY]

    def flags(name: str) -> tuple[str, ...]:
        ident = pki.identities[name]
        return (
            "--tls-ca",
            str(pki.ca),
            "--tls-cert",
            str(ident.cert),
            "--tls-key",
            str(ident.key),
            "--user",
            ident.name,
            "--password-file",
            str(ident.password_file),
        )

    return Fabric(
        f"tls/localhost:{port}",
        planner_flags=(
            "--tls-ca",
            str(pki.ca),
            "--tls-cert",
            str(planner.cert),
            "--tls-key",
            str(planner.key),
            "--users-file",
            str(pki.users_file),
            "--access-control",
            "--worker-identities",
            *workers,
            "--controller-identities",
            WATCH_IDENTITY,
        ),
        worker_flags=tuple(flags(w) for w in workers),
        watch_security=FabricSecurity(
            tls_ca=pki.ca, tls_cert=watch.cert, tls_key=watch.key, user=watch.name, password_file=watch.password_file
        ),
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def in_group(c: RunConfig) -> bool:
    return not c.run.independent and c.run.workers > 1


def planner_command(c: RunConfig, endpoint: str, run_dir: Path, security_flags: tuple[str, ...] = ()) -> list[str]:
    return [
        sys.executable,
        "-m",
        "planner_service",
        "--mode",
        "router",
        "--listen",
        endpoint,
        *to_flags(c.planner, _given(c.planner, PLANNER_OWNED)),
        "--seed",
        str(c.run.seed),
        "--checkpoint-dir",
        str(run_dir / "planner"),
        *security_flags,
        *(["--override"] if c.run.override else []),
    ]


def worker_command(
    c: RunConfig,
    i: int,
    endpoint: str,
    run_dir: Path,
    rendezvous_port: int | None = None,
    security_flags: tuple[str, ...] = (),
) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "agent_worker",
        "--env",
        c.env,
        *to_flags(c.worker, _given(c.worker, WORKER_OWNED)),
        "--seed",
        str(c.run.seed + i),
        "--connect",
        endpoint,
        "--worker-id",
        worker_id_of(i),
        "--run-dir",
        str(run_dir / f"worker-{i}"),
        "--no-progress",
        *(["--override"] if c.run.override else []),
    ]
    if in_group(c):
        if rendezvous_port is None:
            raise ValueError("a training group needs a rendezvous port")
        cmd += [
            "--group-size",
            str(c.run.workers),
            "--group-rank",
            str(i),
            "--group-rendezvous",
            f"tcp://127.0.0.1:{rendezvous_port}",
            "--group-id",
            run_dir.name,
        ]
    return cmd + list(security_flags)


def wait_for_port(port: int, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the planner exited with code {proc.returncode} before listening; see its log")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"the planner did not listen on port {port} within {timeout_s:.0f} s")


def stop(procs: list[subprocess.Popen], timeout_s: float) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def describe_exit(code: int | None) -> str:
    if code is None:
        return "running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    if code == EXIT_GROUP_LOST:
        return "stopped: its group lost a member"
    if code == EXIT_CORRUPT_CHECKPOINT:
        return "stopped: its checkpoint cannot be used"
    return f"exit code {code}"


def say(msg: str) -> None:
    print(f"hp-run: {msg}", flush=True)


@dataclass
class Child:
    """One process hp-run started: its command, its log, how often it was restarted."""

    name: str
    command: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    _log: IO | None = field(default=None, repr=False)

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        if self._log is None:
            self._log = open(self.log_path, "a")
        # start_new_session: a Ctrl-C in the terminal reaches hp-run only, which then stops
        # the children in order (workers first, so their last episodes reach the planner).
        self.proc = subprocess.Popen(self.command, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def tail(self, n: int = 5) -> str:
        lines = self.log_path.read_text(errors="replace").strip().splitlines()[-n:] if self.log_path.is_file() else []
        return "\n  ".join(lines)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


class PlannerWatch:
    """Planner status for the epoch lines (warm-up progress), over a Zenoh session that rides out restarts."""

    def __init__(self, endpoint: str, task: str, security: FabricSecurity) -> None:
        import zenoh

        from protocol.client import PlannerClient
        from protocol.zenoh_config import ZenohSettings, make_zenoh_config

        self.session = zenoh.open(
            make_zenoh_config(ZenohSettings(mode="peer", connect=[endpoint], retry_connect=True, security=security))
        )
        self.client = PlannerClient(self.session, task)
        self.task = task

    def line(self, warmup: int) -> str:
        status = self.client.status(timeout_s=0.5)
        if status is None:
            return "planner: not answering"
        st = status.get("tasks", {}).get(self.task)
        if st is None:
            return "planner: no episode of this task yet"
        if st.get("ready"):
            return f"planner: plans v{st['model_version']} ({st['qualified']} qualified episodes)"
        need = (st.get("ready_after") or {}).get("train_steps", 0)
        if st["qualified"] >= warmup and st["model_version"] < need:
            return f"planner: training {st['model_version']}/{need} steps ({st['qualified']} qualified episodes)"
        return f"planner: warm-up {st['qualified']}/{warmup} qualified episodes"

    def close(self) -> None:
        self.session.close()


class Supervisor:
    def __init__(self, c: RunConfig, run_dir: Path, fabric: Fabric) -> None:
        self.c = c
        self.run_dir = run_dir
        self.fabric = fabric
        self.endpoint = fabric.endpoint
        self.planner: Child | None = None
        self.planner_restart_at: float | None = None
        self.workers: list[Child] = []
        self.group_restarts = 0
        self.failed: str | None = None  # why the run gave up
        self.printed: dict[int, int] = {}  # worker -> last epoch printed
        # Rows written before this hp-run started are not this run's: a resumed run keeps the epochs of its
        # checkpoint, and a run whose checkpoint is gone finds the old rows until its workers set them aside.
        # Printed with this planner's status, they would read as the run's progress.
        self.started_at = time.time()
        self.watch: PlannerWatch | None = None
        self.epoch_ends: dict[int, list[tuple[int, float]]] = {}  # worker -> (epoch, wall clock at its end) printed

    # ---- planner ----------------------------------------------------------------------
    def start_planner(self) -> None:
        c = self.c
        self.planner = Child(
            "planner",
            planner_command(c, self.endpoint, self.run_dir, self.fabric.planner_flags),
            self.run_dir / "planner" / "planner.log",
        )
        self.planner.start()
        port = int(self.endpoint.rsplit(":", 1)[1])
        try:
            wait_for_port(port, 60.0, self.planner.proc)
        except (RuntimeError, TimeoutError) as exc:
            raise SystemExit(
                f"hp-run: the planner could not start ({exc}):\n  {self.planner.tail()}\n"
                f"hp-run: nothing was trained; fix the above and run the same command again"
            ) from None
        say(f"planner listening on {self.endpoint} (log: {self.planner.log_path})")
        self.watch = PlannerWatch(self.endpoint, c.env, self.fabric.watch_security)

    def check_planner(self) -> None:
        p = self.planner
        if p is None or p.returncode is None:
            return
        now = time.monotonic()
        if self.planner_restart_at is None:
            if p.restarts >= self.c.run.max_restarts:
                say(
                    f"the planner exited ({describe_exit(p.returncode)}) after {p.restarts} restarts; giving up on it: "
                    f"the workers go on without plans. Its log: {p.log_path}"
                )
                p.close()
                self.planner = None
                return
            backoff = min(30.0, 2.0**p.restarts)
            say(
                f"the planner exited ({describe_exit(p.returncode)}); restarting it from its checkpoint in "
                f"{backoff:.0f} s (restart {p.restarts + 1} of {self.c.run.max_restarts}); the workers keep training "
                f"on their goals meanwhile, and it asks them for the episodes it missed"
            )
            self.planner_restart_at = now + backoff
        elif now >= self.planner_restart_at:
            self.planner_restart_at = None
            p.restarts += 1
            p.start()
            say(f"planner restarted (pid {p.proc.pid})")

    # ---- workers ----------------------------------------------------------------------
    def start_workers(self) -> None:
        c = self.c
        rendezvous = free_port() if in_group(c) else None
        if not self.workers:
            self.workers = [
                Child(f"worker-{i}", [], self.run_dir / f"worker-{i}" / "stdout.log") for i in range(c.run.workers)
            ]
        for i, w in enumerate(self.workers):
            w.command = worker_command(c, i, self.endpoint, self.run_dir, rendezvous, self.fabric.flags_of_worker(i))
            w.start()

    def check_workers(self) -> bool:
        """Handles dead workers; returns False once no worker runs any more (finished, or given up)."""
        codes = [w.returncode for w in self.workers]
        if all(code == 0 for code in codes):
            return False
        dead = [(w, code) for w, code in zip(self.workers, codes) if code not in (None, 0)]
        if not dead:
            return True
        # A user error (bad flag, env, mismatched group) or a checkpoint it cannot read: no restart helps.
        refused = [w for w, code in dead if code in (2, EXIT_CORRUPT_CHECKPOINT)]
        if refused:
            self.failed = f"{refused[0].name} refused to run:\n  {refused[0].tail()}"
            return False
        if in_group(self.c):
            return self._restart_group(dead)
        for w, code in dead:
            if w.restarts >= self.c.run.max_restarts:
                self.failed = f"{w.name} died ({describe_exit(code)}) after {w.restarts} restarts:\n  {w.tail()}"
                return False
            w.restarts += 1
            i = self.workers.index(w)
            epoch = _checkpoint_epoch(self.run_dir / w.name)
            say(
                f"{w.name} died ({describe_exit(code)}); restarting it from its checkpoint (epoch {epoch}; "
                f"restart {w.restarts} of {self.c.run.max_restarts})"
            )
            self.printed[i] = min(self.printed.get(i, -1), epoch - 1)
            w.start()
        return True

    def _restart_group(self, dead: list[tuple[Child, int]]) -> bool:
        c = self.c
        first = ", ".join(f"{w.name} {describe_exit(code)}" for w, code in dead if code != EXIT_GROUP_LOST)
        # The others notice the lost member at their next collective (at once for a dead process,
        # within --group-timeout-s for a hung one) and stop without touching their checkpoints.
        deadline = time.monotonic() + c.worker.config.group_timeout_s + c.run.stop_timeout_s
        while any(w.returncode is None for w in self.workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        stop([w.proc for w in self.workers if w.proc is not None], c.run.stop_timeout_s)
        refused = [w for w in self.workers if w.returncode in (2, EXIT_CORRUPT_CHECKPOINT)]
        if refused:  # the member that refused exited after the one seen first
            self.failed = f"{refused[0].name} refused to run:\n  {refused[0].tail()}"
            return False
        epoch = min(_checkpoint_epoch(self.run_dir / w.name) for w in self.workers)
        if self.group_restarts >= c.run.max_restarts:
            self.failed = (
                f"the training group lost a member ({first or 'see the worker logs'}) again after "
                f"{self.group_restarts} restarts; its checkpoints (epoch {epoch}) are intact"
            )
            return False
        self.group_restarts += 1
        say(
            f"the training group lost a member ({first or 'see the worker logs'}); every member stopped, "
            f"checkpoints intact; restarting the group from epoch {epoch} "
            f"(restart {self.group_restarts} of {c.run.max_restarts})"
        )
        for w in self.workers:
            w.restarts += 1
        # The epochs after the checkpoint are trained (and printed) again.
        self.printed = {i: min(e, epoch - 1) for i, e in self.printed.items()}
        self.start_workers()
        return True

    # ---- output -----------------------------------------------------------------------
    def print_new_epochs(self) -> None:
        c = self.c
        shown = range(1) if in_group(c) else range(c.run.workers)  # in a group every row carries the group's figures
        for i in shown:
            for row in read_metrics(self.run_dir / f"worker-{i}" / "metrics.jsonl"):
                if row["epoch"] <= self.printed.get(i, -1) or row.get("time", 0.0) < self.started_at:
                    continue
                self.printed[i] = row["epoch"]
                ends = self.epoch_ends.setdefault(i, [])
                ends.append((row["epoch"], row.get("time", time.time())))
                prefix = f"group of {c.run.workers}" if in_group(c) else f"worker-{i}"
                epochs = c.worker.config.epochs
                line = f"{prefix} " + epoch_line(row, epochs, seconds_left(ends, row, epochs))
                if self.watch is not None:
                    line += " | " + self.watch.line(c.planner.config.planner.warmup_episodes)
                print(line, flush=True)
                if i == shown[-1] and (row["epoch"] + 1) % CURVES_EVERY_EPOCHS == 0:
                    self.plot_curves()

    def plot_curves(self) -> Path:
        """learning_curves.png from every worker's metrics so far (every CURVES_EVERY_EPOCHS epochs, and at the end)."""
        c = self.c
        files = {f"worker-{i}": self.run_dir / f"worker-{i}" / "metrics.jsonl" for i in range(c.run.workers)}
        shape = f"one training group of {c.run.workers}" if in_group(c) else f"{c.run.workers} independent worker(s)"
        path = self.run_dir / "learning_curves.png"
        plot_learning_curves(files, path, f"{c.env}: HP {c.worker.config.planner.value}, {shape}")
        return path

    def stop_all(self) -> None:
        stop([w.proc for w in self.workers if w.proc is not None and w.returncode is None], self.c.run.stop_timeout_s)
        if self.watch is not None:
            self.watch.close()
        if self.planner is not None and self.planner.proc is not None:
            stop([self.planner.proc], self.c.run.stop_timeout_s)
        for child in [*self.workers, *([self.planner] if self.planner else [])]:
            child.close()


def _checkpoint_epoch(worker_dir: Path) -> int:
    from agent_worker.checkpoint import CorruptCheckpoint, checkpoint_epoch

    try:
        return checkpoint_epoch(worker_dir / "checkpoint")
    except CorruptCheckpoint:  # the worker itself says so, and exits EXIT_CORRUPT_CHECKPOINT: not restarted
        return 0


CURVES_EVERY_EPOCHS = 5  # learning_curves.png is redrawn after every this many epochs while the run goes


def seconds_left(ends: list[tuple[int, float]], row: dict, epochs: int) -> float | None:
    """Time to the last epoch at the current rate: the wall clock per epoch over the last (up to) 5 epochs this
    hp-run printed, or the epoch's own time before there are two."""
    left = epochs - row["epoch"] - 1
    recent = ends[-6:]
    if len(recent) >= 2 and recent[-1][0] > recent[0][0]:
        per_epoch = (recent[-1][1] - recent[0][1]) / (recent[-1][0] - recent[0][0])
    elif "epoch_time_s" in row:
        per_epoch = row["epoch_time_s"]
    else:
        return None
    return max(0.0, left * per_epoch)


def format_duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return (
        f"{minutes // 60} h {minutes % 60:02d} min"
        if minutes >= 60
        else (f"{minutes} min" if minutes >= 1 else f"{seconds:.0f} s")
    )


def epoch_line(m: dict, epochs: int | None = None, left_s: float | None = None) -> str:
    """One epoch's line; with `epochs`: "epoch N/M" (N counted from 1), with `left_s`: the time left."""
    at = f"epoch {m['epoch']:3d}" if epochs is None else f"epoch {m['epoch'] + 1}/{epochs}"
    if left_s is not None:
        at += f" ({format_duration(left_s)} left)"
    if "group_size" in m:
        s = (
            f"{at} | test {m['group_test_success']:.2f} ({m['group_test_episodes']} episodes) | "
            f"train {m['train_success']:.2f} | episodes {m['group_episodes']} | {m['group_env_steps_per_s']:.0f} steps/s "
            f"| sync {100 * m['sync_share']:.0f}%"
        )
        direct = m.get("group_test_success_direct")
    else:
        s = (
            f"{at} | test {m['test_success']:.2f} | train {m['train_success']:.2f} | "
            f"episodes {m['episodes']} | {m['env_steps_per_s']:.0f} steps/s"
        )
        direct = m.get("test_success_direct")
    if "plan_share" in m:
        s += (
            f" | direct {direct:.2f} | planned {m['plan_share']:.2f} | "
            f"reached {m['subgoals_reached']:.2f} | planner v{m['planner_version']}"
        )
    return s


def resume_command(c: RunConfig, run_dir: Path) -> str:
    return " ".join(shlex.quote(a) for a in ["hp-run", *sys.argv[1:]]) + (
        "" if c.run.run_dir is not None else f" --run-dir {shlex.quote(str(run_dir))}"
    )


def run_cosmetic() -> dict[str, frozenset[str]]:
    from agent_worker.__main__ import COSMETIC as WORKER_COSMETIC
    from planner_service.__main__ import COSMETIC as PLANNER_COSMETIC

    return {"launcher": LAUNCHER_COSMETIC, "worker": WORKER_COSMETIC, "planner": PLANNER_COSMETIC}


def main(c: RunConfig) -> int:
    w = c.worker.config
    try:  # fail before starting anything if the env id (or an option it does not take) is wrong
        make_env(c.env, end_on_flip=w.end_on_flip, ant_gear=w.ant_gear).close()
    except EnvSpecError as exc:
        print(f"hp-run: {exc}", file=sys.stderr)
        return 2
    port = c.run.port
    if c.planner_on and port and not port_is_free(port):
        print(
            f"hp-run: port {port} on 127.0.0.1 is taken (another hp-run or hp-planner?), so the planner cannot "
            f"listen there. Pass --port N for another port, or --port 0 to pick a free one.",
            file=sys.stderr,
        )
        return 2
    run_dir = c.run.run_dir or Path("runs") / f"hp-{c.env}-{datetime.now():%Y%m%d-%H%M%S}"
    from agent_worker.checkpoint import has_checkpoint

    try:  # a run dir trained with other settings is not resumed with these (unless --override)
        if any(has_checkpoint(run_dir / f"worker-{i}" / "checkpoint") for i in range(c.run.workers)):
            settings.refuse_changed_resume(run_dir, c.sections, run_cosmetic(), c.run.override, "hp-run")
    except settings.ConfigError as exc:
        print(f"hp-run: {exc}", file=sys.stderr)
        return 2
    run_dir.mkdir(parents=True, exist_ok=True)
    settings.write_record(run_dir, settings.run_record("hp-run", c.sections))
    fabric = make_fabric(c, run_dir, port or free_port())
    shape = f"one training group of {c.run.workers}" if in_group(c) else f"{c.run.workers} independent worker(s)"
    say(
        f"{shape} on {c.env}, planner {w.planner.value}, run dir {run_dir} (watch it live: tensorboard --logdir "
        f"{run_dir})"
    )

    stopping = {"now": False}

    def on_signal(signum, _frame):
        stopping["now"] = True

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)

    sup = Supervisor(c, run_dir, fabric)
    resume_at = min(_checkpoint_epoch(run_dir / f"worker-{i}") for i in range(c.run.workers))
    if resume_at > 0:
        say(f"resuming from the workers' checkpoints: epoch {resume_at} on")
    try:
        if c.planner_on:
            sup.start_planner()
        sup.start_workers()
        while not stopping["now"]:
            time.sleep(1.0)
            sup.print_new_epochs()
            sup.check_planner()
            if not sup.check_workers():
                break
        sup.print_new_epochs()
        if stopping["now"]:
            say("stopping: workers checkpoint first, then the planner")
    finally:
        sup.stop_all()
    files = {w.name: run_dir / w.name / "metrics.jsonl" for w in sup.workers}
    sup.plot_curves()
    summary: dict = {name: (read_metrics(f) or [{}])[-1] for name, f in files.items()}
    summary["exit_codes"] = {w.name: w.returncode for w in sup.workers}
    summary["restarts"] = {w.name: w.restarts for w in sup.workers}
    if sup.planner is not None:
        summary["restarts"]["planner"] = sup.planner.restarts
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if sup.failed is not None:
        say(f"gave up: {sup.failed}")
        say(f"to resume from the last checkpoints: {resume_command(c, run_dir)}")
        return 1
    if not stopping["now"]:
        for w in sup.workers:
            if w.returncode != 0:  # say why, so nobody has to go looking
                say(f"{w.name}: {describe_exit(w.returncode)}:\n  {w.tail()}")
    say(f"done; curves in {run_dir / 'learning_curves.png'}")
    return 0 if all(w.returncode == 0 for w in sup.workers) else 1


PASS_THROUGH_FLAGS = ("--worker-args", "--planner-args")


def join_repeated_flags(argv: list[str], names: tuple[str, ...] = PASS_THROUGH_FLAGS) -> list[str]:
    """Join the values of a pass-through flag given more than once into one, in order, where the argument
    parser would keep only the last (a script that adds its own --worker-args to a user's would otherwise
    drop the user's flags without a word). Both `--flag=value` and `--flag value` are read."""
    values: dict[str, list[str]] = {}
    rest: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        name, eq, value = arg.partition("=")
        if name in names and eq:
            values.setdefault(name, []).append(value)
        elif arg in names and i + 1 < len(argv):
            values.setdefault(arg, []).append(argv[i + 1])
            i += 1
        else:
            rest.append(arg)
        i += 1
    return rest + [f"{name}={' '.join(v for v in vs if v)}" for name, vs in values.items()]


DESCRIPTION = (
    "Run the planner and a training group of workers on one machine. Settings, per section ([launcher]: "
    "the flags below; [worker]: every hp-worker flag as --worker.FLAG; [planner]: every hp-planner flag as "
    "--planner.FLAG): built-in default < the env's preset (presets/*.toml) < --config FILE < flags "
    "(docs/presets.md). Short forms: "
    + ", ".join(f"{k} = {v}" for k, v in SHORT_FLAGS.items())
    + ". `hp-run --worker.help` and `--planner.help` list those flags."
)


def parse_args(argv: list[str]) -> RunConfig:
    return resolve_run(argv)


def cli(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    try:
        c = resolve_run(argv)
    except settings.ConfigError as exc:
        print(f"hp-run: {exc}", file=sys.stderr)
        sys.exit(2)
    if c.run.print_config:
        print(settings.format_config(c.sections, f"# hp-run {' '.join(argv)}"))
        sys.exit(0)
    sys.exit(main(c))


if __name__ == "__main__":
    cli()
