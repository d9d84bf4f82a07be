"""`hp-run`: the whole Hindsight Planner system on one machine (the embedded default).

Starts the planner service as the Zenoh router and N agent workers as separate processes
connected to it. By default the N workers are ONE training group: they train a single policy
together (torch.distributed, gloo, rendezvous on 127.0.0.1), so more workers learn faster;
`--independent` starts N separate learners instead (one policy each, as the seed studies did).
It shows one line per epoch of the group, and leaves everything in one run directory:

    <run_dir>/planner/            planner log and per-task checkpoints
    <run_dir>/worker-<i>/         metrics.jsonl/.csv, worker.log, stdout.log, checkpoint (and
                                  metrics.superseded-<n>.jsonl: rows a restart wrote again)
    <run_dir>/learning_curves.png
    <run_dir>/summary.json        the last metrics of every worker, exit codes, restarts

hp-run supervises what it started. A planner that dies is restarted from its checkpoint, with
backoff. A worker that dies takes its group down with it (the others notice at once and stop
without touching their checkpoints); hp-run then restarts the whole group, which resumes from
the last checkpoint. An independent worker that dies is restarted alone. After `--max-restarts`
of either, hp-run stops and says what to run to resume. Ctrl-C or SIGTERM stops every process
cleanly: the workers agree on a cycle, finish it and checkpoint, then the planner checkpoints.
"""
from __future__ import annotations

import json
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO

import tyro

from agent_worker.config import PlannerMode
from agent_worker.envs import EnvSpecError, make_env
from agent_worker.group import EXIT_GROUP_LOST
from agent_worker.metrics import read_metrics
from agent_worker.plots import plot_learning_curves
from hp_common.accel import Device, Precision
from planner_service.planner import Strategy  # the planner's own enum: one list of waypoint strategies
from protocol.zenoh_config import FabricSecurity


@dataclass
class RunConfig:
    env: str = "FetchPush-v4"
    """Env id every worker trains on."""
    workers: int = 2
    """Agent worker processes: one training group (one policy) unless --independent."""
    independent: bool = False
    """Run the workers as separate learners, one policy each, instead of one training group."""
    epochs: int = 50
    """Epochs per worker."""
    cycles: int = 50
    """Cycles per epoch of every worker."""
    seed: int = 0
    """Worker i gets seed + i (its envs, exploration and replay sampling); the planner gets seed."""
    planner: PlannerMode = PlannerMode.ON
    """off: the same workers run vanilla HER and no planner is started."""
    k: int | None = None
    """Subgoals per plan; default: the planner's per-task default, the paper's 2 for the Hand tasks and 4 for the
    others."""
    strategy: Strategy = Strategy.time
    """Waypoint strategy the planner learns from: time-sample or route-sample."""
    warmup_episodes: int = 500
    """Qualified episodes the planner needs before it answers with subgoals."""
    port: int = 7447
    """TCP port on 127.0.0.1 where the planner listens as the Zenoh router (0: pick a free one)."""
    run_dir: Path | None = None
    """Run directory (default runs/hp-<env>-<time>)."""
    precision: Precision = Precision.AUTO
    """Learner arithmetic of every worker and of the planner's trainer (their --precision; docs/hardware.md)."""
    device: Device = Device.AUTO
    """Learner device of every worker and of the planner's trainer (their --device)."""
    worker_args: str = ""
    """Extra flags for every hp-worker, one string: --worker-args="--test-episodes 20 --updates 40" (given
    twice, the strings are joined)."""
    planner_args: str = ""
    """Extra flags for hp-planner, one string: --planner-args="--qualify-factor 1.0" (given twice, joined)."""
    max_restarts: int = 3
    """Restarts of a dead planner, and of a dead worker's group (or of an independent worker), before giving up."""
    group_timeout_s: float = 120.0
    """A group member that neither answers nor closes its connection for this long counts as lost."""
    stop_timeout_s: float = 60.0
    """How long to wait for processes to checkpoint and exit before killing them."""
    secure: bool = False
    """Secure fabric: make a throw-away CA, certificates and passwords for this run (<run_dir>/pki) and run
    Zenoh with mutual TLS on tls/localhost:<port>, user/password authentication, and the planner's access
    control (only workers put episodes; only the planner serves plans)."""


