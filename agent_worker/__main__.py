"""`hp-worker`: train a DDPG+HER agent (optionally guided by the planner); `hp-worker eval`."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import sys
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from agent_worker import checkpoint
from agent_worker.config import PlannerMode, WorkerConfig
from agent_worker.ddpg import DDPGHyperParams
from agent_worker.envs import EnvSpecError, env_state, restore_env_state
from agent_worker.group import (
    EXIT_GROUP_LOST,
    GroupLost,
    GroupMismatch,
    PeerStopped,
    SettingsDisagree,
    default_rendezvous_env,
    open_group,
)
from agent_worker.loop import (
    EpochInterrupted,
    Worker,
    default_run_dir,
    default_worker_id,
    resolve_learner,
    started_by_torchrun,
)
from agent_worker.metrics import MetricsWriter, TensorBoardMissing, set_aside_rows_from
from agent_worker.rollout import SubgoalSource
from hp_common import settings
from hp_common.accel import UnsupportedCompute, distributed_backend

log = logging.getLogger("hp.worker")

# run_dir/outbox: the episodes this worker published (protocol/outbox.py), so that a restarted worker continues
# its stream and the planner can fetch what it has not seen (PROTOCOL.md, "Delivery guarantee").
OUTBOX_DIR = "outbox"


# Enum flags take their values (--planner on), not their Python names (--planner ON).
CLI_STYLE = (tyro.conf.EnumChoicesFromValues,)


def _setup_logging(run_dir: Path) -> None:
    handlers = [logging.StreamHandler(sys.stderr), logging.FileHandler(run_dir / "worker.log")]
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", handlers=handlers, force=True
    )


def summary_line(m: dict) -> str:
    parts = [
        f"epoch {m['epoch']:3d}",
        f"test {m['test_success']:.2f}",
        f"train {m['train_success']:.2f}",
        f"episodes {m['episodes']}",
        f"{m['env_steps_per_s']:.0f} steps/s",
        f"Q {m['q_mean']:.2f}",
    ]
    if "group_size" in m:
        parts += [
            f"group of {m['group_size']}: test {m['group_test_success']:.2f} over {m['group_test_episodes']}, "
            f"episodes {m['group_episodes']}, {m['group_env_steps_per_s']:.0f} steps/s, sync {100 * m['sync_share']:.0f}%"
        ]
    if "plan_share" in m:
        parts += [
            f"direct {m['test_success_direct']:.2f}",
            f"planned {m['plan_share']:.2f}",
            f"reached {m['subgoals_reached']:.2f}",
            f"planner v{m['planner_version']}",
        ]
    return " | ".join(parts)


class RunDirInUse(RuntimeError):
    """Another live worker writes to this run directory (two workers would tear each other's checkpoints)."""


def _lock_run_dir(run_dir: Path):
    import fcntl

    f = open(run_dir / ".lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        raise RunDirInUse(
            f"run directory {run_dir} is in use by another worker (pid {f.read().strip() or '?'}); give "
            f"each worker its own --run-dir (or --worker-id, which names the default one)"
        ) from None
    f.truncate(0)
    f.write(str(os.getpid()))
    f.flush()
    return f


def run(config: WorkerConfig, resolved: settings.Resolved | None = None) -> list[dict]:
    """Train as configured; returns every epoch's metrics (also in run_dir/metrics.jsonl). Raises
    GroupLost when a member of its training group is lost; the last checkpoint is then left as it was.
    `resolved`: where each setting came from (the CLI's resolution), recorded in the run dir; raises
    settings.ConfigError when the run dir's checkpoint was trained with other training-shaping settings
    (unless config.override)."""
    torch.set_num_threads(config.num_threads)
    torch.set_flush_denormal(config.flush_denormal)  # bench/update_denormals.py measures why
    if config.group_rendezvous is None and config.group_size == 1 and default_rendezvous_env():
        config.group_rendezvous = "env://"  # started by torchrun: the group is in its variables
    worker_id = config.worker_id = config.worker_id or default_worker_id()
    if config.seed < 0:
        config.seed = zlib.crc32(worker_id.encode()) % 100_000
    run_dir = config.run_dir or default_run_dir(config, worker_id)
    run_dir.mkdir(parents=True, exist_ok=True)
    config.run_dir = run_dir
    # Before the group forms: the device picks its backend. A member's GPU is its local rank's (one per member).
    local_rank = int(os.environ.get("LOCAL_RANK", config.group_rank))
    compute = resolve_learner(config, device_index=local_rank)
    lock = _lock_run_dir(run_dir)  # held until run() returns (or the process dies)
    _setup_logging(run_dir)
    resolved = (
        resolved
        if resolved is not None and resolved.config is config
        else settings.Resolved(config, {k: "python" for k in settings.keys_of(WorkerConfig)})
    )
    if checkpoint.has_checkpoint(run_dir / "checkpoint"):
        try:
            settings.refuse_changed_resume(
                run_dir, {"worker": resolved}, {"worker": COSMETIC}, config.override, "hp-worker"
            )
        except settings.ConfigError:
            lock.close()
            raise
    settings.write_record(run_dir, settings.run_record("hp-worker", {"worker": resolved}))
    log.info("learner: %s", compute.describe())
    (run_dir / "config.json").write_text(json.dumps(asdict(config), indent=2, default=str))

    stop = {"requested": False}

    def request_stop(signum, _frame):
        log.info("signal %d: finishing the current cycle, then checkpointing", signum)
        stop["requested"] = True

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGTERM, signal.SIGINT)}
    history: list[dict] = []
    try:
        with contextlib.ExitStack() as stack:
            link = None
            if config.planner is PlannerMode.ON:
                from agent_worker.planner_link import open_planner_link  # Zenoh only when asked for

                # Beside the checkpoint, not in it: a corrupt checkpoint is moved aside whole, the episodes stay.
                link = stack.enter_context(open_planner_link(config, worker_id, outbox_dir=run_dir / OUTBOX_DIR))
            group = open_group(
                config.group_rendezvous,
                config.group_rank,
                config.group_size,
                config.group_timeout_s,
                distributed_backend(compute.device),
            )
            # A clean close (every member leaves at the same point) when the run ended or the group stopped together.
            stack.push(
                lambda kind, exc, tb: group.close(
                    clean=kind is None or isinstance(exc, (PeerStopped, SettingsDisagree))
                )
            )
            worker = Worker(config, planner=link, sink=link, group=group, compute=compute)
            ckpt_dir = run_dir / "checkpoint"
            if ckpt_dir.is_dir():
                checkpoint.finish_interrupted_save(ckpt_dir)
            if checkpoint.has_checkpoint(ckpt_dir):
                try:
                    worker.restore(ckpt_dir)
                    log.info("resumed from %s at epoch %d (%d episodes)", ckpt_dir, worker.epoch, worker.episodes)
                except checkpoint.CorruptCheckpoint as exc:
                    if not started_by_torchrun():
                        raise
                    # Under torchrun (compose) an exit would only be retried, by torchrun and then by the
                    # container's restart policy, with nobody to act in between: set it aside and start fresh,
                    # which in a training group means from the state of the member furthest along (join_group).
                    aside = checkpoint.set_aside(ckpt_dir)
                    log.error(
                        "the checkpoint cannot be used: %s. Under torchrun this worker does not stop for it: "
                        "the checkpoint is moved to %s and the worker starts fresh%s",
                        exc,
                        aside,
                        " (it takes the group's state from the member furthest along)" if group.size > 1 else "",
                    )
                    worker = Worker(config, planner=link, sink=link, group=group)
            worker.join_group()
            aside = set_aside_rows_from(run_dir / "metrics.jsonl", worker.epoch)
            if aside is not None:
                log.warning(
                    "metrics.jsonl held epochs from %d on, which this run writes again (its checkpoint "
                    "is older, or gone); the file as it was is kept as %s",
                    worker.epoch,
                    aside,
                )
            writer = MetricsWriter(run_dir, tensorboard=config.tensorboard)
            stack.callback(writer.close)
            if writer.tb_dir is not None:
                log.info("TensorBoard: tensorboard --logdir %s", writer.tb_dir)
            log.info("worker %s: %s, planner %s, run dir %s", worker_id, config.env, config.planner.value, run_dir)
            try:
                while worker.epoch < config.epochs:
                    bar = _progress(config, worker.epoch)

                    def on_cycle(_cycle: int, bar=bar) -> None:
                        if bar is not None:
                            bar.update(1)

                    try:
                        metrics = worker.train_epoch(on_cycle, stop_requested=lambda: stop["requested"])
                    finally:
                        if bar is not None:
                            bar.close()
                    if link is not None:
                        metrics["planner_queries"] = link.counters
                    writer.write(metrics)
                    history.append(metrics)
                    log.info(summary_line(metrics))
                    if worker.epoch % config.checkpoint_every == 0 or worker.epoch == config.epochs:
                        worker.save(ckpt_dir)
                    if worker.group.any(stop["requested"]):
                        raise EpochInterrupted
            except EpochInterrupted:
                worker.save(ckpt_dir)
                log.info("stopped at epoch %d; checkpoint written to %s", worker.epoch, ckpt_dir)
                if not stop["requested"]:
                    # Another member was asked to stop (its container restarted, say), not this one: exit as a
                    # member of a group that lost one, so torchrun (or hp-run) restarts this worker and it waits
                    # at the rendezvous for the other; exiting 0 would tell torchrun this member is done.
                    raise PeerStopped(
                        f"another member of the training group was asked to stop at epoch {worker.epoch} "
                        f"cycle {worker.progress.cycle}; this worker stopped with it, checkpoint written "
                        f"to {ckpt_dir}"
                    ) from None
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        lock.close()
    return history


