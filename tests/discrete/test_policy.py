import pytest
import torch

from torch_lsoc import compose_final_cost, compose_log_z, kernel_log_weights
from torch_lsoc.discrete import KroneckerPassive, composite_joint_control, joint_control, local_control, solve

from .oracles import random_problem


def _all_states(shape):
    return torch.stack(torch.unravel_index(torch.arange(torch.Size(shape).numel()), shape), 1)


def _dense_control(log_z, K):
    """ū*(x̄'|x̄) = p̄ Z(x̄') / G[Z](x̄) on the materialised joint matrix: (F, n, n)."""
    P = K.dense()
    w = P[None] * log_z.reshape(log_z.shape[0], 1, -1).exp()
    return w / w.sum(-1, keepdim=True)


def _to_dense(control, shape):
    """Scatter a JointControl over successor combinations into (F, B, n)."""
    k = len(shape)
    F, B = control.log_prob.shape[:2]
    flat = 0
    for a in range(k):
        view = [B] + [1] * k
        view[1 + a] = control.successors[a].shape[1]
        flat = flat * shape[a] + control.successors[a].reshape(view)
    flat = flat.expand(control.log_prob.shape[1:]).reshape(B, -1)
    out = torch.zeros(F, B, torch.Size(shape).numel(), dtype=control.log_prob.dtype)
    return out.scatter_add_(2, flat.expand(F, B, -1), control.log_prob.exp().reshape(F, B, -1))


@pytest.fixture(scope="module")
def solved():
    factors, q, boundary, h = random_problem((4, 3, 5), n_tasks=2, seed=11)
    K = KroneckerPassive(factors)
    return K, q, boundary, h, solve(K, q, boundary, h).log_z


def test_joint_control_matches_dense_formula(solved):
    K, _, _, _, log_z = solved
    states = _all_states(K.state_shape)
    control = joint_control(log_z, K, states)
    assert control.log_prob.shape == (2, 60, *(f.max_successors for f in K.factors))
    torch.testing.assert_close(_to_dense(control, K.state_shape), _dense_control(log_z, K), rtol=0, atol=1e-14)


def test_local_control_is_marginal(solved):
    K, _, _, _, log_z = solved
    states = _all_states(K.state_shape)
    dense = _dense_control(log_z, K).reshape(2, -1, *K.state_shape)
    log_prob, succ = local_control(log_z, K, states, member=1)
    marginal = dense.sum(dim=(2, 4))  # (F, B, S_2)
    expected = marginal.gather(2, succ[None].expand(2, -1, -1))
    valid = torch.isfinite(K.factors[1].log_p[states[:, 1]])
    torch.testing.assert_close(torch.where(valid, log_prob.exp(), 0), torch.where(valid, expected, 0), rtol=0, atol=1e-14)


def test_theorem1_composite_control_equals_control_of_composite(solved):
    K, q, boundary, h, log_z = solved
    log_w = kernel_log_weights(torch.tensor([[0.0, 1.0], [2.0, 0.0]], dtype=torch.float64), torch.tensor([1.0, 1.0], dtype=torch.float64), [1.0, 3.0])
    states = _all_states(K.state_shape)
    mixture, weights = composite_joint_control(log_z, log_w, K, states)
    direct = joint_control(compose_log_z(log_z, log_w), K, states)
    torch.testing.assert_close(mixture.log_prob.exp(), direct.log_prob.exp(), rtol=0, atol=1e-14)
    torch.testing.assert_close(weights.sum(0), torch.ones(states.shape[0], dtype=torch.float64))
    # And the composite log_z is the solution of the composed final cost (exactness).
    resolved = solve(K, q, boundary, compose_final_cost(h, log_w)).log_z[0]
    torch.testing.assert_close(compose_log_z(log_z, log_w), resolved, rtol=0, atol=1e-10)


def test_state_errors(solved):
    K, _, _, _, log_z = solved
    with pytest.raises(ValueError, match="states must be"):
        joint_control(log_z, K, torch.zeros(3, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="out of range"):
        joint_control(log_z, K, torch.tensor([[4, 0, 0]]))
    with pytest.raises(ValueError, match="log_z must be"):
        joint_control(log_z[..., :2], K, torch.tensor([[0, 0, 0]]))


def test_log_z_of_another_dtype_is_refused_naming_both(solved):
    K, _, _, _, log_z = solved
    states = torch.tensor([[0, 0, 0]])
    message = r"log_z is torch.float32 on cpu, but P is torch.float64 on cpu"
    with pytest.raises(TypeError, match=message):
        joint_control(log_z.float(), K, states)
    with pytest.raises(TypeError, match=message):
        local_control(log_z.float(), K, states, 0)
    with pytest.raises(TypeError, match=message):
        composite_joint_control(log_z.float(), torch.zeros(2), K, states)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_or_plus_inf_log_z_where_the_control_reads_it_is_refused(solved, bad):
    K, _, _, _, log_z = solved
    broken = log_z.clone()
    broken[1, 2, 1, 3] = bad
    states = torch.tensor([[0, 0, 0], [2, 1, 3]])
    with pytest.raises(ValueError, match=rf"log_z\[1\] is {bad} at joint state \[2, 1, 3\], a successor of states\[1\] = \[2, 1, 3\]"):
        joint_control(broken, K, states)
    with pytest.raises(ValueError, match=rf"log_z\[0\] is {bad}"):
        joint_control(broken[1], K, states)
    # -inf (an unreachable state) is a move of probability 0, not an error.
    broken[1, 2, 1, 3] = -float("inf")
    control = joint_control(broken, K, states)
    assert bool(torch.isfinite(control.log_gain).all()) and not bool(control.log_prob.isnan().any())
