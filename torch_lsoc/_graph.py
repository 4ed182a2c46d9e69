"""Agent communication graphs and the factorial subsystems they induce (paper §II-B)."""

from __future__ import annotations

from collections.abc import Iterable

from ._validate import is_integer


def agent_id(value, what: str = "got agent") -> int:
    """``value`` as an int agent id; ``1.5``, ``"1"`` or ``True`` is a ``ValueError``, not agent 1."""
    if not is_integer(value):
        raise ValueError(f"{what} {value!r}, but agent ids are integers")
    return int(value)


class AgentGraph:
    """A validated undirected connected graph over agents ``1..N``.

    Args:
        n_agents: number of agents ``N`` (ids are 1-based).
        edges: pairs ``(i, j)`` of agent ids; order inside a pair does not matter.

    Raises:
        ValueError: on ids that are not integers (``1.5`` is not agent 1), ids outside ``1..N``,
            self-loops, repeated edges or a disconnected graph.
    """

    def __init__(self, n_agents: int, edges: Iterable[Iterable[int]]):
        if not is_integer(n_agents) or n_agents < 1:
            raise ValueError(f"n_agents must be a positive integer, got {n_agents!r}")
        self.n_agents = int(n_agents)
        self._neighbours: dict[int, set[int]] = {a: set() for a in self.agents}
        seen: set[tuple[int, int]] = set()
        for edge in edges:
            if not isinstance(edge, Iterable):
                raise ValueError(f"edges must be pairs (i, j) of agent ids, got the edge {edge!r} (one edge is [(1, 2)], not (1, 2))")
            ids = tuple(edge)
            pair = tuple(agent_id(a, f"edge {ids!r} names agent") for a in ids)
            if len(pair) != 2:
                raise ValueError(f"an edge must join two agents, got {ids!r}")
            i, j = pair
            for a in pair:
                if not 1 <= a <= self.n_agents:
                    raise ValueError(f"edge {pair} names agent {a}, but agents are 1..{self.n_agents}")
            if i == j:
                raise ValueError(f"self-loop on agent {i}: an agent is always in its own subsystem")
            key = (min(i, j), max(i, j))
            if key in seen:
                raise ValueError(f"edge {key} is given twice")
            seen.add(key)
            self._neighbours[i].add(j)
            self._neighbours[j].add(i)
        self.edges: tuple[tuple[int, int], ...] = tuple(sorted(seen))
        unreached = set(self.agents) - self._reachable_from(1)
        if unreached:
            raise ValueError(f"the agent graph is disconnected: agents {sorted(unreached)} are not connected to agent 1")

    @property
    def agents(self) -> range:
        return range(1, self.n_agents + 1)

    def neighbours(self, agent: int) -> tuple[int, ...]:
        """The neighbours of ``agent``, by id."""
        return tuple(sorted(self._neighbours[agent]))

    def subsystem(self, central: int) -> tuple[int, ...]:
        """Members of the factorial subsystem of ``central``: it and its neighbours, by id."""
        return tuple(sorted({central, *self._neighbours[central]}))

    def subsystems(self) -> dict[int, tuple[int, ...]]:
        """``{central agent: member tuple}`` for every agent."""
        return {a: self.subsystem(a) for a in self.agents}

    def _reachable_from(self, start: int) -> set[int]:
        reached, frontier = {start}, [start]
        while frontier:
            nxt = [b for a in frontier for b in self._neighbours[a] if b not in reached]
            reached.update(nxt)
            frontier = nxt
        return reached

    def __repr__(self) -> str:
        return f"AgentGraph(n_agents={self.n_agents}, edges={list(self.edges)})"
