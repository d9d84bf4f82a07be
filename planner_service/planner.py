"""One task's planner: buffer, normaliser, model, optimiser, train_step(), plan(). No Zenoh.

Thread-safety: ``ingest`` (the ingest thread), ``train_step`` (the training thread) and ``plan`` (Zenoh query
callbacks) may run concurrently. Buffer and normaliser are guarded by ``self.lock``; gradient steps run outside
it on a sampled copy. Inference uses a frozen numpy snapshot of the weights and of the normaliser, swapped in
atomically every ``publish_every`` train steps; ``model_version`` is the train step count of that snapshot.

Training in another process (trainer.py): the service's planner keeps the buffer, the counters and the budget,
and hands every new label row to an outbox (``attach_outbox``); the trainer's copy takes the rows
(``add_rows``), trains, and sends weights back, which the service installs as its snapshot
(``install_snapshot``) and reports progress with (``note_trained``).
"""

from __future__ import annotations

import dataclasses
import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from hp_common.accel import Compute
from hp_common.goal_geometry import GoalGeometry, canonical, moved
from hp_common.normalizer import RunningNormalizer
from planner_service import waypoints as wp
from planner_service.known_tasks import TaskGoals
from planner_service.model import NumpyPlanner, Seq2SeqPlanner
from protocol.codec import MAX_GOAL_DIM


class Strategy(str, enum.Enum):
    """How hindsight waypoints are picked from a trajectory (Sec. 3.1)."""

    time = "time"
    route = "route"


@dataclass
class PlannerHyperParams:
    """What a task's planner learns and how; the field docstrings are hp-planner's --help."""

    k: int | None = None
    """Number of subgoals the planner learns and returns. None: the paper's for the task's goals, 2 for position +
    quaternion goals (the Hand tasks) and 4 for the rest (Fetch, the mazes)."""
    strategy: Strategy = Strategy.time
    """Hindsight waypoint strategy: time (equal time intervals) or route (equal path-length intervals)."""
    warmup_episodes: int = 500
    """Qualified episodes a task's planner needs before it answers with subgoals (the reference's 500; the
    presets' 20-50)."""
    min_train_steps: int = 1000
    """Train steps a task's planner needs (besides the warm-up episodes) before it answers (docs/results.md,
    section 6)."""
    updates_per_episode: int = 20
    """Planner updates per ingested qualified episode (the reference: 40 updates per 2 episodes)."""
    max_backlog: int = 20_000
    """Cap on pending planner updates: if ingestion outpaces training, training lags by at most this many."""
    batch_size: int = 128
    """Planner minibatch size."""
    lr: float = 1e-3
    """Adam learning rate."""
    hidden_size: int = 64
    """LSTM hidden size of encoder and decoder."""
    buffer_episodes: int = 10_000
    """Planner buffer size per task (a ring of episodes)."""
    reverse_decoding: bool = False
    """Decode subgoals nearest-to-destination first (the authors' code), then flip them."""
    rho_weighting: bool = False
    """Weight each episode's likelihood by rho = |end - start| / completion time (Eq. 6; the completion time is the
    first step within delta of the episode's end), normalised to batch mean 1."""
    qualify_factor: float = 2.0
    """An episode qualifies when its achieved goal moves more than qualify_factor x distance_threshold."""
    distance_threshold: float = 0.05
    """The environment's success distance threshold delta (0.05 for Fetch), for tasks whose workers do not
    declare their own (episode info `distance_threshold`; ours do: 0.45 for the mazes)."""
    rotation_threshold: float | None = None
    """Orientation success angle (rad) of 7-D position + quaternion goals, for tasks whose workers declare none
    (ours do: the Hand's 0.1). None: such goals qualify by their position alone."""
    clip: float = 5.0
    """Normalised goals are clipped to +-clip."""
    publish_every: int = 10
    """Train steps between refreshes of the inference copy of the weights (model_version = its train steps)."""
    seed: int = 0
    """Random seed (torch and numpy)."""