@dataclass(frozen=True)
class Fabric:
    """How this run's processes reach the planner: its endpoint and, on a secure fabric, the flags that
    carry each role's credentials."""
    endpoint: str
    planner_flags: tuple[str, ...] = ()
    worker_flags: tuple[str, ...] = ()
    watch_security: FabricSecurity = field(default_factory=FabricSecurity)


def make_fabric(c: RunConfig, run_dir: Path, port: int) -> Fabric:
    if not c.secure:
        return Fabric(f"tcp/127.0.0.1:{port}")
    from launcher.certs import make_run_pki

    pki = make_run_pki(run_dir / "pki")
    planner, worker = pki.identities["planner"], pki.identities["worker"]
    worker_security = FabricSecurity(tls_ca=pki.ca, tls_cert=worker.cert, tls_key=worker.key, user=worker.name,
                                     password_file=worker.password_file)
    return Fabric(f"tls/localhost:{port}",
                  planner_flags=("--tls-ca", str(pki.ca), "--tls-cert", str(planner.cert), "--tls-key", str(planner.key),
                                 "--users-file", str(pki.users_file), "--access-control"),
                  worker_flags=("--tls-ca", str(pki.ca), "--tls-cert", str(worker.cert), "--tls-key", str(worker.key),
                                "--user", worker.name, "--password-file", str(worker.password_file)),
                  watch_security=worker_security)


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
    return not c.independent and c.workers > 1


def planner_command(c: RunConfig, endpoint: str, run_dir: Path, security_flags: tuple[str, ...] = ()) -> list[str]:
    return [sys.executable, "-m", "planner_service", "--mode", "router", "--listen", endpoint,
            # Without --k the planner gives each task the paper's k by its goals (2 for the Hand's, else 4).
            *(["--k", str(c.k)] if c.k is not None else []),
            "--strategy", c.strategy.value, "--warmup-episodes", str(c.warmup_episodes),
            "--checkpoint-dir", str(run_dir / "planner"), "--seed", str(c.seed), *security_flags,
            # The workers share this machine: the planner's training keeps its share of the CPU beside them (at
            # idle priority it would get none while they train); --planner-args can say otherwise.
            "--trainer-priority", "normal", "--precision", c.precision.value, "--device", c.device.value,
            *shlex.split(c.planner_args)]


