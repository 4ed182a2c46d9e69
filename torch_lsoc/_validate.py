"""Boundary checks for both time settings: each error names what was expected and what came.

Inner code trusts its inputs; these run once per public call. The dtype policy: Python numbers
and lists take the dtype and device of what they are combined with (torch's default dtype where
there is nothing); a tensor of another dtype or device is refused, naming both, never cast or
moved. Tolerances that depend on the dtype are named here, keyed by dtype.
"""

from __future__ import annotations

import copy
import math
import numbers

import torch
from torch import Tensor
from torch._C._functorch import is_functorch_wrapped_tensor
from torch.autograd import forward_ad

FLOATS = (torch.float32, torch.float64)
# Named tolerances, keyed by dtype: what each bounds is said where it is used.
TOLERANCES = {
    "row_sum": {torch.float32: 1e-5, torch.float64: 1e-10},  # |Σ_x' P(x'|x) − 1| of a passive matrix
    "solve": {torch.float32: 1e-5, torch.float64: 1e-12},  # a solver's change in log Z, relative to 1 + |log Z|
    "evaluate": {torch.float32: 1e-6, torch.float64: 1e-13},  # policy evaluation's GMRES residual, relative
    "checkpoint_probe": {torch.float32: 1e-4, torch.float64: 1e-9},  # a reloaded network's outputs, relative
    "saved_problem": {torch.float32: 1e-6, torch.float64: 1e-10},  # saved components' problem against the given one
}


def tolerance(name: str, dtype: torch.dtype) -> float:
    """The named tolerance for ``dtype`` (float32 or float64)."""
    return TOLERANCES[name][dtype]


class TensorHolder:
    """A plain class whose floating tensors share one dtype and device; ``to`` returns a moved copy."""

    def _floating_tensors(self):
        for value in vars(self).values():
            if isinstance(value, Tensor) and value.is_floating_point():
                yield value
            elif isinstance(value, TensorHolder):
                yield from value._floating_tensors()
            elif isinstance(value, (list, tuple)):
                for item in value:
                    if isinstance(item, TensorHolder):
                        yield from item._floating_tensors()

    def _only(self, attribute: str):
        found = {getattr(t, attribute) for t in self._floating_tensors()}
        if len(found) > 1:
            raise TypeError(f"{type(self).__name__} mixes {attribute}s {sorted(map(str, found))}: build its parts with one {attribute}")
        return next(iter(found), None)

    @property
    def dtype(self) -> torch.dtype | None:
        """The one dtype of its floating tensors (``None`` without any); mixed dtypes are an error."""
        return self._only("dtype")

    @property
    def device(self) -> torch.device | None:
        return self._only("device")

    def to(self, dtype: torch.dtype | None = None, device=None):
        """A copy with every floating tensor cast to ``dtype`` and every tensor moved to ``device``."""
        new = copy.copy(self)
        for name, value in vars(self).items():
            setattr(new, name, _moved(value, dtype, device))
        return new


def _moved(value, dtype, device):
    if isinstance(value, Tensor):
        return value.to(device=device, dtype=dtype if value.is_floating_point() else None)
    if isinstance(value, TensorHolder):
        return value.to(dtype, device)
    if isinstance(value, (list, tuple)) and any(isinstance(v, TensorHolder) for v in value):
        return type(value)(_moved(v, dtype, device) for v in value)
    return value


def as_float(name: str, value, dtype=None, device=None) -> Tensor:
    """``value`` as a float32/float64 tensor of ``dtype`` and ``device`` (where given).

    Numbers and lists are made with ``dtype`` (torch's default without one) on ``device``; a tensor
    must already be floating and of that dtype and device: anything else is a ``TypeError``.
    """
    if not isinstance(value, Tensor):
        return torch.as_tensor(value, dtype=dtype or torch.get_default_dtype(), device=device)
    check_dtype(name, value)
    if dtype is not None and value.dtype != dtype:
        raise TypeError(f"{name} is {value.dtype}, expected {dtype}: build it in {dtype}")
    if device is not None and value.device != _resolved(device):
        raise TypeError(f"{name} is on {value.device}, expected {_resolved(device)}: build it there")
    return value


