"""Experiments reproducing the paper's results; each module is one ``ferl experiment <name>``.

A module ``ferl/experiments/<name>.py`` that defines ``register_experiment(sub)`` (adding one
sub-parser called ``<name>`` with ``func`` set) is discovered by :mod:`ferl.cli.experiment`.
Shared figure helpers in the paper's style: :mod:`ferl.experiments.plotting`.
"""
