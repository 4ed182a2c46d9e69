"""Running and final costs of the paper's continuous examples, and the composed final cost."""

import math

import pytest
import torch
from torch.autograd import forward_ad
from torch.func import jvp, vmap

from torch_lsoc._compose import compose_final_cost
from torch_lsoc.continuous import (
    ComposedFinalCost,
    DistanceFinalCost,
    GoalDistanceCost,
    PairDistanceCost,
    QuadraticCost,
    QuadraticFinalCost,
    SumCost,
    TargetDistanceFinalCost,
)
from torch_lsoc.continuous._costs import planar_distance, planar_norm
from torch_lsoc.continuous._gradient import task_gradients

from .oracles import F64

X = torch.tensor([[10, 10, 0.3, 0, 10, 30, 0.3, 0, 13, 24, 0.3, 0]], dtype=F64)  # members 1, 2, 3 of Example 2


def test_paper_running_cost_terms():
    goal = GoalDistanceCost(3, [0, 2], [[35.0, 20.0], [10.0, 20.0]], [0.9, 2.0], [1.0, 0.0], dtype=F64)
    pair = PairDistanceCost(3, [[0, 1]], 1.5, 20.0, dtype=F64)
    d1 = math.hypot(25, 10)
    assert torch.allclose(goal(X), torch.tensor([0.9 * (d1 - 1.0) + 2.0 * 5.0], dtype=F64))
    assert torch.allclose(pair(X), torch.tensor([0.0], dtype=F64))
    assert torch.allclose(SumCost(goal, pair)(X), goal(X) + pair(X))


@pytest.mark.parametrize(("members", "pairs"), [([2, 0, 2], [[0, 1], [2, 1]]), ([0, 1, 2], [[0, 1], [1, 2]])],
                         ids=["gathered members", "consecutive members (read as slices)"])
def test_position_costs_on_a_batch_are_the_terms_written_out(members, pairs):
    """Goal and pair terms of several members on a (4, 5) batch, against the definitions per term."""
    x = torch.randn(4, 5, 12, generator=torch.Generator().manual_seed(3), dtype=F64) * 10
    goals = torch.tensor([[35.0, 20.0], [10.0, 20.0], [3.0, -4.0]], dtype=F64)
    weights, offsets = torch.tensor([0.9, 2.0, 1.0], dtype=F64), torch.tensor([1.0, 0.0, 2.0], dtype=F64)
    position = lambda m: x[..., 4 * m : 4 * m + 2]  # noqa: E731
    expected = sum(w * ((position(m) - g).norm(dim=-1) - o) for m, g, w, o in zip(members, goals, weights, offsets, strict=True))
    goal = GoalDistanceCost(3, members, goals, weights, offsets, dtype=F64)
    assert isinstance(goal._members, slice) == (members == [0, 1, 2])
    torch.testing.assert_close(goal(x), expected, rtol=1e-14, atol=0)
    pair_weights = torch.tensor([1.5, 0.5], dtype=F64)
    expected = sum(w * ((position(i) - position(j)).norm(dim=-1) - 20.0) for (i, j), w in zip(pairs, pair_weights, strict=True))
    torch.testing.assert_close(PairDistanceCost(3, pairs, pair_weights, 20.0, dtype=F64)(x), expected, rtol=1e-14, atol=0)


def test_position_costs_without_offsets_are_the_weighted_distances():
    # No offsets: nothing is subtracted (a pass saved), and the value is the weighted distances alone.
    x = torch.randn(4, 5, 12, generator=torch.Generator().manual_seed(4), dtype=F64) * 10
    position = lambda m: x[..., 4 * m : 4 * m + 2]  # noqa: E731
    goal = GoalDistanceCost(3, [1], [[35.0, 20.0]], 0.9, dtype=F64)
    pair = PairDistanceCost(3, [[0, 2]], 1.5, dtype=F64)
    assert goal.constant is None and pair.constant is None
    torch.testing.assert_close(goal(x), 0.9 * (position(1) - torch.tensor([35.0, 20.0], dtype=F64)).norm(dim=-1), rtol=1e-14, atol=0)
    torch.testing.assert_close(pair(x), 1.5 * (position(0) - position(2)).norm(dim=-1), rtol=1e-14, atol=0)
    assert GoalDistanceCost(3, [1], [[35.0, 20.0]], 0.9, 2.0, dtype=F64).constant == 1.8


