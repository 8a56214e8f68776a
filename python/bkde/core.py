"""Sampling and simulation of a :class:`bkde.System`, numpy in and out."""

from __future__ import annotations

from typing import Optional

import numpy as np

from . import _bkde
from ._bkde import System

__all__ = ["sample", "simulate", "flow_map", "as_states"]


def as_states(x, d: int, name: str = "x") -> np.ndarray:
    """``x`` as a C-contiguous float64 array of ``n x d`` states.

    Any array-like is accepted: other dtypes, Fortran order and strided views are copied
    (numpy's ``ascontiguousarray``); a single state of shape ``(d,)`` is one row. Anything
    that does not hold ``d`` finite values per row is a ``ValueError``.
    """
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected real numbers, got an array of dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim == 1 and a.shape[0] == d:
        a = a.reshape(1, d)
    if a.ndim != 2 or a.shape[1] != d:
        raise ValueError(f"{name}: expected shape (n, {d}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        row = int(np.argwhere(~np.isfinite(a))[0][0])
        raise ValueError(f"{name}: row {row} is not finite: {a[row]}")
    return a


def _as_inputs(u, n: int, steps: int, p: int) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(u, dtype=np.float64))
    if a.ndim == 2 and a.shape == (steps, p):
        a = np.broadcast_to(a, (n, steps, p)).copy()
    if a.shape != (n, steps, p):
        raise ValueError(
            f"u: expected shape ({n}, {steps}, {p}) (an input per state, step and input) "
            f"or ({steps}, {p}) (one sequence for all), got {a.shape}"
        )
    return a


def sample(
    system: System, n: int, *, raw: bool = False, start: int = 0, device: str = "cpu"
) -> np.ndarray:
    """Halton samples of ``system``'s region ``{x in box : H(x) <= H_max}``.

    ``n`` accepted states (``n x d``), or with ``raw=True`` those of the ``n`` Halton indices
    ``start .. start + n`` that lie in the region (the paper's pendulum set is
    ``sample(pendulum, 80_000, raw=True)``: 51,558 states). ``device`` is ``"cpu"``,
    ``"gpu"`` or ``"auto"``, the GPU's precision after a colon (``"gpu:f64"``).
    """
    return _bkde.sample(system, int(n), raw=raw, start=int(start), device=device)


def flow_map(
    system: System,
    x,
    u=None,
    *,
    integrator: str = "rk4",
    substeps: Optional[int] = None,
    device: str = "cpu",
) -> np.ndarray:
    """The discrete map ``x(t + dt)`` of each state of ``x`` (``n x d``), with each state's
    input ``u`` (``n x p``) held over the step when given.

    ``integrator`` is ``"rk4"`` or ``"rk8"``, with ``substeps`` steps per ``dt``
    (default: the system's). A system of functions with a flow map calls it instead.
    """
    xs = as_states(x, system.dim, "x")
    us = None if u is None else as_states(u, system.n_inputs, "u")
    return _bkde.flow_map(system, xs, us, integrator=integrator, substeps=substeps, device=device)


def simulate(
    system: System,
    x0,
    steps: int,
    u=None,
    *,
    integrator: str = "rk4",
    substeps: Optional[int] = None,
    device: str = "cpu",
) -> np.ndarray:
    """Trajectories of ``steps`` steps from each state of ``x0``: shape
    ``(n, steps + 1, d)``, the initial states first.

    ``u``: inputs held over each step, ``(n, steps, p)`` or one sequence ``(steps, p)``
    for every trajectory.
    """
    xs = as_states(x0, system.dim, "x0")
    us = None if u is None else _as_inputs(u, xs.shape[0], int(steps), system.n_inputs)
    return _bkde.simulate(
        system, xs, int(steps), us, integrator=integrator, substeps=substeps, device=device
    )
