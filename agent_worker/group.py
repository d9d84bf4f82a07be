"""A training group: N worker processes that train ONE DDPG+HER policy together.

Each member keeps its own envs, replay buffer, HER sampling and planner link. What they share
goes through `torch.distributed` (gloo, CPU), as the MPI workers of the DDPG+HER reference did:

- every update, each member's gradients of its own batch are averaged over the group before
  the optimiser step (one bucketed all-reduce per update: DDPGAgent.update_many), so every
  member holds the same weights at every moment;
- every cycle, the normaliser statistics of the new episodes (sums, sums of squares, counts)
  are summed over the group, and the members agree whether to stop after this cycle;
- when the group forms, the member whose checkpoint is furthest along (rank 0 on a fresh
  start) hands its whole training state to the others, so a member that rejoins without
  a checkpoint, or with an older one, can never diverge silently.

`LoneGroup` is the group of one: every operation is the identity, no process group exists.
A lost member shows up as `GroupLost` from the next collective (gloo notices a closed
connection at once; a member that hangs is noticed after `timeout_s`).
"""

from __future__ import annotations

import io
import ipaddress
import json
import logging
import os
import socket
import sys
import time
from collections.abc import Iterable
from datetime import timedelta
from urllib.parse import urlparse

import numpy as np
import torch

log = logging.getLogger("hp.worker.group")

# hp-worker's exit code when its group lost a member (or stopped because another member was asked
# to): its last checkpoint is intact and the group resumes from it when restarted (hp-run does that;
# so does torchrun's elastic agent).
EXIT_GROUP_LOST = 3


class GroupLost(RuntimeError):
    """A collective failed: a member died, hung past the timeout, or the rendezvous never completed."""


class PeerStopped(RuntimeError):
    """Another member was asked to stop, so the group stopped at one cycle and checkpointed; this member
    was not asked, and exits with EXIT_GROUP_LOST so that whoever supervises it restarts it."""


class GroupMismatch(ValueError):
    """The members were started with settings that cannot train one policy together."""


class SettingsDisagree(GroupMismatch):
    """The members' settings differ (check_settings_agree): raised on every member at the same point."""


class GradientAverage:
    """A gradient average in flight (TorchGroup.start_average): `wait()` leaves the averages in the .grad
    tensors. The group of one has nothing in flight."""

    def wait(self) -> None:
        pass


class LoneGroup:
    """The group of one: today's lone worker, with no process group and no collectives."""

    rank = 0
    size = 1
    sync_time_s = 0.0  # never grows: nothing is synchronised

    def average_gradients(self, params: Iterable[torch.nn.Parameter]) -> None:
        self.start_average(params).wait()

    def start_average(self, params: Iterable[torch.nn.Parameter]) -> GradientAverage:
        return GradientAverage()

    def sum(self, values: np.ndarray) -> np.ndarray:
        return values

    def max(self, values: np.ndarray) -> np.ndarray:
        return values

    def any(self, flag: bool) -> bool:
        return flag

    def broadcast_bytes(self, data: bytes | None, src: int) -> bytes:
        assert data is not None
        return data

    def close(self, clean: bool = True) -> None:
        pass


