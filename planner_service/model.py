"""The seq2seq LSTM planner (paper Fig. 2) and its Gaussian NLL loss (Eq. 5/6). No I/O."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


def lstm_step(cell: nn.LSTMCell, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None):
    """One step of `cell`. Under autocast (bf16) as two autocast matmuls and float32 gates, since torch's fused
    LSTM cell ignores CPU autocast and would run in float32; otherwise the fused cell itself."""
    if not torch.is_autocast_enabled(x.device.type):
        return cell(x, state)
    gates = F.linear(x, cell.weight_ih, cell.bias_ih)
    if state is not None:
        gates = gates + F.linear(state[0], cell.weight_hh, cell.bias_hh)
    i, f, g, o = gates.float().chunk(4, dim=-1)
    c = (
        torch.sigmoid(i) * torch.tanh(g)
        if state is None
        else torch.sigmoid(f) * state[1] + torch.sigmoid(i) * torch.tanh(g)
    )
    return torch.sigmoid(o) * torch.tanh(c), c


class Seq2SeqPlanner(nn.Module):
    """Encoder LSTM over the start goal; decoder LSTM from the encoder state, first input the final goal, then
    its previous output (teacher forcing: the previous ground-truth subgoal); linear head to goal size.
    Works in normalised goal space. ``log_std`` is one learned, input-independent log-std per goal dim."""

    def __init__(self, goal_dim: int, hidden_size: int = 64):
        super().__init__()
        self.goal_dim = goal_dim
        self.hidden_size = hidden_size
        self.encoder = nn.LSTMCell(goal_dim, hidden_size)
        self.decoder = nn.LSTMCell(goal_dim, hidden_size)
        self.head = nn.Linear(hidden_size, goal_dim)
        self.log_std = nn.Parameter(torch.zeros(goal_dim))

    def forward(self, start: torch.Tensor, goal: torch.Tensor, k: int, teacher: torch.Tensor | None = None):
        """start, goal: (B, d). teacher: (B, k, d) targets in decoding order, or None (autoregressive).
        Returns means (B, k, d) in decoding order."""
        h, c = lstm_step(self.encoder, start)
        x = goal
        outs = []
        for i in range(k):
            h, c = lstm_step(self.decoder, x, (h, c))
            with torch.autocast(h.device.type, enabled=False):  # under bf16 autocast the means stay float32
                y = self.head(h.float())
            outs.append(y)
            x = teacher[:, i] if teacher is not None else y
        return torch.stack(outs, dim=1)

    def nll(self, mean: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """Gaussian negative log-likelihood summed over subgoals and dims (Eq. 5), optionally weighted per
        sample (Eq. 6), averaged over the batch (constant terms dropped)."""
        log_std = self.log_std.clamp(-5.0, 2.0)
        z = (target - mean) * torch.exp(-log_std)
        per_sample = (0.5 * z.pow(2) + log_std).sum(dim=(1, 2))
        if weight is not None:
            per_sample = per_sample * weight
        return per_sample.mean()


class NumpyPlanner:
    """A frozen numpy copy of a Seq2SeqPlanner for fast, lock-free inference (one query = a few dozen numpy ops).

    Uses sigmoid(x) = 0.5 + 0.5 tanh(x / 2) so each LSTM step is one fused matmul over [x, h] and one tanh."""

    def __init__(self, model: Seq2SeqPlanner):
        sd = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in model.state_dict().items()}
        H = self.H = model.hidden_size
        scale = np.full(4 * H, 0.5)
        scale[2 * H : 3 * H] = 1.0  # gate order i, f, g, o; g uses tanh directly
        self.enc_w = (sd["encoder.weight_ih"].T * scale).astype(np.float32)  # h0 = 0: no hidden term
        self.enc_b = ((sd["encoder.bias_ih"] + sd["encoder.bias_hh"]) * scale).astype(np.float32)
        self.dec_w = (np.concatenate([sd["decoder.weight_ih"].T, sd["decoder.weight_hh"].T], 0) * scale).astype(
            np.float32
        )
        self.dec_b = ((sd["decoder.bias_ih"] + sd["decoder.bias_hh"]) * scale).astype(np.float32)
        self.wh = sd["head.weight"].T.astype(np.float32).copy()
        self.bh = sd["head.bias"].astype(np.float32)

    def _gates(self, t, c):
        H = self.H
        a = 0.5 + 0.5 * t  # i, f, (unused), o after the sigmoid identity
        g = t[..., 2 * H : 3 * H]
        c = a[..., :H] * g if c is None else a[..., H : 2 * H] * c + a[..., :H] * g
        return a[..., 3 * H :] * np.tanh(c), c

    def __call__(self, start: np.ndarray, goal: np.ndarray, k: int) -> np.ndarray:
        """start, goal: (B, d) normalised. Returns (B, k, d) means in decoding order."""
        start = np.asarray(start, np.float32)
        x = np.asarray(goal, np.float32)
        h, c = self._gates(np.tanh(start @ self.enc_w + self.enc_b), None)
        outs = []
        for _ in range(k):
            h, c = self._gates(np.tanh(np.concatenate([x, h], -1) @ self.dec_w + self.dec_b), c)
            x = h @ self.wh + self.bh
            outs.append(x)
        return np.stack(outs, axis=-2)
