"""The optimisation loop both recipes share: AdamW, warm-up + cosine decay, clipping, a journal, checkpoints."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor, nn

__all__ = ["optimise"]


def optimise(net: nn.Module, losses: Callable[[int], tuple[Tensor, dict[str, Tensor]]], steps: int, lr: float,
             out_dir: Path, name: str, log_every: int, checkpoint_every: int,
             log: Callable[[str], None]) -> None:  # fmt: skip
    """``losses(step)`` → (total, named parts); writes ``<name>.pt`` and ``<name>_train.jsonl``."""
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 100) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps))
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with (out_dir / f"{name}_train.jsonl").open("w") as journal:
        for step in range(steps):
            net.train()
            total, parts = losses(step)
            opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            sched.step()
            if step % log_every == 0 or step == steps - 1:
                row = {"step": step, "s": round(time.perf_counter() - t0, 1), "lr": sched.get_last_lr()[0]}
                row |= {k: round(float(v.detach()), 5) for k, v in parts.items()}
                row["total"] = round(float(total.detach()), 5)
                journal.write(json.dumps(row) + "\n")
                journal.flush()
                log(json.dumps(row))
            if (step + 1) % checkpoint_every == 0 or step == steps - 1:
                torch.save(net.state_dict(), out_dir / f"{name}.pt")
