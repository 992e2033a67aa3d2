"""Local correlation as batched matrix products: the cost volume both flow networks use."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["band_correlation"]


def band_correlation(first: Tensor, second: Tensor, radius: int) -> Tensor:
    """(B,(2r+1)²,H,W): channel sum of ``first(y,x)·second(y+dy, x+dx)`` for |dy|, |dx| ≤ r (zero outside),
    dy outer and dx inner.

    Per dy one batched matrix product of each row of ``first`` with the shifted row of ``second`` (all
    x against all x'), of which the band x' − x ∈ {−r…r} is kept: a few wasted multiply-adds instead of
    (2r+1)² shifted copies of the feature map, about 3× faster on a CPU.
    """
    b, _, h, w = first.shape
    k = 2 * radius + 1
    rows1 = first.permute(0, 2, 3, 1)  # (B,H,W,C)
    rows2 = F.pad(second, (radius, radius, radius, radius)).permute(0, 2, 1, 3)  # (B,H+2r,C,W+2r)
    band = (torch.arange(w).view(w, 1) * (w + 2 * radius + 1) + torch.arange(k).view(1, k)).reshape(-1)
    out = []
    for dy in range(k):
        products = torch.matmul(rows1, rows2[:, dy : dy + h]).reshape(b, h, w * (w + 2 * radius))
        out.append(products.index_select(2, band).reshape(b, h, w, k))
    return torch.cat(out, 3).permute(0, 3, 1, 2)
