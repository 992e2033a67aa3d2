"""PNG plots of an estimate against ground truth: top view (x–z) and per-frame position error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["plot_trajectory"]

F64 = NDArray[np.float64]


def plot_trajectory(
    path: Path, est_n3: F64, gt_n3: F64 | None, title: str, subtitle: str = "", metric: bool = True
) -> Path:
    """Write a two-panel PNG; positions are (N,3) camera centres in the world frame (x right, z forward)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    panels = 2 if gt_n3 is not None else 1
    fig, axes = plt.subplots(1, panels, figsize=(6 * panels, 5.5), squeeze=False)
    ax = axes[0, 0]
    if gt_n3 is not None:
        ax.plot(gt_n3[:, 0], gt_n3[:, 2], "k-", lw=2, label="ground truth")
    ax.plot(est_n3[:, 0], est_n3[:, 2], "-", color="tab:red", lw=1.5, label="dfvo")
    ax.plot(est_n3[:1, 0], est_n3[:1, 2], "o", color="tab:green", label="start")
    unit = "m" if metric or gt_n3 is not None else "trajectory units, scale unknown"
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"z ({unit})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title("top view")
    if gt_n3 is not None:
        err = np.linalg.norm(est_n3 - gt_n3, axis=1)
        ax2 = axes[0, 1]
        ax2.plot(np.arange(len(err)), err, color="tab:blue")
        ax2.set_xlabel("frame")
        ax2.set_ylabel("position error (m)")
        ax2.grid(alpha=0.3)
        ax2.set_title("per-frame error")
    fig.suptitle(f"{title}\n{subtitle}" if subtitle else title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
