"""A fuzz campaign against a running hp-planner (issue 20): what hostile bytes on each key get.

Starts `hp-planner` as its own process (router on 127.0.0.1, its log to a file), trains one task to
ready with valid episodes, then sends --per-kind payloads of each kind below, from a client session:

  episodes key   random bytes; random msgpack values; valid episodes with random byte flips; valid
                 episodes with one field made wrong (type, version, shape, NaN/inf, absurd values, seq
                 past 2^53, names outside the alphabet, huge info); oversized payloads
  subgoals key   the same families, as query payloads (each reply's outcome counted on the client)
  status key     random payloads on the status query
  other keys     puts and queries on junk keys under the prefix (bad names, `@` chunks, deep paths)
  replay replies a fake worker whose replay queryable answers the planner's requests with junk

and reports per key the outcomes by code (the planner's own status counters for puts, the replies
for queries), the planner's RSS before / after / max, its log bytes, and whether it still answers
and plans as before. Prints markdown for docs/results.md.

    python bench/fuzz_planner.py --per-kind 2000
"""

from __future__ import annotations

import collections
import itertools
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import tyro
import zenoh

from launcher.hp_run import free_port
from protocol import codec, keys
from protocol import messages as m
from protocol.client import PlannerClient
from protocol.zenoh_config import ZenohSettings, make_zenoh_config

TASK = "FuzzReach-v0"
GOAL_DIM = 3


@dataclass
class Args:
    per_kind: int = 2000
    """Payloads per kind of junk (there are ~25 kinds)."""
    seed: int = 0
    """Seed of the junk."""
    only: list[str] = field(default_factory=list)
    """Send only the episode junk of these kinds (names as in the report; default every kind), e.g. to
    find which one a memory growth comes from."""
    rounds: int = 1
    """Send the whole campaign this many times (fresh junk each time), RSS sampled after each: memory that
    grows round after round is a leak, memory that levels off is the allocator's high-water mark."""
    planner_args: str = ""
    """Extra hp-planner flags, one string, e.g. --planner-args="--heap-trim-interval-s 0"."""
    heap_probe: bool = False
    """Also read glibc's heap figures (malloc_stats: bytes the heap holds, bytes in use) after each round,
    and RSS after a final malloc_trim, by attaching gdb to the planner (needs gdb and ptrace): bytes in
    use that stay flat while RSS grows are memory freed but kept by the allocator, not a leak."""


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def heap_figures(pid: int, log_path: Path, trim: bool = False) -> dict[str, float]:
    """glibc's heap totals of a live process, in MiB, via gdb: malloc_stats() prints them on the process's
    stderr (the planner's log here); with `trim`, malloc_trim(0) first and RSS after it."""
    offset = log_path.stat().st_size
    commands = (["-ex", "call (int) malloc_trim(0)"] if trim else []) + ["-ex", "call (void) malloc_stats()"]
    subprocess.run(["gdb", "-p", str(pid), "-batch", *commands], capture_output=True, timeout=120)
    time.sleep(0.5)
    with open(log_path, "rb") as log:
        log.seek(offset)
        text = log.read().decode("utf-8", "replace")
    total = text.rpartition("Total (incl. mmap):")[2].splitlines()
    numbers = [int(line.split("=")[1]) for line in total if line.strip().startswith(("system bytes", "in use bytes"))]
    figures = {"rss": rss_mib(pid)}
    if len(numbers) >= 2:
        figures.update(heap=numbers[0] / 2**20, in_use=numbers[1] / 2**20)
    return figures


def good_episode(rng: np.random.Generator, seq: int, worker: str = "w0") -> m.EpisodeMsg:
    T = 50
    start, goal = rng.uniform(0, 1, GOAL_DIM), rng.uniform(0, 1, GOAL_DIM)
    path = start + np.linspace(0, 1, T + 1)[:, None] * (goal - start) + rng.normal(0, 0.01, (T + 1, GOAL_DIM))
    return m.EpisodeMsg(TASK, worker, seq, path.astype(np.float32), goal.astype(np.float32), True, T, stream="s0")


def raw(msg) -> dict:
    return msgpack.unpackb(codec.encode(msg), raw=False)


