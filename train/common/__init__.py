"""Helpers shared by the experiment entry points in ``train/``; none of them knows an experiment.

- ``config``: one-line configuration errors, checked instantiation, the Hydra CLI wrapper;
- ``shell``: undoing the shell's brace expansion of unquoted dict overrides;
- ``results``: atomic ``results.json``, reading a sweep's runs back, flattening to columns;
- ``logging``: tensorboard runs (namespaced scalars, series, figures, hyper-parameters);
- ``plots``: grid-world and plane trajectories and heat maps in the paper's style, sweep plots.
- ``timing``: named wall-clock timings of phases.
"""
