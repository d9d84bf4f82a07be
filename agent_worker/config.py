"""The worker's one config dataclass. Field docstrings are the `hp-worker --help` text: what a flag does, in a line
or two; what was measured is in docs/results.md, and the presets (presets/*.toml) say which section."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from agent_worker.ddpg import DDPGHyperParams
from agent_worker.her_buffer import GoalStrategy, Prioritize
from hp_common.accel import Device, Precision
from protocol.zenoh_config import FabricSecurity


class PlannerMode(str, enum.Enum):
    OFF = "off"  # vanilla HER: act on the final goal g, publish nothing
    ON = "on"  # ask the planner service for subgoals, publish every finished episode


class StoredGoal(str, enum.Enum):
    FINAL = "final"  # transitions stored with the final goal g (the paper's Algorithm 1)
    SUBGOAL = "subgoal"  # stored with the goal being pursued (what the authors' code does)


@dataclass
class WorkerConfig:
    # --- task and run -------------------------------------------------------------------
    env: str = "FetchPush-v4"
    """Goal-conditioned env id: gymnasium-robotics' (Fetch*, HandManipulate*) or ours (RestrictedFetchPush*-v4,
    AntMaze{U,G}-v5, PointMaze{U,G}-v3); its preset (presets/*.toml) sets what no file or flag does."""
    end_on_flip: bool = False
    """Ant mazes only: end an episode, as a terminal state, once the ant lies on its back."""
    ant_gear: float | None = None
    """Ant mazes only: torque of each of the ant's 8 motors per unit of action (None: gymnasium's 150)."""
    seed: int = 0
    """Seed for networks, exploration, replay sampling and the envs (env i gets seed + i);
    -1 derives one from the worker id (for replicas started with identical flags)."""
    epochs: int = 50
    """Training epochs; each is `cycles` cycles followed by the test episodes."""
    cycles: int = 50
    """Cycles per epoch: one batch of rollouts, `updates` DDPG updates, the target updates."""
    rollouts: int = 2
    """Episodes per cycle, run as that many vectorised envs inside this worker."""
    updates: int = 40
    """DDPG updates (gradient steps) per cycle."""
    target_every: int | None = None
    """Polyak-update the target networks every this many DDPG updates; 0: once per cycle (the reference's).
    Default: 1 on the mazes, 0 elsewhere (docs/results.md, Mazes)."""
    batch_size: int = 256
    """Transitions per DDPG update."""
    test_episodes: int = 10
    """Deterministic test episodes at the end of every epoch."""
    run_dir: Path | None = None
    """Where metrics, checkpoints and logs go (default: runs/<env>-<planner>-s<seed>-<worker id>-<time>).
    If it holds a checkpoint, training resumes from it."""
    checkpoint_every: int = 1
    """Write a checkpoint every this many epochs (and always after the last one)."""
    save_replay: bool = True
    """Include the replay buffer in checkpoints, so a resumed run continues exactly."""
    progress: bool = True
    """Show a progress bar per epoch."""
    tensorboard: bool = True
    """Also write every epoch's metrics for TensorBoard to run_dir/tb as the epoch ends."""
    num_threads: int = 1
    """torch threads; 1 by default because workers and the planner share the cores."""
    precision: Precision = Precision.AUTO
    """Learner arithmetic: bf16 (autocast matmuls; weights, optimiser, losses, TD targets stay fp32) or fp32. auto:
    fp32 for now (docs/hardware.md); bf16 is refused on a CPU without AVX512-BF16 or AMX, which would emulate it."""
    device: Device = Device.AUTO
    """Where the learner (and the actor it acts with) runs: cpu or cuda; auto: cuda where torch sees a GPU."""
    flush_denormal: bool = True
    """Flush float32 denormals to zero, which keeps late updates fast (docs/results.md, Throughput);
    --no-flush-denormal keeps IEEE gradual underflow."""

    # --- training group: N workers, one policy (torch.distributed, gloo) -------------------
    group_size: int = 1
    """Workers that train this one policy together (gradients averaged at every update). 1: a lone worker."""
    group_rank: int = 0
    """This worker's rank in the group, 0 .. group_size - 1 (rank 0 hosts the rendezvous)."""
    group_rendezvous: str | None = None
    """tcp://<rank 0 host>:<port>, the same for every member; env:// takes rank and size from torchrun's
    RANK, WORLD_SIZE, MASTER_ADDR and MASTER_PORT (set when started by torchrun)."""
    group_id: str = ""
    """Name of the training group, sent with every episode so the planner's status lists the group and its
    members. Empty: torchrun's --rdzv-id under torchrun, else rank 0's worker id."""
    group_timeout_s: float = 300.0
    """A member silent this long counts as lost (a killed one is noticed at once); also how long the group
    waits for every member to arrive."""

    # --- DDPG + HER (defaults of Plappert et al. 2018) ---------------------------------------
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (stored as whole episodes)."""
    replay_k: int = 4
    """HER ratio: replay_k relabelled goals per real one (4 -> 80% relabelled)."""
    goal_strategy: GoalStrategy = GoalStrategy.FUTURE
    """HER relabelling strategy."""
    prioritize: Prioritize = Prioritize.NONE
    """Which episodes replay draws: none (uniformly, HER) or energy (by trajectory energy: HER+EBP, the paper's
    other baseline; agent_worker/energy.py)."""
    clip_energy: float | None = None
    """EBP: each step's energy increase is clipped to [0, clip_energy]; default 2.5 for the Hand tasks and 0.5
    for the others (the authors' values)."""
    energy_temperature: float = 1.0
    """EBP: episodes are drawn with probability proportional to energy^(1 / (temperature + 0.01))."""
    ddpg: Annotated[DDPGHyperParams, tyro.conf.OmitArgPrefixes] = field(default_factory=DDPGHyperParams)
    """DDPG: discount, target averaging, learning rates, network size."""
    noise_eps: float = 0.2
    """Exploration: Gaussian action noise, std noise_eps * max_u."""
    random_eps: float = 0.3
    """Exploration: probability of a uniformly random action."""

    # --- Hindsight Planner (the service is a separate process: hp-planner) -----------------
    planner: PlannerMode = PlannerMode.OFF
    """on: ask the planner service for subgoals and publish episodes to it; off: vanilla HER."""
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Zenoh endpoints of the router (the planner itself acts as one by default)."""
    prefix: str = "hp"
    """Zenoh key prefix shared with the planner."""
    security: Annotated[FabricSecurity, tyro.conf.OmitArgPrefixes] = field(default_factory=FabricSecurity)
    """Secure fabric: this worker's certificate (common name = its worker id, or its group's identity) and
    password (docs/security.md)."""
    worker_id: str | None = None
    """Name announced to the planner (default: <host>-<pid>)."""
    subgoals: int | None = None
    """Subgoals per plan, k (default: the planner's own k)."""
    plan_timeout_s: float = 0.05
    """Deadline of a subgoal query; past it the episode acts on g alone."""
    subgoal_threshold_factor: float = 2.0
    """A subgoal counts as reached within this many distance thresholds (paper: 2 x delta)."""
    stored_goal: StoredGoal = StoredGoal.FINAL
    """Goal the transitions are stored with before HER relabelling."""

    # --- where the settings come from (docs/presets.md) ------------------------------------
    config: Path | None = None
    """TOML file whose [worker] table overrides the env's preset (flags override both)."""
    print_config: bool = False
    """Print every resolved setting with its source (default, preset, config, flag) and exit."""
    override: bool = False
    """Resume a run dir whose recorded training-shaping settings differ from these."""
