"""Use what `make run` trained, without the training system: no Zenoh, no service, no replay.

    from hindsight_planner import load_policy, load_planner, run_episode, export_policy

    policy = load_policy("runs/hp-FetchPush-v4-20261224-101500")       # a run, worker or checkpoint directory
    planner = load_planner("runs/hp-FetchPush-v4-20261224-101500", policy.env)
    episode = run_episode(policy, planner, seed=0, video="push.mp4")  # subgoals drawn, the pursued one large
    export_policy(policy, "exported")                                  # policy.pt2 (torch.export) + policy.onnx

This package sits above both sides of the system: agent_worker (the policy) and planner_service (the
planner) never import each other, and only this package (and `hp-eval`, its command) joins them.
docs/using-a-trained-policy.md explains each function.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:
    import gymnasium as gym

    from planner_service.planner import TaskPlanner

__all__ = [
    "CheckpointError",
    "EpisodeResult",
    "ExportedPolicy",
    "PlanResult",
    "Planner",
    "Policy",
    "export_policy",
    "load_planner",
    "load_policy",
    "make_env",
    "run_episode",
]


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, unreadable, or not of the shapes it should have. `path` is the
    file (or directory) at fault; the message says what is wrong with it."""

    def __init__(self, path: Path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = path


# ---------------------------------------------------------------------------------------------- the policy
class PolicyNet(nn.Module):
    """The test policy in one module: clip(obs), clip(goal) to +-clip_obs, normalise each with the training
    normaliser's mean and std, clip to +-clip_norm, then the actor (max_u * tanh(MLP)). What `Policy.act` runs
    and what `export_policy` exports: numbers in, action out, nothing else to carry."""

    def __init__(
        self,
        actor: nn.Module,
        obs_mean: np.ndarray,
        obs_std: np.ndarray,
        goal_mean: np.ndarray,
        goal_std: np.ndarray,
        clip_obs: float,
        clip_norm: float,
    ) -> None:
        super().__init__()
        self.actor = actor
        self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.as_tensor(obs_std, dtype=torch.float32))
        self.register_buffer("goal_mean", torch.as_tensor(goal_mean, dtype=torch.float32))
        self.register_buffer("goal_std", torch.as_tensor(goal_std, dtype=torch.float32))
        self.clip_obs = float(clip_obs)
        self.clip_norm = float(clip_norm)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        obs = (observation.clamp(-self.clip_obs, self.clip_obs) - self.obs_mean) / self.obs_std
        g = (goal.clamp(-self.clip_obs, self.clip_obs) - self.goal_mean) / self.goal_std
        x = torch.cat([obs.clamp(-self.clip_norm, self.clip_norm), g.clamp(-self.clip_norm, self.clip_norm)], dim=-1)
        return self.actor(x)


@dataclass(frozen=True)
class Policy:
    """A trained test policy (no exploration noise). `act` takes an env observation dict, or a batch of them
    stacked along the first axis, and returns float32 actions in [-max_action, max_action]."""

    env: str
    obs_dim: int
    goal_dim: int
    action_dim: int
    max_action: float
    source: Path  # the checkpoint directory it was read from
    net: PolicyNet
    trained_epochs: int
    trained_episodes: int
    ant_gear: float | None = None  # the env as it was trained on (ant mazes: the motors' gear, the end on a flip)
    end_on_flip: bool = False
    subgoal_threshold_factor: float = 2.0  # a subgoal counts as reached within this many x the env's thresholds

    def act(self, observation: Mapping[str, np.ndarray], goal: np.ndarray | None = None) -> np.ndarray:
        """The action for observation["observation"] pursuing `goal` (default: observation["desired_goal"]; a
        subgoal of a plan is passed here)."""
        obs = np.asarray(observation["observation"], np.float32)
        g = np.asarray(observation["desired_goal"] if goal is None else goal, np.float32)
        if obs.shape[-1:] != (self.obs_dim,) or g.shape[-1:] != (self.goal_dim,) or obs.shape[:-1] != g.shape[:-1]:
            raise ValueError(
                f"the policy in {self.source} ({self.env}) takes observations of size {self.obs_dim} "
                f"and goals of size {self.goal_dim}; got {obs.shape} and {g.shape}"
            )
        with torch.no_grad():
            return self.net(torch.from_numpy(obs), torch.from_numpy(g)).numpy()


