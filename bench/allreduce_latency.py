"""What one gradient all-reduce of a training group costs on this machine (gloo, 127.0.0.1).

Starts G processes (one thread each, as workers run) that all-reduce a buffer the size of one
network's gradients (140k floats: the critic of FetchPush, 3 x 256) -- bare, back to back, and
after a stretch of matmuls like one update's, where the time also holds the wait for the slower
member. Prints one markdown row per group size.

    python bench/allreduce_latency.py --groups 2 3
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass, field

import tyro


@dataclass
class Args:
    groups: list[int] = field(default_factory=lambda: [2, 3])
    """Group sizes to measure."""
    floats: int = 140_000
    """Floats per all-reduce."""
    repeats: int = 300
    """All-reduces timed back to back."""
    compute_ms: float = 20.0
    """Matmul time between two all-reduces in the second measure (about one update here)."""


def member(rank: int, size: int, port: int, args: Args) -> None:
    import torch
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=size)
    x = torch.randn(args.floats)
    for _ in range(20):
        dist.all_reduce(x)
    t0 = time.perf_counter()
    for _ in range(args.repeats):
        dist.all_reduce(x)
    bare_ms = (time.perf_counter() - t0) / args.repeats * 1e3
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    t0 = time.perf_counter()
    n = 0
    while time.perf_counter() - t0 < args.compute_ms / 1e3:
        a @ b
        n += 1
    waited, rounds = 0.0, max(20, args.repeats // 3)
    for _ in range(rounds):
        for _ in range(n):
            a @ b
        t0 = time.perf_counter()
        dist.all_reduce(x)
        waited += time.perf_counter() - t0
    if rank == 0:
        print(f"| {size} | {args.floats:,} | {bare_ms:.2f} | {waited / rounds * 1e3:.2f} |", flush=True)
    dist.destroy_process_group()


def main(args: Args) -> None:
    from launcher.hp_run import free_port

    print(f"| group | floats | bare all-reduce, ms | after ~{args.compute_ms:.0f} ms of matmuls, ms |")
    print("| --- | --- | --- | --- |", flush=True)
    for size in args.groups:
        port = free_port()
        procs = [
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--member",
                    str(r),
                    str(size),
                    str(port),
                    str(args.floats),
                    str(args.repeats),
                    str(args.compute_ms),
                ]
            )
            for r in range(size)
        ]
        for p in procs:
            p.wait()


if __name__ == "__main__":
    if sys.argv[1:2] == ["--member"]:
        r, s, p, f, n, c = sys.argv[2:8]
        member(int(r), int(s), int(p), Args(floats=int(f), repeats=int(n), compute_ms=float(c)))
    else:
        main(tyro.cli(Args))
