"""Optimal and composite controls at given joint states, and the central agent's local marginal.

A joint state batch is ``states (B, k)``: one state index per member. Controls are
log-probabilities over the successor combinations ``(D_1..D_k)`` (each member's padded successor
list, :class:`PassiveFactor`); ``successors[a] (B, D_a)`` maps member ``a``'s slot to its next state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .._compose import check_log_weights, compose_log_z, log_mixing_weights
from .._validate import check_like, is_integer
from ._passive import KroneckerPassive, as_passive


@dataclass(frozen=True)
class JointControl:
    """``ū(x̄'|x̄)`` at a batch of joint states.

    Attributes:
        log_prob: ``(F, B, D_1..D_k)`` log-probabilities over successor combinations; ``-inf``
            throughout where ``log_gain`` is (no successor has finite ``log_z``: the state cannot
            exit, and no move has positive probability).
        log_gain: ``(F, B)`` ``log G[Z](x̄)``, the normaliser (the paper's ``H_f``).
        successors: per member, ``(B, D_a)`` next-state index of each slot.
        log_passive: per member, ``(B, D_a)`` ``log p_a`` of each slot.
    """

    log_prob: Tensor
    log_gain: Tensor
    successors: tuple[Tensor, ...]
    log_passive: tuple[Tensor, ...]

    def local(self, member: int) -> Tensor:
        """``(F, B, D_member)`` marginal of member axis ``member`` ``0..k-1`` (sum over the others' moves)."""
        k = len(self.successors)
        if not is_integer(member) or not 0 <= member < k:
            raise ValueError(f"member must be a member axis 0..{k - 1} of the joint state, got {member!r}")
        member = int(member)
        others = tuple(2 + a for a in range(k) if a != member)
        return torch.logsumexp(self.log_prob, dim=others) if others else self.log_prob


def _check_states(states: Tensor, passive: KroneckerPassive) -> Tensor:
    k = len(passive.factors)
    if states.ndim != 2 or states.shape[1] != k or states.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"states must be an integer (B, {k}) tensor of member state indices, got {states.dtype} {tuple(states.shape)}")
    high = torch.tensor(passive.state_shape, device=states.device)
    if bool(((states < 0) | (states >= high)).any()):
        raise ValueError(f"states out of range for the joint state shape {passive.state_shape}")
    return states.long()


def _check_successor_log_z(successor_log_z: Tensor, states: Tensor, succ: list[Tensor]) -> None:
    """NaN or ``+inf`` in ``log_z`` where the control reads it would make it NaN: name the first."""
    # Only the entries read are checked: the cost stays that of the control, one reduction, one sync.
    if successor_log_z.numel() == 0 or successor_log_z.max().item() < math.inf:
        return
    bad = torch.isnan(successor_log_z) | torch.isposinf(successor_log_z)
    f, b, *slots = bad.nonzero()[0].tolist()
    state = [int(s[b, d]) for s, d in zip(succ, slots, strict=True)]
    raise ValueError(
        f"log_z[{f}] is {successor_log_z[(f, b, *slots)].item()} at joint state {state}, a successor of states[{b}] = "
        f"{states[b].tolist()}: log_z must be finite or -inf (unreachable)"
    )


def joint_control(log_z: Tensor, P, states: Tensor) -> JointControl:
    """Optimal joint control ``ū*(x̄'|x̄) = p̄(x̄'|x̄) Z(x̄') / G[Z](x̄)`` at ``states (B, k)``.

    Args:
        log_z: ``(F, S_1..S_k)`` or ``(S_1..S_k)``, in P's dtype and on its device; finite or
            ``-inf`` (unreachable) at the states' successors, where NaN or ``+inf`` is a ``ValueError``.
        P: the joint passive operator (or one ``(S, S)`` matrix).
        states: ``(B, k)`` member state indices.
    """
    passive = as_passive(P)
    k = len(passive.factors)
    if tuple(log_z.shape[-k:]) != passive.state_shape or log_z.ndim not in (k, k + 1):
        raise ValueError(f"log_z must be (F, *{passive.state_shape}), got {tuple(log_z.shape)}")
    check_like(log_z, "log_z", passive.dtype, passive.device)
    log_z = log_z if log_z.ndim == k + 1 else log_z.unsqueeze(0)
    states = _check_states(states, passive)
    succ, log_p = [], []
    for a, factor in enumerate(passive.factors):
        succ.append(factor.successors[states[:, a]])
        log_p.append(factor.log_p[states[:, a]])
    index, log_joint_p = [], 0
    for a in range(k):
        view = [states.shape[0]] + [1] * k
        view[1 + a] = succ[a].shape[1]
        index.append(succ[a].reshape(view))
        log_joint_p = log_joint_p + log_p[a].reshape(view)
    successor_log_z = log_z[(slice(None), *index)]
    _check_successor_log_z(successor_log_z, states, succ)
    logits = successor_log_z + log_joint_p
    dims = tuple(range(2, 2 + k))
    log_gain = torch.logsumexp(logits, dim=dims)
    # Where G = 0 every logit is -inf: subtracting 0 keeps them -inf (-inf - -inf would be NaN).
    log_prob = logits - torch.nan_to_num(log_gain, neginf=0.0).reshape(log_gain.shape + (1,) * k)
    return JointControl(log_prob, log_gain, tuple(succ), tuple(log_p))


def composite_joint_control(log_z: Tensor, log_weights: Tensor, P, states: Tensor) -> tuple[JointControl, Tensor]:
    """Theorem 1: ``ū = Σ_f W_f(x̄) ū^f`` with ``W_f = softmax_f(log w_f + log G[Z^f](x̄))``.

    Args:
        log_z: ``(F, S_1..S_k)`` component solutions; ``log_weights``: ``(F,)``.
    Returns:
        the composite control (``F = 1``) and the mixing weights ``W (F, B)``: they sum to one
        where some component of positive weight can exit, and are 0 where none can (there the
        composite, like :func:`joint_control`, has ``log_gain`` and ``log_prob`` ``-inf``).
    """
    components = joint_control(log_z, P, states)
    gain = components.log_gain
    log_weights = check_log_weights(log_weights, gain.shape[0], gain.dtype, gain.device)  # once, for both uses
    # In log space: a weight that underflows (e^-120 in float32) still carries its component's moves.
    log_w = torch.nan_to_num(log_mixing_weights(gain, log_weights, checked=True), nan=-math.inf, neginf=-math.inf)
    k = len(components.successors)
    log_prob = torch.logsumexp(log_w.reshape(log_w.shape + (1,) * k) + components.log_prob, dim=0, keepdim=True)
    weights = log_w.exp()
    log_gain = compose_log_z(gain, log_weights, checked=True).unsqueeze(0)
    return JointControl(log_prob, log_gain, components.successors, components.log_passive), weights


def local_control(log_z: Tensor, P, states: Tensor, member: int) -> tuple[Tensor, Tensor]:
    """Local control of member axis ``member``: ``u_j(x'_j|x̄) = Σ_neighbours' moves ū*``.

    Returns ``(log_prob (F, B, D_member), successors (B, D_member))``.
    """
    control = joint_control(log_z, P, states)
    return control.local(member), control.successors[member]  # local() checks member