def test_offsets_that_cancel_in_the_weighted_sum_keep_the_weights_and_offsets_gradients():
    # Offsets (2, -2) at weights (1, 1) sum to 0, but d/dw_g is Σ (distance_g − offset_g); zero
    # offsets that require grad have d/do_g = −Σ w_g.
    x = torch.randn(4, 12, generator=torch.Generator().manual_seed(0), dtype=F64)
    goals = torch.tensor([[35.0, 20.0], [5.0, 5.0]], dtype=F64)
    distance = torch.stack([(x[:, 0:2] - goals[0]).norm(dim=-1), (x[:, 4:6] - goals[1]).norm(dim=-1)], -1)
    weights, offsets = torch.tensor([1.0, 1.0], dtype=F64, requires_grad=True), torch.tensor([2.0, -2.0], dtype=F64)
    (grad,) = torch.autograd.grad(GoalDistanceCost(3, [0, 1], goals, weights, offsets, dtype=F64)(x).sum(), weights)
    torch.testing.assert_close(grad, (distance - offsets).sum(0), rtol=1e-14, atol=0)
    zero = torch.zeros(2, dtype=F64, requires_grad=True)
    weights = torch.tensor([0.9, 0.5], dtype=F64)
    (grad,) = torch.autograd.grad(GoalDistanceCost(3, [0, 1], goals, weights, zero, dtype=F64)(x).sum(), zero)
    torch.testing.assert_close(grad, -4 * weights, rtol=1e-15, atol=0)
    (grad,) = torch.autograd.grad(PairDistanceCost(3, [[0, 1]], 1.5, zero[:1], dtype=F64)(x).sum(), zero)
    torch.testing.assert_close(grad, torch.tensor([-6.0, 0.0], dtype=F64), rtol=1e-15, atol=0)