def worker_command(c: RunConfig, i: int, endpoint: str, run_dir: Path, rendezvous_port: int | None = None,
                   security_flags: tuple[str, ...] = ()) -> list[str]:
    cmd = [sys.executable, "-m", "agent_worker", "--env", c.env, "--seed", str(c.seed + i),
           "--epochs", str(c.epochs), "--cycles", str(c.cycles), "--planner", c.planner.value,
           "--connect", endpoint, "--worker-id", f"worker-{i}", "--run-dir", str(run_dir / f"worker-{i}"),
           "--no-progress", "--precision", c.precision.value, "--device", c.device.value]
    if in_group(c):
        if rendezvous_port is None:
            raise ValueError("a training group needs a rendezvous port")
        cmd += ["--group-size", str(c.workers), "--group-rank", str(i),
                "--group-rendezvous", f"tcp://127.0.0.1:{rendezvous_port}", "--group-timeout-s", str(c.group_timeout_s),
                "--group-id", run_dir.name]
    return cmd + list(security_flags) + shlex.split(c.worker_args)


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

        self.session = zenoh.open(make_zenoh_config(ZenohSettings(mode="peer", connect=[endpoint], retry_connect=True,
                                                                  security=security)))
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

    # ---- planner ----------------------------------------------------------------------
    def start_planner(self) -> None:
        c = self.c
        self.planner = Child("planner", planner_command(c, self.endpoint, self.run_dir, self.fabric.planner_flags),
                             self.run_dir / "planner" / "planner.log")
        self.planner.start()
        port = int(self.endpoint.rsplit(":", 1)[1])
        try:
            wait_for_port(port, 60.0, self.planner.proc)
        except (RuntimeError, TimeoutError) as exc:
            raise SystemExit(f"hp-run: the planner could not start ({exc}):\n  {self.planner.tail()}\n"
                             f"hp-run: nothing was trained; fix the above and run the same command again") from None
        say(f"planner listening on {self.endpoint} (log: {self.planner.log_path})")
        self.watch = PlannerWatch(self.endpoint, c.env, self.fabric.watch_security)

    def check_planner(self) -> None:
        p = self.planner
        if p is None or p.returncode is None:
            return
        now = time.monotonic()
        if self.planner_restart_at is None:
            if p.restarts >= self.c.max_restarts:
                say(f"the planner exited ({describe_exit(p.returncode)}) after {p.restarts} restarts; giving up on it: "
                    f"the workers go on without plans. Its log: {p.log_path}")
                p.close()
                self.planner = None
                return
            backoff = min(30.0, 2.0 ** p.restarts)
            say(f"the planner exited ({describe_exit(p.returncode)}); restarting it from its checkpoint in "
                f"{backoff:.0f} s (restart {p.restarts + 1} of {self.c.max_restarts}); the workers keep training "
                f"on their goals meanwhile, and it asks them for the episodes it missed")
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
            self.workers = [Child(f"worker-{i}", [], self.run_dir / f"worker-{i}" / "stdout.log") for i in range(c.workers)]
        for i, w in enumerate(self.workers):
            w.command = worker_command(c, i, self.endpoint, self.run_dir, rendezvous, self.fabric.worker_flags)
            w.start()

    def check_workers(self) -> bool:
        """Handles dead workers; returns False once no worker runs any more (finished, or given up)."""
        codes = [w.returncode for w in self.workers]
        if all(code == 0 for code in codes):
            return False
        dead = [(w, code) for w, code in zip(self.workers, codes) if code not in (None, 0)]
        if not dead:
            return True
        if any(code == 2 for _, code in dead):  # a user error (bad flag, env, mismatched group): no restart helps
            w = next(w for w, code in dead if code == 2)
            self.failed = f"{w.name} refused to run:\n  {w.tail()}"
            return False
        if in_group(self.c):
            return self._restart_group(dead)
        for w, code in dead:
            if w.restarts >= self.c.max_restarts:
                self.failed = f"{w.name} died ({describe_exit(code)}) after {w.restarts} restarts:\n  {w.tail()}"
                return False
            w.restarts += 1
            i = self.workers.index(w)
            epoch = _checkpoint_epoch(self.run_dir / w.name)
            say(f"{w.name} died ({describe_exit(code)}); restarting it from its checkpoint (epoch {epoch}; "
                f"restart {w.restarts} of {self.c.max_restarts})")
            self.printed[i] = min(self.printed.get(i, -1), epoch - 1)
            w.start()
        return True

    def _restart_group(self, dead: list[tuple[Child, int]]) -> bool:
        c = self.c
        first = ", ".join(f"{w.name} {describe_exit(code)}" for w, code in dead if code != EXIT_GROUP_LOST)
        # The others notice the lost member at their next collective (at once for a dead process,
        # within --group-timeout-s for a hung one) and stop without touching their checkpoints.
        deadline = time.monotonic() + c.group_timeout_s + c.stop_timeout_s
        while any(w.returncode is None for w in self.workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        stop([w.proc for w in self.workers if w.proc is not None], c.stop_timeout_s)
        epoch = min(_checkpoint_epoch(self.run_dir / w.name) for w in self.workers)
        if self.group_restarts >= c.max_restarts:
            self.failed = (f"the training group lost a member ({first or 'see the worker logs'}) again after "
                           f"{self.group_restarts} restarts; its checkpoints (epoch {epoch}) are intact")
            return False
        self.group_restarts += 1
        say(f"the training group lost a member ({first or 'see the worker logs'}); every member stopped, "
            f"checkpoints intact; restarting the group from epoch {epoch} "
            f"(restart {self.group_restarts} of {c.max_restarts})")
        for w in self.workers:
            w.restarts += 1
        # The epochs after the checkpoint are trained (and printed) again.
        self.printed = {i: min(e, epoch - 1) for i, e in self.printed.items()}
        self.start_workers()
        return True

    # ---- output -----------------------------------------------------------------------
    def print_new_epochs(self) -> None:
        c = self.c
        shown = range(1) if in_group(c) else range(c.workers)  # in a group every row carries the group's figures
        for i in shown:
            for row in read_metrics(self.run_dir / f"worker-{i}" / "metrics.jsonl"):
                if row["epoch"] <= self.printed.get(i, -1) or row.get("time", 0.0) < self.started_at:
                    continue
                self.printed[i] = row["epoch"]
                prefix = f"group of {c.workers}" if in_group(c) else f"worker-{i}"
                line = f"{prefix} " + epoch_line(row)
                if self.watch is not None:
                    line += " | " + self.watch.line(c.warmup_episodes)
                print(line, flush=True)

    def stop_all(self) -> None:
        stop([w.proc for w in self.workers if w.proc is not None and w.returncode is None], self.c.stop_timeout_s)
        if self.watch is not None:
            self.watch.close()
        if self.planner is not None and self.planner.proc is not None:
            stop([self.planner.proc], self.c.stop_timeout_s)
        for child in [*self.workers, *([self.planner] if self.planner else [])]:
            child.close()


def _checkpoint_epoch(worker_dir: Path) -> int:
    from agent_worker.checkpoint import checkpoint_epoch

    return checkpoint_epoch(worker_dir / "checkpoint")


def epoch_line(m: dict) -> str:
    if "group_size" in m:
        s = (f"epoch {m['epoch']:3d} | test {m['group_test_success']:.2f} ({m['group_test_episodes']} episodes) | "
             f"train {m['train_success']:.2f} | episodes {m['group_episodes']} | {m['group_env_steps_per_s']:.0f} steps/s "
             f"| sync {100 * m['sync_share']:.0f}%")
        direct = m.get("group_test_success_direct")
    else:
        s = (f"epoch {m['epoch']:3d} | test {m['test_success']:.2f} | train {m['train_success']:.2f} | "
             f"episodes {m['episodes']} | {m['env_steps_per_s']:.0f} steps/s")
        direct = m.get("test_success_direct")
    if "plan_share" in m:
        s += (f" | direct {direct:.2f} | planned {m['plan_share']:.2f} | "
              f"reached {m['subgoals_reached']:.2f} | planner v{m['planner_version']}")
    return s


def resume_command(c: RunConfig, run_dir: Path) -> str:
    return " ".join(shlex.quote(a) for a in ["hp-run", *sys.argv[1:]]) + (
        "" if c.run_dir is not None else f" --run-dir {shlex.quote(str(run_dir))}")


def main(c: RunConfig) -> int:
    try:  # fail before starting anything if the env id is wrong
        make_env(c.env).close()
    except EnvSpecError as exc:
        print(f"hp-run: {exc}", file=sys.stderr)
        return 2
    if c.planner is PlannerMode.ON and c.port and not port_is_free(c.port):
        print(f"hp-run: port {c.port} on 127.0.0.1 is taken (another hp-run or hp-planner?), so the planner cannot "
              f"listen there. Pass --port N for another port, or --port 0 to pick a free one.", file=sys.stderr)
        return 2
    run_dir = c.run_dir or Path("runs") / f"hp-{c.env}-{datetime.now():%Y%m%d-%H%M%S}"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run_config.json").write_text(json.dumps(asdict(c), indent=2, default=str))
    fabric = make_fabric(c, run_dir, c.port or free_port())
    shape = f"one training group of {c.workers}" if in_group(c) else f"{c.workers} independent worker(s)"
    say(f"{shape} on {c.env}, planner {c.planner.value}, run dir {run_dir}")

    stopping = {"now": False}

    def on_signal(signum, _frame):
        stopping["now"] = True

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)

    sup = Supervisor(c, run_dir, fabric)
    resume_at = min(_checkpoint_epoch(run_dir / f"worker-{i}") for i in range(c.workers))
    if resume_at > 0:
        say(f"resuming from the workers' checkpoints: epoch {resume_at} on")
    try:
        if c.planner is PlannerMode.ON:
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
    plot_learning_curves(files, run_dir / "learning_curves.png", f"{c.env}: HP {c.planner.value}, {shape}")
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


def parse_args(argv: list[str]) -> RunConfig:
    return tyro.cli(RunConfig, prog="hp-run", args=join_repeated_flags(argv), config=(tyro.conf.EnumChoicesFromValues,))


def cli() -> None:
    sys.exit(main(parse_args(sys.argv[1:])))


if __name__ == "__main__":
    cli()
