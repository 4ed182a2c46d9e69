"""Closed-form oracles (docs/math.md §2) and sampling-error helpers for the continuous-time tests."""


import torch

from torch_lsoc.continuous import ControlNoise, LinearSDE
from torch_lsoc.continuous.learned import sample_training_paths

F64 = torch.float64


def brownian_log_z(x, goal, alpha, sigma, lam, tau):
    """docs/math.md §2: ``log Z`` of ``dx = σ dw`` in R^n with ``h = (α/2)‖x − g‖²``, ``τ = T − t``."""
    n = x.shape[-1]
    s = lam + alpha * sigma**2 * tau
    return -(n / 2) * torch.log(torch.as_tensor(s / lam, dtype=x.dtype)) - alpha * ((x - goal) ** 2).sum(-1) / (2 * s)


def brownian_control(x, goal, alpha, sigma, lam, tau):
    """docs/math.md §2: ``u* = −σ²α(x − g)/(λ + ασ²τ)``."""
    return -(sigma**2) * alpha * (x - goal) / (lam + alpha * sigma**2 * tau)


def own_task(value, grad, heads):
    """The learned values' ``heads`` convention for a stand-in: ``V (F, *B)``, ``∇V (F, *B, n)`` of
    each point's own task ``heads`` (broadcastable to ``*B``), ``(1, *B)``; all of them without it."""
    if heads is None or value.shape[0] == 1:
        return value, grad
    own = heads.expand(value.shape[1:]).unsqueeze(0)
    return value.gather(0, own), grad.gather(0, own.unsqueeze(-1).expand(*own.shape, grad.shape[-1]))


def log_z_standard_error(log_sample_weights):
    """Delta-method standard error of ``log Ẑ``: ``sqrt((K/ESS − 1)/K)``, from the normalised weights."""
    K = log_sample_weights.shape[-1]
    inv_ess = torch.exp(torch.logsumexp(2 * log_sample_weights, -1))
    return torch.sqrt((K * inv_ess - 1).clamp_min(0) / K)


def control_standard_error(log_sample_weights, first_controls, control):
    """Standard error of the self-normalised estimate ``Σ_k w_k v_k``: ``sqrt(Σ_k w_k² (v_k − u)²)``.

    ``log_sample_weights (F, K)``, ``first_controls (K, nu)``, ``control (F, nu)`` -> ``(F, nu)``.
    """
    w2 = torch.exp(2 * log_sample_weights).unsqueeze(-1)
    return torch.sqrt((w2 * (first_controls.unsqueeze(0) - control.unsqueeze(1)) ** 2).sum(1))


class BrownianValue:
    """The closed-form ``V = −λ log Z`` of Brownian motion with quadratic final costs (docs/math.md §2),
    with the interface the learned-value losses and rollouts call (a stand-in for a trained network).

    ``goals (F, n)``, ``alphas (F,)``; ``shift(x, t)`` optionally adds a perturbation ``(F, *B)`` to ``V``.
    """

    n_params = 0

    def __init__(self, goals, alphas, sigma, lam, t_final, shift=None):
        self.goals, self.alphas, self.sigma, self.lam, self.t_final = goals, alphas, sigma, lam, t_final
        self.n_tasks, self.nx = goals.shape
        self.value_scale = torch.ones((), dtype=goals.dtype)
        self.shift = shift

    def final_value(self, x, params=None):
        d = x.unsqueeze(0) - self.goals.reshape(self.n_tasks, *(1,) * (x.ndim - 1), self.nx)
        return 0.5 * self.alphas.reshape(-1, *(1,) * (x.ndim - 1)) * d.pow(2).sum(-1)

    def value_and_grad_unchecked(self, x, t, params=None, grad=True, heads=None):
        t = torch.as_tensor(t, dtype=x.dtype)
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            tau = self.t_final - t
            values = torch.stack([
                -self.lam * brownian_log_z(xg, self.goals[f], self.alphas[f].item(), self.sigma, self.lam, tau)
                for f in range(self.n_tasks)])
            if self.shift is not None:
                values = values + self.shift(xg, t)
            grads = torch.stack([torch.autograd.grad(values[f].sum(), xg, retain_graph=True)[0] for f in range(self.n_tasks)])
        return own_task(values.detach(), grads, heads)


class AnalyticBrownianValue(BrownianValue):
    """:class:`BrownianValue` with ``V`` and ``∇V = λα(x − g)/s`` in closed form, by plain tensor
    operations (so forward-mode differentiation sees them): ``∇²V = (λα/s) I``, ``s = λ + ασ²τ``."""

    def value_and_grad_unchecked(self, x, t, params=None, grad=True, heads=None):
        t = torch.as_tensor(t, dtype=x.dtype)
        lead = (-1,) + (1,) * (x.ndim - 1)
        alpha = self.alphas.reshape(lead)
        s = self.lam + alpha * self.sigma**2 * (self.t_final - t)  # (F, *B) after broadcasting
        d = x.unsqueeze(0) - self.goals.reshape(self.n_tasks, *(1,) * (x.ndim - 1), self.nx)
        value = self.lam * (0.5 * self.nx * torch.log(s / self.lam) + alpha * d.pow(2).sum(-1) / (2 * s))
        return own_task(value, self.lam * alpha.unsqueeze(-1) * d / s.unsqueeze(-1), heads)


def brownian_training_paths(goals, alphas, sigma, lam, t_final, dt, n_paths, seed=0):
    """Training paths of ``dx = σ dw`` in ``n = goals.shape[1]`` dimensions under :class:`BrownianValue`'s
    optimal controls (path ``b`` follows task ``b mod F``), from ``N(0, I)`` at random start steps,
    with exploration of s.d. 0.3 and correlation 0.5."""
    n = goals.shape[1]
    dynamics, noise = LinearSDE.brownian(n, dtype=goals.dtype), ControlNoise(torch.full((n,), sigma, dtype=goals.dtype), lam)
    g = torch.Generator().manual_seed(seed)
    steps = round(t_final / dt)
    x0 = torch.randn(n_paths, n, generator=g, dtype=goals.dtype)
    start = torch.randint(0, steps, (n_paths,), generator=g)
    return sample_training_paths(BrownianValue(goals, alphas, sigma, lam, t_final), dynamics, noise, x0, start, dt=dt,
                                 n_steps=steps, params=None, follows=torch.arange(n_paths) % goals.shape[0],
                                 exploration=torch.full((n,), 0.3, dtype=goals.dtype), correlation=0.5, generator=g)


class WalledFinalCost:
    """Two tasks on ``R^1`` that forbid ``x_T > 0`` (``h = +inf`` there) and differ by 1 elsewhere: from
    far beyond 0 every rollout of both tasks has infinite cost."""

    n_tasks, nx, dtype, device = 2, 1, F64, torch.device("cpu")

    def __call__(self, x):
        h = torch.where(x[..., 0] > 0.0, torch.inf, 0.0 * x[..., 0])
        return torch.stack((h, h + 1.0))