def _progress(config: WorkerConfig, epoch: int):
    if not config.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=config.cycles, desc=f"{config.env} epoch {epoch}", unit="cycle", leave=False, file=sys.stderr)


@dataclass
class EvalConfig:
    checkpoint: Path
    """A checkpoint directory (run_dir/checkpoint) written by hp-worker."""
    episodes: int = 100
    """Deterministic test episodes to run."""
    seed: int = 1234
    """Seed of the evaluation envs."""
    planner: PlannerMode = PlannerMode.OFF
    """on: evaluate with the planner's subgoals (needs a running hp-planner); a planner checkpoint without one: hp-eval."""
    connect: list[str] | None = None
    """Zenoh endpoints for --planner on (default: the ones the checkpoint was trained with)."""
    video: Path | None = None
    """Directory to write MP4s of --video-episodes episodes to, the goal and the subgoals drawn (MUJOCO_GL=egl)."""
    video_episodes: int = 3
    """Episodes recorded with --video (after the evaluation, on envs of their own)."""
    video_size: tuple[int, int] = (480, 480)
    """Width and height of the videos in pixels (even numbers)."""


def eval_worker_config(meta: dict, config: EvalConfig) -> WorkerConfig:
    """The worker that plays a checkpoint's policy: the env as it was trained on (an ant maze's gear, its end on
    a flip, the subgoal threshold), the evaluation's seed and planner, a replay too small to matter."""
    saved = meta["config"]
    return tyro.cli(
        WorkerConfig,
        args=[],
        default=WorkerConfig(
            env=meta["env"],
            ddpg=DDPGHyperParams(**saved["ddpg"]),
            seed=config.seed,
            rollouts=min(config.episodes, 10),
            planner=config.planner,
            prefix=saved["prefix"],
            connect=config.connect or saved["connect"],
            buffer_size=1000,
            tensorboard=False,
            # .get: checkpoints written before these flags existed trained with their defaults.
            ant_gear=saved.get("ant_gear"),
            end_on_flip=saved.get("end_on_flip", False),
            subgoal_threshold_factor=saved.get("subgoal_threshold_factor", WorkerConfig.subgoal_threshold_factor),
        ),
    )


