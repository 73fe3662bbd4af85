"""An independent PyTorch implementation of the official module, written from MODULE.md with
torch layers and the release's state-dict keys. Used by the converter tests and by
`bench/module.py` (as the PyTorch baseline); not a test file itself."""

from __future__ import annotations

import math

import torch
from torch import nn


class TorchMemoryModule(nn.Module):
    """The official module written from MODULE.md with torch layers (keys as the release)."""

    def __init__(self, dim=256, prior_dim=768, persistent=16, heads=8, dropout=0.5):
        super().__init__()
        self.dim = dim
        self.persistent_memory = nn.Parameter(torch.randn(1, persistent, dim))
        self.memory_projection = nn.Module()
        self.memory_projection.projection = nn.Sequential(
            nn.Conv1d(prior_dim, dim, kernel_size=1),
            nn.BatchNorm1d(dim),
            nn.ReLU(),
            nn.Conv1d(dim, dim, kernel_size=3, padding=1),
            nn.BatchNorm1d(dim),
            nn.ReLU(),
        )
        self.memory_attention = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.memory_gate = nn.Sequential(
            nn.Linear(2 * dim + 2, dim // 4), nn.GELU(), nn.Linear(dim // 4, dim)
        )
        nn.init.constant_(self.memory_gate[2].bias, -2.0)
        self.fusion_norm = nn.LayerNorm(dim)
        self.q_norm = nn.LayerNorm(dim)
        self.k_norm = nn.LayerNorm(dim)
        self.m_norm = nn.LayerNorm(dim)

    def sinusoid(self, xy):
        half = self.dim // 2
        freq = torch.exp(torch.arange(0, half, 2).float() * (-math.log(10000.0) / half))

        def encode(v):
            angles = v[..., None] * freq
            out = torch.zeros(*v.shape, half)
            out[..., 0::2] = torch.sin(angles)
            out[..., 1::2] = torch.cos(angles)
            return out

        return torch.cat([encode(xy[..., 0]), encode(xy[..., 1])], dim=-1)

    def forward(self, S, V, X, mask):
        batch = V.shape[0]
        phi = self.memory_projection.projection(V.transpose(1, 2)).transpose(1, 2)
        context = phi + self.sinusoid(X)
        memory = torch.cat([self.persistent_memory.expand(batch, -1, -1), context], dim=1)
        valid = (V.abs().sum(-1) != 0) & (X.norm(dim=-1) <= 100.0) & mask
        persistent_valid = torch.ones(batch, self.persistent_memory.shape[1], dtype=torch.bool)
        padding = ~torch.cat([persistent_valid, valid], dim=1)
        q = self.q_norm(S)
        keys = self.k_norm(memory)
        attended, weights = self.memory_attention(
            q, keys, keys, key_padding_mask=padding, need_weights=True
        )
        m = self.m_norm(attended)
        d = (q - m).norm(dim=-1, keepdim=True) / math.sqrt(self.dim)
        c = nn.functional.cosine_similarity(q, m, dim=-1, eps=1e-8).unsqueeze(-1)
        gate = torch.sigmoid(self.memory_gate(torch.cat([q, m, d, c], dim=-1)))
        return self.fusion_norm(S + gate * m), weights
