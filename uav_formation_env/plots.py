"""Paper-style figures of one trajectory (Figs. 11-15, 21-25) and of the Fig. 6 envelope.

``traj`` is the dict returned by ``training.simulate.run_scenario`` (the trajectory.npz format).
matplotlib is imported inside the functions (Agg backend), so importing this module is cheap.
"""

from __future__ import annotations

import pathlib

import numpy as np

from .envelope import required_clearance, required_clearance_eq30

DPI = 110
KM = 1e-3
_OBS_STYLES = ("-", "--", ":", "-.")
_OBS_COLORS = ("0.25", "C5", "C4", "C8")


def _pyplot():
    """Headless pyplot (Agg backend)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path) -> pathlib.Path:
    """Save ``fig`` to ``path`` at DPI and close it."""
    path = pathlib.Path(path)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    fig.clf()
    _pyplot().close(fig)
    return path


def _uav_color(n):
    return f"C{n % 10}"


def _uav_lw(n):
    """Thinner lines for later UAVs, so UAVs flying in lockstep stay visible."""
    return max(2.4 - 0.6 * n, 0.8)


def _title(title, what):
    """Figure title: the caller's title (if any) above what the figure shows."""
    return f"{title}\n{what}" if title else what


def _legend_right(ax, **kw):
    """Legend outside the axes on the right, so it never covers data."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0, **kw)


def _trajectories(plt, traj, title):
    """Top (x-y) and side (x-z) views with the closest-approach snapshot per obstacle."""
    uav, obs, d_obs = traj["uav_pos"] * KM, traj["obs_pos"] * KM, traj["d_obs"]
    t, d_c, goal = traj["t"], float(traj["d_C"]) * KM, np.asarray(traj["goal"]) * KM
    n_uav, n_obs = uav.shape[1], obs.shape[1]
    fig, axes = plt.subplots(2, 1, figsize=(11, 10), layout="constrained",
                             gridspec_kw={"height_ratios": [2.2, 1]})
    for ax, (j, name) in zip(axes, ((1, "y"), (2, "z")), strict=True):
        for n in range(n_uav):
            ax.plot(uav[:, n, 0], uav[:, n, j], color=_uav_color(n), lw=_uav_lw(n) * 0.7,
                    label=f"UAV {n + 1}")
            ax.plot(uav[0, n, 0], uav[0, n, j], "o", color=_uav_color(n), ms=6)
        for k in range(n_obs):
            i = int(np.argmin(d_obs[:, :, k].min(axis=1)))  # closest approach to any UAV
            c, ls, (x0, y0) = _OBS_COLORS[k % 4], ("--", "-.", ":")[k % 3], obs[i, k, [0, j]]
            ax.plot(obs[:, k, 0], obs[:, k, j], ls=ls, color=c, lw=1.2, label=f"Obstacle {k + 1}")
            ax.plot(obs[0, k, 0], obs[0, k, j], "s", color=c, ms=6)
            ax.add_patch(plt.Circle((x0, y0), d_c, fill=False, color="red", lw=1.0, ls=ls))
            ax.plot(x0, y0, "x", color="red", ms=7)
            ax.scatter(uav[i, :, 0], uav[i, :, j], facecolors="none",
                       edgecolors=[_uav_color(n) for n in range(n_uav)], s=45, zorder=3)
            if j == 1:
                ax.annotate(f"Obstacle {k + 1}, t = {t[i]:.0f} s", (x0 + 0.72 * d_c,
                            y0 + 0.72 * d_c), fontsize=8, color="red", ha="left", va="bottom")
        ax.plot(goal[0], goal[j], "*", color="k", ms=11, label="goal")
        ax.plot([], [], "o", mfc="none", mec="k", label="UAVs at closest approach")
        ax.plot([], [], "r--", lw=1.0, label=f"d_C = {d_c:g} km at closest approach")
        ax.set(xlabel="x [km]", ylabel=f"{name} [km]")
        ax.grid(alpha=0.3)
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].set_title("top view (XY plane); o / s: start of UAV / obstacle")
    axes[1].set_title("side view (XZ plane)")
    _legend_right(axes[0])
    if title:
        fig.suptitle(title)
    return fig


def _distance_figure(plt, t, series, limit, limit_style, name):
    """Distances [km] vs time, one line per (label, values, style kwargs), with a limit line."""
    fig, ax = plt.subplots(figsize=(10, 5))
    for label, values, style in series:
        ax.plot(t, values, label=label, **style)
    ax.axhline(limit[1], label=limit[0], **limit_style)
    ax.set(xlabel="t [s]", ylabel="distance [km]", title=name)
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    _legend_right(ax)
    return fig


def _distances(plt, traj, title):
    """UAV-obstacle distances vs time with the d_C line."""
    d = traj["d_obs"] * KM
    series = [(f"UAV {n + 1} - Obstacle {k + 1}", d[:, n, k], {"color": _uav_color(n), "ls": _OBS_STYLES[k % 4]})
              for n in range(d.shape[1]) for k in range(d.shape[2])]
    return _distance_figure(plt, traj["t"], series, (f"d_C = {traj['d_C'] * KM:g} km", float(traj["d_C"]) * KM),
                            {"color": "red", "lw": 1.2}, _title(title, "UAV-obstacle distances"))


def _rates(plt, traj, title):
    """Yaw and flight-path rates [deg/s] vs time with the +-r_lim / +-q_lim lines."""
    t = traj["t"]
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True, layout="constrained")
    for ax, key, lim, name in ((axes[0], "psi_rate", "r_lim", "yaw rate"),
                               (axes[1], "gamma_rate", "q_lim", "flight-path (pitch) rate")):
        rate = np.degrees(traj[key])
        for n in range(rate.shape[1]):
            ax.plot(t, rate[:, n], color=_uav_color(n), lw=_uav_lw(n), label=f"UAV {n + 1}")
        lim_deg = np.degrees(float(traj[lim]))
        ax.axhline(lim_deg, color="k", ls="--", lw=0.9, label=f"±{lim} = {lim_deg:g} deg/s")
        ax.axhline(-lim_deg, color="k", ls="--", lw=0.9)
        top = max(1.25 * lim_deg, 1.05 * np.abs(rate).max())
        ax.set(ylabel=f"{name} [deg/s]", ylim=(-top, top))
        ax.grid(alpha=0.3)
        _legend_right(ax)
    axes[1].set_xlabel("t [s]")
    axes[0].set_title(_title(title, "angular rates"))
    return fig


def _inter_uav(plt, traj, title):
    """Distances between every UAV pair vs time with the d_FS line."""
    d = traj["d_uav"] * KM
    series = [(f"UAV {i + 1} - UAV {j + 1}", d[:, i, j], {})
              for i, j in zip(*np.triu_indices(d.shape[1], 1), strict=True)]
    return _distance_figure(plt, traj["t"], series, (f"d_FS = {traj['d_FS'] * KM:g} km", float(traj["d_FS"]) * KM),
                            {"color": "k", "ls": "--", "lw": 1.0}, _title(title, "inter-UAV distances"))


def _margin(plt, traj, title):
    """S in the XY and XZ planes vs time per (UAV, obstacle); dots at decision instants."""
    t, decide = traj["t"], np.asarray(traj["decide"], dtype=bool)
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True, layout="constrained")
    for ax, key, plane in ((axes[0], "S_H", "XY"), (axes[1], "S_V", "XZ")):
        s = traj[key] * KM
        for n in range(s.shape[1]):
            for k in range(s.shape[2]):
                ok = np.isfinite(s[:, n, k])
                if not ok.any():
                    continue
                c, dots = _uav_color(n), decide[:, n, k] & ok
                alone = ok & ~np.r_[False, ok[:-1]] & ~np.r_[ok[1:], False]  # no line drawn
                ax.plot(t, s[:, n, k], color=c, ls=_OBS_STYLES[k % 4], lw=_uav_lw(n) * 0.7,
                        label=f"UAV {n + 1} - Obstacle {k + 1}")
                ax.plot(t[alone], s[alone, n, k], ".", color=c, ms=4)
                ax.plot(t[dots], s[dots, n, k], "o", color=c, mfc="none", ms=7, mew=1.5)
        if not np.isfinite(s).any():
            ax.text(0.5, 0.5, "S undefined (no collision course)", transform=ax.transAxes,
                    ha="center", va="center", color="0.4")
        ax.axhline(0.0, color="k", lw=0.9)
        ax.plot([], [], "ko", mfc="none", ms=7, mew=1.5, label="decision instant")
        ax.set(ylabel=f"S ({plane} plane) [km]")
        ax.grid(alpha=0.3)
        _legend_right(ax)
    axes[1].set_xlabel("t [s]")
    axes[0].set_title(_title(title, "collision-avoidance margin S"))
    return fig


def save_scenario_figures(traj: dict, out_dir, title: str = "") -> list[pathlib.Path]:
    """Write the paper-style figures of one trajectory as PNGs.

    Args:
        traj: run_scenario output: ``t`` (T,) s; ``uav_pos`` (T,N,3), ``obs_pos`` (T,K,3) m;
            ``psi_rate``, ``gamma_rate`` (T,N) rad/s; ``d_obs`` (T,N,K), ``d_uav`` (T,N,N) m;
            ``S_H``, ``S_V`` (T,N,K) m (NaN where undefined); ``decide`` (T,N,K) bool;
            scalars ``d_C``, ``d_FS`` m, ``r_lim``, ``q_lim`` rad/s; ``goal`` (3,) m.
        out_dir: directory, created if missing.
        title: prefix of the figure titles (e.g. the scenario name).

    Returns:
        Paths of trajectories.png, distances.png, rates.png, inter_uav.png (only if N > 1)
        and margin.png.
    """
    plt = _pyplot()
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    makers = [("trajectories", _trajectories), ("distances", _distances), ("rates", _rates)]
    if np.shape(traj["uav_pos"])[1] > 1:
        makers.append(("inter_uav", _inter_uav))
    makers.append(("margin", _margin))
    return [_save(make(plt, traj, title), out / f"{name}.png") for name, make in makers]


def save_envelope_figure(path, d_c=2900.0, sigma_deg=20.0, w=400.0,
                         rate_deg=10.0) -> pathlib.Path:
    """Fig. 6: required clearance at detection vs detection angle, in the relative frame.

    Plots ``(D cos phi, D sin phi)`` for phi in [-pi/2, pi/2] where ``D sin|phi| < d_C``, for
    D from Eq. (28) with sigma fixed (the paper's Fig. 6) and from Eq. (30) (sigma from the
    geometry), with the d_C circle around the obstacle at the origin.

    Args:
        path: output PNG path (parent directory created).
        d_c: collision radius [m]. sigma_deg: fixed turn of Eq. (28) [deg].
        w: relative speed |v_ou| [m/s]. rate_deg: angular-rate limit [deg/s].

    Returns:
        The PNG path.
    """
    plt = _pyplot()
    phi = np.linspace(-np.pi / 2, np.pi / 2, 721)
    rate = np.radians(rate_deg)
    curves = ((f"Eq. (28), σ = {sigma_deg:g}°",
               required_clearance(np.abs(phi), np.radians(sigma_deg), w, rate, d_c), "C0", "-"),
              ("Eq. (30), σ = asin(d_C/D) − |φ|",
               required_clearance_eq30(np.abs(phi), w, rate, d_c), "C1", "--"))
    fig, ax = plt.subplots(figsize=(10, 7), layout="constrained")
    ax.add_patch(plt.Circle((0, 0), d_c, color="red", alpha=0.12, label=f"d_C = {d_c:,.0f} m"))
    ax.add_patch(plt.Circle((0, 0), d_c, color="red", fill=False, lw=1.2))
    for y, lab in ((-d_c, "collision-course limit |D sin φ| = d_C"), (d_c, None)):
        ax.axhline(y, color="0.5", ls=":", lw=0.9, label=lab)
    for label, dist, color, ls in curves:
        dist = np.maximum(dist, d_c)  # "d_C is chosen as the lower boundary"
        x, y = dist * np.cos(phi), dist * np.sin(phi)
        x, y = (np.where(dist * np.sin(np.abs(phi)) < d_c, v, np.nan) for v in (x, y))
        head_on = float(dist[len(phi) // 2])
        ax.plot(x, y, color=color, ls=ls, lw=1.8, label=label)
        ax.plot(head_on, 0.0, "o", color=color)
        text = f"{head_on:,.0f} m" if abs(head_on - round(head_on)) < 0.05 else f"{head_on:,.1f} m"
        ax.annotate(f"head-on:\n{text}", (head_on, 0.0), xytext=(-70 if ls == "-" else 8, 8),
                    textcoords="offset points", color=color, fontsize=10)
    ax.plot(0, 0, "kx", label="obstacle")
    ax.set_aspect("equal")
    ax.set(xlabel="D cos φ [m]  (UAV relative to obstacle; relative velocity along −x)",
           ylabel="D sin φ [m]",
           title=f"Fig. 6 envelope: d_C = {d_c:,.0f} m, σ = {sigma_deg:g}°, "
                 f"|v_ou| = {w:g} m/s, rate limit = {rate_deg:g} deg/s")
    ax.grid(alpha=0.3)
    ax.set_xlim(-1.1 * d_c, None)
    _legend_right(ax)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _save(fig, path)
