"""Applying the joint passive operator in log space: ``log G[Z](x̄) = log Σ_x̄' p̄(x̄'|x̄) Z(x̄')``.

Joint fast path first: shift ``log_v`` once per task (its max; in float32, once a shift at the max
has failed, 80 below it, so the largest term is ``e^80``), ``exp`` (floored at ``e^-650``; f32 ``e^-78``), apply every member's
factor in linear space (a dense matmul, a gathered sum, or for a :class:`GridStencil` on large
tensors 5 shifted multiply-adds), ``log``, unshift: one exp and one log per state and product (a
float64 fixed-point run whose iterate has no ``-inf`` keeps the linear product and skips the exp:
:mod:`._linear_sweeps`). A
floored term adds at most ``e^-650`` to a sum, so wherever the sum is above ``e^-550`` (f32:
``e^-58``) the result is exact to ``e^-100`` (f32: ``e^-20``) relative; a smaller sum is exact only
where no joint successor is finite (``-inf``). A float32 tensor whose values spread too far for
that is then tried in float64, and anywhere else the product is recomputed mode by mode (one
member's factor at a time):

- fast: shift every fibre (the ``S_a`` states that differ only in this member) by its max,
  ``exp``, multiply by the factor in linear space, ``log``, unshift.
- exact: where the linear sum fell below ``e^-600`` (float64; ``e^-60`` float32) the shift may
  have underflowed a successor that matters (a fibre can span 10⁵ in log: docs/math.md §1), so those
  states are recomputed as a logsumexp over their own successors (gathered; for a stencil the 5
  shifted terms, block by block), which is exact per state, or set to ``-inf`` where no
  successor is finite. Above that threshold a term floored at ``e^-700`` (f32: ``e^-80``) is
  < e⁻¹⁰⁰ (f32: e⁻²⁰) of the sum.

Full-size outputs come from a :class:`Buffers` pool that a solver keeps across sweeps (a fresh
multi-MB tensor per mode costs page faults on every sweep).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .._cpu_kernels import exp_, log_
from ._passive import KroneckerPassive, PassiveFactor
from ._stencil import GridStencil
from ._support import any_successor, successor_in

# Elements in one gathered (successors × slice) buffer: bounds the temporary memory of a mode
# product to about 8 bytes × this in float64, whatever the joint state size.
CHUNK_ELEMENTS = 1 << 23
# Factors up to this many states are applied by a dense matmul (faster than gathers there).
# A stencil factor with at most DENSE_MAX_STATES states is applied like a general one on the
# per-mode path, as a dense matmul: on 4 agents × 7×7 from -inf, where the early sweeps repair most
# states, the whole solve took 463 s with the stencil's blockwise repair against 314 s for the
# gathered repair (both under load).
DENSE_MAX_STATES = 128
SAFE_LOG_SUM = {torch.float32: -60.0, torch.float64: -600.0}
# Above this fraction of states to repair, one chunked gathered pass over all states is cheaper.
REPAIR_ALL_FRACTION = 0.05
EXP_FLOOR = {torch.float32: -80.0, torch.float64: -700.0}
# Elements of one block of the per-mode stencil path on CPU (whole fibres): a block is repaired
# only if it has a small sum. Not smaller: on a busy 2-core machine every op's parallel region
# can wait milliseconds for its second thread (measured: 2^16-element blocks made a product
# 10× slower). On other devices a block is the whole tensor (a per-block check would be a sync).
STENCIL_BLOCK = 1 << 20
# The joint fast path applies a stencil factor as 5 shifted multiply-adds per block of
# JOINT_STENCIL_BLOCK elements (whole fibres; on CPU, so that the 5 passes over a block stay in
# cache) once the tensor has JOINT_STENCIL_MIN elements; a smaller factor on a smaller tensor, or
# off the CPU (where one matmul is one kernel against five passes; not measured), by one dense
# matmul (one operation against five per block). Measured on the idle 2-core machine, float64,
# 4 agents × 7×7 (23 M elements), each of the 4 mode products: 50-83 ms as a matmul, 54-93 ms as
# 5 passes over the whole tensor, 32-48 ms in blocks of 2^19 (2^15: 97-106 ms, the ops' parallel
# regions dominate; 2^21: 51-85 ms); float32 22-26 ms against 32-43 ms. On the paper's subsystem
# (3 × 25 cells, 2 threads, the whole solve, best of 6 interleaved) the stencil products won from
# F = 16 tasks (2.5·10^5 elements: 59 against 67 ms; F = 32: 83 against 107 ms; F = 64: 154
# against 206 ms); at F = 8 the two tied (28 ms).
JOINT_STENCIL_BLOCK = 1 << 19
JOINT_STENCIL_MIN = 1 << 17
# Full-size tensors a Buffers pool keeps for reuse.
POOL_SIZE = 4
# The joint fast path's floor and threshold (module docstring). The floor leaves room for a few
# factors of small weights before a floored term turns subnormal (slow, and negligible anyway).
# After m failures in a row the joint path is skipped for 2^m - 1 calls (at most JOINT_MAX_SKIP).
JOINT_EXP_FLOOR = {torch.float32: -78.0, torch.float64: -650.0}
JOINT_SAFE_LOG_SUM = {torch.float32: -58.0, torch.float64: -550.0}
# Where float32's joint path cannot hold a task's spread at its max, that task's shift moves this far
# below its max: the largest term is then e^80 (float32's largest is e^88.7, and a product with
# stochastic factors never exceeds its largest term), so it trusts sums down to e^-138 of the max
# instead of e^-58. Only then, and only for that task: the shifted arguments and logs near 80 round
# to its ulp (7.6e-6, 36-55 roundings of a log_z near 0 measured per product), which the solvers'
# error floors count. float64 needs no headroom.
JOINT_HEADROOM = 80.0
JOINT_MAX_SKIP = 63


class ProductRounding(NamedTuple):
    """How far the last product's roundings can reach beyond the dtype's own (read by the solvers'
    error floor, ``shift_rounding``): its arguments ``log_v - s`` and logs round to ``eps |log - s|``
    for the shift ``s``, and a sum is trusted only within ``reach`` nats of it.

    ``below_max``: how far below each task's max the shift lay (a number, or one per task);
    ``reach``: the most ``|log - s|`` of a trusted sum, summed over the mode products where the
    product went mode by mode (each below its own fibre's max), ``inf`` before any product;
    ``eps``: the rounding unit of the products' arithmetic (float64's where float32 went wide;
    ``None``: the dtype's).
    """

    below_max: Tensor | float = 0.0
    reach: float = math.inf
    eps: float | None = None


# Before any log-space product: a shift's rounding unbounded by any reach.
NO_PRODUCT = ProductRounding()
# The joint products' roundings at each task's max, and in float64 for float32 (see ProductRounding).
_JOINT_AT_MAX = {dtype: ProductRounding(0.0, -safe) for dtype, safe in JOINT_SAFE_LOG_SUM.items()}
_WIDE = ProductRounding(0.0, -JOINT_SAFE_LOG_SUM[torch.float64], torch.finfo(torch.float64).eps)


class Buffers:
    """A pool of full-size scratch tensors, reused across mode products and sweeps.

    ``take(like, dtype=None)`` returns a contiguous tensor shaped like ``like``, of its dtype or
    ``dtype`` (a pooled one if it fits);
    ``give(t)`` hands one back: its owner must not read it afterwards.
    """

    def __init__(self):
        self.free: list[Tensor] = []
        self.joint_misses = 0  # consecutive failures of the joint fast path
        self.joint_skip = 0  # calls left that go straight to the per-mode path
        self.go_wide = False  # float32 only: the joint path runs in float64
        # float32 only: JOINT_HEADROOM for each leading index (shaped like its max) whose shift at
        # the max has failed, 0 for the others; 0.0 while none has.
        self.headroom: Tensor | float = 0.0
        self.rounding = NO_PRODUCT  # the last product's

    def take(self, like: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        dtype = like.dtype if dtype is None else dtype
        for i, t in enumerate(self.free):
            if t.shape == like.shape and t.dtype == dtype and t.device == like.device:
                return self.free.pop(i)
        return torch.empty(like.shape, dtype=dtype, device=like.device)

    @property
    def wide(self) -> Buffers:
        """A pool of its own for float64 copies of float32 tensors (mixed in one pool they would
        keep evicting each other)."""
        if "_wide" not in self.__dict__:
            self._wide = Buffers()
        return self._wide

    def give(self, t: Tensor) -> None:
        if len(self.free) < POOL_SIZE:
            self.free.append(t)



def finite(log_v: Tensor) -> Tensor:
    """``isfinite`` of a log-space tensor, whose entries are finite or ``-inf`` (never NaN or
    ``+inf``): one comparison, where ``torch.isfinite`` takes four passes (measured 21 against
    161 ms on 23 M doubles)."""
    return log_v > -math.inf

def _linear_product(factor: PassiveFactor, values: Tensor, dense: Tensor | None, out: Tensor | None = None) -> Tensor:
    """``Σ_x' p(x'|x) values[:, x', :]`` for ``values (pre, S, post)``, in linear space, into
    ``out`` (contiguous, shaped like ``values``) where given. A fresh full-size output costs page
    faults on every call: on 23 M doubles the matmul took 0.24 s into a fresh one, 0.06 s into a reused one."""
    pre, n, post = values.shape
    if dense is not None:
        # mm and bmm directly: matmul's broadcasting costs about 5 µs a call, a tenth of a product
        # on the paper's subsystem (2 × 25³ elements).
        if post == 1:  # last mode: one GEMM, not `pre` tiny matrix-vector products
            return torch.mm(values.view(pre, n), dense.T, out=None if out is None else out.view(pre, n)).view(pre, n, 1)
        if pre == 1:
            return torch.mm(dense, values.view(n, post), out=None if out is None else out.view(n, post)).view(1, n, post)
        return torch.bmm(dense.expand(pre, n, n), values, out=out)
    d = factor.max_successors
    index = factor.successors.reshape(-1)
    p = factor.log_p.exp().reshape(1, n, d, 1)
    out = torch.empty_like(values) if out is None else out
    step = max(1, CHUNK_ELEMENTS // (n * d * pre))
    for j in range(0, post, step):
        block = values[:, :, j : j + step]
        out[:, :, j : j + step] = (block.index_select(1, index).view(pre, n, d, -1) * p).sum(2)
    return out


def _exact_at(factor: PassiveFactor, v: Tensor, flat_positions: Tensor) -> Tensor:
    """Gathered logsumexp at flat positions of ``v (pre, S, post)``; exact per state."""
    _, n, post = v.shape
    state = (flat_positions // post) % n
    base = flat_positions - state * post  # the position with this state index set to 0
    gathered = v.reshape(-1)[base[:, None] + factor.successors[state] * post] + factor.log_p[state]
    return torch.logsumexp(gathered, dim=1)


def _exact_all(factor: PassiveFactor, v: Tensor) -> Tensor:
    """Gathered logsumexp at every position of ``v (pre, S, post)``, in bounded chunks."""
    pre, n, post = v.shape
    d = factor.max_successors
    index = factor.successors.reshape(-1)
    log_p = factor.log_p.reshape(1, n, d, 1)
    out = torch.empty_like(v)
    step = max(1, CHUNK_ELEMENTS // (n * d * post))
    inner = post if step > 1 or n * d * post <= CHUNK_ELEMENTS else max(1, CHUNK_ELEMENTS // (n * d))
    for i in range(0, pre, step):
        for j in range(0, post, inner):
            block = v[i : i + step, :, j : j + inner]
            gathered = block.index_select(1, index).view(block.shape[0], n, d, block.shape[2])
            out[i : i + step, :, j : j + inner] = torch.logsumexp(gathered + log_p, dim=2)
    return out


def log_apply_factor(log_v: Tensor, factor: PassiveFactor, dim: int, dense: Tensor | None = None,
                     buffers: Buffers | None = None) -> Tensor:
    """``logsumexp_{x'} (log p(x'|x) + log_v[..., x', ...])`` along ``dim``; same shape out (taken
    from ``buffers`` where given)."""
    shape = log_v.shape
    n = factor.n_states
    v = log_v.reshape(math.prod(shape[:dim]), n, math.prod(shape[dim + 1 :]))
    shift = v.amax(1, keepdim=True)
    shift = torch.where(finite(shift), shift, 0)
    e, target = (None, None) if buffers is None else (buffers.take(log_v).view(v.shape), buffers.take(log_v).view(v.shape))
    # Floored so exp stays a normal number (subnormal arithmetic is ~100× slower); a floored
    # term is < e^(FLOOR - SAFE) of any sum that is not repaired below.
    e = exp_(torch.sub(v, shift, out=e).clamp_min_(EXP_FLOOR[log_v.dtype]))
    linear_sum = _linear_product(factor, e, dense, target)
    if buffers is not None:
        buffers.give(e.view(shape))
    safe_sum = math.exp(SAFE_LOG_SUM[log_v.dtype])
    small = linear_sum.amin().item() < safe_sum  # one reduction instead of a mask, usually
    unsafe = linear_sum < safe_sum if small else None
    out = log_(linear_sum).add_(shift)
    if small and int(unsafe.sum()) <= REPAIR_ALL_FRACTION * unsafe.numel():
        # A few: each recomputed from its own successors (-inf where none is finite), with no
        # further pass over the whole tensor.
        positions = unsafe.reshape(-1).nonzero().squeeze(1)
        out.view(-1)[positions] = _exact_at(factor, v, positions)
    elif small:
        # Many, most of them states with no finite successor yet (early sweeps from -inf): one
        # indicator product tells them apart from true underflows.
        has_finite_successor = _linear_product(factor, finite(v).to(v.dtype), dense) > 0
        out.masked_fill_(unsafe & ~has_finite_successor, -math.inf)
        repair = unsafe & has_finite_successor
        count = int(repair.sum())
        if count > REPAIR_ALL_FRACTION * repair.numel():
            out = torch.where(repair, _exact_all(factor, v), out)
        elif count:
            positions = repair.reshape(-1).nonzero().squeeze(1)
            out.view(-1)[positions] = _exact_at(factor, v, positions)
    return out.view(shape)


def _blocks(v: Tensor, block: int | None = None) -> tuple[int, list[tuple[slice, slice]]]:
    """Blocks of whole fibres of ``v (pre, S, post)`` of about ``block`` elements (default
    :data:`STENCIL_BLOCK`; off the CPU the whole tensor): their size and ``(pre, post)`` slices."""
    pre, n, post = v.shape
    block = (STENCIL_BLOCK if block is None else block) if v.device.type == "cpu" else v.numel()
    rows = max(1, block // (n * post))
    width = post if rows > 1 else max(1, min(post, block // n))
    slices = [(slice(i, i + rows), slice(j, j + width)) for i in range(0, pre, rows) for j in range(0, post, width)]
    return min(rows, pre) * n * width, slices


def stencil_apply_factor(log_v: Tensor, factor: GridStencil, dim: int, out: Tensor) -> Tensor:
    """:func:`log_apply_factor` for a stencil factor, written into ``out`` (shaped like ``log_v``)."""
    shape, n = log_v.shape, factor.n_states
    pre, post = math.prod(shape[:dim]), math.prod(shape[dim + 1 :])
    v, o = log_v.reshape(pre, n, post), out.view(pre, n, post)
    size, blocks = _blocks(v)
    scratch = v.new_empty(3, size)
    floor, safe_sum = EXP_FLOOR[log_v.dtype], math.exp(SAFE_LOG_SUM[log_v.dtype])
    for i, j in blocks:
        vb, ob = v[i, :, j], o[i, :, j]
        e, s, t = (buf[: vb.numel()].view(vb.shape) for buf in scratch)
        shift = torch.nan_to_num_(vb.amax(1, keepdim=True), neginf=0.0)
        exp_(torch.sub(vb, shift, out=e).clamp_min_(floor))
        factor.linear_product(e, s)
        small = s.amin().item() < safe_sum
        unsafe = s < safe_sum if small else None
        torch.add(log_(s), shift, out=ob)
        if small:
            # As in the general path: most small sums are states with no finite successor yet.
            reached = any_successor(finite(vb), factor, 1)
            ob.masked_fill_(unsafe & ~reached, -math.inf)
            repair = unsafe & reached
            if bool(repair.any()):
                torch.where(repair, factor.log_product(vb, e, s, t), ob, out=ob)
    return out


def _joint_linear(e: Tensor, passive: KroneckerPassive, lead: int, buffers: Buffers) -> Tensor:
    """``Σ_ȳ p̄(ȳ|x̄) e(ȳ)`` mode by mode in linear space; ``e`` (owned) goes back to ``buffers``."""
    shape = e.shape
    large_on_cpu = e.device.type == "cpu" and e.numel() >= JOINT_STENCIL_MIN
    pre, post = math.prod(shape[:lead]), math.prod(shape[lead:])
    for factor in passive.factors:
        n = factor.n_states
        post //= n
        target = buffers.take(e).view(pre, n, post)
        if isinstance(factor, GridStencil) and (n > DENSE_MAX_STATES or large_on_cpu):
            source = e.view(pre, n, post)
            for i, j in _blocks(source, JOINT_STENCIL_BLOCK)[1]:
                factor.linear_product(source[i, :, j], target[i, :, j])
            out = target
        elif n <= DENSE_MAX_STATES:
            out = _linear_product(factor, e.view(pre, n, post), factor.dense(), target)
        else:
            out = _linear_product(factor, e.view(pre, n, post), None, target)
        buffers.give(e)
        e = out.view(shape)
        pre *= n
    return e


def _joint_apply(log_v: Tensor, passive: KroneckerPassive, buffers: Buffers, headroom: Tensor | float = 0.0):
    """The fast path with one shift per leading index for the whole joint product, ``headroom``
    below its max (a number, or one per leading index shaped like the max): ``(product, None)``, or
    ``(None, failed)`` where some sum is too small to trust, ``failed`` marking the leading indices
    (shaped like the max) that have one (the caller then takes the per-mode path)."""
    lead = log_v.ndim - len(passive.factors)
    shift = torch.nan_to_num_(log_v.amax(tuple(range(lead, log_v.ndim)), keepdim=True), neginf=0.0)
    if isinstance(headroom, Tensor) or headroom:
        shift.sub_(headroom)
    e = exp_(torch.sub(log_v, shift, out=buffers.take(log_v)).clamp_min_(JOINT_EXP_FLOOR[log_v.dtype]))
    linear_sum = _joint_linear(e, passive, lead, buffers)
    safe_sum = math.exp(JOINT_SAFE_LOG_SUM[log_v.dtype])
    if not linear_sum.amin().item() < safe_sum:
        return log_(linear_sum).add_(shift), None
    # A small sum is exact where no joint successor is finite (-inf, e.g. not yet reached from
    # a start at -inf): only the others need the per-mode path.
    unsafe = linear_sum < safe_sum
    failed = (unsafe & successor_in(finite(log_v), passive)).flatten(lead).any(-1).view(shift.shape)
    if bool(failed.any()):
        buffers.give(linear_sum)
        return None, failed
    return log_(linear_sum).add_(shift).masked_fill_(unsafe, -math.inf), None


def _narrow_joint_apply(log_v: Tensor, passive: KroneckerPassive, buffers: Buffers) -> Tensor | None:
    """:func:`_joint_apply` in ``log_v``'s dtype; ``None`` as there. In float32 a leading index
    whose sums at its max cannot be trusted is shifted :data:`JOINT_HEADROOM` below it from then on
    (its values only spread further), and the product is retried once; the others keep their shift
    at the max, and its rounding. ``None`` where an index with the headroom fails too."""
    headroom = buffers.headroom
    lead_shape = log_v.shape[: log_v.ndim - len(passive.factors)] + (1,) * len(passive.factors)
    if isinstance(headroom, Tensor) and headroom.shape != lead_shape:  # another batch on the same pool: not its tasks'
        headroom = buffers.headroom = 0.0
    out, failed = _joint_apply(log_v, passive, buffers, headroom)
    if out is not None or log_v.dtype != torch.float32:
        return out
    had = headroom > 0 if isinstance(headroom, Tensor) else torch.zeros_like(failed)
    if bool((failed & had).any()):
        return None
    buffers.headroom = (failed | had).to(log_v.dtype).mul_(JOINT_HEADROOM)
    return _joint_apply(log_v, passive, buffers, buffers.headroom)[0]


def _wide_joint_apply(log_v: Tensor, passive: KroneckerPassive, buffers: Buffers) -> Tensor | None:
    """:func:`_joint_apply` of a float32 ``log_v`` computed in float64, rounded back; ``None`` as there.

    float32's ``exp`` spans about 87 nats, and the fast path trusts 58 of them: once a sweep's
    values spread wider than that (4 agents on 7×7: 166 nats between a task's best and worst
    state), most sums are too small to trust. float64 trusts 550 and costs one conversion each
    way, against the per-mode path's fibre-wise shifts and repairs (measured: 0.75 s against 1.8 s
    a sweep there).
    """
    wide = buffers.wide
    if wide.__dict__.get("source") is not passive:  # the float64 factors, built once per solve
        wide.source, wide.passive = passive, passive.to(dtype=torch.float64)
    v = wide.take(log_v, dtype=torch.float64).copy_(log_v)
    out = _joint_apply(v, wide.passive, wide)[0]
    wide.give(v)
    if out is None:
        return None
    narrow = buffers.take(log_v).copy_(out)
    wide.give(out)
    return narrow


def log_passive_apply(log_v: Tensor, passive: KroneckerPassive, buffers: Buffers | None = None) -> Tensor:
    """``log G[exp(log_v)]`` over the trailing ``k`` state dims of ``log_v (*B, S_1..S_k)``.

    Memory stays O(size of log_v) plus bounded chunks. The result is a new tensor (taken from
    ``buffers`` if given; intermediate ones go back there). ``buffers`` also remembers how the
    joint fast path fared, so that a solver stops trying it on problems where it keeps failing.
    """
    buffers = Buffers() if buffers is None else buffers
    if buffers.joint_skip == 0:
        # Once float32's range has failed, the values only spread further: the headroom, then
        # float64, from then on.
        out = None if buffers.go_wide else _narrow_joint_apply(log_v, passive, buffers)
        if out is not None:
            headroom = buffers.headroom
            buffers.rounding = (ProductRounding(headroom.reshape(-1), max(-JOINT_SAFE_LOG_SUM[log_v.dtype], JOINT_HEADROOM))
                                if isinstance(headroom, Tensor) else _JOINT_AT_MAX[log_v.dtype])
        elif log_v.dtype == torch.float32:
            buffers.go_wide = True
            out = _wide_joint_apply(log_v, passive, buffers)
            buffers.rounding = _WIDE
        if out is not None:
            buffers.joint_misses = 0
            return out
        buffers.joint_misses += 1
        buffers.joint_skip = min(JOINT_MAX_SKIP, 2**buffers.joint_misses - 1)
    else:
        buffers.joint_skip -= 1
    k = len(passive.factors)
    lead = log_v.ndim - k
    buffers.rounding = ProductRounding(0.0, -k * SAFE_LOG_SUM[log_v.dtype])
    owned = None
    for a, factor in enumerate(passive.factors):
        if isinstance(factor, GridStencil) and factor.n_states > DENSE_MAX_STATES:
            out = stencil_apply_factor(log_v, factor, lead + a, buffers.take(log_v))
        else:
            dense = factor.dense() if factor.n_states <= DENSE_MAX_STATES else None
            out = log_apply_factor(log_v, factor, lead + a, dense, buffers)
        if owned is not None:
            buffers.give(owned)
        log_v = owned = out
    return log_v
