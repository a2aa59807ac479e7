"""Experiments reproducing the paper's results; each module is one ``ferl experiment <name>``.

A module ``ferl/experiments/<name>.py`` that defines ``register_experiment(sub)`` (adding one
sub-parser called ``<name>`` with ``func`` set) is discovered by :mod:`ferl.cli.experiment`.
What they share: :mod:`ferl.experiments.common` (trace pools, oracle teacher, summaries, results,
command line), :mod:`ferl.experiments.evaluation` (the reward experiments' test set and metrics),
:mod:`ferl.experiments.plotting` (figures in the paper's style); seeds: :mod:`ferl.seeding`.
"""
