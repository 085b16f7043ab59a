"""Headless matplotlib rendering of one env: top view (XY) and side view (XZ)."""

from __future__ import annotations

import numpy as np


def render_frame(state, b: int, d_c: float, trail=None, title: str = "") -> np.ndarray:
    """RGB image (H, W, 3) uint8 of env ``b``: UAVs (with trails), obstacles with their d_C circle,
    goals. Works without a display (Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 6), dpi=80)
    canvas = FigureCanvasAgg(fig)
    top, side = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    alive = state.alive[b]
    pos = state.uav_pos[b] / 1000.0
    obs = state.obs_pos[b][state.obs_mask[b]] / 1000.0
    goals = state.uav_goal[b][alive] / 1000.0
    for ax, (i, j), label in ((top, (0, 1), "y [km]"), (side, (0, 2), "z [km]")):
        if trail is not None and len(trail):
            tr = np.asarray(trail)[:, :, :] / 1000.0
            for u in range(tr.shape[1]):
                if alive[u]:
                    ax.plot(tr[:, u, i], tr[:, u, j], lw=0.8, color=f"C{u % 10}")
        ax.scatter(pos[alive, i], pos[alive, j], s=25, c=[f"C{u % 10}" for u in np.flatnonzero(alive)],
                   zorder=3, label="UAVs")
        ax.scatter(goals[:, i], goals[:, j], marker="*", s=60, c="k", label="goals")
        for o in obs:
            ax.add_patch(_circle(fig, (o[i], o[j]), d_c / 1000.0))
        if len(obs):
            ax.scatter(obs[:, i], obs[:, j], marker="s", s=20, c="r", label="obstacles")
        ax.set_xlabel("x [km]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.set_aspect("equal", adjustable="datalim")
    top.legend(loc="upper right", fontsize=7)
    top.set_title(title or f"t = {state.t[b]}", fontsize=9)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _circle(fig, centre, radius):
    from matplotlib.patches import Circle

    return Circle(centre, radius, fill=False, ls="--", color="r", lw=0.8)