def _worker_checkpoint_dir(path: Path, worker: int) -> Path:
    """The checkpoint directory meant by a checkpoint, worker run or hp-run run directory."""
    for candidate in (path, path / "checkpoint", path / f"worker-{worker}" / "checkpoint"):
        if (candidate / "meta.json").is_file() or (candidate / "meta.json.next").is_file():
            return candidate
    if not path.exists():
        raise CheckpointError(path, "no such file or directory")
    raise CheckpointError(
        path,
        f"no worker checkpoint here: expected meta.json and policy.pt in it, in "
        f"checkpoint/ (a worker's run directory) or in worker-{worker}/checkpoint/ (hp-run's)",
    )


def _read(path: Path, what: str, read):
    from agent_worker.checkpoint import CorruptCheckpoint

    try:
        try:
            return read()
        except CorruptCheckpoint as exc:  # the worker's own reader names the file; say what is wrong in our words
            raise exc.__cause__ if isinstance(exc.__cause__, Exception) else exc from None
    except FileNotFoundError:
        raise CheckpointError(path, f"missing ({what})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(path, f"not valid JSON ({what}): {exc}") from None
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, CorruptCheckpoint) as exc:
        raise CheckpointError(
            path,
            f"unreadable or corrupt ({what}); torch.load(weights_only=True) said: {str(exc).splitlines()[0][:300]}",
        ) from None


def _tensor(state: Mapping, key: str, path: Path) -> torch.Tensor:
    value = state.get(key) if isinstance(state, Mapping) else None
    if not isinstance(value, torch.Tensor):
        raise CheckpointError(path, f"has no tensor {key!r}: not a policy written by hp-worker")
    return value


def load_policy(run_or_checkpoint_dir: str | Path, worker: int = 0) -> Policy:
    """The test policy of a worker checkpoint: `run_or_checkpoint_dir` is hp-run's run directory (worker-<worker>'s
    checkpoint: in a training group every member holds the same policy), a worker's run directory or its
    checkpoint/ itself. Reads meta.json and policy.pt only (actor weights and normalisers; never the critic,
    optimisers or replay). Raises CheckpointError naming the file at fault."""
    from agent_worker import checkpoint as worker_ckpt
    from agent_worker.networks import Actor
    from hp_common.normalizer import RunningNormalizer

    directory = _worker_checkpoint_dir(Path(run_or_checkpoint_dir), worker)
    meta_path, policy_path = directory / worker_ckpt.META_FILE, directory / worker_ckpt.POLICY_FILE
    meta = _read(meta_path, "the checkpoint's meta data", lambda: worker_ckpt.load_meta(directory))
    state = _read(policy_path, "the policy's weights and normalisers", lambda: worker_ckpt.load_policy(directory))
    try:
        env, obs_dim, goal_dim, action_dim = (
            meta["env"],
            int(meta["obs_dim"]),
            int(meta["goal_dim"]),
            int(meta["action_dim"]),
        )
        ddpg = meta["config"]["ddpg"]
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(meta_path, f"lacks {exc}: not the meta data of an hp-worker checkpoint") from None
    actor_state = state.get("actor") if isinstance(state, Mapping) else None
    if not isinstance(actor_state, Mapping):
        raise CheckpointError(policy_path, "has no 'actor' weights: not a policy written by hp-worker")
    weights = [k for k in actor_state if k.endswith(".weight")]
    if not weights:
        raise CheckpointError(policy_path, "its actor has no layers")
    first, last = _tensor(actor_state, weights[0], policy_path), _tensor(actor_state, weights[-1], policy_path)
    if first.shape[1] != obs_dim + goal_dim or last.shape[0] != action_dim:
        raise CheckpointError(
            policy_path,
            f"its actor maps {first.shape[1]} inputs to {last.shape[0]} actions, but "
            f"{meta_path.name} says {env}: observation {obs_dim} + goal {goal_dim} -> "
            f"{action_dim} actions (weights of another env?)",
        )
    norms = {}
    for name, size in (("obs_norm", obs_dim), ("goal_norm", goal_dim)):
        ns = state.get(name)
        if not isinstance(ns, Mapping):
            raise CheckpointError(policy_path, f"has no {name!r}: not a policy written by hp-worker")
        norm = RunningNormalizer(size, float(ddpg.get("norm_eps", 0.01)), float(ddpg.get("clip_norm", 5.0)))
        for key in ("sum", "sumsq"):
            if tuple(_tensor(ns, key, policy_path).shape) != (size,):
                raise CheckpointError(
                    policy_path,
                    f"its {name} {key} has shape {tuple(ns[key].shape)}, {meta_path.name} says size {size} ({env})",
                )
        norm.load_state_dict({k: v.numpy() for k, v in ns.items()})
        norms[name] = norm
    max_u = meta.get("max_u")
    if max_u is None:  # checkpoints from before meta.json kept it: the env's own action bound
        from agent_worker.envs import env_info, make_env

        probe = make_env(env)
        max_u = env_info(probe).max_u
        probe.close()
    hidden, layers = int(first.shape[0]), len(weights) - 1
    actor = Actor(obs_dim + goal_dim, action_dim, float(max_u), hidden, layers)
    try:
        actor.load_state_dict(actor_state)
    except RuntimeError as exc:
        raise CheckpointError(
            policy_path, f"its actor does not fit {layers} x {hidden} layers: {str(exc)[:300]}"
        ) from None
    actor.eval()
    net = PolicyNet(
        actor,
        norms["obs_norm"].mean,
        norms["obs_norm"].std,
        norms["goal_norm"].mean,
        norms["goal_norm"].std,
        float(ddpg.get("clip_obs", 200.0)),
        float(ddpg.get("clip_norm", 5.0)),
    )
    net.eval()
    saved = meta["config"]
    return Policy(
        env,
        obs_dim,
        goal_dim,
        action_dim,
        float(max_u),
        directory,
        net,
        int(meta.get("epoch", 0)),
        int(meta.get("episodes", 0)),
        saved.get("ant_gear"),
        bool(saved.get("end_on_flip", False)),
        float(saved.get("subgoal_threshold_factor", 2.0)),
    )


