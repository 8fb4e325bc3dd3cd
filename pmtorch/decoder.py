"""Prediction heads (UPSTREAM_SPEC B.7). Shape letters: B batch, K modes, F future steps, D width."""

from __future__ import annotations

import torch.nn.functional as F
from torch import nn

__all__ = ["PredictionHead", "MultimodalDecoder", "DensePredictor"]


class PredictionHead(nn.Module):
    """fc1 -> ReLU -> fc2 -> ReLU -> fc3: (..., D) -> (..., out)."""

    def __init__(self, dim: int, out: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, 256)
        self.fc2 = nn.Linear(256, 128)
        self.fc3 = nn.Linear(128, out)

    def forward(self, x):
        return self.fc3(F.relu(self.fc2(F.relu(self.fc1(x)))))


class MultimodalDecoder(nn.Module):
    """Focal token (B, D) -> x_mode (B, K, D), y_hat (B, K, F, 2), pi logits (B, K)."""

    def __init__(self, dim: int, num_modes: int, future_steps: int):
        super().__init__()
        self.num_modes, self.future_steps = num_modes, future_steps
        self.multimodal_proj = nn.Linear(dim, num_modes * dim)
        self.loc = PredictionHead(dim, future_steps * 2)
        self.pi = PredictionHead(dim, 1)

    def forward(self, x):
        b, d = x.shape
        x_mode = self.multimodal_proj(x).view(b, self.num_modes, d)              # (B, K, D)
        y_hat = self.loc(x_mode).view(b, self.num_modes, self.future_steps, 2)  # (B, K, F, 2)
        pi = self.pi(x_mode).squeeze(-1)                                        # (B, K)
        return x_mode, y_hat, pi


class DensePredictor(nn.Module):
    """Other agents' tokens (B, N-1, D) -> (B, N-1, F, 2): fc1 -> ReLU -> fc2."""

    def __init__(self, dim: int, future_steps: int):
        super().__init__()
        self.future_steps = future_steps
        self.fc1 = nn.Linear(dim, 256)
        self.fc2 = nn.Linear(256, future_steps * 2)

    def forward(self, x):
        b, n, _ = x.shape
        return self.fc2(F.relu(self.fc1(x))).view(b, n, self.future_steps, 2)