def evaluate(config: EvalConfig, planner: SubgoalSource | None = None) -> dict:
    """Success rate of a checkpoint's policy on `episodes` deterministic episodes. With subgoals (a live planner
    with --planner on, or `planner`: anything with plan_many, such as hindsight_planner's checkpoint planner)
    the same starts and goals are played again without them: `success_rate` is with plans, `success_rate_direct`
    without."""
    torch.set_num_threads(1)
    meta = checkpoint.load_meta(config.checkpoint)
    wc = eval_worker_config(meta, config)
    with contextlib.ExitStack() as stack:
        if planner is None and config.planner is PlannerMode.ON:
            from agent_worker.planner_link import open_planner_link

            planner = stack.enter_context(open_planner_link(wc, f"eval-{default_worker_id()}"))
        worker = Worker(wc, planner=planner)
        worker.agent.load_state(checkpoint.load_policy(config.checkpoint))
        before = [env_state(e) for e in worker.test_envs]
        result = worker.evaluate(config.episodes, use_planner=planner is not None)
        if planner is not None:  # the same starts and goals, without subgoals
            for env, state in zip(worker.test_envs, before):
                restore_env_state(env, state)
            result["success_rate_direct"] = worker.evaluate(config.episodes, use_planner=False)["success_rate"]
        if config.video is not None:
            result["videos"] = [str(p) for p in record_videos(worker, config, planner)]
    return {
        "env": meta["env"],
        "checkpoint": str(config.checkpoint),
        "trained_epochs": meta["epoch"],
        "trained_episodes": meta["episodes"],
        **result,
    }