def episode_junk(rng: np.random.Generator, n: int) -> dict[str, list[bytes]]:
    """kind -> payloads for the episodes key."""
    base = raw(good_episode(rng, 1, "fuzz"))

    fresh = itertools.count(2)

    def with_(**changes) -> bytes:
        # a fresh seq each (unless the kind sets its own): a repeated one would stop at the duplicate check,
        # before the validation this junk is meant to meet
        d = {**base, "seq": next(fresh)}
        d.update(changes)
        return msgpack.packb({k: v for k, v in d.items() if v is not ...}, use_bin_type=True)

    def arr(a: np.ndarray, dtype="<f4") -> dict:
        return {"dtype": dtype, "shape": list(a.shape), "data": a.astype(dtype).tobytes()}

    good = codec.encode(good_episode(rng, 1, "fuzz"))
    out: dict[str, list[bytes]] = collections.defaultdict(list)
    for i in range(n):
        ag = rng.uniform(0, 1, (51, GOAL_DIM))
        out["random bytes"].append(rng.bytes(int(rng.integers(0, 2048))))
        out["random msgpack value"].append(msgpack.packb(random_value(rng, 3), use_bin_type=True))
        flipped = bytearray(good)
        for _ in range(int(rng.integers(1, 8))):
            flipped[int(rng.integers(0, len(flipped)))] = int(rng.integers(0, 256))
        out["valid episode, bytes flipped"].append(bytes(flipped))
        out["truncated episode"].append(good[: int(rng.integers(0, len(good)))])
        out["wrong version"].append(with_(v=int(rng.integers(2, 1000))))
        out["wrong type tag"].append(with_(type=rng.choice(["subgoal_request", "status", "", "EPISODE"])))
        out["field missing"].append(with_(**{str(rng.choice(["task", "seq", "achieved_goals", "length"])): ...}))
        wrong = str(rng.choice(["seq", "success", "length", "task"]))
        out["field of wrong type"].append(with_(**{wrong: random_value(rng, 1)}))
        out["shape != data"].append(
            with_(achieved_goals={"dtype": "<f4", "shape": [51, GOAL_DIM], "data": rng.bytes(100)})
        )
        out["length != steps"].append(with_(length=int(rng.integers(0, 10_000))))
        dtype = str(rng.choice(["|O", "<U4", "<c8", "<M8"]))
        out["dtype not allowed"].append(
            with_(achieved_goals={"dtype": dtype, "shape": [51, GOAL_DIM], "data": ag.astype("<f4").tobytes()})
        )
        bad = ag.copy()
        bad[int(rng.integers(0, 51)), int(rng.integers(0, GOAL_DIM))] = rng.choice([np.nan, np.inf, -np.inf])
        out["NaN / inf"].append(with_(achieved_goals=arr(bad)))
        out["absurd but finite values"].append(with_(achieved_goals=arr(ag * 10.0 ** rng.integers(6, 30))))
        out["seq out of range"].append(with_(seq=int(rng.choice([-1, 2**53, 2**63 - 1]))))
        out["seq jump"].append(with_(seq=int(rng.integers(10**6, 2**52)), worker_id=f"jumper{i % 50}"))
        name = rng.choice(["..", ".", "a/b", "\x00", "\u202e", "x" * 200, "", "*", "**", "$*", "@x"])
        out["bad names"].append(with_(**{str(rng.choice(["task", "worker_id", "stream"])): str(name)}))
        out["huge info"].append(with_(info={f"k{j}": "v" * 200 for j in range(int(rng.integers(65, 500)))}))
        out["oversized payload"].append(
            with_(achieved_goals=arr(rng.uniform(0, 1, (int(rng.integers(100_001, 200_000)), GOAL_DIM))))
        )
    return out


def random_value(rng: np.random.Generator, depth: int):
    kind = int(rng.integers(0, 8 if depth > 0 else 6))
    if kind == 0:
        return None
    if kind == 1:
        return bool(rng.integers(0, 2))
    if kind == 2:
        return int(rng.integers(-(2**63), 2**63 - 1, dtype=np.int64))
    if kind == 3:
        return float(rng.choice([rng.normal(), np.nan, np.inf, 1e308]))
    if kind == 4:
        return "".join(chr(int(c)) for c in rng.integers(0, 0x2FFF, int(rng.integers(0, 40))))
    if kind == 5:
        return rng.bytes(int(rng.integers(0, 64)))
    if kind == 6:
        return [random_value(rng, depth - 1) for _ in range(int(rng.integers(0, 6)))]
    return {
        str(random_value(rng, 0)) if rng.random() < 0.5 else rng.choice(["v", "type", "task", "seq"]): random_value(
            rng, depth - 1
        )
        for _ in range(int(rng.integers(0, 6)))
    }


