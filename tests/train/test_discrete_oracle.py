"""The default experiment's deterministic results against an independent float64 computation.

Everything here is rebuilt from docs/discrete_experiment.md in numpy, without torch_lsoc or the configs: the grid
and its wind, the running costs, the boundaries and final costs, soft value iteration on each
subsystem's joint grid, the kernel weights, and iterative evaluation of the composite's policy.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logsumexp

ROWS = COLS = 5
OBSTACLES = {(3, 2), (4, 3), (2, 4)}
GOALS = {1: [(2, 2), (3, 3), (2, 3)], 2: [(2, 2), (3, 3), (2, 3)], 3: [(4, 5), (5, 4), (5, 5)]}
MEMBERS = {1: (1, 2), 2: (1, 2, 3), 3: (2, 3)}
STARTS = {1: (5, 1), 2: (5, 2), 3: (1, 5)}
COMPONENTS = [{1: (2, 2), 2: (2, 2), 3: (4, 5)}, {1: (3, 3), 2: (3, 3), 3: (5, 4)}]
NEW = {1: (2, 3), 2: (2, 3), 3: (5, 5)}
KAPPA, LAM = 100.0, 1.0
CELLS = [(r, c) for r in range(1, ROWS + 1) for c in range(1, COLS + 1)]
S = len(CELLS)
RC = np.array(CELLS, dtype=float)
OBSTACLE_COST = np.array([50.0 if cell in OBSTACLES else 2.5 for cell in CELLS])
# Deterministic values must agree to this (absolute; values are O(10..400)).
TOL = 1e-8


def index(cell) -> int:
    return COLS * (cell[0] - 1) + cell[1] - 1


def joint_states(k: int) -> np.ndarray:
    """``(k, S**k)`` member cell indices of every joint state, row-major."""
    return np.indices((S,) * k).reshape(k, -1)


def joint_successors(k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(S**k, 5**k)`` flat successor indices and their log passive probabilities (wind: the
    cell itself or a 4-neighbour inside the grid, uniformly; padding has probability 0)."""
    successors = []
    for r, c in CELLS:
        moves = [(r + dr, c + dc) for dr, dc in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1))]
        successors.append([index(m) for m in moves if 1 <= m[0] <= ROWS and 1 <= m[1] <= COLS])
    padded = np.array([s + [s[0]] * (5 - len(s)) for s in successors])
    log_p = np.array([[-np.log(len(s))] * len(s) + [-np.inf] * (5 - len(s)) for s in successors])
    X = joint_states(k)
    n = X.shape[1]
    flat, logp = np.zeros((n,) + (5,) * k, dtype=np.int64), np.zeros((n,) + (5,) * k)
    for i in range(k):
        shape = [n] + [1] * k
        shape[1 + i] = 5
        flat = flat * S + padded[X[i]].reshape(shape)
        logp = logp + log_p[X[i]].reshape(shape)
    return flat.reshape(n, -1), logp.reshape(n, -1)


def running_cost(central: int) -> np.ndarray:
    X = joint_states(len(MEMBERS[central]))
    obstacle_product = np.prod(OBSTACLE_COST[X], axis=0)
    if central == 3:
        return 3.5 * obstacle_product
    return 3.5 * np.abs(RC[X[0]] - RC[X[1]]).sum(1) + obstacle_product


def boundary(central: int) -> np.ndarray:
    X = joint_states(len(MEMBERS[central]))
    return np.all([np.isin(X[i], [index(g) for g in GOALS[a]]) for i, a in enumerate(MEMBERS[central])], axis=0)


def final_cost(central: int, targets) -> np.ndarray:
    X = joint_states(len(MEMBERS[central]))
    return KAPPA * sum(np.abs(RC[X[i]] - np.array(targets[a])).sum(1) for i, a in enumerate(MEMBERS[central]))


def soft_value_iteration(central: int, h: np.ndarray, flat, logp) -> np.ndarray:
    """``log_z`` of the first-exit problem by iterating the log-space Bellman equation."""
    q, b = running_cost(central), boundary(central)
    log_z = np.where(b, -h / LAM, -q / LAM)
    for _ in range(10_000):
        new = np.where(b, -h / LAM, -q / LAM + logsumexp(logp + log_z[flat], axis=1))
        change = np.max(np.abs(new - log_z) / (1 + np.abs(new)))
        log_z = new
        if change < 1e-15:
            return log_z
    raise AssertionError("soft value iteration did not converge")


def policy_value(central: int, policy_log_z: np.ndarray, h: np.ndarray, flat, logp) -> np.ndarray:
    """Expected cost-to-go of ``u ∝ p exp(policy_log_z)`` under final cost ``h``, by iterating
    ``V = q + λ KL(u‖p) + E_u V`` on the interior."""
    q, b = running_cost(central), boundary(central)
    logits = logp + policy_log_z[flat]
    log_u = logits - logsumexp(logits, axis=1, keepdims=True)
    u = np.exp(log_u)
    kl = np.sum(u * np.where(u > 0, log_u - np.where(np.isfinite(logp), logp, 0), 0), axis=1)
    cost = q + LAM * kl
    value = np.where(b, h, 0.0)
    for _ in range(10_000):
        new = np.where(b, h, cost + np.sum(u * value[flat], axis=1))
        change = np.max(np.abs(new - value) / (1 + np.abs(new)))
        value = new
        if change < 1e-15:
            return value
    raise AssertionError("policy evaluation did not converge")


def expected_subsystem(central: int) -> dict:
    members = MEMBERS[central]
    flat, logp = joint_successors(len(members))
    start = np.ravel_multi_index([index(STARTS[a]) for a in members], (S,) * len(members))
    components = np.array([soft_value_iteration(central, final_cost(central, c), flat, logp) for c in COMPONENTS])
    stacked = np.array([[v for a in members for v in c[a]] for c in COMPONENTS], dtype=float)
    new_target = np.array([v for a in members for v in NEW[a]], dtype=float)
    log_w_bar = -0.5 * ((new_target - stacked) ** 2).sum(1)  # P = I
    log_w = log_w_bar - logsumexp(log_w_bar)
    composite = logsumexp(log_w[:, None] + components, axis=0)
    h_new = final_cost(central, NEW)
    optimal = -LAM * soft_value_iteration(central, h_new, flat, logp)[start]
    on_new = policy_value(central, composite, h_new, flat, logp)[start]
    return {
        "weights": np.exp(log_w),
        "logz_start_components": components[:, start],
        "logz_start_composite": composite[start],
        "V_start_new_optimal": optimal,
        "V_start_composite_on_new": on_new,
        "gap": on_new - optimal,
    }


@pytest.mark.parametrize("central", [1, 2, 3])
def test_default_results_match_numpy_soft_value_iteration(default_run, central):
    _, results = default_run
    got = results["subsystems"][str(central)]
    assert got["agents"] == list(MEMBERS[central])
    assert got["n_joint"] == S ** len(MEMBERS[central])
    assert got["n_boundary"] == int(boundary(central).sum())
    for key, value in expected_subsystem(central).items():
        np.testing.assert_allclose(got[key], value, rtol=0, atol=TOL, err_msg=f"subsystem {central}: {key}")
