"""Figures of single closed loops (matplotlib; report layer, never imported by the core)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

# Okabe-Ito: distinguishable with the common colour-vision deficiencies.
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
AXES = ("roll", "pitch", "yaw")


def trajectory_figure(traj, limits, *, title: str = ""):
    """Angles against references and inputs against their limits (a 2x3 grid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(traj.t)
    x = np.asarray(traj.x)
    ref = np.asarray(traj.reference)
    u = np.asarray(traj.u)
    u_max = np.asarray(limits.u_max)
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True, constrained_layout=True)
    for i, name in enumerate(AXES):
        ax = axes[0, i]
        ax.plot(t, np.rad2deg(x[:, 2 * i]), color=PALETTE[0], label="measured")
        ax.plot(t, np.rad2deg(ref[:, i]), color=PALETTE[1], ls="--", label="reference")
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(alpha=0.3)
        ax = axes[1, i]
        ax.step(t[:-1], u[:, i], where="post", color=PALETTE[2], label="applied torque")
        for s in (-1, 1):
            ax.axhline(s * u_max[i], color="0.3", ls=":", label="limit" if s > 0 else None)
        ax.set_ylabel(f"u{i + 1} [N m]")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    axes[1, 0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def save_figure_atomically(fig, path: str | os.PathLike) -> None:
    """Write to a temporary file beside ``path`` and rename: never a half-written figure."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        fig.savefig(tmp, format=fmt, dpi=120)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