def query_junk(rng: np.random.Generator, n: int) -> dict[str, list[bytes]]:
    base = raw(m.SubgoalRequest(TASK, np.zeros(GOAL_DIM, np.float32), np.ones(GOAL_DIM, np.float32)))
    good = codec.encode(m.SubgoalRequest(TASK, np.zeros(GOAL_DIM, np.float32), np.ones(GOAL_DIM, np.float32)))

    def with_(**changes) -> bytes:
        return msgpack.packb({**base, **changes}, use_bin_type=True)

    out: dict[str, list[bytes]] = collections.defaultdict(list)
    for _ in range(n):
        out["random bytes"].append(rng.bytes(int(rng.integers(0, 512))))
        out["random msgpack value"].append(msgpack.packb(random_value(rng, 3), use_bin_type=True))
        flipped = bytearray(good)
        flipped[int(rng.integers(0, len(flipped)))] = int(rng.integers(0, 256))
        out["valid request, a byte flipped"].append(bytes(flipped))
        out["k out of range"].append(with_(k=int(rng.choice([-1, 0, 33, 2**40]))))
        out["wrong goal size"].append(
            with_(
                goal={
                    "dtype": "<f4",
                    "shape": [int(rng.integers(4, 64))],
                    "data": bytes(4 * 64)[: 4 * int(rng.integers(4, 64))],
                }
            )
        )
        out["NaN goal"].append(
            with_(goal={"dtype": "<f4", "shape": [GOAL_DIM], "data": np.array([np.nan, 0, 0], "<f4").tobytes()})
        )
        out["unknown task"].append(with_(task=f"NoSuchTask{int(rng.integers(0, 10**6))}-v0"))
        out["wrong version"].append(with_(v=int(rng.integers(2, 1000))))
    return out


def main(args: Args) -> None:
    rng = np.random.default_rng(args.seed)
    port = free_port()
    work = Path(tempfile.mkdtemp(prefix="hp-fuzz-"))
    log_path = work / "planner.log"
    planner = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "planner_service",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--warmup-episodes",
            "20",
            "--min-train-steps",
            "200",
            "--checkpoint-dir",
            str(work / "ckpt"),
            *shlex.split(args.planner_args),
        ],
        stdout=open(log_path, "wb"),
        stderr=subprocess.STDOUT,
    )
    settings = ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    heap: list[dict[str, float]] = []
    try:
        for _ in range(200):
            try:
                session = zenoh.open(make_zenoh_config(settings))
                break
            except zenoh.ZError:
                time.sleep(0.1)
        with session, PlannerClient(session, TASK, worker_id="w0", timeout_s=2.0) as client:
            # A task trained to ready on valid episodes first: the junk then meets a planner with state.
            for seq in range(1, 41):
                client.publish_episode(good_episode(rng, seq).achieved_goals, rng.uniform(0, 1, GOAL_DIM), True)
            while not (client.status(timeout_s=2.0) or {}).get("tasks", {}).get(TASK, {}).get("ready"):
                time.sleep(0.5)
            probe = (np.full(GOAL_DIM, 0.1, np.float32), np.full(GOAL_DIM, 0.9, np.float32))
            plan_before = client.plan(*probe)
            status_before = client.status(timeout_s=2.0)
            rss = {"before": rss_mib(planner.pid)}
            rss_max = rss["before"]
            log_before = log_path.stat().st_size
            sampling = threading.Event()

            def sample():
                nonlocal rss_max
                while not sampling.is_set():
                    rss_max = max(rss_max, rss_mib(planner.pid))
                    time.sleep(0.2)

            threading.Thread(target=sample, daemon=True).start()

            # A fake worker: announces itself and answers every replay request with junk.
            fake = "fakeworker"
            replay_answers = collections.Counter()

            def answer_replay(query: zenoh.Query) -> None:
                kind = int(rng.integers(0, 3))
                replay_answers[("random bytes", "msgpack value", "other task's episode")[kind]] += 1
                payload = (
                    rng.bytes(200),
                    msgpack.packb(random_value(rng, 2), use_bin_type=True),
                    codec.encode(
                        m.EpisodeMsg(
                            "OtherTask-v0",
                            fake,
                            1,
                            np.zeros((3, GOAL_DIM), np.float32),
                            np.zeros(GOAL_DIM, np.float32),
                            False,
                            2,
                        )
                    ),
                )[kind]
                query.reply(query.key_expr, payload)

            token = session.liveliness().declare_token(keys.worker_presence_key("hp", TASK, fake))
            replay_q = session.declare_queryable(keys.replay_key("hp", TASK, fake), answer_replay)
            # seqs with holes from the fake worker: the planner asks it to replay them
            for seq in (1, 5, 9, 200):
                session.put(keys.episodes_key("hp", TASK), codec.encode(good_episode(rng, seq, fake)))

            started = time.monotonic()
            sent = collections.Counter()
            query_outcomes: dict[tuple[str, str], collections.Counter] = collections.defaultdict(collections.Counter)
            rss_rounds = []
            if args.heap_probe:
                heap.append(heap_figures(planner.pid, log_path))
            for _ in range(args.rounds):
                campaign(session, rng, args.per_kind, sent, query_outcomes, args.only)
                time.sleep(2)
                rss_rounds.append(rss_mib(planner.pid))
                if args.heap_probe:
                    heap.append(heap_figures(planner.pid, log_path))
            elapsed = time.monotonic() - started
            time.sleep(12)  # the planner's repair loop asks the fake worker for its holes meanwhile
            status_after = client.status(timeout_s=5.0)
            plan_after = client.plan(*probe)
            sampling.set()
            rss["after"] = rss_mib(planner.pid)
            rss["after each round"] = rss_rounds
            if args.heap_probe:
                heap.append(heap_figures(planner.pid, log_path, trim=True))
            replay_q.undeclare()
            token.undeclare()
    finally:
        planner.terminate()
        planner.wait(timeout=60)
    log_bytes = log_path.stat().st_size - log_before
    report(
        args,
        sent,
        query_outcomes,
        status_before,
        status_after,
        rss,
        rss_max,
        log_bytes,
        elapsed,
        plan_before,
        plan_after,
        replay_answers,
        planner.returncode,
    )
    if heap:
        print(
            "\n### The planner's heap (glibc malloc_stats, MiB)\n\n| when | RSS | heap held | heap in use |\n"
            "| --- | --- | --- | --- |"
        )
        labels = ["before"] + [f"after round {i + 1}" for i in range(args.rounds)] + ["after malloc_trim(0)"]
        for label, fig in zip(labels, heap):
            print(
                f"| {label} | {fig['rss']:.0f} | {fig.get('heap', float('nan')):.0f} | "
                f"{fig.get('in_use', float('nan')):.0f} |"
            )


