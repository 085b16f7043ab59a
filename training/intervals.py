"""Exact binomial intervals and the paired risk ratio (pure functions; the Monte Carlo report and
the sweep use them): :func:`clopper_pearson` (with the regularized incomplete beta it needs, no
SciPy), :func:`rate` (k, n, k / n and that interval) and :func:`paired_risk_ratio`."""

from __future__ import annotations

import math

import numpy as np

ALPHA = 0.05
Z95 = 1.959963984540054


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularized incomplete beta (modified Lentz)."""
    tiny, qab, qap, qam = 1e-300, a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta I_x(a, b) for a, b > 0, x in [0, 1]."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    ln = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(ln) * _betacf(a, b, x) / a
    return 1.0 - math.exp(ln) * _betacf(b, a, 1.0 - x) / b


def beta_ppf(q: float, a: float, b: float) -> float:
    """Quantile of Beta(a, b) by bisection on :func:`betainc` (to 1e-12 in x)."""
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if betainc(a, b, mid) < q else (lo, mid)
    return 0.5 * (lo + hi)


def clopper_pearson(k: int, n: int, alpha: float = ALPHA) -> tuple[float, float] | None:
    """Exact (Clopper-Pearson) interval of a proportion k / n: the beta quantiles
    (B(alpha/2; k, n - k + 1), B(1 - alpha/2; k + 1, n - k)); 0 / 1 at k = 0 / n; None for n = 0."""
    if n == 0:
        return None
    if not 0 <= k <= n:
        raise ValueError(f"k must be in [0, n = {n}], got {k}")
    lo = 0.0 if k == 0 else beta_ppf(alpha / 2, k, n - k + 1)
    hi = 1.0 if k == n else beta_ppf(1 - alpha / 2, k + 1, n - k)
    return (lo, hi)


def paired_risk_ratio(policy_loss, goal_loss, z: float = Z95) -> dict:
    """Risk ratio P(loss | policy) / P(loss | goal) over paired encounters, with a 95 % interval.

    Log method with the matched-pairs variance (the paired analogue of Katz's): with a = both
    lost, b = only the policy lost, c = only ``goal`` lost, RR = (a + b) / (a + c) and
    var(log RR) = (b + c) / ((a + b) (a + c)). A zero in a + b or in b + c (no policy loss, or
    identical outcomes) gets 0.5 added to every cell for the interval only (Haldane), so the
    interval stays finite and not degenerate; the estimate is the raw one, and with no policy loss
    the interval's lower end is 0. Without a counterfactual
    loss (a + c = 0) the ratio is undefined: None, with the reason.

    Args:
        policy_loss, goal_loss: (n,) booleans, one per encounter, in the same order.
    """
    p, g = np.asarray(policy_loss, bool), np.asarray(goal_loss, bool)
    if p.shape != g.shape or p.ndim != 1:
        raise ValueError(f"policy_loss and goal_loss must be 1-D of one length, got {p.shape} and {g.shape}")
    a, b, c = int(np.sum(p & g)), int(np.sum(p & ~g)), int(np.sum(~p & g))
    out = {"n": int(p.size), "both": a, "policy_only": b, "goal_only": c, "estimate": None, "ci": None, "note": None}
    if a + c == 0:
        out["note"] = "undefined: the counterfactual lost no separation"
        return out
    out["estimate"] = (a + b) / (a + c)
    no_policy_loss = a + b == 0
    if no_policy_loss or b + c == 0:
        a, b, c = a + 0.5, b + 0.5, c + 0.5
        out["note"] = "interval with 0.5 added to each cell (a zero count)"
    log_rr, se = math.log((a + b) / (a + c)), math.sqrt((b + c) / ((a + b) * (a + c)))
    # no policy loss: the estimate is 0, so the interval starts there
    out["ci"] = (0.0 if no_policy_loss else math.exp(log_rr - z * se), math.exp(log_rr + z * se))
    return out


def rate(flags) -> dict:
    """k, n, k / n and its Clopper-Pearson interval for a list of booleans."""
    k, n = int(sum(bool(f) for f in flags)), len(flags)
    return {"k": k, "n": n, "rate": k / n if n else None, "ci": clopper_pearson(k, n)}
