"""Training off the query path: every task's planner trains in a child process of the service.

    service: ingest thread ── label rows ──> trainer process: one TaskPlanner copy per task, train steps
             query threads <── weights ─────┘  (every publish_every steps, installed as the served snapshot)

Why a process: the service answers queries and ingests episodes in Python callbacks; a training thread in
the same interpreter takes the GIL between its torch ops, so query latency grew with training load and the
whole service never used more than ~1.1 cores. The child trains on a core of its own while the service's
interpreter only decodes, validates and answers.

What stays in the service: the buffer, the normaliser, the counters and the update budget (so status,
qualification and checkpoints read the same as before), and a mirror of the last weights. The child holds
the same buffer (it gets every row, in order), the model and the optimiser. If the child dies the service
logs it, counts it (``restarts``) and starts a new one from its own view: the buffer, the last weights the
child sent and the optimiser state of the last checkpoint (or a fresh one).

Frames over a socketpair, each one msgpack map with an ``op``; arrays are float32 bytes with their shape;
a task's full state (model and optimiser) travels as ``torch.save`` bytes loaded with ``weights_only=True``,
as the checkpoints do. No pickle.

    service -> trainer: attach {task, settings, state}, rows {task, rows, rhos, updates}, state {task, id}, stop
    trainer -> service: hello, weights {task, version, params, mean, std}, trained {task, train_steps, spent,
                        loss}, state {task, id, state}
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import itertools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import msgpack
import numpy as np
import torch

from planner_service.model import Seq2SeqPlanner
from planner_service.planner import PlannerSettings, Strategy, TaskPlanner
from planner_service.tasks import TaskBook

log = logging.getLogger("hp.planner")

TRAIN_CHUNK = 10  # train steps of one task before the trainer reads its inbox and looks at the next task
SEND_INTERVAL_S = 0.005  # the service batches new label rows for this long
STATE_TIMEOUT_S = 10.0
RESTART_BACKOFF_S = 1.0


# ---- frames -------------------------------------------------------------------------------------
def _arr(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a, np.float32)
    return {"shape": list(a.shape), "data": a.tobytes()}


def _unarr(d: dict) -> np.ndarray:
    return np.frombuffer(d["data"], np.float32).reshape(d["shape"]).copy()


def _tensors(obj: Any) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _untensors(data: bytes) -> Any:
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)


def settings_to_dict(s: PlannerSettings) -> dict:
    d = dataclasses.asdict(s)
    d["strategy"] = s.strategy.value
    return d


def settings_from_dict(d: dict) -> PlannerSettings:
    return PlannerSettings(**{**d, "strategy": Strategy(d["strategy"])})


# ---- the service's side -------------------------------------------------------------------------
class TrainerProcess:
    """Starts the trainer child, feeds it every task's new label rows, installs the weights it sends back, and
    starts a new one if it dies. ``start()`` / ``stop()``; ``restarts`` counts the children that died."""

    def __init__(self, book: TaskBook, num_threads: int = 1, log_level: str = "INFO", priority: str = "idle") -> None:
        self.book = book
        self.num_threads = num_threads
        self.priority = priority
        self.log_level = log_level
        self.restarts = 0
        self.pid: int | None = None
        self._proc: subprocess.Popen | _ForkedChild | None = None
        self._conn: Connection | None = None
        self._send_lock = threading.Lock()
        self._attached: set[str] = set()
        self._trained: set[str] = set()  # tasks the current child has trained (else this side's state is its state)
        self._child_up = threading.Event()  # the child's hello: its imports are done
        self._stopping = threading.Event()
        self._ids = itertools.count(1)
        self._waiting: dict[int, list] = {}  # request id -> [event, state or None]
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        """Call before the service opens its Zenoh session and starts its threads: the first child is forked from
        this process while it runs one Python thread (and, in hp-planner, no Zenoh session yet), so it starts at
        once with torch already imported (its pages shared with the service's). A child started after a crash,
        with the service's threads running, is a fresh interpreter instead."""
        fork = threading.active_count() == 1
        if fork:
            _warm_up_torch()
        self._spawn(fork=fork)
        for name, fn in (("send", self._send_loop), ("recv", self._recv_loop)):
            t = threading.Thread(target=fn, name=f"hp-trainer-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def _spawn(self, fork: bool = False) -> None:
        mine, theirs = socket.socketpair()
        if fork:
            proc = _ForkedChild(mine, theirs, self.num_threads, self.priority)
        else:
            cmd = [
                sys.executable,
                "-m",
                "planner_service.trainer",
                "--fd",
                str(theirs.fileno()),
                "--num-threads",
                str(self.num_threads),
                "--log-level",
                self.log_level,
                "--priority",
                self.priority,
            ]
            proc = subprocess.Popen(cmd, pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        # The child sets its own priority too, but only once it runs (a fresh interpreter: after its imports): set
        # here, it holds from the moment the child exists, so no training step ever runs at normal priority.
        set_priority(self.priority, proc.pid)
        theirs.close()
        with self._send_lock:
            self._proc, self._conn, self.pid = proc, Connection(mine.detach()), proc.pid
            self._attached = set()  # the new child knows no task yet: the send loop attaches them all again
            self._trained = set()
            self._child_up.clear()
        log.info(
            "trainer process %d started (%s, %s priority)",
            proc.pid,
            "forked" if fork else "a fresh interpreter",
            self.priority,
        )

    def _send(self, obj: dict) -> None:
        data = _pack(obj)
        with self._send_lock:
            if self._conn is not None:
                self._conn.send_bytes(data)

    def _send_loop(self) -> None:
        while not self._stopping.wait(SEND_INTERVAL_S):
            try:
                self.flush()
            except (OSError, ValueError):
                pass  # the child died mid-send; the receive loop starts a new one and the rows go with its state
            except Exception as e:
                log.exception("trainer feed failed: %s", e)

    def flush(self) -> None:
        """Attach the tasks the child does not know yet, and send every task's new rows."""
        for task, ts in list(self.book.tasks.items()):
            p = ts.planner
            if p is None:
                continue
            if task not in self._attached:
                state = p.attach_outbox()
                p.remote_state = lambda task=task: self.fetch_state(task)
                p.trainer = {"where": "process", "pid": self.pid, "restarts": self.restarts, "up": False}
                if self._child_up.is_set():  # after the assignment: a hello in between marks this dict, or is seen
                    p.trainer = {**p.trainer, "up": True}
                self._send({"op": "attach", "task": task, "settings": settings_to_dict(p.s), "state": _tensors(state)})
                self._attached.add(task)
                continue
            rows = p.take_outbox()
            if rows:
                self._send(
                    {
                        "op": "rows",
                        "task": task,
                        "rows": _arr(np.stack([r for r, _, _ in rows])),
                        "rhos": _arr(np.array([rho for _, rho, _ in rows], np.float32)),
                        "updates": int(sum(n for _, _, n in rows)),
                    }
                )

    def _recv_loop(self) -> None:
        # Reads until the child's end closes, stopping or not: a child blocked on a full socket never stops.
        while True:
            conn = self._conn
            try:
                msg = _unpack(conn.recv_bytes())
            except (EOFError, OSError):
                if self._stopping.is_set():
                    return
                self._restart()
                continue
            try:
                self._handle(msg)
            except Exception as e:
                log.exception("bad frame from the trainer process: %s", e)

    def _handle(self, msg: dict) -> None:
        op, ts = msg["op"], self.book.tasks.get(msg.get("task", ""))
        p = ts.planner if ts is not None else None
        if op == "hello":
            self._child_up.set()
            for ts in list(self.book.tasks.values()):
                if ts.planner is not None and ts.planner.trainer.get("pid") == self.pid:
                    ts.planner.trainer = {**ts.planner.trainer, "up": True}
        elif op == "weights" and p is not None:
            p.install_snapshot(
                {k: _unarr(v) for k, v in msg["params"].items()},
                _unarr(msg["mean"]),
                _unarr(msg["std"]),
                int(msg["version"]),
            )
        elif op == "trained" and p is not None:
            p.note_trained(msg["train_steps"], msg["spent"], msg["loss"])
            self._trained.add(msg["task"])
        elif op == "state":
            waiter = self._waiting.get(int(msg["id"]))
            if waiter is not None:
                waiter[1] = _untensors(msg["state"])
                waiter[0].set()

    def _restart(self) -> None:
        code = None
        if self._proc is not None:
            try:  # reaped, so no zombie is left behind; a child that closed its end but lives on is killed
                code = self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                code = self._proc.wait()
        self.restarts += 1
        log.error(
            "trainer process %s died (exit code %s); starting another from the service's state (restart %d)",
            self.pid,
            code,
            self.restarts,
        )
        for waiter in list(self._waiting.values()):
            waiter[0].set()  # a checkpoint waiting for its state falls back to this side's
        time.sleep(RESTART_BACKOFF_S)
        if not self._stopping.is_set():
            self._spawn()

    def fetch_state(self, task: str, timeout_s: float = STATE_TIMEOUT_S) -> dict | None:
        """The child's model and optimiser state of one task (for a checkpoint); None if it has not trained the
        task (it holds what this side gave it) or does not answer."""
        if task not in self._trained:
            return None
        rid = next(self._ids)
        waiter = self._waiting[rid] = [threading.Event(), None]
        try:
            self._send({"op": "state", "task": task, "id": rid})
            if not waiter[0].wait(timeout_s):
                log.error("the trainer process did not send the state of %s within %.0f s", task, timeout_s)
            return waiter[1]
        except (OSError, ValueError):
            return None
        finally:
            self._waiting.pop(rid, None)

    def stop(self) -> None:
        self._stopping.set()
        try:
            self._send({"op": "stop"})
        except (OSError, ValueError):
            pass
        if self._proc is not None:
            try:  # the final checkpoints have its state; a child still importing has nothing to finish
                self._proc.wait(timeout=5 if self._child_up.is_set() else 0.1)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for t in self._threads:
            t.join(timeout=5)
        with self._send_lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None


def set_priority(priority: str, pid: int = 0) -> None:
    """`idle`: the process (`pid`; 0: the calling one) runs only on CPU time nothing else wants (Linux SCHED_IDLE),
    so training never delays the service's queries and ingest, nor the workers on the same machine, and takes every
    idle core. `normal`: it competes like any process."""
    if priority == "idle":
        try:
            os.sched_setscheduler(pid, os.SCHED_IDLE, os.sched_param(0))
        except (AttributeError, OSError) as e:  # not Linux: the lowest nice level does the same, less strictly
            if pid == 0:
                log.warning("SCHED_IDLE unavailable (%s); running the trainer at nice 19", e)
                os.nice(19)


def _warm_up_torch() -> None:
    """torch imports and initialises lazily on the first optimiser and the first backward pass (measured: 3-4 s
    on a loaded 2-core machine); done once before the fork, the trainer inherits it instead of paying again."""
    model = Seq2SeqPlanner(3, 8)
    optim = torch.optim.Adam(model.parameters(), fused=True)
    x = torch.zeros(2, 3)
    target = torch.zeros(2, 1, 3)
    model.nll(model(x, x, 1, teacher=target), target).backward()
    optim.step()


class _ForkedChild:
    """The trainer forked from the service (the Popen calls the service makes: pid, poll, wait, kill)."""

    def __init__(self, mine: socket.socket, theirs: socket.socket, num_threads: int, priority: str) -> None:
        pid = os.fork()
        if pid == 0:  # the child: never returns into the service's code
            code = 0
            try:
                mine.close()  # else the service's end stays open here, and its death would go unnoticed
                signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the service's handlers are not ours
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the service, which stops us
                set_priority(priority)
                torch.set_num_threads(max(1, num_threads))
                conn = Connection(theirs.detach())
                try:
                    serve(conn)
                except (EOFError, OSError):
                    pass
            except BaseException:
                code = 1
                logging.getLogger("hp.planner").exception("trainer process failed")
            finally:
                os._exit(code)
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() > end:
                raise subprocess.TimeoutExpired(f"trainer {self.pid}", timeout)
            time.sleep(0.01)
        return self.returncode

    def kill(self) -> None:
        if self.poll() is None:
            os.kill(self.pid, signal.SIGKILL)


# ---- the child ----------------------------------------------------------------------------------
class _TrainerSide(TaskPlanner):
    """A task's planner in the trainer process: it trains, and sends its weights where the service's copy would
    publish them."""

    def __init__(self, task: str, s: PlannerSettings, send) -> None:
        self.task, self.send, self.sent_version = task, send, -1
        super().__init__(s)

    def publish(self) -> None:
        super().publish()  # this side's snapshot marks what was published (train_step() publishes when it has none)
        params, mean, std = self.weights()
        self.send(
            {
                "op": "weights",
                "task": self.task,
                "version": self.train_steps,
                "params": {k: _arr(v) for k, v in params.items()},
                "mean": _arr(mean),
                "std": _arr(std),
            }
        )
        self.sent_version = self.train_steps


def serve(conn: Connection) -> None:
    """The trainer's loop: read every waiting frame, then train each task for up to TRAIN_CHUNK steps."""
    tasks: dict[str, _TrainerSide] = {}

    def send(obj: dict) -> None:
        conn.send_bytes(_pack(obj))

    send({"op": "hello"})
    while True:
        busy = any(p.budget > 0 for p in tasks.values())
        while conn.poll(0 if busy else 0.5):
            msg = _unpack(conn.recv_bytes())
            op = msg["op"]
            if op == "stop":
                return
            if op == "attach":
                p = _TrainerSide(msg["task"], settings_from_dict(msg["settings"]), send)
                p.load_state_dict(_untensors(msg["state"]))
                tasks[msg["task"]] = p
            elif op == "rows" and msg["task"] in tasks:
                tasks[msg["task"]].add_rows(_unarr(msg["rows"]), _unarr(msg["rhos"]), msg["updates"])
            elif op == "state" and msg["task"] in tasks:
                st = tasks[msg["task"]].state_dict()
                send(
                    {
                        "op": "state",
                        "task": msg["task"],
                        "id": msg["id"],
                        "state": _tensors({k: st[k] for k in ("model", "optim", "train_steps")}),
                    }
                )
            busy = any(p.budget > 0 for p in tasks.values())
        for task, p in tasks.items():
            n = p.available_budget(TRAIN_CHUNK)
            for _ in range(n):
                p.train_step()
            p.spend_budget(n)
            if n == 0 and p.filled and p.sent_version != p.train_steps:
                p.publish()  # idle: let the served weights catch up with the last steps
            if n:
                send({"op": "trained", "task": task, "train_steps": p.train_steps, "spent": n, "loss": p.last_loss})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="The planner service's trainer process (started by hp-planner).")
    ap.add_argument("--fd", type=int, required=True, help="the socket to the service")
    ap.add_argument("--num-threads", type=int, default=1)
    ap.add_argument("--log-level", default="INFO")
    ap.add_argument("--priority", choices=("idle", "normal"), default="idle")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s hp.trainer[%(process)d]: %(message)s")
    set_priority(args.priority)
    torch.set_num_threads(max(1, args.num_threads))
    conn = Connection(args.fd)
    try:
        serve(conn)
    except (EOFError, OSError):
        pass  # the service is gone: so is its trainer
    finally:
        conn.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
