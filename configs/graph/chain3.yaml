# Agents 1-2-3 in a chain: subsystems {1,2}, {1,2,3}, {2,3} (docs/discrete_experiment.md).
_target_: torch_lsoc.AgentGraph
n_agents: 3
edges: [[1, 2], [2, 3]]