def _resolved(device) -> torch.device:
    """``device`` with its index filled in (``"cuda"`` is the current ``cuda:0``), as a tensor reports it."""
    if isinstance(device, torch.device) and (device.type == "cpu" or device.index is not None):
        return device  # already as a tensor reports it: no allocation on the hot path
    return torch.empty(0, device=device).device


def check_dtype(name: str, tensor: Tensor) -> None:
    if tensor.dtype not in FLOATS:
        raise TypeError(f"{name} must be float32 or float64, got {tensor.dtype}")


def check_like(t: Tensor, name: str, ref_dtype: torch.dtype, ref_device: torch.device, ref_name: str = "P") -> None:
    """``t`` has the reference dtype and device, or a ``TypeError`` names both."""
    if t.dtype != ref_dtype or t.device != ref_device:
        raise TypeError(f"{name} is {t.dtype} on {t.device}, but {ref_name} is {ref_dtype} on {ref_device}: convert one of them")


def check_shape(name: str, tensor: Tensor, expected: tuple, what: str = "") -> None:
    """Raise naming ``expected`` (ints, or None for any size) and the actual shape."""
    ok = tensor.ndim == len(expected) and all(e is None or e == a for e, a in zip(expected, tensor.shape, strict=True))
    if not ok:
        shown = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ("," if len(expected) == 1 else "") + ")"
        raise ValueError(f"{name} must have shape {shown}{what}, got {tuple(tensor.shape)}")


def check_state_size(x: Tensor, nx: int) -> None:
    """``x`` is ``(*B, nx)``, or a ValueError names both."""
    if x.ndim == 0 or x.shape[-1] != nx:
        raise ValueError(f"x must have shape (*B, nx) with nx = {nx}, got {tuple(x.shape)}")


def check_finite(name: str, tensor: Tensor) -> None:
    finite = torch.isfinite(tensor)
    if not bool(finite.all()):
        index = tuple(int(i) for i in (~finite).nonzero()[0])
        raise ValueError(f"{name} must be finite, got {tensor[index].item()} at index {index}")


def is_integer(value) -> bool:
    """An int, or a float with an integral value (``5.0``): never a bool, never a truncation."""
    if isinstance(value, Tensor) and value.ndim == 0:
        value = value.item()
    if isinstance(value, bool):
        return False
    if isinstance(value, numbers.Integral):
        return True
    return isinstance(value, numbers.Real) and math.isfinite(value) and float(value).is_integer()


def check_positive_int(name: str, value) -> int:
    """``value`` as an ``int``: a ValueError naming ``name`` unless it is a whole number > 0
    (``5`` or ``5.0``; never a bool, ``None``, NaN, ``inf`` or ``"5"``)."""
    if not is_integer(value) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def grid_steps(t_final: float, dt: float, name: str) -> int:
    """The number of steps of ``dt`` in ``[0, t_final]``; a clear error where ``t_final`` is not a multiple of it."""
    n_steps = round(t_final / dt)
    if n_steps < 1 or abs(n_steps * dt - t_final) > 1e-9 * t_final:
        raise ValueError(f"t_final = {t_final} must be a positive multiple of {name} = {dt}")
    return n_steps


def check_positive_float(name: str, value) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be finite and positive, got {value!r}")
    return value


def check_compatible(**objects) -> None:
    """All named tensors/holders share one dtype and device (objects without tensors, e.g. plain callables, match anything)."""
    seen: tuple[str, torch.dtype, torch.device] | None = None
    for name, obj in objects.items():
        if obj is None:
            continue
        dtype, device = getattr(obj, "dtype", None), getattr(obj, "device", None)
        if dtype is None:
            continue
        if seen is None:
            seen = (name, dtype, device)
            continue
        if dtype != seen[1]:
            raise TypeError(f"dtype mismatch: {seen[0]} is {seen[1]} but {name} is {dtype}")
        if device != seen[2]:
            raise TypeError(f"device mismatch: {seen[0]} is on {seen[2]} but {name} is on {device}")


