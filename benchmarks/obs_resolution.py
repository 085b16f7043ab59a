"""Observation resolution: do the observation entries resolve what the expert decides on?

Flies the expert over validation entries (``benchmarks/validation.py``, v1 rules) with
``ObsConfig(cone_features=True)`` and, at every decision, reads the observation the policy sees
before acting together with the expert's decision log. For the states where the expert is
avoiding and the nearest observed obstacle is in the band d_C .. 1.1 d_C it prints the spread of
the entries that carry the nearest obstacle's distance, closing speed, time to CPA, CPA, S_H and S_V
and the nearest UAV's distance, in observation units and in metres (seconds, m/s), with the float32
spacing there; then how far (in metres and in observation units) the expert's decisions sit from
their flip: a threat begins when CPA < d_C (Eq. 19-20), the side follows the sign of S_L - S_R.
Run: ``python benchmarks/obs_resolution.py [--n 60] [--seed 777]``.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from baselines.expert import LEFT_UP
from baselines.policy import ExpertPolicy
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.observations import ObsLayout
from uav_formation_env.suites import base_config


def collect(entries: list) -> dict:
    """Per (decision, alive UAV with an observed obstacle): observation entries and expert decisions.

    Returns flat arrays: ``dist``, ``closing``, ``tcpa``, ``cpa``, ``s_h``, ``s_v``, ``d_uav`` (the
    nearest obstacle's / UAV's quantities as the observation carries them, in observation units;
    closing speed and time to CPA are derived from its relative position and velocity entries),
    ``avoiding`` (the expert is in an avoidance episode), ``decide`` (the nearest obstacle becomes a threat),
    ``cpa`` the horizontal CPA entry and ``cpa3`` the 3-D CPA derived from the relative position and
    velocity entries (both / d_RG; NaN when opening), ``side_h``, ``s_gap_h`` (S_L - S_R
    in the horizontal plane [m], at decide events meaningful) and ``phi_s_h`` (the cone entry).
    """
    config = base_config(entries[0][1])
    config = dataclasses.replace(config, obs=dataclasses.replace(config.obs, cone_features=True))
    scenarios = [sc for sc, _ in entries]
    env = BatchedEnv(scenarios[0], len(scenarios), config=config, labels=False,
                     max_uavs=max(sc.n_uavs for sc in scenarios), max_obstacles=max(sc.n_obstacles for sc in scenarios))
    env.reset(options={"scenario": scenarios[0]}, observe=False)
    for b in range(1, len(scenarios)):
        env.reset(rows=[b], options={"scenario": scenarios[b]}, observe=False)
    layout = ObsLayout.from_config(config)
    o, c, u = layout["obstacle", 0], layout["cone", 0], layout["other", 0]
    expert = ExpertPolicy()
    expert.reset(env, np.arange(len(scenarios)))
    out: dict[str, list] = {k: [] for k in ("obs", "avoiding", "decide", "side_h", "s_gap_h")}
    while env.active.any():
        obs = env.observe()
        on = env.active.copy()
        actions = expert.act(env, obs)
        info = expert.expert.info
        s_dec = info["S_dec"]  # (B, N, plane, side) [m]
        keep = on & (obs[..., o][..., 7] > 0)  # alive and an obstacle observed
        ws = env.world_state
        gap = np.linalg.norm(ws.obs_pos[:, None] - ws.uav_pos[:, :, None], axis=-1)
        nearest = np.argmin(np.where(ws.obs_mask[:, None], gap, np.inf), axis=-1)  # observation slot 0
        out["obs"].append(obs[keep])
        out["avoiding"].append(info["episode"][keep])
        out["decide"].append(np.take_along_axis(info["decide"], nearest[..., None], -1)[..., 0][keep])
        out["side_h"].append(info["side_h"][keep])
        with np.errstate(invalid="ignore"):  # inf - inf where a side has no interval
            out["s_gap_h"].append((s_dec[..., 0, 0] - s_dec[..., 0, 1])[keep])
        env.step(actions, observe=False)
    cat = {k: np.concatenate(v) for k, v in out.items()}
    x = cat.pop("obs")
    ob, cn, ot = x[:, o], x[:, c], x[:, u]
    r, w = ob[:, 0:3].astype(float), ob[:, 3:6].astype(float)
    p_scale = config.obs.position_scale * config.sensor.d_rg
    v_scale = config.obs.velocity_scale * config.dynamics.speed
    rdotw = (r * w).sum(1) * p_scale * v_scale
    dist_m = np.linalg.norm(r, axis=1) * p_scale
    closing = -rdotw / np.maximum(dist_m, 1e-9)  # [m/s], > 0 closing
    w2 = np.maximum((w * w).sum(1) * v_scale ** 2, 1e-9)
    tcpa = np.where(rdotw < 0, -rdotw / w2, np.nan)  # [s]
    cpa3 = np.sqrt(np.maximum(dist_m ** 2 - rdotw ** 2 / w2, 0.0))  # Eq. 9 in 3-D [m], what the threat test uses
    return {**cat, "dist": ob[:, 6], "closing": closing / v_scale, "tcpa": tcpa, "cpa": cn[:, 2], "s_h": cn[:, 3],
            "cpa3": np.where(rdotw < 0, cpa3, np.nan) / config.sensor.d_rg,
            "s_v": cn[:, 4], "phi_s_h": cn[:, 0], "d_uav": np.where(ot[:, 7] > 0, ot[:, 6], np.nan),
            "p_scale": p_scale, "v_scale": v_scale, "d_rg": config.sensor.d_rg, "d_c": config.sensor.d_c}


def report(d: dict) -> str:
    """The printed figures (see the module docstring)."""
    p, v, d_rg, d_c = d["p_scale"], d["v_scale"], d["d_rg"], d["d_c"]
    band = d["avoiding"] & (d["dist"] * p >= d_c) & (d["dist"] * p <= 1.1 * d_c)
    lines = [f"decisions with an observed obstacle: {d['dist'].size}; avoiding: {int(d['avoiding'].sum())}; "
             f"avoiding in d_C..1.1 d_C: {int(band.sum())}",
             f"{'entry':22s} {'unit->obs':>9s} {'obs p5':>9s} {'obs p50':>9s} {'obs p95':>9s} {'obs IQR':>9s} "
             f"{'phys p5':>9s} {'phys p50':>9s} {'phys p95':>9s} {'f32 ulp':>9s} {'ulp phys':>9s}"]
    rows = (("distance / P [m]", d["dist"], p), ("closing / W [m/s]", d["closing"], v),
            ("CPA_H entry / d_RG [m]", d["cpa"], d_rg), ("CPA 3-D (derived) / d_RG", d["cpa3"], d_rg),
            ("S_H / d_RG [m]", d["s_h"], d_rg), ("S_V / d_RG [m]", d["s_v"], d_rg),
            ("nearest UAV / P [m]", d["d_uav"], p))
    for name, x, scale in rows:
        x = x[band & np.isfinite(x)].astype(np.float64)
        if not x.size:
            continue
        q5, q25, q50, q75, q95 = np.quantile(x, [0.05, 0.25, 0.5, 0.75, 0.95])
        ulp = float(np.spacing(np.float32(abs(q50) if q50 else 1e-3)))
        lines.append(f"{name:22s} {1 / scale:9.2e} {q5:9.4f} {q50:9.4f} {q95:9.4f} {q75 - q25:9.4f} "
                     f"{q5 * scale:9.1f} {q50 * scale:9.1f} {q95 * scale:9.1f} {ulp:9.1e} {ulp * scale:9.1e}")
    t = d["tcpa"][band & np.isfinite(d["tcpa"])]
    if t.size:
        lines.append(f"time to CPA [s] (derived from the position and velocity entries): "
                     f"p5 {np.quantile(t, 0.05):.1f}, p50 {np.median(t):.1f}, p95 {np.quantile(t, 0.95):.1f}")
    dec = d["decide"]
    gap = d_c - d["cpa3"][dec] * d_rg  # how far below d_C the CPA was when the threat began [m]
    gap = gap[np.isfinite(gap)]
    if gap.size:
        q = np.quantile(gap, [0.05, 0.5, 0.95])
        lines.append(f"threat onsets: {int(dec.sum())}; d_C - CPA at onset [m] p5 {q[0]:.1f}, p50 {q[1]:.1f}, "
                     f"p95 {q[2]:.1f} = CPA / d_RG {q[0] / d_rg:.2e} / {q[1] / d_rg:.2e} / {q[2] / d_rg:.2e} below "
                     f"the threshold {d_c / d_rg:.3f} (float32 spacing there {np.spacing(np.float32(d_c / d_rg)):.1e})")
    s_gap = np.abs(d["s_gap_h"][dec])
    s_gap = s_gap[np.isfinite(s_gap)]
    if s_gap.size:
        q = np.quantile(s_gap, [0.05, 0.25, 0.5])
        lines.append(f"side decisions: |S_L - S_R| (horizontal) at onset [m] p5 {q[0]:.1f}, p25 {q[1]:.1f}, "
                     f"p50 {q[2]:.1f}; share below 100 m {np.mean(s_gap < 100):.3f} (in S / d_RG units: "
                     f"{100 / d_rg:.4f})")
    side, phi = d["side_h"][dec], d["phi_s_h"][dec]
    if side.size:
        agree = np.mean((side == LEFT_UP) == (phi > 0))
        lines.append(f"side_h at onset agrees with sign(phi_s_H entry) (left when > 0): {agree:.3f} of {side.size}")
    return "\n".join(lines)


def main():
    from benchmarks.validation import validation_entries

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=60)
    parser.add_argument("--seed", type=int, default=777)
    args = parser.parse_args()
    print(report(collect(validation_entries(args.n, args.seed, "v1"))))


if __name__ == "__main__":
    main()
