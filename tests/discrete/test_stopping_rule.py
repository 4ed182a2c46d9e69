"""The default solve's converged flag on random small problems: within tol of a direct solve.

The fixed point's estimate ``Δ ρ̂/(1-ρ̂)`` is an estimate, not a bound; ``auto`` hands a slowly
mixing fixed point to Newton–Krylov, whose estimate has the dtype's round-off floor. Here, on
problems of both kinds (random sparse chains and lazy walks between two exits, some with q = 0
almost everywhere), every solve that says it converged is within its tol of the direct solve.
"""

import torch

from torch_lsoc.discrete import solve

from .oracles import direct_log_z

F64 = torch.float64


def random_chain(g, n):
    """Up to 4 random successors per state plus a path through all of them (so every state can exit)."""
    P = torch.zeros(n, n, dtype=F64)
    for i in range(n):
        k = int(torch.randint(1, 5, (1,), generator=g))
        P[i, torch.randperm(n, generator=g)[:k]] = torch.rand(k, generator=g, dtype=F64) + 0.05
        P[i, min(i + 1, n - 1)] += 0.05
    boundary = torch.rand(n, generator=g) < 0.12
    boundary[-1] = True
    return P / P.sum(1, keepdim=True), boundary


def lazy_walk(g, n):
    """Stay with a random probability, else one step left or right; exits at both ends (slow mixing)."""
    stay = float(torch.rand(1, generator=g)) * 0.9
    P = torch.zeros(n, n, dtype=F64)
    for i in range(n):
        P[i, i] += stay
        P[i, max(i - 1, 0)] += (1 - stay) / 2
        P[i, min(i + 1, n - 1)] += (1 - stay) / 2
    boundary = torch.zeros(n, dtype=torch.bool)
    boundary[0] = boundary[-1] = True
    return P, boundary


def cases(count):
    g = torch.Generator().manual_seed(11)
    for i in range(count):
        n = int(torch.randint(8, 50, (1,), generator=g))
        P, boundary = (lazy_walk if i % 3 == 0 else random_chain)(g, n)
        q = torch.rand(n, generator=g, dtype=F64) * [0.0, 0.01, 0.1, 1.0][i % 4]
        q[torch.rand(n, generator=g) < 0.5] *= float(i % 2)
        h = torch.rand(int(torch.randint(1, 4, (1,), generator=g)), n, generator=g, dtype=F64) * [1.0, 10.0, 50.0][i % 3]
        tol = 10 ** (-5 - 6 * float(torch.rand(1, generator=g)))
        yield P, q, boundary, h, [0.5, 1.0, 2.0][i % 3], tol, [None, "above"][(i // 2) % 2]


def test_every_converged_solve_is_within_its_tol_of_the_direct_solve():
    compared = 0
    for P, q, boundary, h, lam, tol, init in cases(150):
        sol = solve(P, q, boundary, h, lam, tol=tol, init=init)
        exact = direct_log_z(P, q, boundary, h, lam)
        # The dense solve loses digits where z lies far below a task's largest exit (e^-30 of it
        # is below its rounding): compared only where one Bellman step of it moves it by < 1e-12.
        step = -q / lam + torch.logsumexp(torch.log(P) + exact[:, None, :], dim=-1)
        step[:, boundary] = exact[:, boundary]
        if not bool(((step - exact).abs() / (1 + exact.abs()) < 1e-12).all()):
            continue
        compared += 1
        error = float(((sol.log_z - exact).abs() / (1 + sol.log_z.abs())).max())
        assert sol.converged, sol.describe()
        assert error <= tol, f"{sol.describe()}: error {error:.3g} against the direct solve"
    # The test can tell: most problems are compared (all 150 here); with the estimate Δ alone,
    # no 1/(1-ρ̂), 70 of them said converged off by more than their tol.
    assert compared >= 100