@dataclass(kw_only=True)
class PlannerSettings(PlannerHyperParams):
    """One task's planner: the service-wide hyperparameters plus the task's goal size (inferred from its first
    episode)."""

    goal_dim: int
    precision: str = "fp32"
    """The trainer's arithmetic, resolved by the service (hp_common/accel.py): fp32 or bf16 (autocast)."""
    device: str = "cpu"
    """The trainer's torch device, resolved by the service: cpu, cuda or cuda:<i>."""

    def __post_init__(self) -> None:
        if self.k is None:  # the paper's: 2 on the Hand tasks (position + quaternion goals), 4 on Fetch and the mazes
            self.k = 2 if self.has_quaternion else 4

    @classmethod
    def for_task(
        cls,
        params: PlannerHyperParams,
        goal_dim: int,
        distance_threshold: float | None = None,
        rotation_threshold: float | None = None,
        overrides: dict[str, Any] | None = None,
        known: TaskGoals | None = None,
    ) -> PlannerSettings:
        """`distance_threshold`, `rotation_threshold`: the task's own, as its first episode declared them (None:
        the service-wide ones). `known`: the task's goals from the known-env table (known_tasks.py), which win
        over what an episode declared. `overrides`: the operator's settings for this task (`--task-settings`),
        which win over all of them."""
        s = cls(goal_dim=goal_dim, **dataclasses.asdict(params))
        if distance_threshold is not None:
            s.distance_threshold = float(distance_threshold)
        if rotation_threshold is not None:
            s.rotation_threshold = float(rotation_threshold)
        if known is not None:
            s.distance_threshold, s.rotation_threshold = known.distance_threshold, known.rotation_threshold
        for name, value in (overrides or {}).items():
            setattr(s, name, value)
        return s

    @property
    def has_quaternion(self) -> bool:
        return self.goal_dim == 7

    @property
    def geometry(self) -> GoalGeometry:
        """How the task's episodes qualify (moved by more than qualify_factor x the thresholds) and how its
        labels and plans write orientations: position + quaternion for 7-D goals with a rotation threshold; a
        7-D goal without one qualifies by its position (the first 3 numbers) alone."""
        if self.has_quaternion:
            return GoalGeometry(3, self.distance_threshold, self.rotation_threshold)
        return GoalGeometry(self.goal_dim, self.distance_threshold)


# What `--task-settings` may set for one task, and how each value is read.
TASK_SETTINGS = {
    "goal_dim": int,
    "k": int,
    "strategy": Strategy,
    "warmup_episodes": int,
    "min_train_steps": int,
    "updates_per_episode": int,
    "qualify_factor": float,
    "distance_threshold": float,
    "rotation_threshold": float,
}


def parse_task_settings(specs: list[str]) -> dict[str, dict[str, Any]]:
    """`["HandManipulateBlockRotateZ-v1:k=2,warmup_episodes=100", ...]` -> {task: {field: value}}. Raises
    ValueError naming the bad part (an unknown field, a value of the wrong type, a task given twice)."""
    out: dict[str, dict[str, Any]] = {}
    for spec in specs:
        task, sep, body = spec.partition(":")
        if not sep or not task or not body:
            raise ValueError(f"--task-settings {spec!r}: expected TASK:field=value[,field=value...]")
        if task in out:
            raise ValueError(f"--task-settings: task {task!r} given twice")
        fields: dict[str, Any] = {}
        for item in body.split(","):
            name, eq, raw = item.partition("=")
            name = name.strip().replace("-", "_")
            if not eq or name not in TASK_SETTINGS:
                raise ValueError(
                    f"--task-settings {spec!r}: {item!r} is not field=value with a field among "
                    f"{', '.join(TASK_SETTINGS)}"
                )
            try:
                fields[name] = TASK_SETTINGS[name](raw.strip())
            except ValueError as exc:
                raise ValueError(f"--task-settings {spec!r}: {name}={raw!r}: {exc}") from None
        if fields.get("k", 1) < 1:
            raise ValueError(f"--task-settings {spec!r}: k must be >= 1")
        if not 1 <= fields.get("goal_dim", 1) <= MAX_GOAL_DIM:
            raise ValueError(f"--task-settings {spec!r}: goal_dim must be in 1..{MAX_GOAL_DIM}")
        out[task] = fields
    return out


class _Snapshot:
    __slots__ = ("net", "mean", "std", "version", "made")

    def __init__(self, net, mean, std, version):
        self.net, self.mean, self.std, self.version = net, mean, std, version
        self.made = time.monotonic()


