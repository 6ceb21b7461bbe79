"""Small building blocks shared by every head: MLP, sine positional encodings of metric
coordinates, sigmoid focal loss and pre-norm attention blocks.

Shapes use B batch, L / S query / key lengths, D model width. Positional encodings take metres
and an extent ``((xmin, xmax), (ymin, ymax))`` so that heads never hard-code the ROI.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

Extent = tuple[tuple[float, float], tuple[float, float]]


ACTIVATIONS = {"relu": F.relu, "gelu": F.gelu}


class MLP(nn.Module):
    """``num_layers`` Linear layers with ``activation`` (ReLU or GELU) between them (none after
    the last).

    ``[..., in_dim] -> [..., out_dim]``.
    """

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, num_layers: int = 2, activation: str = "relu") -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"MLP.num_layers: expected >= 1, got {num_layers}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"MLP.activation: expected one of {tuple(ACTIVATIONS)}, got {activation!r}")
        dims = [in_dim] + [hidden_dim] * (num_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.act = ACTIVATIONS[activation]

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = self.act(x)
        return x


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """Logit of ``x`` clamped to ``[eps, 1 - eps]`` (used to refine points in logit space)."""
    x = x.clamp(eps, 1.0 - eps)
    return torch.log(x / (1.0 - x))


def sine_encoding(u: Tensor, dim: int, temperature: float = 10000.0) -> Tensor:
    """DETR-style sine/cosine encoding of coordinates already normalised to ``[0, 1]``.

    u: ``[..., k]``; returns ``[..., dim]`` where each of the k coordinates gets ``dim // k``
    channels (half sine, half cosine). ``dim`` must be divisible by ``2 k``.
    """
    k = u.shape[-1]
    if dim % (2 * k):
        raise ValueError(f"sine_encoding.dim: expected a multiple of {2 * k}, got {dim}")
    per = dim // k
    freq = temperature ** (torch.arange(per // 2, device=u.device, dtype=u.dtype) * 2.0 / per)
    ang = u.unsqueeze(-1) * (2.0 * math.pi) / freq  # [..., k, per/2]
    enc = torch.cat([ang.sin(), ang.cos()], dim=-1)  # [..., k, per]
    return enc.flatten(-2)


def normalise_xy(xy: Tensor, extent: Extent) -> Tensor:
    """Metres ``[..., 2]`` (x, y) -> ``[0, 1]`` coordinates of ``extent`` (0 = min edge)."""
    (x0, x1), (y0, y1) = extent
    lo = xy.new_tensor([x0, y0])
    size = xy.new_tensor([x1 - x0, y1 - y0])
    return (xy - lo) / size


def denormalise_xy(u: Tensor, extent: Extent) -> Tensor:
    """Inverse of :func:`normalise_xy`: ``[0, 1]`` coordinates ``[..., 2]`` -> metres."""
    (x0, x1), (y0, y1) = extent
    lo = u.new_tensor([x0, y0])
    size = u.new_tensor([x1 - x0, y1 - y0])
    return u * size + lo


def metric_encoding(xy: Tensor, extent: Extent, dim: int) -> Tensor:
    """Sine encoding ``[..., dim]`` of metric positions ``xy [..., 2]`` inside ``extent``."""
    return sine_encoding(normalise_xy(xy, extent), dim)


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0, weight: Optional[Tensor] = None) -> Tensor:
    """Element-wise sigmoid focal loss (RetinaNet), same shape as ``logits``; sum it yourself.

    targets: same shape, 0/1 floats. ``alpha < 0`` disables the class-balance factor. ``weight``
    (broadcastable) masks out padded entries.
    """
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = loss * (alpha * targets + (1 - alpha) * (1 - targets))
    if weight is not None:
        loss = loss * weight
    return loss


class Attention(nn.Module):
    """Pre-norm residual multi-head attention: ``x + MHA(LN(x) + pos_q, mem + pos_k, mem)``.

    Self-attention when ``memory`` is None (then keys are ``LN(x) + query_pos``). Memory is used as
    given (it is normally already normalised by its encoder). ``key_padding_mask [B, S]`` is True
    where a key must be ignored. Keep ``dropout = 0`` on CPU: any dropout sends PyTorch to a
    ~3x slower attention kernel.
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)

    def forward(
        self,
        x: Tensor,
        query_pos: Optional[Tensor] = None,
        memory: Optional[Tensor] = None,
        memory_pos: Optional[Tensor] = None,
        key_padding_mask: Optional[Tensor] = None,
    ) -> Tensor:
        h = self.norm(x)
        q = h if query_pos is None else h + query_pos
        if memory is None:
            k, v = q, h
        else:
            k = memory if memory_pos is None else memory + memory_pos
            v = memory
        out, _ = self.attn(q, k, v, key_padding_mask=key_padding_mask, need_weights=False)
        return x + out


class FeedForward(nn.Module):
    """Pre-norm residual feed-forward: ``x + W2 ReLU(W1 LN(x))``."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, dim))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.net(self.norm(x))


class DecoderLayer(nn.Module):
    """One transformer decoder layer: optional self-attention, cross-attention, feed-forward.

    ``x [B, L, D]`` queries, ``memory [B, S, D]``; positions are added to queries / keys only.
    ``cross_attn=False`` builds a layer without cross-attention (e.g. a sampling-mode head that
    gathers its features itself); it must then be called with ``memory=None``.
    """

    def __init__(self, dim: int, heads: int, ffn: int, dropout: float = 0.0, self_attn: bool = True, cross_attn: bool = True) -> None:
        super().__init__()
        self.self_attn = Attention(dim, heads, dropout) if self_attn else None
        self.cross_attn = Attention(dim, heads, dropout) if cross_attn else None
        self.ffn = FeedForward(dim, ffn, dropout)

    def forward(
        self,
        x: Tensor,
        memory: Optional[Tensor],
        query_pos: Optional[Tensor] = None,
        memory_pos: Optional[Tensor] = None,
        key_padding_mask: Optional[Tensor] = None,
    ) -> Tensor:
        if self.self_attn is not None:
            x = self.self_attn(x, query_pos)
        if (memory is None) != (self.cross_attn is None):
            raise ValueError("DecoderLayer: memory must be given exactly when the layer has cross-attention")
        if self.cross_attn is not None:
            x = self.cross_attn(x, query_pos, memory, memory_pos, key_padding_mask)
        return self.ffn(x)


__all__ = [
    "MLP",
    "Attention",
    "FeedForward",
    "DecoderLayer",
    "inverse_sigmoid",
    "sine_encoding",
    "metric_encoding",
    "normalise_xy",
    "denormalise_xy",
    "sigmoid_focal_loss",
    "Extent",
]
