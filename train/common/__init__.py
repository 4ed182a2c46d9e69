"""Helpers shared by the experiment entry points in ``train/``; none of them knows an experiment.

- ``config``: one-line configuration errors, checked instantiation, the Hydra CLI wrapper (sweep
  jobs that fail do not stop the sweep; SIGTERM unwinds);
- ``overrides``: overrides Hydra would apply without effect or misread, and dict overrides the shell
  brace-expanded, refused;
- ``callbacks``, ``rundir``: a run folder belongs to one run (claimed, checked before Hydra writes);
- ``sweep``: a sweep's job list read back, and its unfinished jobs;
- ``convergence``: every iterative result recorded; unconverged ones stop a run unless allowed;
- ``memory``: the memory a run will need against what is free;
- ``results``: atomic ``results.json``, reading a sweep's runs back, flattening to columns;
- ``logging``: tensorboard runs (namespaced scalars, series, figures, hyper-parameters);
- ``plots``: grid-world and plane trajectories and heat maps in the paper's style, sweep plots.
- ``timing``: named wall-clock timings of phases.
"""