def record_videos(worker: Worker, config: EvalConfig, planner: SubgoalSource | None) -> list[Path]:
    """`video_episodes` episodes of the worker's test policy (with the planner's subgoals where it answers), one
    MP4 each in config.video, on envs of their own (seeds seed + 20000 + i)."""
    from agent_worker.envs import make_env
    from agent_worker.video import play_episode, write_video

    wc, width_height = worker.config, config.video_size
    rng = np.random.default_rng(0)

    def act(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return worker.agent.act(obs[None], goal[None], rng)[0]

    def plan(start: np.ndarray, goal: np.ndarray) -> np.ndarray | None:
        got = planner.plan_many(start[None], goal[None])[0]
        return None if got is None else got.subgoals

    paths = []
    for i in range(config.video_episodes):
        env = make_env(
            wc.env,
            seed=config.seed + 20_000 + i,
            end_on_flip=wc.end_on_flip,
            ant_gear=wc.ant_gear,
            render_mode="rgb_array",
            width=width_height[0],
            height=width_height[1],
        )
        try:
            played = play_episode(
                env,
                act,
                plan if planner is not None else None,
                worker.info.geometry,
                wc.subgoal_threshold_factor,
                render=True,
            )
        finally:
            env.close()
        path = write_video(played.frames, config.video / f"{wc.env}-episode-{i}.mp4")
        log.info(
            "%s: success %.0f, %d of %d subgoals reached, %d frames",
            path,
            played.success,
            played.reached,
            len(played.subgoals),
            len(played.frames),
        )
        paths.append(path)
    return paths


@dataclass
class RendezvousConfig:
    host: str = "0.0.0.0"
    """Address to listen on."""
    port: int = 29400
    """TCP port; the members' torchrun gets --rdzv-endpoint <this host>:<port> --rdzv-conf is_host=false."""


DESCRIPTION = (
    "Train a DDPG+HER agent worker. Settings: built-in default < the env's preset (presets/*.toml) < "
    "--config FILE < flags (docs/presets.md). `hp-worker eval --help` evaluates a checkpoint; "
    "`hp-worker rendezvous --help` hosts the meeting point of a training group's torchrun; `hp-worker torchrun "
    "ARGS` is torchrun ARGS, ending with exit code 0 and a message at a closed rendezvous (compose's agents)."
)

# Settings that may differ when a run dir is resumed: how it is shown, logged, connected and how long it runs.
COSMETIC = frozenset(
    {
        "progress",
        "tensorboard",
        "epochs",
        "run_dir",
        "worker_id",
        "checkpoint_every",
        "save_replay",
        "connect",
        "prefix",
        "tls_ca",
        "tls_cert",
        "tls_key",
        "user",
        "password_file",
        "users_file",
        "access_control",
        "num_threads",
        "group_timeout_s",
        "group_rendezvous",
        "group_id",
        "plan_timeout_s",
        "insecure",
        "worker_identities",
        "group_identities",
        "controller_identities",
        # the learner's arithmetic and device: a checkpoint resumes on another device, in either precision
        "planner_identity",
        "precision",
        "device",
    }
)


def env_is_registered(env_id: str) -> bool:
    import gymnasium as gym

    from agent_worker.envs import register_envs

    register_envs()
    return env_id in gym.registry


def _tyro_parse(argv: list[str], default: WorkerConfig) -> WorkerConfig:
    return tyro.cli(
        WorkerConfig, args=argv, default=default, prog="hp-worker", config=CLI_STYLE, description=DESCRIPTION
    )


def resolve_args(argv: list[str], file_data: dict | None = None, config_file: Path | None = None) -> settings.Resolved:
    """The worker's settings from a command line: built-in default < the env's preset < --config < flags. Raises
    settings.ConfigError (a bad file, key, type or preset). `file_data`/`config_file`: a config file hp-run read."""
    if config_file is None and (path := settings.scan_flag(argv, "--config")) is not None:
        config_file = Path(path)
        file_data = settings.read_config_file(config_file)
    env = settings.scan_flag(argv, "--env") or (file_data or {}).get("worker", {}).get("env") or WorkerConfig.env
    presets = settings.load_presets(env_is_registered, {"worker": WorkerConfig})
    return settings.resolve(WorkerConfig, "worker", argv, _tyro_parse, presets.get(env), config_file, file_data)


def parse_args(argv: list[str]) -> WorkerConfig:
    return resolve_args(argv).config


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["rendezvous"]:
        from agent_worker.group import serve_rendezvous

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
        rc = tyro.cli(
            RendezvousConfig,
            args=argv[1:],
            prog="hp-worker rendezvous",
            description="Host the rendezvous of training groups none of whose members hosts it (compose's agents).",
        )
        serve_rendezvous(rc.host, rc.port)
        return
    if argv[:1] == ["torchrun"]:
        from agent_worker.group import run_torchrun

        sys.exit(run_torchrun(argv[1:]))
    if argv[:1] == ["eval"]:
        if any(a.split("=")[0] == "--planner-checkpoint" for a in argv):
            # The worker never loads planner code (the layering: agent_worker and planner_service share only
            # protocol/ and hp_common/); hp-eval, of the package above both, builds the planner and calls evaluate.
            print(
                "hp-worker: a planner checkpoint is read by hp-eval, which takes the flags of hp-worker eval and "
                "--planner-checkpoint: hp-eval " + " ".join(argv[1:]),
                file=sys.stderr,
            )
            sys.exit(2)
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
        try:
            result = evaluate(tyro.cli(EvalConfig, args=argv[1:], prog="hp-worker eval", config=CLI_STYLE))
        except checkpoint.CorruptCheckpoint as exc:
            print(f"hp-worker eval: the checkpoint cannot be used: {exc}", file=sys.stderr)
            sys.exit(checkpoint.EXIT_CORRUPT_CHECKPOINT)
        print(json.dumps(result, indent=2))
        return
    try:
        resolved = resolve_args(argv)
    except settings.ConfigError as exc:
        print(f"hp-worker: {exc}", file=sys.stderr)
        sys.exit(2)
    config = resolved.config
    if config.print_config:
        print(settings.format_config({"worker": resolved}, f"# hp-worker {' '.join(argv)}"))
        return
    try:
        run(config, resolved)
    except (
        EnvSpecError,
        GroupMismatch,
        RunDirInUse,
        settings.ConfigError,
        TensorBoardMissing,
        UnsupportedCompute,
        checkpoint.CheckpointMismatch,
    ) as exc:  # a user error, not a crash: one clear line, exit code 2
        print(f"hp-worker: {exc}", file=sys.stderr)
        sys.exit(2)
    except checkpoint.CorruptCheckpoint as exc:
        ckpt = exc.path.parent
        log.error("the checkpoint cannot be used: %s", exc)
        print(
            f"hp-worker: the checkpoint cannot be used: {exc}\nhp-worker: nothing was trained. Restarting will not "
            f"help: move {ckpt} aside (or delete it) to start this worker fresh (in a training group it then "
            f"takes the group's state from the member furthest along), or put back a good copy. "
            f"Exit code {checkpoint.EXIT_CORRUPT_CHECKPOINT}.",
            file=sys.stderr,
        )
        sys.exit(checkpoint.EXIT_CORRUPT_CHECKPOINT)
    except PeerStopped as exc:
        log.warning("%s", exc)
        print(
            f"hp-worker: {exc}. Start the group again with the same flags and it resumes from there (torchrun and "
            f"hp-run do this by themselves).",
            file=sys.stderr,
        )
        sys.exit(EXIT_GROUP_LOST)
    except GroupLost as exc:
        ckpt = (config.run_dir or Path("<run dir>")) / "checkpoint"
        at = (
            f"epoch {checkpoint.checkpoint_epoch(ckpt)}"
            if checkpoint.has_checkpoint(ckpt)
            else "none yet: from scratch"
        )
        log.error("%s", exc)
        print(
            f"hp-worker: {exc}\nhp-worker: the training group lost a member (or one never came), so this worker stopped without "
            f"writing a checkpoint; its last one ({at}, in {ckpt}) is intact. Start the whole group again with "
            f"the same flags and it resumes from there (hp-run does this by itself).",
            file=sys.stderr,
        )
        sys.exit(EXIT_GROUP_LOST)


if __name__ == "__main__":
    main()