def campaign(
    session: zenoh.Session,
    rng: np.random.Generator,
    per_kind: int,
    sent: collections.Counter,
    query_outcomes: dict,
    only: list[str],
) -> None:
    """One round: every kind of junk on every key."""
    for kind, payloads in episode_junk(rng, per_kind).items():
        if only and kind not in only:
            continue
        for p in payloads:
            session.put(keys.episodes_key("hp", TASK), p, congestion_control=zenoh.CongestionControl.BLOCK)
        sent[("episodes", kind)] += len(payloads)

    def ask(key: str, payload: bytes | None, kind: str, label: str) -> None:
        replies = list(session.get(key, payload=payload, timeout=2.0))
        if not replies:
            query_outcomes[(label, kind)]["no reply"] += 1
        for r in replies:
            body = (r.ok if r.ok is not None else r.err).payload.to_bytes()
            try:
                if r.ok is None:
                    outcome = f"reply_err `{codec.decode_error(body).code}`"
                elif label == "status":
                    outcome = f"status ({len(codec.decode_status(body).tasks)} task)"
                else:
                    rep = codec.decode_reply(body)
                    outcome = (
                        f"error `{rep.code}`"
                        if isinstance(rep, m.ErrorReply)
                        else "plan"
                        if isinstance(rep, m.SubgoalReply) and rep.ready
                        else type(rep).__name__
                    )
            except Exception as e:  # noqa: BLE001 - the tally is what we want
                outcome = f"undecodable reply ({type(e).__name__})"
            query_outcomes[(label, kind)][outcome] += 1

    n_queries = max(1, per_kind // 10)  # queries wait for their replies: fewer of them
    for kind, payloads in query_junk(rng, n_queries).items():
        for p in payloads:
            task = msgpack.unpackb(p).get("task", TASK) if kind == "unknown task" else TASK
            ask(keys.subgoals_key("hp", task), p, kind, "subgoals")
    for _ in range(n_queries):
        ask(keys.status_key("hp"), rng.bytes(int(rng.integers(0, 256))), "random payload", "status")
    for _ in range(n_queries):
        junk_key = "hp/" + "/".join(
            str(rng.choice(["a", "@x", "-", "_", "x" * 130, "v1", "episodes", "subgoals"]))
            for _ in range(int(rng.integers(1, 6)))
        )
        try:
            session.put(junk_key, rng.bytes(64))
            sent[("other keys (puts)", "junk keys")] += 1
            ask(junk_key, rng.bytes(64), "junk keys", "other keys (queries)")
        except zenoh.ZError:  # a key Zenoh itself refuses never leaves the client
            sent[("other keys (puts)", "refused by zenoh itself")] += 1


def report(
    args,
    sent,
    query_outcomes,
    before,
    after,
    rss,
    rss_max,
    log_bytes,
    elapsed,
    plan_before,
    plan_after,
    replay_answers,
    exit_code,
) -> None:
    t0, t1 = before["tasks"][TASK], after["tasks"][TASK]
    rejected = collections.Counter(t1["rejected"]) - collections.Counter(t0["rejected"])
    invalid = collections.Counter(after["invalid"]) - collections.Counter(before["invalid"])
    replay_invalid = collections.Counter(t1.get("replay_invalid", {})) - collections.Counter(
        t0.get("replay_invalid", {})
    )
    puts = sum(v for (key, _), v in sent.items() if key == "episodes")
    print(
        f"## Fuzz campaign: `python bench/fuzz_planner.py --per-kind {args.per_kind} --seed {args.seed} "
        f"--rounds {args.rounds}"
        + (f" --planner-args='{args.planner_args}'" if args.planner_args else "")
        + (" --heap-probe" if args.heap_probe else "")
        + "`\n"
    )
    print(
        f"{puts:,} junk puts on the episodes key in {elapsed:.0f} s (with the queries); "
        f"{sum(sum(c.values()) for c in query_outcomes.values()):,} query replies tallied.\n"
    )
    print("### Puts on `hp/<task>/episodes`: payloads sent per kind\n\n| kind | sent |\n| --- | --- |")
    for (key, kind), n in sent.items():
        if key == "episodes":
            print(f"| {kind} | {n:,} |")
    print("\n### ... and what the planner counted (status deltas)\n\n| counter | code | count |\n| --- | --- | --- |")
    for code, n in sorted(rejected.items(), key=lambda kv: -kv[1]):
        print(f"| tasks.{TASK}.rejected | `{code}` | {n:,} |")
    for code, n in sorted(invalid.items(), key=lambda kv: -kv[1]):
        print(f"| invalid | `{code}` | {n:,} |")
    accepted = t1["episodes_received"] - t0["episodes_received"]
    print(
        f"| tasks.{TASK}.episodes_received | (accepted: valid episodes among the flips and jumps, the fake "
        f"worker's) | {accepted:,} |"
    )
    print(f"| tasks.{TASK}.duplicates | | {t1['duplicates'] - t0['duplicates']:,} |")
    print(f"| tasks.{TASK}.seq_jumps | | {t1.get('seq_jumps', 0) - t0.get('seq_jumps', 0):,} |")
    for code, n in replay_invalid.items():
        print(f"| tasks.{TASK}.replay_invalid | `{code}` | {n:,} |")
    counted = sum(rejected.values()) + sum(invalid.values()) + accepted + t1["duplicates"] - t0["duplicates"]
    print(
        f"\nCounted {counted:,} for {puts + 4:,} puts (4 of them the fake worker's valid episodes) and "
        f"{sum(replay_answers.values())} junk replay replies (a reply that decodes as an episode counts as one).\n"
    )
    print("### Queries: replies by outcome\n\n| key | kind | outcomes |\n| --- | --- | --- |")
    for (label, kind), c in query_outcomes.items():
        print(f"| {label} | {kind} | {', '.join(f'{o}: {n}' for o, n in c.most_common())} |")
    print(
        f"\nReplay requests the fake worker answered with junk: {dict(replay_answers)}; tasks after: "
        f"{sorted(after['tasks'])}.\n"
    )
    moved = (
        float(np.abs(plan_before.subgoals - plan_after.subgoals).max())
        if plan_before is not None and plan_after is not None
        else float("nan")
    )
    print(
        f"Planner RSS: {rss['before']:.0f} MiB before, after each round "
        f"{', '.join(f'{r:.0f}' for r in rss['after each round'])}, {rss['after']:.0f} at the end, "
        f"{rss_max:.0f} max; "
        f"its log grew "
        f"{log_bytes:,} bytes; it answered status and plans to the end (a plan before and after: "
        f"subgoals moved by at most {moved:.3f} in a unit cube, having trained on the accepted episodes; "
        f"model v{plan_before.model_version if plan_before else '-'}"
        f" -> v{plan_after.model_version if plan_after else '-'}); exit code after SIGTERM {exit_code}."
    )


if __name__ == "__main__":
    main(tyro.cli(Args))
