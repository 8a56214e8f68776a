"""bkde: linear Koopman models ``z' = A z`` of nonlinear dynamical systems.

bkde samples a system's energy-bounded region with a Halton sequence, steps every sample
through the true dynamics, and fits ``A`` by exact least squares over those Quasi-Monte
Carlo pairs (Koopman Direct Encoding), with fixed dictionaries (RBFs, orthogonal
polynomials) or learned observables. This package is numpy in, numpy out, over the same
Rust library as the ``bkde`` command line.

>>> import bkde
>>> pendulum = bkde.System.builtin("pendulum")
>>> model = bkde.EDMD().fit(system=pendulum)            # the paper's 51,558 QMC pairs
>>> x0 = bkde.sample(pendulum, 5)
>>> model.predict(x0, steps=100).shape
(5, 101, 2)

Any simulator is a system: :meth:`System.from_function` takes a vectorised flow map
``F(X) -> Y`` (or ``F(X, U)``) or a right-hand side ``f(X) -> dX/dt`` that bkde integrates,
with the state box, ``dt`` and optionally an energy bound. bkde calls it on blocks of
states, with the GIL held only for those calls.
"""

from ._bkde import EdmdModel, InputModel, KoopmanModel, System, __version__
from .core import flow_map, sample, simulate
from .estimators import BKDE, EDMD, MPC, EDMDc, load

__all__ = ["System", "EDMD", "EDMDc", "BKDE", "MPC", "load", "EdmdModel", "InputModel", "KoopmanModel", "sample", "simulate", "flow_map", "__version__"]
