import pytest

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
