"""The worker's one config dataclass. Field docstrings are the `hp-worker --help` text."""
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
    env: str = "FetchReach-v4"
    """gymnasium-robotics goal-conditioned env id (FetchReach-v4, FetchPush-v4, FetchSlide-v4,
    FetchPickAndPlace-v4, Hand* ids) or one of ours: RestrictedFetchPush-v4, RestrictedFetchPushStraight-v4,
    AntMazeU-v5, AntMazeG-v5, PointMazeU-v3, PointMazeG-v3."""
    end_on_flip: bool = False
    """Ant mazes only: an episode ends, as a terminal state (no reward or value after it), once the ant lies on
    its back. Off by default: the env's own semantics run every episode to its time limit, where the ant ends
    91-100 % of episodes on its back (docs/results.md, section 7)."""
    ant_gear: float | None = None
    """Ant mazes only: the torque of each of the ant's 8 motors per unit of action (None: gymnasium's 150). A
    gentler ant flips less: random actions end 10 of 10 episodes with it on its back at 150, 1 of 10 at 60
    (docs/results.md, section 7)."""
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
    """Polyak-update the target networks after every this many DDPG updates; 0: once per cycle, after its
    last update (the reference's schedule). Default: 1 on the mazes, whose values must travel back over
    hundreds of steps (PointMaze U, HER, 3 seeds: 0.6-0.8 mean test success over episodes 100-300, against
    <= 0.03 once per cycle; docs/results.md section 7), 0 elsewhere."""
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
    """Also log to TensorBoard in run_dir/tb when the tensorboard package is installed."""
    num_threads: int = 1
    """torch threads; 1 by default because workers and the planner share the cores."""
    precision: Precision = Precision.AUTO
    """Learner arithmetic: bf16 (autocast matmuls; weights, optimiser, losses, TD targets stay fp32) or fp32. auto:
    fp32 for now (docs/hardware.md); bf16 is refused on a CPU without AVX512-BF16 or AMX, which would emulate it."""
    device: Device = Device.AUTO
    """Where the learner (and the actor it acts with) runs: cpu or cuda; auto: cuda where torch sees a GPU."""
    flush_denormal: bool = True
    """Flush float32 denormals to zero. Adam's moments of dead ReLU units decay into the denormal range
    (a third of them late in a FetchPush run) and every update then runs ~35 % slower on x86 CPUs;
    flushed, they are 0, which changes no update (they sit 30 orders of magnitude under Adam's eps).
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
    """A member that neither answers nor closes its connection for this long counts as lost (a killed one is
    noticed at once); also how long the group waits for every member to arrive."""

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
    """Secure fabric: this worker's certificate (common name `worker`) and password (PROTOCOL.md)."""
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
