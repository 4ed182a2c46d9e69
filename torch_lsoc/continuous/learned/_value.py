"""Learned values ``V_θ^f(x, t)`` with the final condition built in, exposed as ``log_z = −V/λ``.

``V_θ^f(x, t) = h^f(x) + (t_f − t)/t_f · s · N_θ^f(x̂, t̂)``: at ``t_f`` it is the final cost
exactly, ``N_θ`` is an MLP on normalised inputs ``x̂ = (x − μ)/σ_x``, ``t̂ = 2t/t_f − 1`` and ``s``
is a value scale fitted from training data. Learning ``V`` rather than ``log Z`` keeps the
network well scaled at any ``λ`` (at the paper's ``λ = 0.0125``, ``log Z ≈ −10⁵``).

Two kinds share this: :class:`ValueNetwork`, one trunk and ``F`` heads for ``F`` component tasks
of a final cost ``h: (*B, nx) -> (F, *B)``, and :class:`ConditionedValueNetwork`, one head with the
task's parameters as an input, for a family ``h(x; c): (*B, nx), (*B, p) -> (*B,)``;
:meth:`ConditionedValueNetwork.tasks` fixes ``F`` parameter vectors and gives the same interface.

In inference mode (a control step) a network reuses layers folded from its parameters and
normalisation, rebuilt when one of them changes version or storage: an optimiser step, a load, an
in-place change under ``torch.no_grad()``, a move. An in-place change through ``.data`` bumps no
version and is not seen there (the control steps keep the old function): change parameters under
``torch.no_grad()`` instead.
Shapes: ``F`` tasks, ``B`` any batch, ``nx`` state dim, ``p`` task parameters.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..._validate import TensorHolder, check_compatible, check_finite, check_positive_float, check_state_size
from .._gradient import autograd_on, ordinary, task_gradients
from ._mlp import GradientMLP, mlp_forward, mlp_forward_and_input_grad, summed_layers
from ._quadratic import TimeQuadratic


def check_times(t, t_final: float, like: Tensor, batch: tuple[int, ...] | None = None) -> Tensor:
    """``t`` (a number or a tensor broadcastable to the batch, ``like``'s ``*B`` unless ``batch`` is given)
    as a tensor like ``like``, inside ``[0, t_f]``."""
    slack = 1e-9 * max(1.0, t_final)
    number = float(t) if isinstance(t, (int, float)) else None
    t = torch.as_tensor(t, dtype=like.dtype, device=like.device)
    # A number is checked as given: no reduction, and no device sync.
    low, high = (number, number) if number is not None else (t.min().item(), t.max().item())
    if not (low >= -slack and high <= t_final + slack):
        raise ValueError(f"t must be in [0, t_f] = [0, {t_final:g}], got values in [{low:g}, {high:g}]")
    batch = torch.Size(like.shape[:-1] if batch is None else batch)
    # A time of another shape would be broadcast with the batch: (B, 1) times at (B,) states gave (F, B, B) values.
    if t.ndim and (t.ndim > len(batch) or any(a not in (1, b) for a, b in zip(reversed(t.shape), reversed(batch), strict=False))):
        raise ValueError(f"t must be a number or a tensor broadcastable to the batch {tuple(batch)}, got shape {tuple(t.shape)}")
    return t


def own_rows(value: Tensor, grad: Tensor | None, heads: Tensor) -> tuple[Tensor, Tensor | None]:
    """Each point's own task of ``value (F, *B)`` and ``grad (F, *B, n)`` (or ``None``): ``(1, *B)``,
    ``(1, *B, n)``, task ``heads`` (long, broadcastable to ``*B``); one task is returned as it is."""
    if value.shape[0] == 1:
        return value, grad
    own = heads.expand(value.shape[1:]).unsqueeze(0)
    return value.gather(0, own), None if grad is None else grad.gather(0, own.unsqueeze(-1).expand(*own.shape, grad.shape[-1]))


class _LearnedValue(nn.Module):
    """Normalisation buffers, the MLPs and the ``V = h + τ/t_f · s · N`` assembly shared by both kinds.

    With ``final_blend = τ_b`` the value is instead ``V = e^{−τ/τ_b} h + (1 − e^{−τ/τ_b}) s N``: still
    exactly ``h`` at ``t_f``, but away from it the network gives ``V`` itself rather than ``V − h``.
    Where the final cost is far larger than the value (a stiff final cost the control easily
    avoids paying: ``h ~ 10⁴``, ``V ~ 10²``) the additive form must cancel ``h`` to a fraction of
    ``V``; the blended one need not.

    With ``actuated`` (a mask of the state coordinates the control enters, e.g. speed and heading
    of a unicycle, see :func:`actuated_coordinates`), ``N = N_u(unactuated, t) + a · N_a(x, t)``:
    the bulk of the value, which depends on where the system is, comes from ``N_u``, which cannot
    move the control ``−R⁻¹Bᵀ∇V``; the actuated dependence, which sets the control, has its own
    scale ``a·s`` (``actuated_scale = a``). Where the control is small next to the value (at the
    paper's costs ``Bᵀ∇V ~ 1`` while ``V ~ 10³``) this keeps ``∇V`` well conditioned.

    With ``quadratic_degree = k``, ``N`` also holds a learned quadratic form in the normalised state
    and task inputs whose coefficients are polynomials of degree ``k`` in time
    (:class:`~._quadratic.TimeQuadratic`): a linear-quadratic value is then in the network's class up
    to a polynomial fit of its coefficients in time, and the MLPs learn the rest.
    """

    def __init__(self, nx: int, n_params: int, n_out: int, *, lam: float, t_final: float, width: int, depth: int,
                 activation: str, actuated=None, actuated_scale: float = 1.0, final_blend: float | None = None,
                 quadratic_degree: int | None = None, dtype, device):
        super().__init__()
        self.final_blend = None if final_blend is None else check_positive_float("final_blend", final_blend)
        self.lam = check_positive_float("lam", lam)
        self.t_final = check_positive_float("t_final", t_final)
        self.nx, self.n_params = int(nx), int(n_params)
        dtype = dtype or torch.get_default_dtype()
        kw = {"dtype": dtype, "device": device}
        mask = torch.ones(nx, dtype=torch.bool) if actuated is None else torch.as_tensor(actuated, dtype=torch.bool).reshape(-1)
        if mask.shape != (nx,) or not bool(mask.any()):
            raise ValueError(f"actuated must be a (nx,) = ({nx},) mask with at least one actuated coordinate, got {mask.tolist()}")
        self.actuated_scale = check_positive_float("actuated_scale", actuated_scale)
        self.register_buffer("actuated", mask.to(device))
        self.unactuated_index = (~mask).nonzero().flatten().tolist()
        # Not part of the state dict: it is derived from the mask, which the architecture records.
        self.register_buffer("unactuated_positions", (~mask).nonzero().flatten().to(device), persistent=False)
        mlp = {"width": width, "depth": depth, "activation": activation, "dtype": dtype, "device": device}
        self.mlp = GradientMLP(nx + 1 + n_params, n_out, grad_inputs=nx, **mlp)
        self.mlp_unactuated = (GradientMLP(len(self.unactuated_index) + 1 + n_params, n_out, grad_inputs=len(self.unactuated_index), **mlp)
                               if self.unactuated_index else None)
        # An untrained network adds nothing to the final cost (V = h): its first controls are those of
        # h, not of random weights (with V ~ 10³ at the paper's costs those would be huge).
        for net in (self.mlp, self.mlp_unactuated):
            if net is not None:
                nn.init.zeros_(net.head.weight)
                nn.init.zeros_(net.head.bias)
        self.quadratic = (None if quadratic_degree is None else
                          TimeQuadratic(nx + n_params, n_out, quadratic_degree, nx, dtype=dtype, device=device))
        self.architecture = {"width": int(width), "depth": int(depth), "activation": activation,
                             "actuated": mask.tolist(), "actuated_scale": self.actuated_scale, "final_blend": self.final_blend,
                             "quadratic_degree": quadratic_degree}
        self.register_buffer("x_mean", torch.zeros(nx, **kw))
        self.register_buffer("x_scale", torch.ones(nx, **kw))
        self.register_buffer("p_mean", torch.zeros(n_params, **kw))
        self.register_buffer("p_scale", torch.ones(n_params, **kw))
        self.register_buffer("value_scale", torch.ones((), **kw))

    @property
    def dtype(self) -> torch.dtype:
        return self.x_mean.dtype

    @property
    def device(self) -> torch.device:
        return self.x_mean.device

    def _network_share(self, t: Tensor) -> Tensor:
        """The weight of ``s·N`` in ``V`` at time ``t``: ``τ/t_f`` (additive form) or ``1 − exp(−τ/τ_b)`` (blended form)."""
        tau = self.t_final - t
        return tau / self.t_final if self.final_blend is None else 1 - torch.exp(-tau / self.final_blend)

    def final_weight(self, t: Tensor) -> Tensor | float:
        """The weight of ``h`` in ``V`` at time ``t``: 1 (additive form) or ``exp(−τ/τ_b)`` (blended form)."""
        return 1.0 if self.final_blend is None else torch.exp(-(self.t_final - t) / self.final_blend)

    def fit_normalisation(self, states: Tensor, cost_to_go: Tensor, final: Tensor, params: Tensor | None = None) -> None:
        """Set ``μ, σ_x`` from training ``states (*, nx)``, the value scale ``s`` from sampled costs to go
        and the final costs at the same states (the RMS of what the network adds: ``cost − h`` in the
        additive form, the cost itself in the blended one) and the parameters' ``μ, σ`` from ``params (*, p)``."""
        value_spread = cost_to_go - final if self.final_blend is None else cost_to_go
        flat = states.reshape(-1, self.nx)
        self.x_mean.copy_(flat.mean(0))
        # A coordinate that does not vary in the data (e.g. a fixed start) keeps unit scale.
        self.x_scale.copy_(torch.where(flat.std(0) > 1e-8, flat.std(0), 1.0))
        rms = value_spread.pow(2).mean().sqrt()
        self.value_scale.copy_(torch.where(torch.isfinite(rms) & (rms > 1e-8), rms, 1.0))
        if self.n_params:
            p = params.reshape(-1, self.n_params)
            self.p_mean.copy_(p.mean(0))
            self.p_scale.copy_(torch.where(p.std(0) > 1e-8, p.std(0), 1.0))

    @torch.no_grad()
    def renormalise(self, states: Tensor, value_scale: Tensor | None = None) -> list[nn.Parameter]:
        """Refit ``μ, σ_x`` from ``states (*, nx)`` (and ``s`` to ``value_scale``) keeping the function:
        the first layers absorb the change of input coordinates and the heads that of the value
        scale, so ``V_θ`` is the same before and after. Returns the parameters that changed (their
        optimiser state no longer applies)."""
        flat = states.reshape(-1, self.nx)
        mean, std = flat.mean(0), flat.std(0)
        scale = torch.where(std > 1e-8, std, self.x_scale)
        changed = []
        for mlp, index in ((self.mlp, slice(None)), (self.mlp_unactuated, self.unactuated_index)):
            if mlp is None:
                continue
            first = mlp.hidden[0]
            w = first.weight[:, : mlp.grad_inputs]  # columns of the state inputs
            old_mean, old_scale = self.x_mean[index], self.x_scale[index]
            # W (x − μ)/σ + b = W' (x − μ')/σ' + b' with W' = W σ'/σ, b' = b + W (μ' − μ)/σ.
            first.bias.add_(w @ ((mean[index] - old_mean) / old_scale))
            w.mul_(scale[index] / old_scale)
            changed += [first.weight, first.bias]
            if value_scale is not None:
                mlp.head.weight.mul_(self.value_scale / value_scale)
                mlp.head.bias.mul_(self.value_scale / value_scale)
                changed += [mlp.head.weight, mlp.head.bias]
        if self.quadratic is not None:  # x̂_old = (σ'/σ) x̂_new + (μ' − μ)/σ; the task inputs unchanged
            fixed = self.x_mean.new_zeros(self.n_params)
            self.quadratic.change_inputs(torch.cat((scale / self.x_scale, fixed + 1)), torch.cat(((mean - self.x_mean) / self.x_scale, fixed)),
                                         1.0 if value_scale is None else self.value_scale / value_scale)
            changed += list(self.quadratic.parameters())
        self.x_mean.copy_(mean)
        self.x_scale.copy_(scale)
        if value_scale is not None:
            self.value_scale.copy_(value_scale)
        return changed

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        # The final cost is part of the value: it follows the parameters (.to, .double(), .cuda()),
        # else V = h + … would come back in h's dtype and ∇V in the network's.
        final = self.__dict__.get("final_cost")
        if isinstance(final, TensorHolder) and (final.dtype, final.device) != (self.dtype, self.device):
            self.final_cost = final.to(self.dtype, self.device)
        return out

    def _check_input(self, x: Tensor) -> None:
        check_state_size(x, self.nx)
        if x.dtype != self.dtype or x.device != self.device:
            raise TypeError(f"x is {x.dtype} on {x.device} but the network is {self.dtype} on {self.device}")
        if self.__dict__.get("_final_cost_checked") != (self.dtype, self.device):  # once per dtype and device
            check_compatible(network=self, final_cost=self.final_cost)
            self._final_cost_checked = (self.dtype, self.device)
        # A NaN or infinite state would come back as NaN values and controls, far from its cause.
        check_finite("x", x)

    def _network(self, x: Tensor, t: Tensor, params: Tensor | None, grad: bool,
                 heads: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """``s·τ/t_f·N`` and its ``x``-gradient: ``(F, *B)``, ``(F, *B, nx)``; inputs trusted. With
        ``heads`` (long, broadcastable to the batch ``*B``): each point's own output only, ``(1, *B)``."""
        if t.ndim == 0 and params is None and grad and torch.is_inference_mode_enabled():
            return self._control_step(x, t, heads)
        batch = torch.broadcast_shapes(x.shape[:-1], t.shape, () if params is None else params.shape[:-1])
        own = None if heads is None else heads.expand(batch)
        heads = None if own is None else own.reshape(-1)
        x_hat = ((x - self.x_mean) / self.x_scale).expand(*batch, self.nx)
        rest = [(2 * t / self.t_final - 1).expand(batch).unsqueeze(-1)]
        if params is not None:
            rest.append(((params - self.p_mean) / self.p_scale).expand(*batch, self.n_params))
        factor = (self.value_scale * self._network_share(t)).expand(batch)
        z = torch.cat([x_hat, *rest], -1)
        if self.mlp_unactuated is None:
            out, dx = self._run(self.mlp.layers, z, batch, grad, heads=heads)
        elif torch.is_inference_mode_enabled():  # a control step: the two MLPs as one (half the operations)
            out, dx = self._run(self._summed_layers(), z, batch, grad, heads=heads)
        else:  # training: each MLP its own graph
            out, dx = self._run(self.mlp.layers, z, batch, grad, heads=heads)
            out, dx = self.actuated_scale * out, None if dx is None else self.actuated_scale * dx
            index = self.unactuated_index
            out_u, dx_u = self._run(self.mlp_unactuated.layers, torch.cat([x_hat[..., index], *rest], -1), batch, grad, len(index), heads)
            out = out + out_u
            if grad:
                dx = dx.index_add(-1, self.unactuated_positions, dx_u)
        if self.quadratic is not None:
            q, dq = self.quadratic.forward_and_input_grad(torch.cat([x_hat, *rest[1:]], -1).reshape(-1, self.nx + self.n_params),
                                                          rest[0].reshape(-1))
            q, dq = q.T.reshape(-1, *batch), dq.transpose(0, 1).reshape(-1, *batch, self.nx)
            if own is not None:
                q, dq = own_rows(q, dq, own)
            out = out + q
            if grad:
                dx = dx + dq
        if not grad:
            return factor * out, None
        return factor * out, factor.unsqueeze(-1) * dx / self.x_scale

    def _control_step(self, x: Tensor, t: Tensor, heads: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """:meth:`_network` at one time ``t`` with the input gradient, in inference mode: the MLP of
        :meth:`_folded_layers`, so the normalisation, the time input and the value scale cost no
        operation of their own (at a control step's small batch each costs about as much as a layer)."""
        (w_x, w_t, b_0), *layers = self._folded_layers()
        batch = x.shape[:-1]
        if heads is not None:
            heads = heads.expand(batch).reshape(-1)
        out, dx = mlp_forward_and_input_grad([(w_x, torch.addcmul(b_0, w_t, t)), *layers], self.mlp.activation,
                                             x.reshape(-1, self.nx), self.nx, fused_slope=True, heads=heads)
        out, dx = out.T, dx.transpose(0, 1)  # (F, P), (F, P, nx)
        if self.quadratic is not None:  # the form at this time, in raw coordinates: ½ x̂ᵀAx̂ + bᵀx̂ + c, x̂ = (x − μ)/σ_x
            A, b, c = self.quadratic.at_time(2 * t / self.t_final - 1)
            x_hat = (x.reshape(-1, self.nx) - self.x_mean) / self.x_scale
            s_x, b = x_hat @ A, b.unsqueeze(1)  # A is symmetric: x̂ᵀA = (Ax̂)ᵀ, (F, P, nx)
            form, slope = ((0.5 * s_x + b) * x_hat).sum(-1) + c.unsqueeze(-1), s_x + b
            if heads is not None:  # each point's own form: (1, P), (1, P, nx)
                form, slope = own_rows(form, slope, heads)
            out = out + self.value_scale * form
            dx = dx + slope * (self.value_scale / self.x_scale)
        shape = self._network_share(t)
        return (out * shape).reshape(-1, *batch), (dx * shape).reshape(-1, *batch, self.nx)

    def _folded_layers(self) -> list[tuple[Tensor, Tensor]]:
        """The MLP of a control step (:meth:`_summed_layers` where the value is split) as a function
        of the raw state: ``[(W_x, w_t, b_0), *hidden, head]`` with the first layer's pre-activation
        ``W_x x + w_t t + b_0`` equal to ``W (x̂, t̂) + b`` and the head scaled by ``s``; rebuilt when a
        parameter or a normalisation buffer has changed."""
        buffers = (self.x_mean, self.x_scale, self.value_scale)
        key = (self._parameter_key(), *((b._version, b.data_ptr()) for b in buffers))
        cached = self.__dict__.get("_folded_cache")
        if cached is None or cached[0] != key:
            layers = self.mlp.layers if self.mlp_unactuated is None else self._summed_layers()
            (weight, bias), head = layers[0], layers[-1]
            w_x = weight[:, : self.nx] / self.x_scale  # (x − μ)/σ_x folded in
            w_time = weight[:, self.nx]  # t̂ = 2t/t_f − 1
            first = (w_x, w_time * (2 / self.t_final), bias - w_x @ self.x_mean - w_time)
            cached = self._folded_cache = (key, [first, *layers[1:-1], (self.value_scale * head[0], self.value_scale * head[1])])
        return cached[1]

    def _parameter_key(self) -> tuple:
        """Identifies the parameters' values: an optimiser step or a load bumps a version; a move to
        another dtype or device gives new storage."""
        # Through each layer's parameter dict (a replaced parameter is seen), not module attribute
        # lookups: those cost more than the rest of this check.
        linears = self.__dict__.get("_linears")
        if linears is None:
            nets = (self.mlp,) if self.mlp_unactuated is None else (self.mlp, self.mlp_unactuated)
            linears = self._linears = tuple(layer for net in nets for layer in (*net.hidden, net.head))
        return tuple((w._version, w.data_ptr()) for layer in linears for w in (layer._parameters["weight"], layer._parameters["bias"]))

    def _assemble(self, h: Tensor, dh: Tensor | None, n: Tensor, dn: Tensor | None, t: Tensor) -> tuple[Tensor, Tensor | None]:
        """``V = w h + n`` and ``∇V = w ∇h + ∇n`` with ``w`` the final cost's weight at ``t``."""
        if self.final_blend is None:  # w = 1: no multiplication to pay for
            return h + n, None if dh is None else dh + dn
        w = self.final_weight(t)
        return w * h + n, None if dh is None else w.unsqueeze(-1) * dh + dn

    def _assemble_own(self, h: Tensor, dh: Tensor | None, x: Tensor, t: Tensor, params: Tensor | None, grad: bool,
                      heads: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """:meth:`_assemble` of the final cost ``h, ∇h (F, *B(, nx))`` and the network; with ``heads``
        (and more than one task) of each point's own task only, ``(1, *B(, nx))``."""
        if heads is not None and h.shape[0] > 1:
            h, dh = own_rows(h, dh, heads)
        else:
            heads = None
        return self._assemble(h, dh, *self._network(x, t, params, grad, heads), t)

    def _summed_layers(self) -> list[tuple[Tensor, Tensor]]:
        """:func:`summed_layers` of the two MLPs, rebuilt only when a parameter has changed (an
        optimiser step or a load bumps its version; a move to another dtype or device, its storage)."""
        key = self._parameter_key()
        cached = self.__dict__.get("_summed_cache")
        if cached is None or cached[0] != key:
            n_rest = self.mlp.hidden[0].in_features - self.nx
            columns = torch.cat((self.unactuated_positions, torch.arange(self.nx, self.nx + n_rest, device=self.device)))
            cached = self._summed_cache = (key, summed_layers(self.mlp, self.mlp_unactuated, columns, self.actuated_scale))
        return cached[1]

    def _run(self, layers: list[tuple[Tensor, Tensor]], z: Tensor, batch, grad: bool, grad_inputs: int | None = None,
             heads: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """The MLP ``layers`` on ``z (*B, d)``: ``(F, *B)`` and, with ``grad``, ``∂/∂ẑ (F, *B, grad_inputs)``
        (``nx`` by default); with ``heads (P,)`` (the batch flattened), ``F`` is 1: each point's own output."""
        flat = z.reshape(-1, z.shape[-1])
        if not grad:
            return mlp_forward(layers, self.mlp.activation, flat, heads).T.reshape(-1, *batch), None
        grad_inputs = self.nx if grad_inputs is None else grad_inputs
        out, dz = mlp_forward_and_input_grad(layers, self.mlp.activation, flat, grad_inputs, heads=heads)
        return out.T.reshape(-1, *batch), dz.transpose(0, 1).reshape(-1, *batch, grad_inputs)


def actuated_coordinates(dynamics, x: Tensor) -> Tensor:
    """``(nx,)`` mask of the state coordinates the control enters: the non-zero rows of ``B(x)`` at probe states ``x (*B, nx)``."""
    return (dynamics.control_matrix(x).reshape(-1, dynamics.nx, dynamics.nu) != 0).any(-1).any(0).cpu()


class ValueNetwork(_LearnedValue):
    """One trunk, ``F`` heads: ``V_θ^f(x, t)`` of the ``F`` tasks of ``final_cost``.

    Args:
        final_cost: ``h: (*B, nx) -> (F, *B)`` with ``nx`` and ``n_tasks`` attributes, in the
            network's dtype and device (e.g. :class:`~.._final_costs.DistanceFinalCost`).
        lam: temperature ``λ`` (``log_z = −V/λ``); t_final: the tasks' final time ``t_f``.
        width, depth, activation: each MLP; dtype: float32 by default (torch's default), float64 on request.
        actuated, actuated_scale: the split of the value into unactuated and actuated parts (see
            :class:`_LearnedValue`); ``None``: one MLP on every input.
        final_blend: ``τ_b`` of the blended form (see :class:`_LearnedValue`); ``None``: the additive form.
        quadratic_degree: a learned quadratic form beside the MLPs, its coefficients polynomials of
            this degree in time (see :class:`_LearnedValue`); ``None``: none.
    """

    def __init__(self, final_cost, *, lam: float, t_final: float, width: int = 128, depth: int = 2,
                 activation: str = "silu", actuated=None, actuated_scale: float = 1.0, final_blend: float | None = None,
                 quadratic_degree: int | None = None, dtype=None, device=None):
        super().__init__(final_cost.nx, 0, final_cost.n_tasks, lam=lam, t_final=t_final, width=width, depth=depth,
                         activation=activation, actuated=actuated, actuated_scale=actuated_scale, final_blend=final_blend,
                         quadratic_degree=quadratic_degree, dtype=dtype, device=device)
        self.final_cost = final_cost
        self.n_tasks = int(final_cost.n_tasks)

    def final_value(self, x: Tensor, params: Tensor | None = None) -> Tensor:
        """``h (F, *B)``."""
        return self.final_cost(x)

    def final_value_and_grad(self, x: Tensor, params: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``h (F, *B)`` and ``∇h (F, *B, nx)`` (no parameter gradient): the final cost's closed form where it has one."""
        if hasattr(self.final_cost, "value_and_grad"):
            return self.final_cost.value_and_grad(x)
        return task_gradients(self.final_cost, x, self.n_tasks)

    def value_and_grad_unchecked(self, x: Tensor, t: Tensor, params: Tensor | None = None, grad: bool = True,
                                 heads: Tensor | None = None):
        """:meth:`value_and_grad` on trusted inputs (``grad=False``: no gradient); ``heads`` (long,
        broadcastable to the batch): each point's own task only, ``(1, *B)``."""
        h, dh = self.final_value_and_grad(x) if grad else (self.final_value(x), None)
        return self._assemble_own(h, dh, x, t, None, grad, heads)

    def value_and_grad(self, x: Tensor, t) -> tuple[Tensor, Tensor]:
        """``V (F, *B)`` and ``∇_x V (F, *B, nx)`` at states ``x (*B, nx)`` and times ``t`` in ``[0, t_f]``."""
        self._check_input(x)
        return self.value_and_grad_unchecked(x, check_times(t, self.t_final, x))

    def value(self, x: Tensor, t) -> Tensor:
        """``V (F, *B)``."""
        self._check_input(x)
        return self.value_and_grad_unchecked(x, check_times(t, self.t_final, x), grad=False)[0]

    def log_z(self, x: Tensor, t) -> Tensor:
        """``log Z = −V/λ``: ``(F, *B)``; differentiable in ``x`` (for :class:`~.._gradient.GradientDesirability`)."""
        return -self.value(x, t) / self.lam


class ConditionedValueNetwork(_LearnedValue):
    """One head with the task's parameters ``c`` as an input: ``V_θ(x, t; c)`` for a family of tasks.

    Args:
        final_cost: a family ``h(x; c): (*B, nx), (*B, p) -> (*B,)`` with ``nx`` and ``n_params``
            attributes (e.g. :class:`~.._final_costs.TargetDistanceFinalCost`); the other arguments
            as for :class:`ValueNetwork`.
    """

    def __init__(self, final_cost, *, lam: float, t_final: float, width: int = 128, depth: int = 2,
                 activation: str = "silu", actuated=None, actuated_scale: float = 1.0, final_blend: float | None = None,
                 quadratic_degree: int | None = None, dtype=None, device=None):
        super().__init__(final_cost.nx, final_cost.n_params, 1, lam=lam, t_final=t_final, width=width, depth=depth,
                         activation=activation, actuated=actuated, actuated_scale=actuated_scale, final_blend=final_blend,
                         quadratic_degree=quadratic_degree, dtype=dtype, device=device)
        self.final_cost = final_cost
        self.n_tasks = 1

    def final_value(self, x: Tensor, params: Tensor) -> Tensor:
        """``h (1, *B)``."""
        return self.final_cost(x, params).unsqueeze(0)

    def final_value_and_grad(self, x: Tensor, params: Tensor) -> tuple[Tensor, Tensor]:
        """``h (1, *B)`` and ``∇h (1, *B, nx)``: the final cost's closed form where it has one."""
        if hasattr(self.final_cost, "value_and_grad"):
            h, dh = self.final_cost.value_and_grad(x, params)
            return h.unsqueeze(0), dh.unsqueeze(0)
        with autograd_on():
            xg = ordinary(x).detach().requires_grad_(True)
            h = self.final_cost(xg, params)
            (dh,) = torch.autograd.grad(h.sum(), xg)
        return h.detach().unsqueeze(0), dh.unsqueeze(0)

    def value_and_grad_unchecked(self, x: Tensor, t: Tensor, params: Tensor, grad: bool = True, heads: Tensor | None = None):
        """:meth:`value_and_grad` on trusted inputs (``grad=False``: no gradient); ``heads``: as for
        :meth:`ValueNetwork.value_and_grad_unchecked` (one task: nothing to choose)."""
        h, dh = self.final_value_and_grad(x, params) if grad else (self.final_value(x, params), None)
        return self._assemble_own(h, dh, x, t, params, grad, heads)

    def _check_params(self, params: Tensor, x: Tensor) -> None:
        if params.shape[-1:] != (self.n_params,) or params.dtype != x.dtype or params.device != x.device:
            raise ValueError(f"params must be (*B, p) with p = {self.n_params}, {x.dtype} on {x.device}; "
                             f"got {tuple(params.shape)} {params.dtype} on {params.device}")
        check_finite("params", params)

    def value_and_grad(self, x: Tensor, t, params: Tensor) -> tuple[Tensor, Tensor]:
        """``V (1, *B)`` and ``∇_x V (1, *B, nx)`` for tasks ``params (*B, p)``."""
        self._check_input(x)
        self._check_params(params, x)
        batch = torch.broadcast_shapes(x.shape[:-1], params.shape[:-1])
        return self.value_and_grad_unchecked(x, check_times(t, self.t_final, x, batch), params)

    def tasks(self, params: Tensor) -> TaskValues:
        """The network at ``F`` fixed tasks ``params (F, p)``: an ``F``-task value like :class:`ValueNetwork`."""
        if params.ndim != 2:
            raise ValueError(f"params must be (F, p), got shape {tuple(params.shape)}")
        self._check_params(params, self.x_mean)  # the network's dtype and device
        return TaskValues(self, params)


class TaskValues:
    """A :class:`ConditionedValueNetwork` at ``F`` fixed parameter vectors: ``(F, *B)`` values."""

    def __init__(self, network: ConditionedValueNetwork, params: Tensor):
        # Its own copy: a later in-place change of the caller's tensor must not change its tasks.
        self.network, self.params = network, params.clone()
        self.n_tasks, self.nx, self.lam, self.t_final = params.shape[0], network.nx, network.lam, network.t_final

    @property
    def dtype(self) -> torch.dtype:
        return self.network.dtype

    @property
    def device(self) -> torch.device:
        return self.network.device

    def _expand(self, x: Tensor) -> tuple[Tensor, Tensor]:
        batch = x.shape[:-1]
        params = self.params.reshape(self.n_tasks, *(1,) * len(batch), -1).expand(self.n_tasks, *batch, -1)
        return x.unsqueeze(0).expand(self.n_tasks, *x.shape), params

    def value_and_grad(self, x: Tensor, t) -> tuple[Tensor, Tensor]:
        """``V (F, *B)``, ``∇_x V (F, *B, nx)``."""
        self.network._check_input(x)
        xs, params = self._expand(x)
        v, g = self.network.value_and_grad_unchecked(xs, check_times(t, self.t_final, x), params)
        return v[0], g[0]

    def log_z(self, x: Tensor, t) -> Tensor:
        """``log Z = −V/λ``: ``(F, *B)``, differentiable in ``x``."""
        self.network._check_input(x)
        xs, params = self._expand(x)
        return -self.network.value_and_grad_unchecked(xs, check_times(t, self.t_final, x), params, grad=False)[0][0] / self.lam
