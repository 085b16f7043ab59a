"""Figures of the comparison report (matplotlib, headless Agg): metric bars with 95 % intervals,
learning curves, trajectory overlays and an animated encounter.

Positions are plotted in km (x forward, y left, z up, as the world frame).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

#: One colour per policy, in report order.
COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")


def colour(i: int) -> str:
    return COLOURS[i % len(COLOURS)]


def metric_bars(aggs: dict[str, dict], metrics: list[str], labels: dict[str, str], path: Path, title: str,
                rates: set[str] = frozenset()) -> Path:
    """One bar per policy and metric with its 95 % interval as the error bar.

    Args:
        aggs: {policy: {metric: {"value", "ci95", "n"}}} (an ``evaluate`` aggregate per policy).
        metrics: the metrics to plot, one panel each; ``rates`` are shown in percent.
        labels: axis label per metric.
    """
    names = list(aggs)
    cols = 4
    rows = math.ceil(len(metrics) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
    for ax, m in zip(axes.flat, metrics):
        scale = 100.0 if m in rates else 1.0
        for i, name in enumerate(names):
            s = aggs[name][m]
            if s["value"] is None:
                ax.text(i, 0, "n/a", ha="center", va="bottom", fontsize=8)
                continue
            v = s["value"] * scale
            err = None
            if s["ci95"] is not None:
                err = [[max(v - s["ci95"][0] * scale, 0.0)], [max(s["ci95"][1] * scale - v, 0.0)]]
            ax.bar(i, v, color=colour(i), yerr=err, capsize=4)
        ax.set_xticks(range(len(names)), names, rotation=30, fontsize=8)
        ax.set_title(labels[m] + (" [%]" if m in rates else ""), fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(metrics):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def read_progress(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of an SB3-style ``progress.csv`` (blank cells as NaN).

    Raises:
        ValueError: the file is missing, empty or has no numeric column.
    """
    try:
        with open(path, newline="") as f:
            records = list(csv.DictReader(f))
    except OSError as exc:
        raise ValueError(f"cannot read progress file {path}: {exc}") from exc
    if not records:
        raise ValueError(f"progress file {path} has no rows")
    out = {}
    for key in records[0]:
        vals = []
        for r in records:
            try:
                vals.append(float(r[key]) if r[key] not in ("", None) else math.nan)
            except ValueError:
                break
        else:
            out[key] = np.array(vals)
    if not out:
        raise ValueError(f"progress file {path} has no numeric column")
    return out


def learning_curves(runs: dict[str, Path], path: Path) -> Path:
    """Mean episode return, success rate and training loss against training progress, one line per run.

    The x axis is ``timesteps`` when the file has it, else ``iteration`` (DAgger rounds), else the row.

    Raises:
        ValueError: a progress file cannot be read, or none has a y column to plot.
    """
    data = {name: read_progress(p) for name, p in runs.items()}
    panels = [("ep_rew_mean", "mean episode return"), ("success_rate", "success rate"), ("loss", "training loss")]
    panels = [(k, t) for k, t in panels if any(k in d and np.isfinite(d[k]).any() for d in data.values())]
    if not panels:
        raise ValueError(f"none of {[str(p) for p in runs.values()]} has an ep_rew_mean, success_rate or loss column")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.2), squeeze=False)
    for ax, (key, title) in zip(axes[0], panels):
        for i, (name, d) in enumerate(data.items()):
            if key not in d:
                continue
            xkey = next((k for k in ("timesteps", "time/total_timesteps", "iteration") if k in d), None)
            x = d[xkey] if xkey else np.arange(len(d[key]))
            ok = np.isfinite(d[key]) & np.isfinite(x)
            ax.plot(x[ok], d[key][ok], color=colour(i), marker="." if ok.sum() < 30 else None, label=name)
            ax.set_xlabel(xkey or "row")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _km(a):
    return np.asarray(a) / 1000.0


