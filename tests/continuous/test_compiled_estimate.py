"""``PathIntegralEstimator(compile=True)``: the same estimates as the eager code, to rounding.

The compiled function fuses the rollouts, costs and weights; it sums in other orders, so it agrees
with the eager estimate to rounding, not bit for bit. Both draw the same noise (one generator seed).
Compiling on CPU needs a C++ compiler: without one these tests are skipped.
"""

import os
import pickle
import shutil

import pytest
import torch
from torch.autograd import forward_ad

from torch_lsoc.continuous import (
    ControlNoise,
    DistanceFinalCost,
    LinearSDE,
    PathIntegralEstimator,
    QuadraticCost,
    QuadraticFinalCost,
    RecedingHorizonController,
    TeamDynamics,
)
from torch_lsoc.models import Unicycle

from .oracles import F64
from .team_fixtures import STARTS, TARGETS, costs

pytestmark = pytest.mark.skipif(not (os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")),
                                reason="torch.compile on CPU needs a C++ compiler")

FIELDS = ("log_z", "control", "ess", "control_sequence", "log_sample_weights")
# Relative to 1 + |value|: the fused sums round differently, by a few ulp of the path costs (~1e3)
# and of the weights; 1e-10 is far above that and far below any change of the estimate.
TOL = 1e-10


def assert_close_estimates(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        error = float(((x - y).abs() / (1 + y.abs())).max())
        assert error <= TOL, f"{name}: {error:.3g}"


def unicycle_estimators(**kw):
    """The same estimator eagerly and compiled: 3 unicycles, the paper's running cost of agent 2
    (offsets on), and 2 task final costs with an offset and a bonus, from one seed each."""
    running, _ = costs(TARGETS)
    final = DistanceFinalCost(TARGETS[:, None].expand(2, 3, 2), scale=10.0, offset=torch.tensor([1.0, 2.0], dtype=F64),
                              bonus=torch.tensor([0.5, -0.5], dtype=F64))
    noise = ControlNoise(torch.tensor([1.0, 0.5] * 3, dtype=F64), 5.0)

    def make(compile):
        return PathIntegralEstimator(TeamDynamics.replicate(Unicycle(), 3), noise, final, horizon=8, dt=0.1, n_rollouts=64,
                                     running_cost=running[2], generator=torch.Generator().manual_seed(7), compile=compile, **kw)
    return make(False), make(True)


@pytest.fixture(scope="module")
def unicycles():
    return unicycle_estimators()


def test_a_compiled_unicycle_estimate_equals_the_eager_one(unicycles):
    eager, compiled = unicycles
    x = STARTS.reshape(-1)
    plan = 0.3 * torch.randn(8, 6, generator=torch.Generator().manual_seed(1), dtype=F64)
    for t, proposal in ((0.0, plan), (0.7, None), (1.3, plan.flip(0))):  # other times and proposals: no stale graph
        assert_close_estimates(compiled.estimate(x, t, proposal=proposal), eager.estimate(x, t, proposal=proposal))


def test_a_cost_changed_in_place_reaches_the_compiled_estimate(unicycles):
    """The compiled trace reads the costs' offsets as inputs: a change after compiling is used,
    as it is eagerly (where the offsets are settled again when their version changes)."""
    eager, compiled = unicycles
    x = STARTS.reshape(-1)
    before = compiled.estimate(x, 0.0)
    eager.estimate(x, 0.0)  # the same draws taken from both generators: they stay in step
    offsets = [c.offsets for c in eager.running_cost.costs]  # the same cost objects in both estimators
    old = [o.clone() for o in offsets]
    try:
        with torch.no_grad():
            for o in offsets:
                o.add_(3.0)
        after, expected = compiled.estimate(x, 0.0), eager.estimate(x, 0.0)
    finally:
        with torch.no_grad():
            for o, v in zip(offsets, old, strict=True):
                o.copy_(v)
    assert_close_estimates(after, expected)
    assert float((after.log_z - before.log_z).abs().min()) > 1.0  # the offsets moved log Ẑ: the check can fail


def test_a_compiled_controller_acts_as_the_eager_one(unicycles):
    """Warm-started plans carried over three updates: the controls agree at every step."""
    eager, compiled = (RecedingHorizonController(e, task=1) for e in unicycles)
    x = STARTS.reshape(-1)
    for n in range(3):
        a, b = compiled.act(x, 0.1 * n), eager.act(x, 0.1 * n)
        assert float((a.control - b.control).abs().max()) <= TOL * (1 + float(b.control.abs().max()))
        x = x + 0.1 * torch.cat([torch.zeros(2), b.control[:2], torch.zeros(8)]).to(F64)


def test_a_feedback_proposal_runs_eagerly_under_compile(unicycles):
    eager, compiled = unicycles
    x = STARTS.reshape(-1)

    def proposal(state, t):
        return 0.1 * state[..., :6]

    a, b = compiled.estimate(x, 0.0, proposal=proposal), eager.estimate(x, 0.0, proposal=proposal)
    for name in FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name  # the same code: the same numbers


def test_a_compiled_linear_quadratic_estimate_equals_the_eager_one():
    sde = LinearSDE(torch.tensor([[0.0, 1.0], [0.0, -0.2]], dtype=F64), torch.tensor([[0.0], [1.0]], dtype=F64))
    noise = ControlNoise(torch.tensor([1.0], dtype=F64), 1.0)
    q = QuadraticCost(torch.diag(torch.tensor([1.0, 0.1], dtype=F64)))
    h = QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), diagonal=torch.tensor([10.0, 1.0], dtype=F64))
    eager, compiled = (PathIntegralEstimator(sde, noise, h, horizon=15, dt=0.05, n_rollouts=200, running_cost=q,
                                             generator=torch.Generator().manual_seed(3), compile=c) for c in (False, True))
    x = torch.tensor([[1.0, 0.0], [0.5, -0.3]], dtype=F64)  # a batch of two start states
    assert_close_estimates(compiled.estimate(x, 0.0), eager.estimate(x, 0.0))


