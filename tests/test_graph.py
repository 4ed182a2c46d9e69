import numpy as np
import pytest
import torch

from torch_lsoc import AgentGraph


def test_paper_subsystems():
    g = AgentGraph(3, [(2, 1), (2, 3)])
    assert g.subsystems() == {1: (1, 2), 2: (1, 2, 3), 3: (2, 3)}
    assert g.neighbours(2) == (1, 3)


@pytest.mark.parametrize(
    "n, edges, message",
    [
        (3, [(1, 2)], "disconnected"),
        (3, [(1, 1), (2, 3)], "self-loop"),
        (3, [(1, 4)], "agents are 1..3"),
        (3, [(1, 2), (2, 1), (2, 3)], "twice"),
        (0, [], "positive integer"),
        (2, [(1, 2, 3)], "two agents"),
    ],
)
def test_bad_graphs(n, edges, message):
    with pytest.raises(ValueError, match=message):
        AgentGraph(n, edges)


@pytest.mark.parametrize(
    "n, edges, message",
    [
        (3, [(1.5, 2), (2, 3)], r"edge \(1.5, 2\) names agent 1.5, but agent ids are integers"),
        (2, ["12"], r"edge \('1', '2'\) names agent '1'"),
        (2, [(True, 2)], "names agent True"),
        (3, [(1, 2), (2, float("nan"))], "names agent nan"),
        (True, [], "n_agents must be a positive integer, got True"),
        (2.5, [(1, 2)], "n_agents must be a positive integer, got 2.5"),
    ],
)
def test_ids_that_are_not_integers_are_refused_not_truncated(n, edges, message):
    with pytest.raises(ValueError, match=message):
        AgentGraph(n, edges)


def test_integer_scalars_of_numpy_and_torch_are_ids():
    g = AgentGraph(np.int64(3), [(np.int32(1), torch.tensor(2)), (2.0, 3)])
    assert g.edges == ((1, 2), (2, 3)) and all(type(a) is int for edge in g.edges for a in edge)
