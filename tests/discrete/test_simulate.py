import math

import pytest
import torch

from torch_lsoc import compose_log_z, kernel_log_weights
from torch_lsoc.discrete import SubsystemPolicy, joint_control, run_team, solve

from .oracles import PAPER_COMPONENTS, PAPER_NEW, paper_team

STARTS = [(5, 1), (5, 2), (1, 5)]


@pytest.fixture(scope="module")
def team_and_solutions():
    team = paper_team()
    sols = {}
    for j, sub in team.subsystems.items():
        h = torch.stack([team.final_cost(j, c, 100.0) for c in PAPER_COMPONENTS])
        sols[j] = (solve(sub.passive, sub.q, sub.boundary, h).log_z, h)
    return team, sols


def _policies(team, sols, task):
    return {
        j: SubsystemPolicy(j, sub.members, sub.passive, sub.q, sub.boundary, sols[j][0][task], sols[j][1][task])
        for j, sub in team.subsystems.items()
    }


def _cells(team, cells):
    return torch.tensor([team.grid.index(c) for c in cells])


def test_component_episodes_shapes_and_semantics(team_and_solutions):
    team, sols = team_and_solutions
    targets = _cells(team, [PAPER_COMPONENTS[0][a] for a in (1, 2, 3)])
    ep = run_team(_policies(team, sols, 0), _cells(team, STARTS), targets, episodes=300, generator=torch.Generator().manual_seed(0))
    T1, E, N = ep.states.shape
    assert (E, N) == (300, 3) and T1 <= 51 and ep.costs.shape == (300, 3)
    assert torch.equal(ep.states[0], _cells(team, STARTS).expand(300, 3))
    # Frozen agents never move again; agents that froze sit on a boundary of their subsystem.
    for e in range(20):
        for a in range(3):
            s = int(ep.freeze_steps[e, a])
            if s >= 0:
                assert (ep.states[s:, e, a] == ep.states[s, e, a]).all()
    # Every move is to a wind successor (self or 4-neighbour).
    steps = (ep.states[1:] - ep.states[:-1]).abs()
    assert bool(((steps == 0) | (steps == 1) | (steps == 5)).all())
    assert ep.success.float().mean() > 0.9  # the component policy reaches its own targets


def test_seeded_runs_repeat(team_and_solutions):
    team, sols = team_and_solutions
    args = (_policies(team, sols, 1), _cells(team, STARTS), _cells(team, [(3, 3), (3, 3), (5, 4)]))
    a = run_team(*args, episodes=50, generator=torch.Generator().manual_seed(5))
    b = run_team(*args, episodes=50, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.states, b.states) and torch.equal(a.costs, b.costs)


def test_first_move_frequencies_follow_local_marginal(team_and_solutions):
    team, sols = team_and_solutions
    pols = _policies(team, sols, 0)
    starts = _cells(team, STARTS)
    E = 4000
    ep = run_team(pols, starts, starts, episodes=E, max_steps=1, generator=torch.Generator().manual_seed(1))
    pol = pols[3]  # agent 3 in subsystem (2, 3)
    control = joint_control(pol.log_z, pol.passive, starts[[1, 2]][None])
    probs, succ = control.local(1)[0, 0].exp(), control.successors[1][0]
    for p, s in zip(probs.tolist(), succ.tolist(), strict=True):
        freq = (ep.states[1, :, 2] == s).float().mean().item()
        assert abs(freq - p) < 4 * math.sqrt(p * (1 - p) / E) + 1e-12  # 4σ binomial band