# ---------------------------------------------------------------------------------------------- the planner
@dataclass(frozen=True)
class PlanResult:
    """One plan, in the shape the worker's rollouts take (agent_worker.rollout.PlanLike)."""

    subgoals: np.ndarray  # (k, goal_dim) float32
    model_version: int


class Planner:
    """A task's planner from its checkpoint, answering as the service answers for those weights: the same
    normaliser, network, decoding order and quaternion canonicalisation (it runs planner_service's own
    TaskPlanner.plan_many). Unlike the service it answers before its warm-up is over; `ready_by_default` says
    whether a service with the default warm-up (500 qualified episodes, 1,000 train steps) would."""

    def __init__(self, task: str, source: Path, task_planner: TaskPlanner) -> None:
        self.task = task
        self.source = source
        self._planner = task_planner
        self.goal_dim: int = task_planner.s.goal_dim
        self.k: int = task_planner.s.k
        self.train_steps: int = task_planner.train_steps
        self.qualified_episodes: int = task_planner.qualified

    @property
    def ready_by_default(self) -> bool:
        from planner_service.planner import PlannerHyperParams

        d = PlannerHyperParams()
        return self.qualified_episodes >= d.warmup_episodes and self.train_steps >= d.min_train_steps

    def plan(self, start: np.ndarray, goal: np.ndarray, k: int | None = None) -> np.ndarray:
        """Subgoals from achieved goal `start` to desired goal `goal`: (k, goal_dim) float32, in the order to
        pursue them; batched (B, goal_dim) inputs give (B, k, goal_dim)."""
        if k is not None and k != self.k:
            raise ValueError(f"the planner in {self.source} is trained for k={self.k}, not k={k}")
        s, g = np.asarray(start, np.float32), np.asarray(goal, np.float32)
        if s.shape != g.shape or s.shape[-1:] != (self.goal_dim,) or s.ndim > 2:
            raise ValueError(
                f"the planner in {self.source} ({self.task}) plans between goals of size {self.goal_dim}; "
                f"got start {s.shape} and goal {g.shape}"
            )
        out = self._planner.plan_many(s.reshape(-1, self.goal_dim), g.reshape(-1, self.goal_dim))
        subgoals = out[0]
        return subgoals if s.ndim == 2 else subgoals[0]

    def plan_many(self, starts: np.ndarray, goals: np.ndarray) -> list[PlanResult]:
        """The worker's SubgoalSource: what `hp-eval --planner-checkpoint` hands agent_worker's evaluate."""
        subgoals = self.plan(np.atleast_2d(starts), np.atleast_2d(goals))
        return [PlanResult(sg, self.train_steps) for sg in subgoals]