def test_planar_norm_is_the_norm_and_keeps_its_gradient_at_zero():
    d = torch.randn(20, 64, 3, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    torch.testing.assert_close(planar_norm(d), torch.linalg.vector_norm(d, dim=-1), rtol=1e-15, atol=0)
    at_zero = torch.zeros(2, 2, dtype=F64, requires_grad=True)
    planar_norm(at_zero).sum().backward()
    assert torch.equal(at_zero.grad, torch.zeros(2, 2, dtype=F64))  # the root of a sum of squares would give NaN here


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated")  # raised inside torch.func.jvp
def test_zero_shifts_keep_their_forward_mode_derivatives():
    # Inside torch.func.jvp and with forward-AD duals a tracked tensor reports requires_grad=False:
    # zero offsets and bonuses are still shifts there. d/dα of Σ_f Σ_m α_f along 1 is F·M; d/dc_g of
    # Σ_g w_g (d_g − c_g) along 1 is −Σ w_g per state.
    x = torch.randn(12, generator=torch.Generator().manual_seed(2), dtype=F64)
    targets, scale, zeros, ones = torch.randn(4, 3, 2, dtype=F64), torch.ones(4, dtype=F64), torch.zeros(4, dtype=F64), torch.ones(4, dtype=F64)
    _, bonus_tangent = jvp(lambda b: DistanceFinalCost(targets, scale, bonus=b)(x).sum(), (zeros,), (ones,))
    _, offset_tangent = jvp(lambda c: DistanceFinalCost(targets, scale, offset=c)(x).sum(), (zeros,), (ones,))
    assert bonus_tangent.item() == 12.0 and offset_tangent.item() == -6.0  # 3 members × −½ scale × 4 tasks
    with forward_ad.dual_level():
        dual = DistanceFinalCost(targets, scale, bonus=forward_ad.make_dual(zeros, ones))(x)
        assert torch.equal(forward_ad.unpack_dual(dual).tangent, torch.full((4,), 3.0, dtype=F64))
    _, tangent = jvp(lambda c: GoalDistanceCost(3, [0, 1], [[1.0, 2.0], [3.0, 4.0]], [0.5, 1.5], c, dtype=F64)(x).sum(),
                     (torch.zeros(2, dtype=F64),), (torch.ones(2, dtype=F64),))
    assert tangent.item() == -2.0
    _, tangent = jvp(lambda c: PairDistanceCost(3, [[0, 1]], 1.5, c, dtype=F64)(x).sum(), (torch.zeros(1, dtype=F64),), (torch.ones(1, dtype=F64),))
    assert tangent.item() == -1.5


def test_planar_distance_is_the_norm_of_the_difference_and_keeps_its_gradient():
    g = torch.Generator().manual_seed(1)
    p = torch.randn(20, 64, 12, generator=g, dtype=F64).unflatten(-1, (3, 4))[..., :2]  # strided, as read from a state
    q = torch.randn(8, 1, 1, 3, 2, generator=g, dtype=F64)
    assert torch.equal(planar_distance(p, q), planar_norm(p - q))  # the same numbers, not only close
    torch.testing.assert_close(planar_distance(p, q), torch.linalg.vector_norm(p - q, dim=-1), rtol=1e-15, atol=0)
    a = torch.tensor([[4.0, 5.0], [1.0, 1.0]], dtype=F64, requires_grad=True)
    planar_distance(a, torch.tensor([1.0, 1.0], dtype=F64)).sum().backward()
    assert torch.allclose(a.grad, torch.tensor([[0.6, 0.8], [0.0, 0.0]], dtype=F64), rtol=1e-15, atol=0)  # 0 on the point itself
    with pytest.raises(ValueError, match=r"needs points \(\.\.\., 2\)"):
        planar_distance(torch.zeros(4, 3, dtype=F64), torch.zeros(3, dtype=F64))


def test_distance_final_cost_without_offset_or_bonus_and_with_their_gradient():
    targets = torch.tensor([[[35.0, 28.0]] * 3, [[35.0, 14.0]] * 3], dtype=F64)
    x = X.expand(5, 12)
    scale = torch.tensor([2.0, 4.0], dtype=F64)
    plain = DistanceFinalCost(targets, scale=scale)
    p = X[0].reshape(3, 4)[:, :2]
    for f in range(2):
        assert torch.allclose(plain(x)[f], (scale[f] / 2 * (p - targets[f]).norm(dim=-1)).sum().expand(5), rtol=1e-15, atol=0)
    # Zero offsets and bonuses that want their gradient are still subtracted and added: d h / d c = -d/2 per member, d h / d α = 1.
    offset, bonus = torch.zeros(2, dtype=F64, requires_grad=True), torch.zeros(2, dtype=F64, requires_grad=True)
    offset_grad, bonus_grad = torch.autograd.grad(DistanceFinalCost(targets, scale=scale, offset=offset, bonus=bonus)(X).sum(), (offset, bonus))
    assert torch.equal(offset_grad, -1.5 * scale) and torch.equal(bonus_grad, torch.full((2,), 3.0, dtype=F64))


def _distance_costs():
    """A goal, a pair and a final distance cost on 2 members, with offsets and without."""
    return {"goal": GoalDistanceCost(2, [0, 1], [[1.0, 2.0], [0.0, -1.0]], 0.9, 0.5, dtype=F64),
            "pair": PairDistanceCost(2, [[0, 1]], 1.5, 0.3, dtype=F64),
            "final": DistanceFinalCost([[[1.0, 2.0], [0.0, -1.0]]], 2.0, dtype=F64)}


@pytest.mark.parametrize("name", ["goal", "pair", "final"])
def test_distance_costs_under_forward_mode_and_vmap_match_reverse_mode_and_the_batched_call(name):
    # Forward-mode duals and torch.func's transforms report requires_grad=False, yet refuse the
    # distances' out= fast path; a state on the goal (distance 0) has derivative 0 there, not NaN.
    cost = _distance_costs()[name]
    g = torch.Generator().manual_seed(0)
    x, dx = torch.randn(5, 8, generator=g, dtype=F64), torch.randn(5, 8, generator=g, dtype=F64)
    x[0, :2] = torch.tensor([1.0, 2.0], dtype=F64)  # member 0 on its goal
    x[0, 4:6] = torch.tensor([0.0, -1.0], dtype=F64)  # member 1 on its goal
    reverse = torch.autograd.functional.jvp(cost, x, dx)[1]
    assert torch.isfinite(reverse).all()
    torch.testing.assert_close(jvp(cost, (x,), (dx,))[1], reverse, rtol=1e-14, atol=1e-14)
    with forward_ad.dual_level():
        tangent = forward_ad.unpack_dual(cost(forward_ad.make_dual(x, dx))).tangent
    torch.testing.assert_close(tangent, reverse, rtol=1e-14, atol=1e-14)
    batched = vmap(cost)(x)
    torch.testing.assert_close(batched if name != "final" else batched.T, cost(x), rtol=1e-15, atol=0)


def test_shifts_changed_after_construction_count_from_then_on():
    # A shift written in place, reassigned, or made to require grad after the cost is built is the
    # one a call uses, in the value and in its closed-form gradient alike.
    x = torch.tensor([[0.0, 0.0, 0.1, 0.2], [3.0, 4.0, 0.0, 0.0]], dtype=F64)
    bonus = torch.zeros(1, dtype=F64)
    h = DistanceFinalCost([[[0.0, 0.0]]], 2.0, offset=0.0, bonus=bonus, dtype=F64)
    assert h(x).tolist() == [[0.0, 5.0]]
    bonus.fill_(10.0)
    assert h(x).tolist() == h.value_and_grad(x)[0].tolist() == [[10.0, 15.0]]
    h.offset = torch.ones(1, dtype=F64)
    assert h(x).tolist() == h.value_and_grad(x)[0].tolist() == [[9.0, 14.0]]
    offset = torch.zeros(1, dtype=F64)
    h = DistanceFinalCost([[[0.0, 0.0]]], 2.0, offset=offset, dtype=F64)
    h(x)
    offset.requires_grad_()
    (grad,) = torch.autograd.grad(h(x).sum(), offset)
    assert grad.tolist() == [-2.0]  # -(d/2) per state
    goal = GoalDistanceCost(1, [0], [[0.0, 0.0]], 0.5, dtype=F64)
    assert goal(x).tolist() == [0.0, 2.5]
    goal.offsets.fill_(1.0)
    assert goal(x).tolist() == [-0.5, 2.0]


def test_offsets_that_require_grad_take_a_gradient_on_every_call():
    # The weighted offsets' sum is taken on each call under autograd: a graph built once at
    # construction could be walked back only once.
    offsets = torch.tensor([2.0], dtype=F64, requires_grad=True)
    goal = GoalDistanceCost(3, [1], [[35.0, 20.0]], 0.9, offsets, dtype=F64)
    x = torch.randn(5, 12, generator=torch.Generator().manual_seed(1), dtype=F64)
    for _ in range(2):
        (grad,) = torch.autograd.grad(goal(x).sum(), offsets)
        assert grad.tolist() == [-4.5]  # -weight per state


def test_distance_final_cost_per_task_and_member():
    targets = torch.tensor([[[35.0, 28.0]] * 3, [[35.0, 14.0]] * 3], dtype=F64)
    h = DistanceFinalCost(targets, scale=torch.tensor([2.0, 4.0], dtype=F64), offset=1.0, bonus=torch.tensor([0.0, 3.0], dtype=F64))
    out = h(X.expand(5, 12))
    assert out.shape == (2, 5)
    p = X[0].reshape(3, 4)[:, :2]
    for f in range(2):
        d = (p - targets[f]).norm(dim=-1)
        expected = ((h.scale[f] / 2) * (d - 1.0) + h.bonus[f]).sum()
        assert torch.allclose(out[f], expected.expand(5))


def test_distance_final_costs_closed_form_gradients_match_autograd():
    """The closed-form ``∇h`` equals autograd's to float64 rounding, also on a target (both 0 there)."""
    targets = torch.tensor([[[35.0, 28.0]] * 3, [[10.0, 10.0], [35.0, 14.0], [13.0, 24.0]]], dtype=F64)
    h = DistanceFinalCost(targets, scale=torch.tensor([2.0, 4.0], dtype=F64), offset=1.0, bonus=torch.tensor([0.0, 3.0], dtype=F64))
    x = torch.cat([X, X + torch.randn(4, 12, generator=torch.Generator().manual_seed(0), dtype=F64)])  # row 0: members 1, 3 on task 2's targets
    value, grad = h.value_and_grad(x)
    expected_value, expected_grad = task_gradients(h, x, 2)
    assert torch.allclose(value, expected_value, rtol=0, atol=1e-12)
    assert torch.allclose(grad, expected_grad, rtol=0, atol=1e-12)
    assert torch.equal(grad[1, 0, :2], torch.zeros(2, dtype=F64))
    family = TargetDistanceFinalCost(3, scale=4.0, offset=1.0, bonus=3.0, dtype=F64)
    params = targets[1].flatten().expand(5, 6)
    value, grad = family.value_and_grad(x, params)
    assert torch.allclose(value, expected_value[1], rtol=0, atol=1e-12)
    assert torch.allclose(grad, expected_grad[1], rtol=0, atol=1e-12)


def test_quadratic_costs_and_composed_final_cost():
    x = torch.tensor([[1.0, 2.0], [0.0, -1.0]], dtype=F64)
    Q = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F64)
    assert torch.allclose(QuadraticCost(Q)(x), 0.5 * ((x @ Q) * x).sum(-1))
    h = QuadraticFinalCost(torch.tensor([[1.0, 1.0], [0.0, 0.0]], dtype=F64), torch.tensor([1.0, 3.0], dtype=F64))
    assert torch.allclose(h(x), torch.stack([0.5 * ((x - 1) ** 2).sum(-1), 1.5 * (x**2).sum(-1)]))
    lw = torch.log(torch.tensor([0.25, 0.75], dtype=F64))
    composed = ComposedFinalCost(h, lw, lam=2.0)
    assert composed(x).shape == (1, 2)
    assert torch.allclose(composed(x)[0], -2.0 * torch.log((lw.exp().unsqueeze(-1) * torch.exp(-h(x) / 2.0)).sum(0)))
    assert torch.allclose(composed(x)[0], compose_final_cost(h(x), lw, 2.0))


