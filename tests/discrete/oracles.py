"""Independent float64 reference computations for the discrete tests (dense, small problems)."""

import math

import torch

from torch_lsoc._graph import AgentGraph
from torch_lsoc.models import GridObstacleCost, GridPairDistanceCost, GridTeam, GridWorld


def random_stochastic(n, density=0.5, generator=None, dtype=torch.float64):
    """A random row-stochastic (n, n) matrix with a random sparsity pattern; a self-loop and a
    cycle through all states keep it irreducible and aperiodic (so products are too)."""
    m = torch.rand(n, n, generator=generator, dtype=dtype) * (torch.rand(n, n, generator=generator) < density)
    m = m + 0.05 * torch.eye(n, dtype=dtype) + 0.05 * torch.roll(torch.eye(n, dtype=dtype), 1, dims=1)
    return m / m.sum(1, keepdim=True)


def reflecting_walk(n):
    """``(n, n)``: stay 1/2, left or right 1/4, reflecting at both ends (slow mixing for long ``n``)."""
    P = torch.zeros(n, n, dtype=torch.float64)
    for i in range(n):
        P[i, i] += 0.5
        P[i, max(i - 1, 0)] += 0.25
        P[i, min(i + 1, n - 1)] += 0.25
    return P


def direct_log_z(P, q, boundary, h, lam=1.0):
    """Dense scaled direct solve (I - D P_II) z_I = D P_IB z_B, one task per row of h (F, n)."""
    q, b = q.reshape(-1), boundary.reshape(-1)
    interior = ~b
    d = torch.exp(-q[interior] / lam)
    A = torch.eye(int(interior.sum()), dtype=P.dtype) - d[:, None] * P[interior][:, interior]
    z_b = torch.exp(-h.reshape(h.shape[0], -1)[:, b] / lam)
    z_i = torch.linalg.solve(A, (d[:, None] * (P[interior][:, b] @ z_b.T))).T
    z = torch.zeros(h.shape[0], q.numel(), dtype=P.dtype)
    z[:, interior], z[:, b] = z_i, z_b
    return z.log().reshape(h.shape)


def random_problem(state_shape, n_tasks=3, seed=0, q_scale=2.0, boundary_fraction=0.2):
    g = torch.Generator().manual_seed(seed)
    factors = [random_stochastic(s, generator=g) for s in state_shape]
    q = torch.rand(state_shape, generator=g, dtype=torch.float64) * q_scale
    boundary = torch.rand(state_shape, generator=g) < boundary_fraction
    boundary.reshape(-1)[0] = True
    h = torch.rand((n_tasks, *state_shape), generator=g, dtype=torch.float64) * 5
    return factors, q, boundary, h


PAPER_GOALS = {1: [(2, 2), (3, 3), (2, 3)], 2: [(2, 2), (3, 3), (2, 3)], 3: [(4, 5), (5, 4), (5, 5)]}
PAPER_COMPONENTS = [{1: (2, 2), 2: (2, 2), 3: (4, 5)}, {1: (3, 3), 2: (3, 3), 3: (5, 4)}]
PAPER_NEW = {1: (2, 3), 2: (2, 3), 3: (5, 5)}


def paper_team(dtype=torch.float64, device=None):
    """The paper's 3 UAVs on a 5×5 grid (docs/discrete_experiment.md)."""
    grid = GridWorld(5, 5, [(3, 2), (4, 3), (2, 4)])
    graph = AgentGraph(3, [(1, 2), (2, 3)])
    costs = {
        1: [GridPairDistanceCost(3.5, (1, 2)), GridObstacleCost()],
        2: [GridPairDistanceCost(3.5, (1, 2)), GridObstacleCost()],
        3: [GridObstacleCost(3.5)],
    }
    return GridTeam(grid, graph, PAPER_GOALS, costs, dtype=dtype, device=device)


def soft_value_iteration(P, q, boundary, h, lam=1.0, sweeps=20000, tol=1e-13):
    """V = q + softmin over successors, by plain value iteration in numpy-free float64 torch."""
    b = boundary.reshape(-1)
    v = torch.where(b, h.reshape(-1), torch.zeros_like(q.reshape(-1)))
    logp = torch.where(P > 0, P.log(), -math.inf)
    for _ in range(sweeps):
        new = q.reshape(-1) - lam * torch.logsumexp(logp - v[None, :] / lam, dim=1)
        new = torch.where(b, h.reshape(-1), new)
        if (new - v).abs().max() < tol:
            return new.reshape(q.shape)
        v = new
    return v.reshape(q.shape)