def test_windows_shorter_than_the_horizon_run_eagerly():
    """Towards a final time the window shrinks every step: those updates run the eager code (the
    same numbers exactly), not a compile per window length."""
    eager, compiled = (RecedingHorizonController(e, final_time=1.0) for e in unicycle_estimators())
    x = STARTS.reshape(-1)
    for n in range(4, 10):  # t = 0.4 … 0.9: windows of 6 down to 1 steps (the horizon is 8)
        a, b = compiled.act(x, 0.1 * n), eager.act(x, 0.1 * n)
        assert torch.equal(a.control, b.control), n
        assert torch.equal(a.log_z, b.log_z), n


def test_forward_mode_duals_run_eagerly_under_compile(unicycles):
    """A compiled graph would drop a dual's tangent: the estimate of a dual state runs the eager code."""
    eager, compiled = unicycles
    x = STARTS.reshape(-1)
    with forward_ad.dual_level():
        a = forward_ad.unpack_dual(compiled.estimate(forward_ad.make_dual(x, torch.ones_like(x)), 0.0).log_z)
        b = forward_ad.unpack_dual(eager.estimate(forward_ad.make_dual(x, torch.ones_like(x)), 0.0).log_z)
    assert a.tangent is not None and torch.equal(a.tangent, b.tangent)
    assert torch.equal(a.primal, b.primal)


def test_a_compiled_estimator_pickles_and_its_copy_estimates_alike(unicycles):
    eager, compiled = unicycles
    x = STARTS.reshape(-1)
    compiled.estimate(x, 0.0), eager.estimate(x, 0.0)  # compiled by now; the generators stay in step
    copy = pickle.loads(pickle.dumps(compiled))  # its generator a copy of the original's state
    assert_close_estimates(copy.estimate(x, 0.2), compiled.estimate(x, 0.2))
    eager.estimate(x, 0.2)


def linear_estimator(lam):
    sde = LinearSDE(torch.tensor([[0.0, 1.0], [0.0, -0.2]], dtype=F64), torch.tensor([[0.0], [1.0]], dtype=F64))
    h = QuadraticFinalCost(torch.zeros(1, 2, dtype=F64), diagonal=torch.tensor([10.0, 1.0], dtype=F64))
    return PathIntegralEstimator(sde, ControlNoise(torch.tensor([1.0], dtype=F64), lam), h, horizon=4, dt=0.05,
                                 n_rollouts=16, generator=torch.Generator().manual_seed(0), compile=True)


def test_estimators_compile_apart():
    """What torch saw vary in one estimator (its batch sizes, its λ) does not make another's first
    compile dynamic, and λ never splits the compiled graph: the new estimator compiles for its own
    static shape, and once more at another batch size."""
    counters = torch._dynamo.utils.counters
    breaks = sum(counters["graph_break"].values())
    other = linear_estimator(1.0)
    for n in (4, 5):
        other.estimate(torch.ones(n, 2, dtype=F64), 0.0)
    linear_estimator(2.0).estimate(torch.ones(4, 2, dtype=F64), 0.0)
    fresh = linear_estimator(3.0)
    graphs = counters["stats"]["unique_graphs"]
    fresh.estimate(torch.ones(3, 2, dtype=F64), 0.0)
    fresh.estimate(torch.ones(6, 2, dtype=F64), 0.0)
    assert counters["stats"]["unique_graphs"] - graphs == 2
    assert sum(counters["graph_break"].values()) == breaks


def test_reverse_mode_gradients_flow_through_the_compiled_estimate():
    eager, compiled = linear_estimator(1.0), linear_estimator(1.0)
    eager.compile = False
    grads = []
    for estimator in (compiled, eager):
        x = torch.tensor([[1.0, 0.0], [0.5, -0.3]], dtype=F64, requires_grad=True)
        estimator.estimate(x, 0.0).log_z.sum().backward()
        grads.append(x.grad)
    assert float((grads[0] - grads[1]).abs().max()) <= TOL * (1 + float(grads[1].abs().max()))
    assert float(grads[1].abs().min()) > 0.01  # non-zero: agreeing is not trivial
