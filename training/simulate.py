"""Run a policy on a paper scenario and record the trajectory (the format of trajectory.npz).

The time loop is the only loop; each step is one batched expert decision and one core step.
"""

from __future__ import annotations

import numpy as np

from baselines.expert import CollisionConeExpert, ExpertConfig
from uav_formation_env.config import EnvConfig
from uav_formation_env.core import FormationSim, separations
from uav_formation_env.scenarios import make_scenario

#: Per-step expert decisions copied into the trajectory, as (trajectory key, info key).
EXPERT_LOG = (("S_H", "S_paper_h"), ("S_V", "S_paper_v"), ("split", "split"),
              ("friendly_active", "friendly_active"), ("plane", "plane"), ("side_h", "side_h"),
              ("side_v", "side_v"), ("turn_dir", "turn_dir"), ("episode", "episode"),
              ("avoiding", "avoiding"), ("decide", "decide"), ("done", "done"),
              ("unavoidable", "unavoidable"), ("S_dec", "S_dec"), ("delta", "delta"),
              ("phi_s_h", "phi_s_h"), ("n_intervals", "n_intervals"), ("group", "group"),
              ("lead", "lead"), ("main", "main"), ("first_done", "first_done"))


def run_scenario(scenario: str | EnvConfig, expert_config: ExpertConfig | None = None,
                 progress=None) -> dict[str, np.ndarray]:
    """Fly the expert through one scenario (B = 1) and return the trajectory as arrays.

    Row i of every per-step array is the state at ``t[i]``, the decisions taken from it and the
    rates realised over the following step.

    Args:
        scenario: a scenario name or an EnvConfig.
        expert_config: controller parameters (defaults: spec section 2).
        progress: optional callable ``progress(steps_done)`` called every 100 steps.

    Returns:
        dict with the keys documented in the README (trajectory.npz), arrays without the env axis.
    """
    config = make_scenario(scenario) if isinstance(scenario, str) else scenario
    sim = FormationSim(config)
    expert = CollisionConeExpert(config, expert_config)
    state = sim.reset(1)
    expert.reset(state)
    n_steps = config.n_steps
    log: dict[str, list] = {k: [] for k in ("uav_pos", "uav_psi", "uav_gamma", "psi_rate",
                                            "gamma_rate", "obs_pos", "d_obs", "d_uav", "u")}
    for key, _ in EXPERT_LOG:
        log[key] = []
    d_obs, d_uav = separations(state)
    for i in range(n_steps):
        u = expert.act(sim.observed(state))
        tr = sim.step(state, u)
        for key, val in (("uav_pos", state.uav_pos), ("uav_psi", state.uav_psi),
                         ("uav_gamma", state.uav_gamma), ("psi_rate", tr.state.psi_rate),
                         ("gamma_rate", tr.state.gamma_rate), ("obs_pos", state.obs_pos),
                         ("d_obs", d_obs), ("d_uav", d_uav), ("u", u)):
            log[key].append(val[0])
        for key, ikey in EXPERT_LOG:
            log[key].append(expert.info[ikey][0])
        state, d_obs, d_uav = tr.state, tr.d_obs, tr.d_uav
        if progress is not None and (i + 1) % 100 == 0:
            progress(100)
    out = {k: np.asarray(v) for k, v in log.items()}
    d, s = config.dynamics, config.sensor
    out.update(
        t=np.arange(n_steps) * d.dt, obs_vel=np.repeat(config.scenario.obs_vel[None], n_steps, 0),
        d_C=np.float64(s.d_c), d_RG=np.float64(s.d_rg), r_lim=np.float64(d.r_lim),
        q_lim=np.float64(d.q_lim), gamma_max=np.float64(d.gamma_max),
        d_FS=np.float64(config.formation.d_fs), dt=np.float64(d.dt),
        delay_s=np.float64(config.delay_s), goal=np.asarray(config.scenario.goal),
        slots=np.asarray(config.scenario.slots))
    return out