def test_quadratic_final_cost_forms_cannot_be_confused_when_f_equals_nx():
    # F = nx = 2: a shared (nx, nx) matrix and an (F, nx) stack of diagonals have one shape.
    targets = torch.tensor([[1.0, 1.0], [0.0, 0.0]], dtype=F64)
    x = torch.tensor([[1.0, 2.0], [0.0, -1.0], [3.0, 0.5]], dtype=F64)
    Q = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F64)
    D = torch.tensor([[1.0, 4.0], [2.0, 3.0]], dtype=F64)
    d = x.unsqueeze(0) - targets[:, None]  # (F, B, nx)
    shared = QuadraticFinalCost(targets, matrix=Q)(x)
    torch.testing.assert_close(shared, 0.5 * torch.einsum("fbi,ij,fbj->fb", d, Q, d), rtol=1e-15, atol=0)
    per_task = QuadraticFinalCost(targets, diagonal=D)(x)
    torch.testing.assert_close(per_task, 0.5 * (D[:, None] * d**2).sum(-1), rtol=1e-15, atol=0)
    torch.testing.assert_close(QuadraticFinalCost(targets, diagonal=D[0])(x), 0.5 * (D[0] * d**2).sum(-1), rtol=1e-15, atol=0)
    stacked = torch.stack([Q, 2 * Q])
    torch.testing.assert_close(QuadraticFinalCost(targets, matrix=stacked)(x)[1], 2 * shared[1], rtol=1e-15, atol=0)
    with pytest.raises(ValueError, match=r"weight must be a scalar or \(F,\) = \(2,\).*diagonal=.*matrix="):
        QuadraticFinalCost(targets, Q)
    with pytest.raises(ValueError, match="exactly one of weight=, diagonal= or matrix="):
        QuadraticFinalCost(targets, 1.0, matrix=Q)
    with pytest.raises(ValueError, match=r"matrix must have shape \(2, 2, 2\)"):
        QuadraticFinalCost(targets, matrix=torch.eye(3, dtype=F64).expand(3, 3, 3))


def test_a_quadratic_cost_target_that_is_not_finite_is_refused():
    with pytest.raises(ValueError, match="target must be finite, got nan"):
        QuadraticCost(torch.eye(2, dtype=F64), torch.tensor([0.0, math.nan], dtype=F64))