def _planner_file(path: Path, task: str | None) -> tuple[Path, str | None]:
    from planner_service import checkpoint as planner_ckpt

    name = planner_ckpt.FILE_NAME
    if path.is_file():
        return path, task
    roots = [path, path / "planner"]  # the planner's --checkpoint-dir, or hp-run's run directory
    if (path / name).is_file():
        return path / name, task or path.name
    if task is not None:
        for root in roots:
            if (root / task / name).is_file():
                return root / task / name, task
    found = {root: planner_ckpt.list_tasks(root) for root in roots}
    tasks = sorted({t for ts in found.values() for t in ts})
    if not path.exists():
        raise CheckpointError(path, "no such file or directory")
    if task is None and len(tasks) == 1:
        root = next(r for r, ts in found.items() if ts)
        return root / tasks[0] / name, tasks[0]
    if task is None and tasks:
        raise CheckpointError(path, f"holds planners of several tasks ({', '.join(tasks)}): name one")
    raise CheckpointError(
        path,
        f"no planner checkpoint{' of ' + task if task else ''} here (expected "
        f"<task>/{name} in it or in planner/ under it)" + (f"; it holds {', '.join(tasks)}" if tasks else ""),
    )


def load_planner(checkpoint_dir: str | Path, task: str | None = None, reverse_decoding: bool | None = None) -> Planner:
    """A task's planner from hp-planner's --checkpoint-dir (or hp-run's run directory, or <dir>/<task>/planner.pt
    itself). `task`: the env id (may be left out where the directory holds one task). `reverse_decoding`: for
    checkpoints from before it was saved in them (None: the checkpoint's, else the service's default). Raises
    CheckpointError naming the file at fault."""
    from planner_service import checkpoint as planner_ckpt
    from planner_service.planner import PlannerSettings, TaskPlanner

    path, task = _planner_file(Path(checkpoint_dir), task)
    saved = _read(path, "a planner checkpoint", lambda: planner_ckpt.load(path))
    state = saved.get("planner") if isinstance(saved, Mapping) else None
    if not isinstance(state, Mapping) or "model" not in state:
        raise CheckpointError(path, "has no 'planner' state: not a checkpoint written by hp-planner")
    saved_task = saved.get("task")
    if task is not None and saved_task is not None and saved_task != task:
        raise CheckpointError(path, f"is the planner of {saved_task}, not of {task}")
    try:
        goal_dim, k = int(state["settings_goal_dim"]), int(state["settings_k"])
        model = state["model"]
        hidden = int(model["encoder.weight_hh"].shape[1])  # LSTMCell: (4 * hidden, hidden)
        in_dim = int(model["encoder.weight_ih"].shape[1])
        buffer_episodes = int(state["labels"].shape[0])
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise CheckpointError(path, f"lacks {exc}: not a checkpoint written by hp-planner") from None
    if in_dim != goal_dim:
        raise CheckpointError(path, f"its network takes goals of size {in_dim}, its settings say {goal_dim}")
    rotation = state.get("settings_rotation_threshold")
    settings = PlannerSettings(
        goal_dim=goal_dim,
        k=k,
        hidden_size=hidden,
        buffer_episodes=max(1, buffer_episodes),
        reverse_decoding=bool(
            state.get("settings_reverse_decoding", False) if reverse_decoding is None else reverse_decoding
        ),
        clip=float(state.get("settings_clip", 5.0)),
        warmup_episodes=0,
        min_train_steps=0,
        distance_threshold=float(state.get("settings_distance_threshold", 0.05)),
        rotation_threshold=None if rotation is None else float(rotation),
    )
    planner = TaskPlanner(settings)
    try:
        planner.load_state_dict(state)
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise CheckpointError(
            path, f"does not load as a planner of {goal_dim}-D goals, k={k}: {str(exc)[:300]}"
        ) from None
    return Planner(task or str(saved_task), path, planner)


# ---------------------------------------------------------------------------------------------- episodes
def make_env(env: str | Policy, seed: int | None = None, **kwargs: Any) -> gym.Env:
    """An env as the workers make it (our mazes and restricted Fetch tasks registered, an ant maze's wrappers): by
    id, or a Policy's, as it was trained on (an ant maze's gear and end on a flip). `kwargs` go to gymnasium.make
    (render_mode="rgb_array", width=, height=, max_episode_steps=, ...)."""
    from agent_worker.envs import make_env as make_worker_env

    if isinstance(env, Policy):
        kwargs = {"ant_gear": env.ant_gear, "end_on_flip": env.end_on_flip, **kwargs}
        env = env.env
    return make_worker_env(env, seed=seed, **kwargs)


