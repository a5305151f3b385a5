"""Reproductions of the MaxCondDiv paper's experiments.

Each experiment lives in its own module with a ``main(argv)`` entry point, run as
``python -m torchrl_maxconddiv.experiments.<name>``:

- :mod:`torchrl_maxconddiv.experiments.thought_experiment`: the 2-D open-world
  thought experiment of Section 4.1 (Fig. 2, the "fireworks").

:mod:`torchrl_maxconddiv.experiments.compare` (every method at every seed on
one env, and its summary) runs as ``maxconddiv compare``;
:mod:`torchrl_maxconddiv.experiments.sweep` (one kernel reward over a grid of
``sigma`` x ``2 tau``, the paper's Fig. 15) as ``maxconddiv sweep``.

Modules are not imported here, so that ``python -m`` runs them without a
double-import warning.
"""