def trajectory_overlay(trajs: dict[str, dict], goal: np.ndarray, d_c: float, path: Path, title: str) -> Path:
    """Top view (x-y) and side view (x-z) of every policy's flight of the same encounter.

    Args:
        trajs: {policy: trajectory} from ``runner.run_entries(..., record=True)``: t (T,),
            uav_pos (T, N, 3), obs_pos (T, K, 3) [m]; the first policy is drawn solid, the others dashed.
        goal: (3,) goal point [m]; d_c: separation distance drawn around the obstacles' closest approach.
    """
    fig, (top, side) = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, (j, lab) in ((top, (1, "y [km]")), (side, (2, "z [km]"))):
        longest = max(trajs.values(), key=lambda tr: len(tr["t"]))
        for k in range(longest["obs_pos"].shape[1]):
            o = longest["obs_pos"][:, k]
            ax.plot(_km(o[:, 0]), _km(o[:, j]), color="0.55", lw=1.0, label="obstacle" if k == 0 else None)
            ax.plot(_km(o[0, 0]), _km(o[0, j]), "s", color="0.55", ms=4)
        for i, (name, tr) in enumerate(trajs.items()):
            style = "-" if i == 0 else "--"
            for n in range(tr["uav_pos"].shape[1]):
                p = tr["uav_pos"][:, n]
                ax.plot(_km(p[:, 0]), _km(p[:, j]), style, color=colour(i), lw=1.2,
                        label=name if n == 0 else None)
            ax.plot(_km(tr["uav_pos"][0, :, 0]), _km(tr["uav_pos"][0, :, j]), "o", color=colour(i), ms=3)
            if tr["obs_pos"].shape[1]:  # the closest approach of this flight, with the d_C circle
                d = np.linalg.norm(tr["uav_pos"][:, :, None] - tr["obs_pos"][:, None], axis=-1)
                s, n, k = np.unravel_index(np.argmin(d), d.shape)
                c = tr["obs_pos"][s, k]
                ax.add_patch(Circle((_km(c[0]), _km(c[j])), d_c / 1000, fill=False, color=colour(i), ls=":"))
                ax.plot(_km(tr["uav_pos"][s, n, 0]), _km(tr["uav_pos"][s, n, j]), "x", color=colour(i), ms=6)
        ax.plot(_km(goal[0]), _km(goal[j]), "*", color="k", ms=10, label="goal")
        ax.set_xlabel("x [km]")
        ax.set_ylabel(lab)
        ax.set_aspect("equal", adjustable="box")
        ax.grid(alpha=0.3)
    top.set_title("top view (x-y); dotted: d_C at each flight's closest approach", fontsize=9)
    side.set_title("side view (x-z)", fontsize=9)
    top.legend(fontsize=8, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def encounter_gif(trajs: dict[str, dict], goal: np.ndarray, d_c: float, path: Path, title: str,
                  frames: int = 20, fps: int = 5) -> Path:
    """Animated top view of the encounter: every policy's formation, the obstacles and their d_C circles.

    ``frames`` evenly spaced times over the longest flight (a policy whose episode ended holds its
    last position); small figure and palette so the file stays well under 2 MB.
    """
    t_end = max(float(tr["t"][-1]) for tr in trajs.values())
    times = np.linspace(0.0, t_end, frames)
    longest = max(trajs.values(), key=lambda tr: len(tr["t"]))
    allpos = np.concatenate([tr["uav_pos"].reshape(-1, 3) for tr in trajs.values()]
                            + [longest["obs_pos"].reshape(-1, 3), goal[None]])
    lo, hi = _km(allpos.min(0)) - d_c / 1000, _km(allpos.max(0)) + d_c / 1000
    span = hi - lo
    fig, ax = plt.subplots(figsize=(5.0, float(np.clip(5.0 * span[1] / span[0], 2.5, 6.0)) + 0.6))  # data aspect

    def draw(f):
        ax.clear()
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.plot(_km(goal[0]), _km(goal[1]), "*", color="k", ms=9)
        s_long = min(np.searchsorted(longest["t"], times[f]), len(longest["t"]) - 1)
        for c in longest["obs_pos"][s_long]:
            ax.add_patch(Circle((_km(c[0]), _km(c[1])), d_c / 1000, fill=False, color="0.5", lw=0.8))
            ax.plot(_km(c[0]), _km(c[1]), "s", color="0.4", ms=3)
        for i, (name, tr) in enumerate(trajs.items()):
            s = min(np.searchsorted(tr["t"], times[f]), len(tr["t"]) - 1)
            p = tr["uav_pos"][: s + 1]
            for n in range(p.shape[1]):
                ax.plot(_km(p[:, n, 0]), _km(p[:, n, 1]), color=colour(i), lw=1.0, label=name if n == 0 else None)
            ax.plot(_km(p[-1, :, 0]), _km(p[-1, :, 1]), "o", color=colour(i), ms=3)
        ax.legend(fontsize=7, loc="upper left")
        ax.set_title(f"{title}  t = {times[f]:.0f} s", fontsize=8)
        ax.set_xlabel("x [km]", fontsize=8)
        ax.set_ylabel("y [km]", fontsize=8)
        ax.tick_params(labelsize=7)

    anim = FuncAnimation(fig, draw, frames=frames)
    anim.save(path, writer=PillowWriter(fps=fps), dpi=80)
    plt.close(fig)
    return path