@dataclass(frozen=True)
class EpisodeResult:
    success: bool
    desired_goal: np.ndarray
    subgoals: np.ndarray  # (k, goal_dim) the plan followed; (0, goal_dim) without a planner
    subgoals_reached: int
    steps: int
    video: Path | None


def run_episode(
    policy: Policy,
    planner: Planner | None = None,
    seed: int | None = None,
    video: str | Path | None = None,
    video_size: tuple[int, int] = (480, 480),
    subgoal_threshold_factor: float | None = None,
) -> EpisodeResult:
    """One deterministic episode of the policy's env as it was trained on, with the planner's subgoals (Algorithm
    1: pursue each until it is within `subgoal_threshold_factor` x the env's thresholds, default the one the policy
    trained with, then the next, then the goal), and with `video` an MP4 of it: the goal and subgoals drawn, the
    pursued one large."""
    from agent_worker.envs import env_info
    from agent_worker.video import play_episode, write_video

    if planner is not None and planner.goal_dim != policy.goal_dim:
        raise ValueError(
            f"the planner in {planner.source} plans {planner.goal_dim}-D goals ({planner.task}), the "
            f"policy in {policy.source} pursues {policy.goal_dim}-D ones ({policy.env})"
        )
    kwargs = {} if video is None else {"render_mode": "rgb_array", "width": video_size[0], "height": video_size[1]}
    env = make_env(policy, seed=seed, **kwargs)
    factor = policy.subgoal_threshold_factor if subgoal_threshold_factor is None else subgoal_threshold_factor
    try:
        info = env_info(env)

        def act(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
            return policy.act({"observation": obs, "desired_goal": goal})

        played = play_episode(
            env,
            act,
            planner.plan if planner is not None else None,
            info.geometry,
            factor,
            seed=seed,
            render=video is not None,
        )
    finally:
        env.close()
    path = write_video(played.frames, Path(video)) if video is not None else None
    return EpisodeResult(bool(played.success), played.desired_goal, played.subgoals, played.reached, played.steps, path)


# ---------------------------------------------------------------------------------------------- export
@dataclass(frozen=True)
class ExportedPolicy:
    torch_export: Path  # torch.export program: torch.export.load(path).module()(observation, goal)
    onnx: Path | None  # inputs "observation" (B, obs_dim) and "goal" (B, goal_dim), output "action" (B, action_dim)


def export_policy(policy: Policy, directory: str | Path, onnx: bool = True) -> ExportedPolicy:
    """The policy with its normaliser folded in, as a torch.export program (policy.pt2) and as ONNX
    (policy.onnx, opset 18): float32 observation and goal batches in, actions out; any batch size."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    example = (torch.zeros(2, policy.obs_dim), torch.zeros(2, policy.goal_dim))
    batch = torch.export.Dim("batch", min=1)
    program = torch.export.export(policy.net, example, dynamic_shapes=({0: batch}, {0: batch}))
    pt2 = directory / "policy.pt2"
    torch.export.save(program, pt2)
    onnx_path = None
    if onnx:
        import logging

        onnx_path = directory / "policy.onnx"
        # The exporter logs every pass it runs at INFO (and torchvision's absence at WARNING): quiet while it runs.
        loggers = [logging.getLogger(name) for name in ("torch.onnx", "onnxscript", "onnx_ir")]
        levels = [lg.level for lg in loggers]
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        # Its progress bars would start tqdm's monitor thread, which lives to the end of the process: a process
        # with a second thread no longer forks (the planner's trainer process is forked from a single thread).
        from tqdm import tqdm

        monitor_interval, tqdm.monitor_interval = tqdm.monitor_interval, 0
        try:
            # From the program above: traced once, the same graph in both files.
            torch.onnx.export(
                program,
                example,
                onnx_path,
                input_names=["observation", "goal"],
                output_names=["action"],
                opset_version=18,
                dynamo=True,
                external_data=False,
                verbose=False,
            )
        finally:
            tqdm.monitor_interval = monitor_interval
            for lg, level in zip(loggers, levels):
                lg.setLevel(level)
    return ExportedPolicy(pt2, onnx_path)