def test_one_step_cost_accounting():
    # Agent 3 starts one step from its goal: its cost = q + λ log(u/p) of the step, plus the
    # final cost at the new joint state of its subsystem (agents 2, 3) if it froze there.
    team = paper_team()
    sub = team.subsystems[3]
    h = team.final_cost(3, PAPER_COMPONENTS[0], 100.0)
    log_z = solve(sub.passive, sub.q, sub.boundary, h).log_z[0]
    pol = SubsystemPolicy(3, sub.members, sub.passive, sub.q, sub.boundary, log_z, h)
    others = {j: SubsystemPolicy(j, s.members, s.passive, s.q, s.boundary, torch.zeros_like(s.q), torch.zeros_like(s.q)) for j, s in team.subsystems.items() if j != 3}
    starts = _cells(team, [(2, 2), (2, 2), (3, 5)])
    ep = run_team({**others, 3: pol}, starts, starts, episodes=200, max_steps=1, generator=torch.Generator().manual_seed(2))
    assert (ep.freeze_steps[:, 2] == 1).any() and (ep.freeze_steps[:, 2] == -1).any()  # both branches
    control = joint_control(log_z, sub.passive, starts[[1, 2]][None])
    local = control.local(1)[0, 0]
    for e in range(200):
        nxt = int(ep.states[1, e, 2])
        d = control.successors[1][0].tolist().index(nxt)
        expected = sub.q[starts[1], starts[2]] + local[d] - control.log_passive[1][0, d]
        if ep.freeze_steps[e, 2] == 1:
            assert sub.boundary[ep.states[1, e, 1], nxt]
            expected = expected + h[ep.states[1, e, 1], nxt]
        assert ep.costs[e, 2].item() == pytest.approx(expected.item(), abs=1e-10)


def test_kernel_composite_ends_on_component_targets(team_and_solutions):
    # docs/discrete_experiment.md: the kernel composite's composed final cost has its minima at the components'
    # targets, so it does not reach the new targets: report it, don't tune it away.
    team, sols = team_and_solutions
    pols = {}
    for j, sub in team.subsystems.items():
        targets = torch.stack([team.stacked_target(j, c) for c in PAPER_COMPONENTS])
        log_w = kernel_log_weights(targets, team.stacked_target(j, PAPER_NEW), 1.0)
        pols[j] = SubsystemPolicy(j, sub.members, sub.passive, sub.q, sub.boundary, compose_log_z(sols[j][0], log_w), team.final_cost(j, PAPER_NEW, 100.0))
    new = _cells(team, [PAPER_NEW[a] for a in (1, 2, 3)])
    ep = run_team(pols, _cells(team, STARTS), new, episodes=200, generator=torch.Generator().manual_seed(3))
    assert ep.success.float().mean() < 0.1


def test_per_episode_starts_run_like_repeated_starts_and_bad_starts_are_refused(team_and_solutions):
    """``x0 (E, N)`` holding one start ``E`` times is the ``(N,)`` start with ``episodes=E``: the
    same draws give the same moves."""
    team, sols = team_and_solutions
    pols, starts, targets = _policies(team, sols, 0), _cells(team, STARTS), _cells(team, [(3, 3), (3, 3), (5, 4)])
    repeated = run_team(pols, starts, targets, episodes=7, generator=torch.Generator().manual_seed(4))
    stacked = run_team(pols, starts.expand(7, 3), targets, generator=torch.Generator().manual_seed(4))
    assert torch.equal(repeated.states, stacked.states) and torch.equal(repeated.costs, stacked.costs)
    mixed = torch.stack([starts, _cells(team, [(1, 1), (1, 2), (2, 5)])])
    run = run_team(pols, mixed, targets, generator=torch.Generator().manual_seed(4))
    assert torch.equal(run.states[0], mixed) and run.states.shape[1:] == (2, 3)
    with pytest.raises(ValueError, match="episodes=3 but x0 holds 2"):
        run_team(pols, mixed, targets, episodes=3)
    with pytest.raises(ValueError, match=r"targets must have shape \(N,\)"):
        run_team(pols, starts, targets[:2])
    with pytest.raises(ValueError, match=r"x0 must have shape \(N,\) or \(E, N\)"):
        run_team(pols, starts.reshape(1, 1, 3), targets)