class TaskPlanner:
    def __init__(self, s: PlannerSettings):
        self.s = s
        d, n = s.goal_dim, s.buffer_episodes
        torch.manual_seed(s.seed)
        self.rng = np.random.default_rng(s.seed)
        self.compute = Compute(s.device, s.precision, "the service's --device and --precision")
        # The model sits on the CPU until its first train step moves it to the trainer's device: the service's
        # mirror of a task trained in the trainer process never touches the GPU (nor initialises CUDA before the
        # trainer process is forked).
        self.device = torch.device("cpu")
        self.model = Seq2SeqPlanner(d, s.hidden_size)
        # fused: one kernel for all parameters; a train step 13.6 -> 10.7 ms on one idle core here (same math, other
        # rounding). A checkpoint of an unfused optimiser stays unfused (its saved settings win on load).
        self.optim = torch.optim.Adam(self.model.parameters(), lr=s.lr, fused=True)
        self.norm = RunningNormalizer(d, eps=1e-2, clip_range=s.clip)
        self.labels = np.zeros((n, s.k + 2, d), np.float32)
        self.rhos = np.zeros(n, np.float32)
        self.filled = 0
        self.ptr = 0
        self.lock = threading.Lock()
        self.train_steps = 0
        self.last_loss = float("nan")
        self.budget = 0
        # updates_dropped: updates the qualified episodes asked for (updates_per_episode each) that the
        # max_backlog cap threw away because training had not kept up.
        self.counters = {"received": 0, "qualified": 0, "unqualified": 0, "updates_dropped": 0}
        self._snap: _Snapshot | None = None
        # (row, rho, updates added) of each qualified episode since the trainer process took the last ones;
        # None while training runs in this process.
        self.outbox: list[tuple[np.ndarray, float, int]] | None = None
        # The trainer process's full state for checkpoints (model and optimiser live there); None: here.
        self.remote_state: Callable[[], dict | None] | None = None
        self.trainer: dict[str, Any] = {"where": "thread"}  # where this task trains (status), set by trainer.py

    # ------------------------------------------------------------ data
    def ingest(self, achieved_goals: np.ndarray) -> bool:
        """Add one episode; returns whether it qualified (and so entered the buffer)."""
        s = self.s
        ag = np.asarray(achieved_goals, np.float32)
        if ag.ndim != 2 or ag.shape[1] != s.goal_dim or ag.shape[0] < 2:
            raise ValueError(f"achieved_goals must be (T+1>=2, {s.goal_dim}), got {ag.shape}")
        q = moved(ag, s.geometry, s.qualify_factor)
        with self.lock:
            self.counters["received"] += 1
            if not q:
                self.counters["unqualified"] += 1
                return False
            row = canonical(wp.label_row(ag, s.k, s.strategy), s.geometry)  # quaternions (if any): unit, w >= 0
            rho = wp.rho(ag, s.geometry)
            self._store_row(row, rho)
            self.counters["qualified"] += 1
            kept = min(self.budget + s.updates_per_episode, s.max_backlog)
            self.counters["updates_dropped"] += self.budget + s.updates_per_episode - kept
            added, self.budget = kept - self.budget, kept
            if self.outbox is not None:
                self.outbox.append((row, rho, added))
        return True

    def _store_row(self, row: np.ndarray, rho: float) -> None:
        s = self.s
        self.labels[self.ptr] = row
        self.rhos[self.ptr] = rho
        self.ptr = (self.ptr + 1) % s.buffer_episodes
        self.filled = min(self.filled + 1, s.buffer_episodes)
        self.norm.update(row)

    def add_rows(self, rows: np.ndarray, rhos: np.ndarray, updates: int) -> None:
        """The trainer process's side of ``ingest``: label rows the service has qualified, in its order (so both
        buffers and normalisers hold the same), and the updates they added to the budget (after its cap)."""
        with self.lock:
            for row, rho in zip(rows, rhos):
                self._store_row(row, float(rho))
            self.budget += int(updates)

    def attach_outbox(self) -> dict:
        """Start handing new rows to a trainer process: returns the state it starts from (this planner's
        buffer, weights and budget), taken atomically with the start of the outbox."""
        with self.lock:
            self.outbox = []
            return self._state_unlocked()

    def take_outbox(self) -> list[tuple[np.ndarray, float, int]]:
        with self.lock:
            out, self.outbox = self.outbox or [], ([] if self.outbox is not None else None)
            return out

    @property
    def qualified(self) -> int:
        return self.counters["qualified"]

    def training_account(self) -> dict:
        """What training owes and has done: updates the qualified episodes asked for (owed), done (train
        steps), dropped by the --max-backlog cap, pending; the updates per qualified episode actually made;
        and the weights served: how many train steps and seconds they lag the trainer."""
        with self.lock:
            owed = self.counters["qualified"] * self.s.updates_per_episode
            dropped, pending, done = self.counters["updates_dropped"], self.budget, self.train_steps
        snap = self._snap
        return {
            "updates_owed": owed,
            "updates_done": done,
            "updates_dropped": dropped,
            "updates_pending": pending,
            "updates_per_episode": self.s.updates_per_episode,
            "updates_per_episode_made": done / self.qualified if self.qualified else None,
            "weights_behind_steps": done - (snap.version if snap is not None else 0),
            "weights_age_s": None if snap is None else round(time.monotonic() - snap.made, 3),
            "trainer": dict(self.trainer),
        }

    def take_budget(self, n: int) -> int:
        with self.lock:
            got = min(n, self.budget)
            self.budget -= got
            return got

    def available_budget(self, n: int) -> int:
        """Up to n pending updates, left pending until spend_budget() (so the status never
        shows 0 pending while updates are still running)."""
        with self.lock:
            return min(n, self.budget)

    def spend_budget(self, n: int = 1) -> None:
        with self.lock:
            self.budget = max(0, self.budget - n)

    # ------------------------------------------------------------ training
    def _batch(self):
        with self.lock:
            if self.filled == 0:
                return None
            idx = self.rng.integers(0, self.filled, size=self.s.batch_size)  # only filled rows
            rows = self.labels[idx].copy()
            rho = self.rhos[idx].copy()
            rows_n = self.norm.normalize(rows)
        return rows_n, rho

    def _to_training_device(self) -> None:
        device = torch.device(self.s.device)
        if device == self.device:
            return
        self.model.to(device)  # in place: the optimiser keeps its parameters
        for state in self.optim.state.values():  # a restored checkpoint's Adam moments are on the CPU
            for key, value in state.items():
                if torch.is_tensor(value):
                    state[key] = value.to(device)
        self.device = device

    def train_step(self) -> float | None:
        b = self._batch()
        if b is None:
            return None
        self._to_training_device()
        rows_n, rho = b
        s = self.s
        rows_t = torch.from_numpy(rows_n).to(self.device, non_blocking=True)
        start, dest, target = rows_t[:, 0], rows_t[:, 1], rows_t[:, 2:]
        if s.reverse_decoding:
            target = target.flip(1)
        weight = None
        if s.rho_weighting:
            r = torch.from_numpy(rho).double().to(self.device)
            weight = (r / r.mean().clamp_min(1e-8)).float()  # normalised to mean 1 over the batch
        with self.compute.autocast():  # bf16: the LSTMs' matmuls; the head, the loss and Adam stay float32
            mean = self.model(start, dest, s.k, teacher=target)
        loss = self.model.nll(mean.float(), target, weight)
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        self.train_steps += 1
        self.last_loss = float(loss.detach())
        if self.train_steps % s.publish_every == 0 or self._snap is None:
            self.publish()
        return self.last_loss

    def publish(self) -> None:
        """Swap in a fresh inference snapshot (numpy weights + normaliser)."""
        with self.lock:
            mean, std = self.norm.mean.copy(), self.norm.std.copy()
        self._snap = _Snapshot(NumpyPlanner(self.model), mean, std, self.train_steps)

    def weights(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """The model's weights and the normaliser they were trained with (what a trainer process sends)."""
        with self.lock:
            mean, std = self.norm.mean.copy(), self.norm.std.copy()
        return {k: v.detach().cpu().numpy().copy() for k, v in self.model.state_dict().items()}, mean, std

    def install_snapshot(self, params: dict[str, np.ndarray], mean: np.ndarray, std: np.ndarray, version: int) -> None:
        """Serve weights trained elsewhere (the trainer process) at train step ``version``; this planner's
        model mirrors them, so a restarted trainer starts from them."""
        with self.lock:  # a checkpoint may be reading the mirror
            self.model.load_state_dict({k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in params.items()})
        self._snap = _Snapshot(
            NumpyPlanner(self.model), np.asarray(mean, np.float32), np.asarray(std, np.float32), version
        )

    def note_trained(self, train_steps: int, spent: int, loss: float) -> None:
        """Progress the trainer process reports: its train step count, the updates it spent, its last loss."""
        with self.lock:
            self.train_steps = int(train_steps)
            self.budget = max(0, self.budget - int(spent))
            self.last_loss = float(loss)

    # ------------------------------------------------------------ inference
    @property
    def ready(self) -> bool:
        snap = self._snap
        return self.qualified >= self.s.warmup_episodes and snap is not None and snap.version >= self.s.min_train_steps

    @property
    def model_version(self) -> int:
        return self._snap.version if self._snap is not None else 0

    def plan(self, start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, int] | None:
        """(k, d) float32 subgoal means and the model version, or None while not ready."""
        out = self.plan_many(np.asarray(start)[None], np.asarray(goal)[None])
        return None if out is None else (out[0][0], out[1])

    def plan_many(self, starts: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, int] | None:
        """(B, k, d) float32 subgoal means for B (start, goal) pairs in one forward pass, and the model version;
        None while not ready. One pass of B rows costs little more than one of 1 (numpy calls, not flops)."""
        snap = self._snap
        if snap is None or not self.ready:
            return None
        clip = self.s.clip
        st = np.clip((np.asarray(starts, np.float32) - snap.mean) / snap.std, -clip, clip)
        gl = np.clip((np.asarray(goals, np.float32) - snap.mean) / snap.std, -clip, clip)
        out = snap.net(st, gl, self.s.k)
        if self.s.reverse_decoding:
            out = out[:, ::-1]
        out = out * snap.std + snap.mean
        out = canonical(out, self.s.geometry)  # quaternions (if any): unit, w >= 0, whatever the network's output
        return np.ascontiguousarray(out, dtype=np.float32), snap.version

    # ------------------------------------------------------------ state
    def fetch_remote_state(self) -> dict | None:
        """The trainer process's state of this task (its model and optimiser), or None (training runs here, or
        the trainer did not answer)."""
        return self.remote_state() if self.remote_state is not None else None

    def state_dict(self, remote: dict | None = None) -> dict:
        """Everything a checkpoint holds; `remote`: the trainer process's state (fetch_remote_state()), whose
        model and optimiser win over this side's (the last weights it sent, the optimiser state of the last
        restore)."""
        with self.lock:
            st = self._state_unlocked()
        if remote is not None:
            # The trainer may be a few steps past its last report: the checkpoint counts them as done.
            ahead = max(0, int(remote["train_steps"]) - st["train_steps"])
            st.update(
                model=remote["model"],
                optim=remote["optim"],
                train_steps=st["train_steps"] + ahead,
                budget=max(0, st["budget"] - ahead),
            )
        return st

    def _state_unlocked(self) -> dict:
        return {
            "settings_goal_dim": self.s.goal_dim,
            "settings_k": self.s.k,
            "settings_distance_threshold": float(self.s.distance_threshold),
            "settings_rotation_threshold": self.s.rotation_threshold,
            # What plan() needs besides the weights, so a checkpoint alone answers as the service did
            # (hindsight_planner.load_planner); restoring reads neither, the service's own flags win.
            "settings_reverse_decoding": bool(self.s.reverse_decoding),
            "settings_clip": float(self.s.clip),
            "model": {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()},
            "optim": self.optim.state_dict(),
            "norm": {k: torch.as_tensor(v) for k, v in self.norm.state_dict().items()},
            "labels": torch.from_numpy(self.labels[: self.s.buffer_episodes].copy()),
            "rhos": torch.from_numpy(self.rhos.copy()),
            "filled": int(self.filled),
            "ptr": int(self.ptr),
            "train_steps": int(self.train_steps),
            "last_loss": float(self.last_loss),
            "budget": int(self.budget),
            "counters": dict(self.counters),
        }

    def load_state_dict(self, st: dict) -> None:
        if int(st["settings_goal_dim"]) != self.s.goal_dim or int(st["settings_k"]) != self.s.k:
            raise ValueError(
                f"checkpoint is for goal_dim={st['settings_goal_dim']}, k={st['settings_k']}; "
                f"this planner has goal_dim={self.s.goal_dim}, k={self.s.k}"
            )
        with self.lock:
            self.model.load_state_dict(st["model"])
            self.optim.load_state_dict(st["optim"])
            self.norm.load_state_dict({k: np.asarray(v) for k, v in st["norm"].items()})
            labels = st["labels"].numpy()
            n = min(labels.shape[0], self.s.buffer_episodes)
            self.labels[:n] = labels[:n]
            self.rhos[:n] = st["rhos"].numpy()[:n]
            self.filled = min(int(st["filled"]), self.s.buffer_episodes)
            self.ptr = int(st["ptr"]) % self.s.buffer_episodes
            self.train_steps = int(st["train_steps"])
            self.last_loss = float(st["last_loss"])
            self.budget = int(st["budget"])
            self.counters.update({k: int(v) for k, v in st["counters"].items()})
        self.publish()
