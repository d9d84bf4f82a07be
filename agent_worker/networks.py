"""Actor and critic: MLP 3 x 256 with ReLU (Plappert et al. 2018).

Under bf16 autocast the hidden layers multiply in bfloat16 and the output layer (256 -> 1 for Q, 256 -> 4 for the
action: a negligible share of the work) in float32, so Q values, TD targets and actions are never rounded to
bf16's 8 significant bits (Q near -10 would be off by up to 0.04)."""

from __future__ import annotations

import torch
from torch import nn


def mlp(in_dim: int, out_dim: int, hidden: int, layers: int) -> nn.Sequential:
    dims = [in_dim] + [hidden] * layers
    blocks: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        blocks += [nn.Linear(a, b), nn.ReLU()]
    blocks.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*blocks)


def forward_fp32_head(net: nn.Sequential, inputs: torch.Tensor) -> torch.Tensor:
    """`net(inputs)` with its last layer outside any autocast, in float32."""
    h = inputs
    for layer in list(net)[:-1]:
        h = layer(h)
    with torch.autocast(h.device.type, enabled=False):
        return net[-1](h.float())


class Actor(nn.Module):
    """mu(s || g) = max_u * tanh(MLP)."""

    def __init__(self, input_dim: int, action_dim: int, max_u: float, hidden: int = 256, layers: int = 3) -> None:
        super().__init__()
        self.max_u = max_u
        self.net = mlp(input_dim, action_dim, hidden, layers)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return self.max_u * torch.tanh(forward_fp32_head(self.net, inputs))


class Critic(nn.Module):
    """Q(s || g, a); the action enters scaled to [-1, 1] as in the reference."""

    def __init__(self, input_dim: int, action_dim: int, max_u: float, hidden: int = 256, layers: int = 3) -> None:
        super().__init__()
        self.max_u = max_u
        self.net = mlp(input_dim + action_dim, 1, hidden, layers)

    def forward(self, inputs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return forward_fp32_head(self.net, torch.cat([inputs, actions / self.max_u], dim=-1))