class TorchGroup(LoneGroup):
    """N members over torch.distributed with the gloo backend.

    `rendezvous` is `tcp://host:port` (rank 0's address; every member names the same one) or
    `env://` (torchrun's RANK, WORLD_SIZE, MASTER_ADDR and MASTER_PORT; rank and size then come
    from there)."""

    def __init__(
        self, rendezvous: str, rank: int | None, size: int | None, timeout_s: float, backend: str = "gloo"
    ) -> None:
        import torch.distributed as dist

        self._dist = dist
        self._lost = False
        started = time.monotonic()
        try:
            if rendezvous == "env://":  # torchrun's variables
                rank, size = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
                self._store = open_torchrun_store(rank, size, timeout_s)
                dist.init_process_group(
                    backend, store=self._store, rank=rank, world_size=size, timeout=timedelta(seconds=timeout_s)
                )
            else:
                host, port = parse_tcp_rendezvous(rendezvous)
                pin_gloo_to_loopback(host)
                self._store = open_store(host, port, rank, size, timeout_s)
                dist.init_process_group(
                    backend, store=self._store, rank=rank, world_size=size, timeout=timedelta(seconds=timeout_s)
                )
        except GroupMismatch:
            raise
        except Exception as exc:  # a timeout (a member never came) or a refused connection
            raise GroupLost(f"the training group did not form at {rendezvous} within {timeout_s:.0f} s: {exc}") from exc
        self.rank = dist.get_rank()
        self.size = dist.get_world_size()
        self.sync_time_s = 0.0
        log.info(
            "joined training group at %s as rank %d of %d over %s (%.1f s)",
            rendezvous,
            self.rank,
            self.size,
            backend,
            time.monotonic() - started,
        )

    def _collective(self, what: str, fn, *args, **kwargs) -> None:
        t0 = time.perf_counter()
        try:
            fn(*args, **kwargs)
        except Exception as exc:  # DistBackendError and friends: a peer closed, reset or timed out
            self._lost = True
            raise GroupLost(f"{what} failed in the training group (rank {self.rank} of {self.size}): {exc}") from exc
        finally:
            self.sync_time_s += time.perf_counter() - t0

    def start_average(self, params: Iterable[torch.nn.Parameter]) -> GradientAverage:
        # One bucket: a single all-reduce of every gradient, flattened, instead of one per tensor, which
        # costs a round trip each. It runs on gloo's thread; the caller can work until it waits.
        grads = [p.grad for p in params if p.grad is not None]
        flat = torch.cat([g.reshape(-1) for g in grads])
        work = []
        self._collective("gradient all-reduce", lambda: work.append(self._dist.all_reduce(flat, async_op=True)))
        return _TorchAverage(self, work[0], flat, grads)

    def _reduce(self, values: np.ndarray, op) -> np.ndarray:
        t = torch.from_numpy(np.ascontiguousarray(values, np.float64).copy())
        self._collective("all-reduce", self._dist.all_reduce, t, op=op)
        return t.numpy()

    def sum(self, values: np.ndarray) -> np.ndarray:
        return self._reduce(values, self._dist.ReduceOp.SUM)

    def max(self, values: np.ndarray) -> np.ndarray:
        return self._reduce(values, self._dist.ReduceOp.MAX)

    def any(self, flag: bool) -> bool:
        return bool(self.max(np.array([float(flag)]))[0] > 0)

    def broadcast_bytes(self, data: bytes | None, src: int) -> bytes:
        size = torch.tensor([len(data) if self.rank == src else 0], dtype=torch.int64)
        self._collective("broadcast", self._dist.broadcast, size, src=src)
        buf = (
            torch.frombuffer(bytearray(data), dtype=torch.uint8)
            if self.rank == src
            else torch.empty(int(size.item()), dtype=torch.uint8)
        )
        self._collective("broadcast", self._dist.broadcast, buf, src=src)
        return data if self.rank == src else buf.numpy().tobytes()

    def close(self, clean: bool = True) -> None:
        """Leaves the group. `clean`: every member is closing at the same point of the run (the run ended or
        the group stopped together), so they leave together; otherwise (a member was lost, or this one failed)
        it just tears down.

        Leaving together matters because the store lives in rank 0's process (tcp://): rank 0 exiting while a
        peer still tore down its gloo pairs and store connection aborted one of them at exit ("terminate
        called without an active exception", exit -6) after a run that had finished. So: a barrier (no
        collective in flight anywhere), then each member destroys its process group, then every member but
        rank 0 says so on the store, and rank 0 keeps its store until it has heard from all of them."""
        dist = self._dist
        if not dist.is_initialized():
            return
        together = clean and not self._lost
        if together:
            try:
                self._collective("exit barrier", dist.barrier)
            except GroupLost as exc:
                log.warning("a member left before the others: %s", exc)
                together = False
        dist.destroy_process_group()
        store, self._store = self._store, None
        if together and store is not None:
            try:
                if self.rank == 0:
                    store.wait([_left_key(r) for r in range(1, self.size)], timedelta(seconds=EXIT_WAIT_S))
                else:
                    store.set(_left_key(self.rank), "1")
            except Exception as exc:  # a peer died after the barrier: nothing left to protect
                log.warning("leaving the training group: %s", exc)
        del store


class _TorchAverage(GradientAverage):
    def __init__(self, group: TorchGroup, work, flat: torch.Tensor, grads: list[torch.Tensor]) -> None:
        self.group, self.work, self.flat, self.grads = group, work, flat, grads

    def wait(self) -> None:
        self.group._collective("gradient all-reduce", self.work.wait)
        self.flat.div_(self.group.size)
        offset = 0
        for g in self.grads:
            n = g.numel()
            g.copy_(self.flat[offset : offset + n].view_as(g))
            offset += n


