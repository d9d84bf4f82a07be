"""DDPG with target networks, on normalised (obs || goal) inputs.

The update reads top to bottom: TD target (clipped to the reachable return range),
critic step, actor step with the action L2 penalty. Target networks move once per cycle
through `update_targets()` (polyak averaging), as in the reference implementations.
The learner trains on `compute.device` in `compute.precision` (hp_common/accel.py): under bf16 the forward passes
run in autocast (bf16 matmuls) while weights, Adam's state, losses, TD targets and normalisers stay float32.
Acting runs the same actor on the same device, in float32 (one or two observations: bf16 buys nothing there).
`update_many` runs the updates of a cycle with the same results and half the all-reduces of a
training group.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agent_worker.group import LoneGroup
from agent_worker.networks import Actor, Critic
from hp_common.accel import Compute
from hp_common.normalizer import RunningNormalizer

FP32_CPU = Compute("cpu", "fp32", "default")


@dataclass
class DDPGHyperParams:
    """DDPG's settings; the defaults are those of Plappert et al. (2018). Part of WorkerConfig,
    where each field is a flag of its own (--gamma, --hidden, ...)."""

    gamma: float | None = None
    """Discount factor; default 1 - 1/T from the env's episode length T (the reference's rule: 0.98 for
    Fetch, 0.99 for Hand); the maze presets set 0.98 where it was measured."""
    polyak: float = 0.95
    """Target networks: target <- polyak * target + (1 - polyak) * online, once per cycle (or every
    `--target-every` updates)."""
    lr_actor: float = 1e-3
    """Actor learning rate (Adam)."""
    lr_critic: float = 1e-3
    """Critic learning rate (Adam)."""
    action_l2: float = 1.0
    """Weight of the (pi / max_u)^2 penalty in the actor loss."""
    clip_obs: float = 200.0
    """Observations and goals are clipped to +-clip_obs before normalising."""
    clip_norm: float = 5.0
    """Normalised inputs are clipped to +-clip_norm."""
    norm_eps: float = 0.01
    """Smallest standard deviation the normalisers divide by."""
    hidden: int = 256
    """Hidden units per layer of actor and critic."""
    layers: int = 3
    """Hidden layers of actor and critic."""


def td_target_range(reward_range: tuple[float, float], gamma: float) -> tuple[float, float]:
    """The values a discounted return of rewards in [lo, hi] can take, over any horizon: the TD target is
    clipped to them. -1/0 rewards (Fetch, Hand) give [-1/(1-gamma), 0]; 0/1 rewards (the mazes) give
    [0, 1/(1-gamma)], so clipping never erases the success signal, whatever the env's reward values."""
    lo, hi = reward_range
    return min(lo, 0.0) / (1.0 - gamma), max(hi, 0.0) / (1.0 - gamma)


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, polyak: float) -> None:
    """target <- polyak * target + (1 - polyak) * source, parameter by parameter."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.mul_(polyak).add_(s, alpha=1.0 - polyak)


class DDPGAgent:
    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        action_dim: int,
        max_u: float,
        hp: DDPGHyperParams,
        group: LoneGroup | None = None,
        reward_range: tuple[float, float] = (-1.0, 0.0),
        compute: Compute = FP32_CPU,
    ) -> None:
        if hp.gamma is None:
            raise ValueError("DDPGHyperParams.gamma is unset: resolve it from the env's episode length first")
        self.hp = hp
        self.compute = compute
        self.device = torch.device(compute.device)
        # A training group averages every gradient and sums every normaliser update over its
        # members; the LoneGroup (one worker) does neither.
        self.group = group if group is not None else LoneGroup()
        self.max_u = max_u
        self.action_dim = action_dim
        in_dim = obs_dim + goal_dim
        self.actor = Actor(in_dim, action_dim, max_u, hp.hidden, hp.layers)
        self.critic = Critic(in_dim, action_dim, max_u, hp.hidden, hp.layers)
        self.actor_target = Actor(in_dim, action_dim, max_u, hp.hidden, hp.layers)
        self.critic_target = Critic(in_dim, action_dim, max_u, hp.hidden, hp.layers)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        for net in (self.actor, self.critic, self.actor_target, self.critic_target):
            net.to(self.device)
        for p in (*self.actor_target.parameters(), *self.critic_target.parameters()):
            p.requires_grad_(False)
        # fused: one kernel per step instead of a loop over parameters (measured ~0.5 ms/update saved on CPU).
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=hp.lr_actor, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=hp.lr_critic, fused=True)
        self.obs_norm = RunningNormalizer(obs_dim, hp.norm_eps, hp.clip_norm)
        self.goal_norm = RunningNormalizer(goal_dim, hp.norm_eps, hp.clip_norm)
        self.target_lo, self.target_hi = td_target_range(reward_range, hp.gamma)

    # ---- acting -------------------------------------------------------------------------
    def preprocess(self, obs: np.ndarray, goals: np.ndarray) -> torch.Tensor:
        obs = np.clip(obs, -self.hp.clip_obs, self.hp.clip_obs)
        goals = np.clip(goals, -self.hp.clip_obs, self.hp.clip_obs)
        x = np.concatenate([self.obs_norm.normalize(obs), self.goal_norm.normalize(goals)], axis=-1)
        return torch.as_tensor(x, dtype=torch.float32).to(self.device, non_blocking=True)

    def _tensor(self, values: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(values, dtype=torch.float32).to(self.device, non_blocking=True)

    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray,
        goals: np.ndarray,
        rng: np.random.Generator,
        noise_eps: float = 0.0,
        random_eps: float = 0.0,
    ) -> np.ndarray:
        """Batched actions: Gaussian noise (noise_eps * max_u), then a uniformly random
        action with probability random_eps. noise_eps = random_eps = 0 is the test policy."""
        u = self.actor(self.preprocess(obs, goals)).cpu().numpy()
        if noise_eps > 0:
            u = np.clip(u + noise_eps * self.max_u * rng.standard_normal(u.shape), -self.max_u, self.max_u)
        if random_eps > 0:
            random_u = rng.uniform(-self.max_u, self.max_u, size=u.shape)
            pick = rng.random((u.shape[0], 1)) < random_eps
            u = np.where(pick, random_u, u)
        return u.astype(np.float32)

    # ---- learning -----------------------------------------------------------------------
    def update(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        """One update: critic step, then the actor step on the updated critic."""
        x, critic_loss, q = self._critic_backward(batch)
        self.group.average_gradients(self.critic.parameters())
        self.critic_opt.step()
        actor_loss = self._actor_backward(x)
        self.group.average_gradients(self.actor.parameters())
        self.actor_opt.step()
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(), "q_mean": q.mean().item()}

    def update_many(self, batches: Iterable[dict[str, np.ndarray]]) -> list[dict[str, float]]:
        """The same updates as `update` on each batch in turn, bit for bit, in about half the group
        all-reduces: one per update instead of two, plus one.

        Update i+1's critic loss reads the online critic and the target networks, never the online
        actor, so its gradients can be computed before update i's actor step is applied; both then
        travel in one all-reduce. A training group waits for every all-reduce (a round trip between
        its members and the slowest member's lag), so halving them is what pays. The target networks
        must stay fixed over `batches`: update them between calls."""
        results = []
        batches = iter(batches)
        batch = next(batches, None)
        if batch is None:
            return results
        x, critic_loss, q = self._critic_backward(batch)
        average = self.group.start_average(self.critic.parameters())
        batch = next(batches, None)  # the next batch is drawn while the all-reduce is in flight
        average.wait()
        self.critic_opt.step()
        while True:
            actor_loss = self._actor_backward(x)
            results.append(
                {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(), "q_mean": q.mean().item()}
            )
            if batch is None:
                self.group.average_gradients(self.actor.parameters())
                self.actor_opt.step()
                return results
            x, critic_loss, q = self._critic_backward(batch)  # on the critic the actor step above used
            average = self.group.start_average([*self.actor.parameters(), *self.critic.parameters()])
            batch = next(batches, None)
            average.wait()
            self.actor_opt.step()
            self.critic_opt.step()

    def _critic_backward(self, batch: dict[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The critic's TD loss on `batch`, its gradients left in the critic's .grad (not applied)."""
        x = self.preprocess(batch["obs"], batch["goals"])
        x_next = self.preprocess(batch["next_obs"], batch["goals"])
        actions = self._tensor(batch["actions"])
        rewards = self._tensor(batch["rewards"]).unsqueeze(-1)
        with torch.no_grad():
            with self.compute.autocast():
                q_next = self.critic_target(x_next, self.actor_target(x_next))
            q_next = q_next.float()  # fp32 already (the networks' heads are): the TD target is float32 arithmetic
            if "dones" in batch:  # a terminal step's value is its reward alone; time limits still bootstrap
                q_next = q_next * (1.0 - self._tensor(batch["dones"]).unsqueeze(-1))
            target = (rewards + self.hp.gamma * q_next).clamp(self.target_lo, self.target_hi)
        with self.compute.autocast():
            q = self.critic(x, actions)
        critic_loss = (q.float() - target).pow(2).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        return x, critic_loss, q

    def _actor_backward(self, x: torch.Tensor) -> torch.Tensor:
        """The actor's loss on the current critic, its gradients left in the actor's .grad."""
        # Critic weights are not trained by the actor loss; freezing them skips their gradients.
        self.critic.requires_grad_(False)
        with self.compute.autocast():
            pi = self.actor(x)
            q_pi = self.critic(x, pi)
        pi = pi.float()
        actor_loss = -q_pi.float().mean() + self.hp.action_l2 * (pi / self.max_u).pow(2).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.critic.requires_grad_(True)
        return actor_loss

    def update_targets(self) -> None:
        polyak_update(self.actor_target, self.actor, self.hp.polyak)
        polyak_update(self.critic_target, self.critic, self.hp.polyak)

    def update_normalizers(self, obs: np.ndarray, goals: np.ndarray) -> None:
        """Adds this batch's statistics, summed over the group (one all-reduce for both)."""
        obs_stats = self.obs_norm.batch_stats(np.clip(obs, -self.hp.clip_obs, self.hp.clip_obs))
        goal_stats = self.goal_norm.batch_stats(np.clip(goals, -self.hp.clip_obs, self.hp.clip_obs))
        total = self.group.sum(np.concatenate([obs_stats, goal_stats]))
        self.obs_norm.add_stats(total[: len(obs_stats)])
        self.goal_norm.add_stats(total[len(obs_stats) :])

    # ---- state --------------------------------------------------------------------------
    def policy_state(self) -> dict:
        """What acting needs: actor weights and both normalisers."""
        return {
            "actor": self.actor.state_dict(),
            "obs_norm": {k: torch.as_tensor(v) for k, v in self.obs_norm.state_dict().items()},
            "goal_norm": {k: torch.as_tensor(v) for k, v in self.goal_norm.state_dict().items()},
        }

    def training_state(self) -> dict:
        return {
            **self.policy_state(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
        }

    def load_state(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.obs_norm.load_state_dict({k: v.numpy() for k, v in state["obs_norm"].items()})
        self.goal_norm.load_state_dict({k: v.numpy() for k, v in state["goal_norm"].items()})
        for name in ("critic", "actor_target", "critic_target", "actor_opt", "critic_opt"):
            if name in state:
                getattr(self, name).load_state_dict(state[name])
