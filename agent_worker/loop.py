"""The training loop of the DDPG+HER reference implementations, with the planner optional.

epoch = `cycles` x (collect `rollouts` episodes -> store -> update normalisers ->
`updates` DDPG updates -> the target updates), then `test_episodes` deterministic episodes.
`Worker.train_epoch()` returns that epoch's metrics as a dict; printing, files and
progress bars are the caller's business (`run`).
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from agent_worker import checkpoint
from agent_worker.config import WorkerConfig
from agent_worker.ddpg import DDPGAgent
from agent_worker.envs import env_info, env_state, is_hand_task, is_maze_task, make_env, restore_env_state
from agent_worker.group import (
    GroupMismatch,
    LoneGroup,
    check_settings_agree,
    pick_source,
    state_from_bytes,
    state_to_bytes,
)
from agent_worker.her_buffer import HerReplayBuffer
from agent_worker.rollout import RolloutBatch, SubgoalSource, run_episodes
from hp_common.accel import Compute, resolve_compute
from protocol.keys import as_name

log = logging.getLogger("hp.worker")


# Why the learner's --precision auto would keep fp32 even on a CPU with native bf16; None: auto picks bf16 there.
# None since FetchPush HER groups of 2 learned within noise of fp32 in bf16 on 3 seeds (docs/results.md, "The
# learner in bf16 on an AVX512-BF16 CPU"); a learner whose bf16 step measured no faster (the planner's) says why.
AUTO_KEEPS_FP32: str | None = None


def resolve_learner(config: WorkerConfig, device_index: int | None = None) -> Compute:
    """The device and precision this worker's learner trains in (hp_common.accel.resolve_compute)."""
    return resolve_compute(config.device, config.precision, device_index, auto_bf16=AUTO_KEEPS_FP32)


class EpochInterrupted(Exception):
    """The worker (every member of its group, at the same cycle) was asked to stop mid-epoch."""


class EpisodeSink(Protocol):
    def publish_episode(self, achieved_goals: np.ndarray, desired_goal: np.ndarray, success: bool, **extra) -> int: ...


def started_by_torchrun() -> bool:
    return "TORCHELASTIC_RUN_ID" in os.environ and "LOCAL_RANK" in os.environ


def default_run_dir(config: WorkerConfig, worker_id: str) -> Path:
    if started_by_torchrun():
        # torchrun restarts its workers in place (after a member is lost, or its container restarted):
        # the same node and local rank must find the same run directory, and resume its checkpoint.
        return Path("runs") / f"{config.env}-{config.planner.value}-{worker_id}"
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{config.env}-{config.planner.value}-s{config.seed}-{worker_id}-{stamp}"


def default_worker_id() -> str:
    """<host>-<pid>; under torchrun <host>-<local rank>, which outlives a restart of the process."""
    suffix = f"l{os.environ['LOCAL_RANK']}" if started_by_torchrun() else str(os.getpid())
    return as_name(f"{socket.gethostname()}-{suffix}")


@dataclass
class EpochProgress:
    """What the current epoch has done so far. It is checkpointed, so a run stopped mid-epoch
    resumes inside that epoch: every epoch keeps exactly `cycles` x `rollouts` episodes, and
    its metrics still cover all of them."""

    cycle: int = 0
    env_steps: int = 0
    train_time_s: float = 0.0
    successes: list[float] = field(default_factory=list)
    had_plan: list[bool] = field(default_factory=list)
    subgoals_reached: list[int] = field(default_factory=list)  # of the episodes that had a plan
    plan_versions: list[int] = field(default_factory=list)
    critic_loss: list[float] = field(default_factory=list)
    actor_loss: list[float] = field(default_factory=list)
    q_mean: list[float] = field(default_factory=list)
    sync_time_s: float = 0.0  # spent in the group's collectives (waiting for the slowest member included)