def open_group(rendezvous: str | None, rank: int, size: int, timeout_s: float, backend: str = "gloo") -> LoneGroup:
    """The group the config asks for: a LoneGroup for one member without a rendezvous."""
    if rendezvous is None and size == 1:
        return LoneGroup()
    if rendezvous is None:
        raise GroupMismatch(f"a group of {size} needs --group-rendezvous (tcp://<rank 0 host>:<port>, or env://)")
    if rendezvous != "env://" and not 0 <= rank < size:
        raise GroupMismatch(f"--group-rank {rank} is outside a group of {size}")
    if rendezvous == "env://" and torchrun_store_outlives_restarts():
        log.warning(
            "torchrun shares its rendezvous store with the workers and keeps it across restarts, so a "
            "restarted group can read the addresses of the members it lost and fail to form again "
            "(pytorch/pytorch#135712); start torchrun with TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1 in its "
            "environment (the compose file does)"
        )
    return TorchGroup(rendezvous, rank, size, timeout_s, backend)


# How long rank 0 keeps its store for members still leaving the group (each says so within milliseconds
# of the exit barrier unless it died, which this bounds).
EXIT_WAIT_S = 30.0


def _left_key(rank: int) -> str:
    return f"hp/left/{rank}"


def parse_tcp_rendezvous(rendezvous: str) -> tuple[str, int]:
    """`tcp://host:port` (host may be an IPv6 address in brackets) as (host, port)."""
    parsed = urlparse(rendezvous)
    if parsed.scheme != "tcp" or parsed.hostname is None or parsed.port is None:
        raise GroupMismatch(f"--group-rendezvous {rendezvous!r} is not tcp://<rank 0 host>:<port> or env://")
    return parsed.hostname, parsed.port


def is_loopback(host: str) -> bool:
    try:
        return all(
            ipaddress.ip_address(info[4][0]).is_loopback
            for info in socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
        )
    except (socket.gaierror, ValueError):
        return False


def pin_gloo_to_loopback(host: str) -> None:
    """A group that meets on a loopback address is on one host: gloo's own connections then stay on loopback
    too. Left alone, gloo binds to the address the machine's hostname resolves to, which is reachable from
    other hosts. GLOO_SOCKET_IFNAME set by the user wins (multi-host groups set it to their interface)."""
    if is_loopback(host):
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")


def open_store(host: str, port: int, rank: int, size: int, timeout_s: float, what: str = "the training group"):
    """The group's key-value store at host:port: rank 0 hosts it, listening on that address only, the others
    connect to it."""
    from torch.distributed import TCPStore

    timeout = timedelta(seconds=timeout_s)
    if rank != 0:
        return TCPStore(host, port, size, is_master=False, timeout=timeout)
    return TCPStore(
        host,
        port,
        size,
        is_master=True,
        timeout=timeout,
        wait_for_workers=False,
        master_listen_fd=listen_on(host, port, what),
    )


def open_torchrun_store(rank: int, size: int, timeout_s: float):
    """The store of a group started by torchrun, at MASTER_ADDR:MASTER_PORT. With the agent's store shared
    (TORCHELASTIC_USE_AGENT_STORE=True) torchrun's rank 0 agent hosts it and every member is a client;
    otherwise (TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1, as the docs run it) rank 0's worker hosts it, and
    listens on MASTER_ADDR only: torch's env:// store would bind every interface. MASTER_ADDR is what rank 0's
    torchrun was given as --local-addr (else its host name)."""
    from torch.distributed import TCPStore

    host, port = os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"])
    pin_gloo_to_loopback(host)
    if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True":
        return TCPStore(host, port, size, is_master=False, timeout=timedelta(seconds=timeout_s))
    return open_store(
        host, port, rank, size, timeout_s, "the training group (MASTER_ADDR: rank 0's torchrun --local-addr)"
    )


def listen_on(host: str, port: int, what: str) -> int:
    """A socket listening on host:port only, as a file descriptor for TCPStore(master_listen_fd=...): c10d's
    TCPStore binds every interface when it opens the port itself, whatever host it is given."""
    family, _, _, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    listener = socket.socket(family, socket.SOCK_STREAM)
    try:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(address)
        listener.listen(128)
    except OSError as exc:
        listener.close()
        raise GroupLost(
            f"cannot listen on {host}:{port} for {what} ({exc}): the host must be an address of this "
            f"machine (rank 0's, for a group), the port a free one"
        ) from exc
    return listener.detach()