def noise_matrix(name: str, value, nu: int, dtype=None, device=None, allow_zero: bool = False) -> Tensor:
    """A ``(nu,)`` per-channel or ``(nu, nu)`` noise gain as a ``(nu, nu)`` matrix, checked.

    Per-channel values must be positive (non-negative with ``allow_zero``); a full matrix must be
    non-singular (any matrix, with ``allow_zero``) and finite.
    """
    sigma = as_float(name, value, dtype, device)
    if sigma.ndim == 0:
        sigma = sigma.expand(nu)
    if sigma.ndim == 1:
        check_shape(name, sigma, (nu,), " (one value per control channel)")
        check_finite(name, sigma)
        low = sigma.min().item()
        if low < 0 or (low == 0 and not allow_zero):
            kind = "non-negative" if allow_zero else "positive"
            raise ValueError(f"{name} must be {kind} on every control channel, got {sigma.tolist()}")
        return torch.diag(sigma)
    check_shape(name, sigma, (nu, nu))
    check_finite(name, sigma)
    if not allow_zero and torch.linalg.matrix_rank(sigma).item() < nu:
        raise ValueError(f"{name} must be non-singular (positive noise on every channel), got {sigma.tolist()}")
    return sigma


def as_vector(name: str, value, n: int, like: Tensor, what: str) -> Tensor:
    """``value`` as a finite ``(n,)`` tensor like ``like`` (a scalar is broadcast); ``what`` names
    the entries in the error, e.g. " (one per task)"."""
    out = as_float(name, value, like.dtype, like.device)
    out = out.expand(n) if out.ndim == 0 else out
    check_shape(name, out, (n,), what)
    check_finite(name, out)
    return out


def untracked(*tensors: Tensor | None) -> bool:
    """No autograd tracks ``tensors`` (``None`` entries skipped), in reverse or forward mode
    (``torch.func``'s transforms included): only then may an ``out=`` take their memory, which
    autograd refuses or, for a saved tensor, finds changed at backward.

    ``False`` inside a ``torch.compile`` trace: there the hot paths take the plain functional forms
    they take under autograd (no ``out=`` into views, no kept buffers, no host syncs for settled
    shifts), which the compiler fuses and plans memory for itself."""
    if torch.compiler.is_compiling():
        return False
    for t in tensors:  # a plain loop: the hot paths ask this a dozen times a control update
        if t is not None and t.requires_grad:
            return False
    return not forward_tracked(*tensors)


def forward_tracked(*tensors: Tensor | None) -> bool:
    """Whether a forward-mode dual or a ``torch.func`` transform carries any of ``tensors``: those
    report ``requires_grad=False`` but refuse ``out=`` writes all the same. A dual exists only
    inside a ``forward_ad.dual_level``, so outside one no tangent is looked up. ``True`` inside a
    ``torch.compile`` trace, for the reason :func:`untracked` is ``False`` there."""
    if torch.compiler.is_compiling():
        return True
    dual = forward_ad._current_level >= 0
    for t in tensors:
        if t is not None and (is_functorch_wrapped_tensor(t) or (dual and forward_ad.unpack_dual(t).tangent is not None)):
            return True
    return False


def refuse_tracked(name: str, *tensors: Tensor | None) -> None:
    """Raise, naming ``name``, where autograd or a ``torch.func`` transform carries ``tensors``
    (see :func:`untracked`), for inputs that the discrete solvers take as plain numbers: what
    carries them, and what to pass instead."""
    if torch.compiler.is_compiling():  # untracked() says False for every tensor of a trace: ask only for grad
        tensors = tuple(t for t in tensors if t is not None and t.requires_grad)
    if untracked(*tensors) or not tensors:
        return
    if any(t is not None and is_functorch_wrapped_tensor(t) for t in tensors):
        raise ValueError(f"{name} is under a torch.func transform (vmap, grad, jvp), which the discrete solvers do not "
                         "support: they take a batch of tasks as h of shape (F, *state_shape), and do not "
                         "differentiate their inputs")
    if any(t is not None and t.requires_grad for t in tensors):
        raise ValueError(f"{name} requires grad, but the discrete solvers do not differentiate their inputs: detach {name} (its tensors)")
    raise ValueError(f"{name} carries a forward-mode tangent, but the discrete solvers do not differentiate their inputs: "
                     f"pass its primal (forward_ad.unpack_dual({name}).primal)")