class Worker:
    def __init__(
        self,
        config: WorkerConfig,
        planner: SubgoalSource | None = None,
        sink: EpisodeSink | None = None,
        group: LoneGroup | None = None,
        compute: Compute | None = None,
    ) -> None:
        self.config = config
        # Resolved once (run() resolves it before the group forms, to pick the group's backend).
        self.compute = compute if compute is not None else resolve_learner(config)
        self.planner = planner
        self.sink = sink
        self.group = group if group is not None else LoneGroup()
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.envs = [
            make_env(config.env, seed=config.seed + i, end_on_flip=config.end_on_flip, ant_gear=config.ant_gear)
            for i in range(config.rollouts)
        ]
        self.test_envs = [
            make_env(
                config.env, seed=config.seed + 10_000 + i, end_on_flip=config.end_on_flip, ant_gear=config.ant_gear
            )
            for i in range(config.rollouts)
        ]
        self.info = env_info(self.envs[0])
        i = self.info
        # gamma unset: 1 - 1/T of this env (0.98 for Fetch's 50 steps).
        self.hyper = config.ddpg if config.ddpg.gamma is not None else replace(config.ddpg, gamma=i.default_gamma)
        self.agent = DDPGAgent(
            i.obs_dim, i.goal_dim, i.action_dim, i.max_u, self.hyper, self.group, i.reward_range, compute=self.compute
        )
        self.target_every = config.target_every if config.target_every is not None else int(is_maze_task(config.env))
        self.clip_energy = (
            config.clip_energy if config.clip_energy is not None else (2.5 if is_hand_task(config.env) else 0.5)
        )
        self.buffer = HerReplayBuffer(
            config.buffer_size,
            i.max_episode_steps,
            i.obs_dim,
            i.goal_dim,
            i.action_dim,
            i.compute_reward,
            config.replay_k,
            config.goal_strategy,
            seed=config.seed,
            prioritize=config.prioritize,
            clip_energy=self.clip_energy,
            energy_temperature=config.energy_temperature,
            position_dims=i.geometry.position_dims,
        )
        self.epoch = 0
        self.episodes = 0
        self.env_steps = 0
        self.wall_time = 0.0
        self.published = 0
        self.progress = EpochProgress()
        self.group_id = ""  # named by rank 0 in join_group()

    # ---- one epoch ----------------------------------------------------------------------
    def collect(self, explore: bool = True, use_planner: bool = True, envs=None) -> RolloutBatch:
        c = self.config
        return run_episodes(
            envs if envs is not None else self.envs,
            self.agent,
            self.rng,
            noise_eps=c.noise_eps if explore else 0.0,
            random_eps=c.random_eps if explore else 0.0,
            planner=self.planner if use_planner else None,
            subgoal_geometry=self.info.geometry,
            subgoal_factor=c.subgoal_threshold_factor,
            stored_goal=c.stored_goal,
        )

    def store(self, batch: RolloutBatch) -> None:
        for episode in batch.episodes:
            self.buffer.add(episode)
        # Published before the group's normaliser all-reduce: a member cut off from its group blocks there until the
        # group timeout and exits (3); its episodes are by then in its outbox, for the planner to fetch by replay.
        self.publish(batch)
        # Normaliser statistics come from HER-relabelled samples of the new episodes, as in
        # the reference, so the goal normaliser sees the goals the networks will be fed.
        stats = self.buffer.sample_from(batch.episodes, sum(len(e) for e in batch.episodes))
        self.agent.update_normalizers(stats["obs"], stats["goals"])

    def publish(self, batch: RolloutBatch) -> None:
        if self.sink is not None:
            for episode, goal, success, reached, planned in zip(
                batch.episodes, batch.final_goals, batch.successes, batch.subgoals_reached, batch.had_plan
            ):
                self.sink.publish_episode(
                    episode.achieved_goals,
                    goal,
                    bool(success),
                    had_plan=bool(planned),
                    subgoals_reached=int(reached),
                    **self.geometry_info(),
                    **self.group_info(),
                )
                self.published += 1

    def train_epoch(
        self, on_cycle: Callable[[int], None] | None = None, stop_requested: Callable[[], bool] | None = None
    ) -> dict:
        """Runs the rest of the current epoch and returns its metrics. `on_cycle(cycle)` is called
        after every cycle; if it raises, the epoch stops there with its progress kept in
        `self.progress`, so a checkpoint written then resumes inside the epoch. After every cycle
        the group agrees whether any member's `stop_requested()` is true; then every member
        raises EpochInterrupted at that same cycle, so their checkpoints line up."""
        c = self.config
        p = self.progress
        started = time.perf_counter()
        sync_before = self.group.sync_time_s
        try:
            while p.cycle < c.cycles:
                batch = self.collect(explore=True)
                self.store(batch)
                self.episodes += len(batch.episodes)
                self.env_steps += batch.env_steps
                p.env_steps += batch.env_steps
                p.successes += batch.successes.astype(float).tolist()
                p.had_plan += batch.had_plan.astype(bool).tolist()
                p.subgoals_reached += batch.subgoals_reached[batch.had_plan].astype(int).tolist()
                p.plan_versions += [int(v) for v in batch.plan_versions]
                # The updates between two target-network updates run as one pipelined run (update_many):
                # the same updates, in half the group's gradient all-reduces.
                done = 0
                while done < c.updates:
                    n = min(self.target_every or c.updates, c.updates - done)
                    for m in self.agent.update_many(self.buffer.sample(c.batch_size) for _ in range(n)):
                        p.critic_loss.append(m["critic_loss"])
                        p.actor_loss.append(m["actor_loss"])
                        p.q_mean.append(m["q_mean"])
                    done += n
                    if self.target_every and done % self.target_every == 0:
                        self.agent.update_targets()
                if not self.target_every or c.updates % self.target_every:
                    self.agent.update_targets()  # the cycle's last (the reference's only) target update
                p.cycle += 1
                if on_cycle is not None:
                    on_cycle(p.cycle - 1)
                if self.group.any(stop_requested is not None and stop_requested()):
                    raise EpochInterrupted
        finally:
            spent = time.perf_counter() - started
            p.train_time_s += spent
            p.sync_time_s += self.group.sync_time_s - sync_before
            self.wall_time += spent
        test_started = time.perf_counter()
        test_envs_before = [env_state(e) for e in self.test_envs]
        test = self.evaluate(c.test_episodes, use_planner=True)

        def mean(values: list[float]) -> float:
            return float(np.mean(values)) if values else float("nan")

        metrics = {
            "epoch": self.epoch,
            "test_success": test["success_rate"],
            "train_success": mean(p.successes),
            "critic_loss": mean(p.critic_loss),
            "actor_loss": mean(p.actor_loss),
            "q_mean": mean(p.q_mean),
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "env_steps_per_s": p.env_steps / p.train_time_s,
            "buffer_episodes": self.buffer.n_episodes,
            "precision": self.compute.precision,
            "device": self.compute.device,
        }
        if self.planner is not None:
            # Without plans on the same starts and goals; then the test envs go on as if only the planned episodes
            # had been played. So the two measures are paired, and an HP run tests on the goals a HER run of its
            # seed tests on, every epoch (the direct episodes used to draw goals of their own).
            test_envs_after = [env_state(e) for e in self.test_envs]
            for env, state in zip(self.test_envs, test_envs_before):
                restore_env_state(env, state)
            direct = self.evaluate(c.test_episodes, use_planner=False)
            for env, state in zip(self.test_envs, test_envs_after):
                restore_env_state(env, state)
            metrics.update(
                test_success_direct=direct["success_rate"],
                test_plan_share=test["plan_share"],
                plan_share=mean(p.had_plan),
                subgoals_reached=mean(p.subgoals_reached) if p.subgoals_reached else 0.0,
                planner_version=max(p.plan_versions) if p.plan_versions else -1,
                episodes_published=self.published,
            )
        if self.group.size > 1:
            metrics.update(self._group_metrics(test, metrics.get("test_success_direct"), p))
        test_time = time.perf_counter() - test_started
        self.wall_time += test_time
        self.epoch += 1
        self.progress = EpochProgress()
        metrics["epoch_time_s"] = p.train_time_s + test_time
        metrics["time"] = time.time()  # wall clock at the end of the epoch, to line up processes
        metrics["wall_time_s"] = self.wall_time
        return metrics

    def _group_metrics(self, test: dict, direct_success: float | None, p: EpochProgress) -> dict:
        """The epoch as the whole group saw it: test success over every member's test episodes,
        episodes and env steps summed over members, the group's env steps per second of training."""
        direct = 0.0 if direct_success is None else direct_success * test["episodes"]
        total = self.group.sum(
            np.array(
                [
                    test["success_rate"] * test["episodes"],
                    test["episodes"],
                    direct,
                    p.env_steps,
                    self.episodes,
                    self.env_steps,
                ]
            )
        )
        slowest = self.group.max(np.array([p.train_time_s]))[0]
        out = {
            "group_size": self.group.size,
            "group_rank": self.group.rank,
            "group_test_success": total[0] / total[1],
            "group_test_episodes": int(total[1]),
            "group_episodes": int(total[4]),
            "group_env_steps": int(total[5]),
            "group_env_steps_per_s": total[3] / slowest,
            "sync_time_s": p.sync_time_s,
            "sync_share": p.sync_time_s / p.train_time_s,
        }
        if direct_success is not None:
            out["group_test_success_direct"] = total[2] / total[1]
        return out

    def geometry_info(self) -> dict:
        """The task's success thresholds, declared with every episode (PROTOCOL.md, episode `info`), so that
        the planner qualifies this task's episodes by its own geometry."""
        info = {"distance_threshold": self.info.distance_threshold}
        if self.info.rotation_threshold is not None:
            info["rotation_threshold"] = self.info.rotation_threshold
        return info

    def group_info(self) -> dict:
        """What an episode says of its worker's training group (PROTOCOL.md, episode `info`)."""
        if self.group.size == 1:
            return {}
        return {"group": self.group_id, "group_rank": self.group.rank, "group_size": self.group.size}

    def group_settings(self) -> dict:
        """What every member of a group must share: anything that changes the order or the shapes of
        the collectives (cycles, updates, networks), or what one policy is trained for."""
        c = self.config
        return {
            "env": c.env,
            "epochs": c.epochs,
            "cycles": c.cycles,
            "updates": c.updates,
            "target_every": self.target_every,
            "rollouts": c.rollouts,
            "batch_size": c.batch_size,
            "replay_k": c.replay_k,
            "goal_strategy": c.goal_strategy.value,
            "prioritize": c.prioritize.value,
            "clip_energy": self.clip_energy,
            "energy_temperature": c.energy_temperature,
            "ddpg": asdict(self.hyper),
            "planner": c.planner.value,
            "stored_goal": c.stored_goal.value,
            "noise_eps": c.noise_eps,
            "random_eps": c.random_eps,
            "group_size": self.group.size,
            # One policy, one arithmetic: a bf16 member beside an fp32 one would make neither run's figures.
            "precision": self.compute.precision,
            "device_type": self.compute.device_type,
        }

    def join_group(self) -> int:
        """Call once the worker has restored its own checkpoint (if any): the members check their settings
        agree, then the one furthest along (rank 0 on a fresh start) hands its training state and position
        to the others. Returns that member's rank."""
        g = self.group
        if g.size == 1:
            return 0
        check_settings_agree(g, self.group_settings())
        # Rank 0 names the group: every member then sends the same name with its episodes.
        name = self.config.group_id or (
            os.environ["TORCHELASTIC_RUN_ID"] if started_by_torchrun() else self.config.worker_id or default_worker_id()
        )
        self.group_id = g.broadcast_bytes(as_name(name).encode() if g.rank == 0 else None, src=0).decode()
        mine = (self.epoch, self.progress.cycle)
        source = pick_source(g, mine)
        data = None
        if g.rank == source:
            data = state_to_bytes({**self.agent.training_state(), "position": torch.tensor(mine, dtype=torch.int64)})
        state = state_from_bytes(g.broadcast_bytes(data, src=source))
        position = tuple(int(x) for x in state.pop("position"))
        if g.rank != source:
            self.agent.load_state(state)
            if position != mine:
                log.warning(
                    "this member's checkpoint is at epoch %d cycle %d, the group's at epoch %d cycle %d "
                    "(rank %d's): it takes rank %d's weights and position",
                    *mine,
                    *position,
                    source,
                    source,
                )
                self.epoch = position[0]
                self.progress = EpochProgress(cycle=position[1])
        log.info("group of %d formed: training state from rank %d, at epoch %d cycle %d", g.size, source, *position)
        return source

    def evaluate(self, n_episodes: int, use_planner: bool = True) -> dict:
        """Deterministic episodes on the test envs; success is the env's verdict at the last step."""
        successes, had_plan = [], []
        while len(successes) < n_episodes:
            envs = self.test_envs[: min(len(self.test_envs), n_episodes - len(successes))]
            batch = self.collect(explore=False, use_planner=use_planner, envs=envs)
            successes += batch.successes.tolist()
            had_plan += batch.had_plan.tolist()
        return {
            "success_rate": float(np.mean(successes)),
            "plan_share": float(np.mean(had_plan)),
            "episodes": len(successes),
        }

    # ---- checkpoints --------------------------------------------------------------------
    def meta(self) -> dict:
        return {
            "env": self.config.env,
            "epoch": self.epoch,
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "wall_time_s": self.wall_time,
            "published": self.published,
            "obs_dim": self.info.obs_dim,
            "goal_dim": self.info.goal_dim,
            "action_dim": self.info.action_dim,
            "max_u": self.info.max_u,  # what the actor's tanh is scaled by (hindsight_planner.load_policy)
            "config": asdict(self.config),
            "rng": self.rng.bit_generator.state,
            "buffer_rng": self.buffer.rng.bit_generator.state,
            "epoch_progress": asdict(self.progress),
            "group_size": self.group.size,
            "group_rank": self.group.rank,
            # Written between episodes: the next reset of every env is the one the run would have made.
            "env_states": {"train": [env_state(e) for e in self.envs], "test": [env_state(e) for e in self.test_envs]},
        }

    def save(self, directory: Path) -> None:
        checkpoint.save_checkpoint(
            directory,
            self.meta(),
            self.agent.policy_state(),
            {**self.agent.training_state(), "torch_rng": torch.get_rng_state()},
            self.buffer.state_dict() if self.config.save_replay else None,
        )

    def restore(self, directory: Path) -> None:
        """Resumes from the checkpoint in `directory`. Raises checkpoint.CorruptCheckpoint, naming the file, where
        one cannot be read or does not hold what it should (the worker may be half restored then: start anew
        from a fresh Worker), CheckpointMismatch where it is another env's and GroupMismatch another group's."""
        meta_file = directory / checkpoint.META_FILE
        meta = checkpoint.load_meta(directory)
        with checkpoint.reading(meta_file):
            env, group_size = meta["env"], meta.get("group_size", 1)
        if env != self.config.env:
            raise checkpoint.CheckpointMismatch(
                f"the checkpoint in {directory} is for {env}, not {self.config.env} "
                f"(another --run-dir, or the same --env)"
            )
        if group_size != self.group.size:
            raise GroupMismatch(
                f"the checkpoint in {directory} was written by a training group of {group_size}, "
                f"and this group has {self.group.size}: a group resumes with the size it had (or start "
                f"a new run directory)"
            )
        # The policy is read even where the training state (a superset) is what resumes: it is what `hp-worker
        # eval` plays, and a broken one is better found now than at the end of the run.
        policy, training = checkpoint.load_policy(directory), checkpoint.load_training(directory)
        with checkpoint.reading(directory / checkpoint.POLICY_FILE):
            self.agent.load_state(policy)
        if training is not None:
            with checkpoint.reading(directory / checkpoint.TRAINING_FILE):
                self.agent.load_state(training)
                if "torch_rng" in training:
                    torch.set_rng_state(training["torch_rng"])
        replay = checkpoint.load_replay(directory)
        if replay is not None:
            with checkpoint.reading(directory / checkpoint.REPLAY_FILE):
                self.buffer.load_state_dict(replay)
        with checkpoint.reading(meta_file):
            self._restore_position(meta, directory)

    def _restore_position(self, meta: dict, directory: Path) -> None:
        self.epoch, self.episodes, self.env_steps = int(meta["epoch"]), int(meta["episodes"]), int(meta["env_steps"])
        self.wall_time, self.published = float(meta["wall_time_s"]), int(meta.get("published", 0))
        self.rng.bit_generator.state = meta["rng"]
        self.buffer.rng.bit_generator.state = meta["buffer_rng"]
        # Checkpoints from before mid-epoch resumption have no progress: they resume at a fresh epoch.
        self.progress = EpochProgress(**meta.get("epoch_progress", {}))
        states = meta.get("env_states")
        if states is not None and len(states["train"]) == len(self.envs) and len(states["test"]) == len(self.test_envs):
            for env, state in zip([*self.envs, *self.test_envs], [*states["train"], *states["test"]]):
                restore_env_state(env, state)
        else:  # a checkpoint from before env states were kept, or of another --rollouts: deterministic, not the same run
            log.warning(
                "the checkpoint in %s has no env states for %d rollouts: the envs are reseeded, so the resumed "
                "run is not the one that was stopped",
                directory,
                len(self.envs),
            )
            for i, env in enumerate(self.envs):
                env.reset(seed=self.config.seed + 1000 * self.epoch + i)
