"""EDMD fits sharded over a Dask cluster (``pip install "bkde[dask]"``).

A run's QMC pairs are the sampler's indices ``start .. start + samples``; shard ``k`` of
``N`` is a slice of that range, sampled, stepped through the system and reduced into its
least-squares factor on a worker, as a pure function of its range: a lost worker's shard
is computed again by Dask and gives the same bytes. The factors merge on the cluster in a
fixed tree (``bkde._bkde.merge_plan``): merges run where their inputs are, as soon as
both are ready, and the result does not depend on which shard finished first. Only the
merged factor (``(2m)^2`` values at most) comes back, and it is solved here exactly as a
one-process fit would be::

    from dask.distributed import Client, LocalCluster
    import bkde, bkde.dask

    client = Client(LocalCluster(n_workers=2))
    model = bkde.dask.fit_edmd(client, bkde.System.builtin("pendulum"), bkde.EDMD(),
                               shards=8, samples=80_000)

On a Slurm cluster the client comes from ``dask_jobqueue.SLURMCluster`` (docs/scale-out.md).
Each task calls the extension with the GIL released, so a worker with several threads runs
several shards at once.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Union

from . import _bkde
from ._bkde import System
from .estimators import EDMD

__all__ = ["fit_edmd", "submit_edmd", "shard_factor", "merge_factors"]

SystemLike = Union[System, Callable[[], System]]


def _system(system: SystemLike) -> System:
    """``system``, or what a function that builds it returns (on the worker that calls it)."""
    if isinstance(system, System):
        return system
    built = system()
    if not isinstance(built, System):
        raise TypeError(f"the system function returned {type(built).__name__}, not a bkde.System")
    return built


def shard_factor(system: SystemLike, params: dict, index: int, count: int,
                 samples: Optional[int], start: int) -> bytes:
    """Shard ``index`` (0-based) of ``count``: its factor file's bytes (a worker's task)."""
    return _bkde.fit_edmd(_system(system), None, None, samples=samples, raw=True,
                          start=int(start), shard=(int(index), int(count)), **params)


def merge_factors(earlier: bytes, later: bytes) -> bytes:
    """Two factor files of consecutive shards merged (a worker's task)."""
    return _bkde.merge_factors([earlier, later])


def submit_edmd(client: Any, system: SystemLike, estimator: Optional[EDMD] = None, *,
                shards: int, samples: Optional[int] = None, start: int = 0,
                retries: int = 0) -> tuple:
    """Submits the shards of ``estimator``'s fit and their merges to ``client``.

    Returns ``(root, shard_futures)``: the future of the merged factor file's bytes and the
    shards' own futures (to watch them). ``retries`` re-runs a task that raised; a task
    lost with its worker is recomputed by Dask whatever it is.
    """
    estimator = EDMD() if estimator is None else estimator
    if not isinstance(estimator, EDMD):
        raise TypeError(f"bkde.dask shards an EDMD fit, not {type(estimator).__name__}")
    if int(shards) < 1:
        raise ValueError(f"shards must be at least 1, not {shards}")
    if isinstance(system, System) and system.kind == "function":
        raise TypeError(
            f"the system {system.name!r} is made of Python functions and cannot be sent to "
            "the workers: pass a function that builds it (bkde.dask.fit_edmd(client, "
            "lambda: System.from_function(...), ...)), so each worker builds its own")
    params = estimator._native_params(_system(system))
    futures = [
        client.submit(shard_factor, system, params, k, int(shards), samples, int(start),
                      pure=True, retries=retries)
        for k in range(int(shards))
    ]

    def tree(node):
        if isinstance(node, int):
            return futures[node]
        earlier, later = node
        return client.submit(merge_factors, tree(earlier), tree(later), pure=True,
                             retries=retries)

    return tree(_bkde.merge_plan(int(shards))), futures


def fit_edmd(client: Any, system: SystemLike, estimator: Optional[EDMD] = None, *,
             shards: int, samples: Optional[int] = None, start: int = 0,
             retries: int = 0) -> EDMD:
    """Fits ``estimator`` (an :class:`bkde.EDMD`, default ``EDMD()``) on ``system``'s QMC
    pairs, ``samples`` raw indices from ``start`` cut into ``shards`` shards computed on
    ``client``'s workers, merged on the cluster and solved here.

    The model is the one ``estimator.fit(system=system, samples=samples, start=start)``
    fits, to rounding (bit for bit where the shards' rows are equal power-of-two numbers of
    the QR's leaves). ``system`` is a :class:`bkde.System` (a built-in or a system file;
    a file must be readable at the same path on the workers) or a function that builds it
    (a system of Python functions: each worker builds its own). ``estimator.shards_`` is
    the merged factor's header (each shard's range, rows, device and seconds).
    """
    estimator = EDMD() if estimator is None else estimator
    root, _ = submit_edmd(client, system, estimator, shards=shards, samples=samples,
                          start=start, retries=retries)
    merged = root.result()
    local = _system(system)
    estimator.model_ = _bkde.fit_edmd(local, None, None, samples=samples, raw=True,
                                      start=int(start), factors=[merged],
                                      progress=estimator.progress,
                                      **estimator._native_params(local))
    estimator.shards_ = _bkde.factor_info(merged)
    return estimator
