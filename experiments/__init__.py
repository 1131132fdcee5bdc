"""Results tooling of truck_lanes: read run directories, write tables, figures and analyses.

Run from the repository root; one command regenerates everything under ``results/`` and the
generated blocks of ``docs/results.md``::

    python -m experiments.aggregate

Modules:
    run_dirs: find run directories and tell which run (env, agent, net, seed) each holds.
    loading: every run's ``evaluations.csv`` as one long DataFrame.
    tables: Table II, the late-training table, the before/after table, ``runs.md``.
    figures: the learning curves, histograms and action shares (one mean-and-band plot).
    dips: when the collision-free dips fall relative to the hard target-network updates.
    collision_analysis, failure_summary: replay and classify the final models' failures.
    aggregate: the one command.

What this package may import: the standard library, numpy, pandas, yaml, matplotlib, and
the public API of ``truck_lanes``: the names that ``truck_lanes``, ``truck_lanes.sim``,
``truck_lanes.envs`` and ``truck_lanes.agents`` export in their ``__all__``. Never a private
module of the package (``truck_lanes.sim.layout``, ``truck_lanes.envs.evaluation`` ...);
``tests/test_experiments.py`` checks it. The ``truck_lanes`` package never imports
``experiments``.
"""
