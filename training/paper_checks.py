"""The outcome checks of spec.md section 7, computed from recorded trajectories.

Each check returns PASS or FAIL with the figure it measured. The thresholds are the spec's
tolerances, never its reference values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from baselines.expert import BOTH, LEFT_UP, H, V

#: Scenarios whose checks compare against other scenarios' trajectories.
REFERENCES = {"paper_delay_1_5": ("paper_left_back",),
              "paper_delay_3_0": ("paper_left_back", "paper_delay_1_5")}


@dataclass(frozen=True)
class Check:
    name: str
    passed: bool
    figure: str

    def as_dict(self):
        return {"name": self.name, "passed": bool(self.passed), "figure": self.figure}


def _decisions(tr):
    """(step, uav, obstacle) index triples of the decision events."""
    return np.argwhere(tr["decide"])


def _pairs(tr):
    n = tr["uav_pos"].shape[1]
    i, j = np.triu_indices(n, 1)
    return tr["d_uav"][:, i, j]


def _common(tr):
    d_c = float(tr["d_C"])
    out = [Check("min distance to obstacles > d_C", tr["d_obs"].min() > d_c,
                 f"{tr['d_obs'].min():.0f} m > {d_c:.0f} m"),
           Check("|yaw rate| <= r_lim", np.abs(tr["psi_rate"]).max() <= tr["r_lim"] + 1e-9,
                 f"{np.degrees(np.abs(tr['psi_rate']).max()):.3f} <= {np.degrees(tr['r_lim']):.3f} deg/s"),
           Check("|pitch rate| <= q_lim", np.abs(tr["gamma_rate"]).max() <= tr["q_lim"] + 1e-9,
                 f"{np.degrees(np.abs(tr['gamma_rate']).max()):.3f} <= {np.degrees(tr['q_lim']):.3f} deg/s"),
           Check("no unavoidable event", not tr["unavoidable"].any(),
                 f"{int(tr['unavoidable'].sum())} events")]
    if tr["uav_pos"].shape[1] > 1:
        dmin = _pairs(tr).min()
        out.append(Check("inter-UAV distance > 1,000 m", dmin > 1000.0, f"min {dmin:.0f} m"))
    return out


def _all_decisions(tr, plane=H, turn=None):
    dec = _decisions(tr)
    planes = tr["plane"][dec[:, 0], dec[:, 1]]
    turns = tr["turn_dir"][dec[:, 0], dec[:, 1]]
    ok = len(dec) > 0 and (planes == plane).all() and (turn is None or (turns == turn).all())
    names = {H: "H", V: "V", BOTH: "BOTH"}
    what = "plane " + names[plane] + ("" if turn is None else (", turn right" if turn < 0 else ", turn left"))
    return Check(f"every decision: {what}", ok,
                 f"{len(dec)} decisions, planes {sorted({names[int(p)] for p in planes})}, "
                 f"turns {sorted(set(turns.tolist()))}")


def _no_split(tr):
    return Check("no split", not tr["split"].any(), f"split {tr['split'].any(0).tolist()}")


def _no_friendly(tr):
    return Check("Eq. 44 never activates", not tr["friendly_active"].any(),
                 f"{int(tr['friendly_active'].sum())} UAV-steps")


def _s_at_detection(tr):
    dec = _decisions(tr)
    first = dec[np.unique(dec[:, 1] * 10_000 + dec[:, 2], return_index=True)[1]]
    s = np.concatenate([tr["S_H"][tuple(first.T)], tr["S_V"][tuple(first.T)]])
    ok = len(first) > 0 and np.isfinite(s).all() and (s > 0).all()
    return Check("S_paper > 0 in XY and XZ at every detection", ok,
                 f"min S_H {np.nanmin(tr['S_H'][tuple(first.T)]):.0f} m, "
                 f"min S_V {np.nanmin(tr['S_V'][tuple(first.T)]):.0f} m")


def _band(tr, lo, hi, spacing, pairs=None, label="inter-UAV distances"):
    d = _pairs(tr) if pairs is None else tr["d_uav"][:, pairs[0], pairs[1]]
    ok = d.min() >= lo * spacing and d.max() <= hi * spacing
    return Check(f"{label} within [{lo:.2f}, {hi:.2f}] x {spacing:.0f} m", ok,
                 f"{d.min():.0f}-{d.max():.0f} m")


def _split_checks(tr, spacing):
    """Sec. IV-D: UAV 2 splits left, UAVs 1 and 3 go right together (spec A20)."""
    dec = _decisions(tr)
    t0 = dec[:, 0].min()
    turns = tr["turn_dir"][t0]
    psi = np.degrees(tr["uav_psi"])
    out = [Check("first decision: UAV 2 left, UAVs 1 and 3 right, all plane H",
                 turns.tolist() == [-1, 1, -1] and (tr["plane"][t0] == H).all(),
                 f"t {tr['t'][t0]:.2f} s, turns {turns.tolist()}, psi max UAV 2 {psi[:, 1].max():+.0f} deg, "
                 f"psi min UAVs 1/3 {psi[:, 0].min():+.0f}/{psi[:, 2].min():+.0f} deg"),
           Check("split == [False, True, False]", tr["split"].any(0).tolist() == [False, True, False],
                 f"split {tr['split'].any(0).tolist()}")]
    shared = (tr["group"][:, 0] == tr["group"][:, 2]) & (tr["group"][:, 0] > 0)
    same_u = np.abs(tr["u"][:, 0, 0] - tr["u"][:, 2, 0]) < 1e-12
    secs = shared.sum() * float(tr["dt"])
    out.append(Check("UAVs 1 and 3 share commands", secs > 10.0 and same_u[shared].all(),
                     f"{secs:.1f} s in one group, identical u_psi: {bool(same_u[shared].all())}"))
    out.append(_band(tr, 0.95, 1.10, spacing, pairs=([0], [2]), label="d13"))
    out.append(_no_friendly(tr))
    out.append(_s_at_detection(tr))
    peak = tr["d_uav"][:, 0, 1].max()
    out.append(Check("peak d12 >= 1.5 x spacing (soft)", peak >= 1.5 * spacing,
                     f"{peak:.0f} m = {peak / spacing:.2f} x"))
    return out


def _yaw_tv(tr):
    """Total variation of the yaw rate per UAV [deg/s]."""
    return np.degrees(np.abs(np.diff(tr["psi_rate"], axis=0)).sum(0))


def scenario_checks(name: str, tr: dict, refs: dict | None = None) -> list[Check]:
    """All checks of one scenario. ``refs`` maps the REFERENCES names to their trajectories."""
    out = _common(tr)
    refs = refs or {}
    n_dec = len(_decisions(tr))
    out.append(Check("at least one avoidance decision", n_dec > 0, f"{n_dec} decisions"))
    if n_dec == 0:  # every paper scenario has an encounter; the specific checks need one
        return out
    if name == "paper_iv_b":
        dec = _decisions(tr)
        done = np.argwhere(tr["done"][:, 0])
        t_done = {k: tr["t"][done[done[:, 1] == k, 0].min()] for k in (0, 1) if (done[:, 1] == k).any()}
        d2 = dec[(dec[:, 1] == 0) & (dec[:, 2] == 1)]
        out += [_all_decisions(tr, H, -1), _no_split(tr),
                Check("UAV 1 completes O1 before O2", len(t_done) == 2 and t_done[0] < t_done[1],
                      f"{t_done.get(0, np.nan):.1f} s < {t_done.get(1, np.nan):.1f} s"),
                Check("O2 decided while O1 active (UAV 1)",
                      len(d2) > 0 and bool(tr["avoiding"][d2[0, 0], 0, 0]),
                      f"O2 decided at {tr['t'][d2[0, 0]]:.2f} s" if len(d2) else "O2 never decided"),
                Check("escape union uses >= 2 intervals", tr["n_intervals"].max() >= 2,
                      f"max {int(tr['n_intervals'].max())} intervals, "
                      f"{(tr['n_intervals'] >= 2).any(1).sum() * float(tr['dt']):.1f} s"),
                _s_at_detection(tr), _band(tr, 0.85, 1.15, 1800.0), _no_friendly(tr)]
    elif name == "paper_right_front":
        out += [_all_decisions(tr, H, -1), _no_split(tr), _s_at_detection(tr),
                _band(tr, 0.90, 1.10, 1800.0)]
    elif name in ("paper_left_back", "paper_delay_1_5", "paper_delay_3_0"):
        dec = _decisions(tr)
        t0 = dec[:, 0].min()
        window = slice(t0, t0 + int(round(60.0 / float(tr["dt"]))))
        psi_min = np.degrees(np.unwrap(tr["uav_psi"], axis=0)[window].min())
        out += [_all_decisions(tr, H), _no_split(tr), _band(tr, 0.80, 1.15, 1800.0),
                Check("left tangent chosen, heading turns right (A12)",
                      (tr["side_h"][dec[:, 0], dec[:, 1]] == LEFT_UP).all() and psi_min < -5.0,
                      f"unwrapped psi min {psi_min:+.1f} deg within 60 s of the decision")]
        if name != "paper_left_back":
            base = refs["paper_left_back"]
            dev = np.linalg.norm(tr["uav_pos"] - base["uav_pos"], axis=-1).max()
            out.append(Check("max deviation from the undelayed run < 500 m", dev < 500.0,
                             f"{dev:.0f} m"))
            chain = [base] + ([refs["paper_delay_1_5"]] if name == "paper_delay_3_0" else []) + [tr]
            tv = np.stack([_yaw_tv(x) for x in chain])
            out.append(Check("yaw-rate total variation grows with delay (soft)",
                             bool((np.diff(tv, axis=0) > 0).all()),
                             "UAV " + "; ".join(" -> ".join(f"{v:.0f}" for v in tv[:, i])
                                                for i in range(tv.shape[1])) + " deg/s"))
    elif name == "paper_iv_d":
        out += _split_checks(tr, 3600.0)
    elif name == "paper_iv_d_1800":
        out += _split_checks(tr, 1800.0)
    elif name == "paper_keep_1800":
        out += [_no_split(tr), _all_decisions(tr, H, -1), _band(tr, 0.90, 1.10, 1800.0)]
    elif name == "unit_vertical":
        dec = _decisions(tr)
        t0, i0, k0 = dec[0]
        s_h, s_v = tr["S_H"][t0, i0, k0], tr["S_V"][t0, i0, k0]
        out += [Check("S_H <= 0 < S_V at detection", s_h <= 0 < s_v,
                      f"S_H {s_h:.0f} m, S_V {s_v:.0f} m"),
                Check("plane V, pitch up", tr["plane"][t0, i0] == V and tr["turn_dir"][t0, i0] == 1
                      and tr["uav_pos"][:, 0, 2].max() > 0,
                      f"plane {int(tr['plane'][t0, i0])}, max z {tr['uav_pos'][:, 0, 2].max():.0f} m")]
    elif name == "unit_head_on_tie":
        dec = _decisions(tr)
        t0, i0, k0 = dec[0]
        phi = abs(tr["phi_s_h"][t0, i0, k0])
        out += [Check("head-on tie turns right (Remark 3.2)",
                      phi <= 1e-6 and tr["turn_dir"][t0, i0] == -1 and tr["uav_psi"].min() < 0,
                      f"|phi_s| {phi:.1e} rad, psi min {np.degrees(tr['uav_psi'].min()):+.1f} deg")]
    else:
        raise ValueError(f"no checks for scenario {name!r}")
    return out
