"""psirl: stochastic inverse reinforcement learning (SIRL) by Monte Carlo EM on tabular MDPs.

Modules: :mod:`psirl.mdp` (core types), :mod:`psirl.envs` (objectworld, gridworld), :mod:`psirl.planning`
(the planning core), :mod:`psirl.likelihood` (the trajectory likelihood), :mod:`psirl.rewards`,
:mod:`psirl.mixture` (Gaussian-mixture EM), :mod:`psirl.demos`, :mod:`psirl.metrics`, :mod:`psirl.io` (worlds
and demos as files), :mod:`psirl.results` (the result layout), :mod:`psirl.files` (atomic writes, locks,
fingerprints), :mod:`psirl.irl` (MaxEnt, Deep MaxEnt, SIRL/DSIRL by MCEM, solution sets, BIRL),
:mod:`psirl.config` (settings fields and the options made from them), :mod:`psirl.cli`. The design:
``docs/design.md``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("psirl")
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"
