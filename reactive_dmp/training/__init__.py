"""Training of coupling-term models: the neural network (LM / Adam) and the Rai et al. 2014 baseline.

Public API:

- :func:`train_coupling_network` -> :class:`TrainingResult` (REFERENCE §5), :class:`TrainingCancelled`,
  :func:`reactive_dmp.metrics.nmse`.
- :func:`rai2014_features`, :func:`fit_rai2014` -> :class:`Rai2014Coupling` (REFERENCE §7).

All arrays are in the DMP's local frame, SI units; coupling terms in the units of the forcing term.
"""

from .adam import AdamConfig
from .lm import LMConfig
from .nn import TrainingCancelled, TrainingResult, train_coupling_network
from .rai2014 import Rai2014Coupling, fit_rai2014, rai2014_features

__all__ = [
    "AdamConfig",
    "LMConfig",
    "Rai2014Coupling",
    "TrainingCancelled",
    "TrainingResult",
    "fit_rai2014",
    "rai2014_features",
    "train_coupling_network",
]