def test_starts_that_are_not_state_indices_are_refused(team_and_solutions):
    team, sols = team_and_solutions
    pols, starts, targets = _policies(team, sols, 0), _cells(team, STARTS), _cells(team, [(3, 3), (3, 3), (5, 4)])
    with pytest.raises(TypeError, match="x0 must hold integer state indices, got torch.float32"):
        run_team(pols, starts.float(), targets)
    with pytest.raises(ValueError, match=r"targets\[2\] = 25 is not a state of agent 3 \(0..24\)"):
        run_team(pols, starts, torch.tensor([0, 0, 25]))
    with pytest.raises(ValueError, match=r"x0\[1, 0\] = -1 is not a state of agent 1"):
        run_team(pols, torch.stack([starts, torch.tensor([-1, 0, 0])]), targets)


@pytest.mark.parametrize("lam", [-1.0, 0.0, math.nan, math.inf])
def test_lam_that_is_not_finite_and_positive_is_refused(team_and_solutions, lam):
    team, sols = team_and_solutions
    with pytest.raises(ValueError, match="lam must be finite and positive"):
        run_team(_policies(team, sols, 0), _cells(team, STARTS), _cells(team, STARTS), lam=lam)


def test_a_log_z_of_several_tasks_is_refused_not_read_as_task_0(team_and_solutions):
    team, sols = team_and_solutions
    pols = _policies(team, sols, 0)
    sub = team.subsystems[2]
    several = {**pols, 2: SubsystemPolicy(2, sub.members, sub.passive, sub.q, sub.boundary, sols[2][0], sols[2][1][0])}
    with pytest.raises(ValueError, match=r"policies\[2\].log_z must have its subsystem's state shape \(25, 25, 25\) \(one task\), got \(2, 25, 25, 25\)"):
        run_team(several, _cells(team, STARTS), _cells(team, STARTS))
    narrow = {**pols, 2: SubsystemPolicy(2, sub.members, sub.passive, sub.q, sub.boundary, sols[2][0][0], sols[2][1][0].float())}
    with pytest.raises(TypeError, match=r"policies\[2\].final_cost is torch.float32 on cpu, but policies\[2\].q is torch.float64"):
        run_team(narrow, _cells(team, STARTS), _cells(team, STARTS))


def test_the_same_seed_gives_the_same_moves_whatever_the_order_of_the_policies(team_and_solutions):
    team, sols = team_and_solutions
    pols, starts, targets = _policies(team, sols, 0), _cells(team, STARTS), _cells(team, [(2, 2), (2, 2), (4, 5)])
    ordered = run_team(pols, starts, targets, episodes=40, generator=torch.Generator().manual_seed(6))
    shuffled = run_team({3: pols[3], 1: pols[1], 2: pols[2]}, starts, targets, episodes=40, generator=torch.Generator().manual_seed(6))
    assert torch.equal(ordered.states, shuffled.states) and torch.equal(ordered.costs, shuffled.costs)


def test_subsystems_that_disagree_on_an_agents_states_are_refused(team_and_solutions):
    # The last subsystem's count was kept, so starts were range-checked against it alone.
    team, sols = team_and_solutions
    pols = _policies(team, sols, 0)
    sub = team.subsystems[3]
    shape = (sub.q.shape[0], sub.q.shape[1] - 1)  # agent 3 with one cell fewer here
    zeros = torch.zeros(shape, dtype=sub.q.dtype)
    odd = {**pols, 3: SubsystemPolicy(3, sub.members, sub.passive, zeros, sub.boundary[:, :-1], zeros, zeros)}
    a, b = sub.members
    with pytest.raises(ValueError, match=rf"agent {b} has {sub.q.shape[1]} states in subsystem 2 but {shape[1]} in subsystem 3"):
        run_team(odd, _cells(team, STARTS), _cells(team, STARTS))