def torchrun_store_outlives_restarts() -> bool:
    """Whether this torchrun worker's env:// store is the agent's own, which lives on across restarts
    with the keys of the group that came before (torch's default when restarts are allowed)."""
    return (
        os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True"
        and int(os.environ.get("TORCHELASTIC_MAX_RESTARTS", "0")) > 0
    )


# ---- forming the group: agree on settings, then on one training state ----------------------
def check_settings_agree(group: LoneGroup, settings: dict) -> None:
    """Raises SettingsDisagree on every member if any member's `settings` differ from rank 0's: a
    member with other cycles or updates would call the collectives in another order and hang."""
    mine = json.dumps(settings, sort_keys=True, default=str).encode()
    theirs = group.broadcast_bytes(mine if group.rank == 0 else None, src=0)
    if group.any(theirs != mine):
        ref = json.loads(theirs)
        diff = {k: (ref.get(k), v) for k, v in settings.items() if ref.get(k) != v}
        raise SettingsDisagree(
            "training group members disagree on settings: "
            + (
                f"rank 0's and this member's (rank 0's value, this one's): {diff}"
                if diff
                else "another member's differ from rank 0's (this one's); that member's log names the fields"
            )
        )


def state_to_bytes(state: dict) -> bytes:
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def state_from_bytes(data: bytes) -> dict:
    # no pickle: tensors and plain containers only; on the CPU, whatever device the sender trained on.
    return torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")


def pick_source(group: LoneGroup, position: tuple[int, int]) -> int:
    """The rank whose (epoch, cycle) is furthest along; the lowest such rank on a tie."""
    flat = float(position[0]) * 1_000_000 + float(position[1])
    best = group.max(np.array([flat]))[0]
    candidate = group.rank if flat == best else group.size
    return int(-group.max(np.array([-float(candidate)]))[0])


def serve_rendezvous(host: str, port: int) -> None:
    """Hosts the key-value store torchrun's c10d rendezvous meets at, until SIGTERM/SIGINT: for groups
    none of whose members should host it (compose's agents, each of which may restart at any time). Every
    member's torchrun names it: --rdzv-endpoint host:port --rdzv-conf is_host=false."""
    import signal
    import threading

    from torch.distributed import TCPStore

    store = TCPStore(
        host,
        port,
        is_master=True,
        wait_for_workers=False,
        multi_tenant=True,
        master_listen_fd=listen_on(host, port, "the rendezvous"),
    )
    done = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: done.set())
    log.info("rendezvous store listening on %s:%d", host, port)
    done.wait()
    del store


def run_torchrun(args: list[str]) -> int:
    """torchrun with `args` (its own flags, then the program), as compose's agents run it; returns the exit code.

    torchrun closes its rendezvous when it ends, whether the group finished or it gave up after --max-restarts
    (its members' exits); the rendezvous store (compose's `rendezvous` service) keeps it closed, and a torchrun
    that comes to a closed rendezvous exits at once. Under `restart: on-failure` that exit was a crash loop
    (a container restarted every few seconds, forever): here it is a clear message and exit code 0, so the
    container stays down. A transient loss (a member killed, a container restarted) is not affected: torchrun
    does not close the rendezvous when a signal stops it, and its members rejoin."""
    from torch.distributed.elastic.rendezvous.api import RendezvousClosedError
    from torch.distributed.run import main as torchrun_main
    from torch.distributed.run import parse_args as torchrun_args

    parsed = torchrun_args(args)  # exits 2 with torchrun's usage on a bad flag
    try:
        torchrun_main(args)
    except RendezvousClosedError:
        print(
            f"hp-worker torchrun: the rendezvous of training group {parsed.rdzv_id!r} at {parsed.rdzv_endpoint} is "
            f"closed: a member's torchrun has ended there (the group finished its epochs, or a member gave up after "
            f"its restarts: each member's log says why). Nothing to join, so this member exits 0 instead of being "
            f"restarted into it again. To run the group again, start a fresh rendezvous (docker compose restart "
            f"rendezvous) or use another group id (HP_GROUP_ID), then start the members.",
            file=sys.stderr,
            flush=True,
        )
        return 0
    return 0


def default_rendezvous_env() -> bool:
    """Whether this process was started by torchrun (its variables name the group)."""
    return all(v in os.environ for v in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"))
