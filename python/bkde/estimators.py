"""Estimators with ``fit`` / ``predict`` / ``score``, as scikit-learn and PyKoopman users
expect them."""

from __future__ import annotations

import inspect
import json
from typing import Any, Callable, Optional, Sequence

import numpy as np

from . import _bkde
from ._bkde import System
from .core import as_states

__all__ = ["EDMD", "EDMDc", "BKDE", "MPC", "load"]

Progress = Callable[[str, int, Optional[int]], Any]


def _data_system(x: np.ndarray, y: np.ndarray) -> System:
    """A data-only system whose box holds every state of ``x`` and ``y``."""
    both = np.vstack([x, y])
    lo, hi = both.min(axis=0), both.max(axis=0)
    pad = np.where(hi > lo, 0.0, 0.5)
    d = x.shape[1]
    return System.from_function(
        states=[f"x{i}" for i in range(d)],
        bounds=[(float(a - p), float(b + p)) for a, b, p in zip(lo, hi, pad)],
        dt=1.0,
        name="data",
    )


class _Params:
    """scikit-learn's parameter protocol, read from ``__init__``'s signature as its
    ``BaseEstimator`` reads it: every constructor argument is an attribute of the same
    name, stored as given (so ``sklearn.base.clone`` works), and converted at ``fit``."""

    @classmethod
    def _param_names(cls) -> list:
        sig = inspect.signature(cls.__init__)
        return [
            p.name
            for p in sig.parameters.values()
            if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        ]

    def get_params(self, deep: bool = True) -> dict:
        """The constructor's parameters (scikit-learn's protocol)."""
        return {k: getattr(self, k) for k in self._param_names()}

    def set_params(self, **params):
        """Sets constructor parameters by name (scikit-learn's protocol); returns self."""
        names = self._param_names()
        for k, v in params.items():
            if k not in names:
                raise ValueError(f"{type(self).__name__} has no parameter {k!r}")
            setattr(self, k, v)
        return self


def _ints(v) -> Optional[list]:
    return None if v is None else [int(x) for x in v]


class _Lifted(_Params):
    """What every fitted model offers: its matrix, its spectrum, its observables."""

    model_: Any = None

    def _model(self):
        if self.model_ is None:
            raise ValueError(f"this {type(self).__name__} is not fitted yet: call fit first")
        return self.model_

    def _dim(self) -> int:
        """State dimension (a fitted model's)."""
        return self._model().system.dim

    @property
    def A(self) -> np.ndarray:
        """``A``: ``z(x_{t+1}) ≈ A z(x_t) (+ B u)``, the state first in ``z``."""
        return self._model().A

    @property
    def eigenvalues_(self) -> np.ndarray:
        re, im = self._model().eigenvalues
        return re + 1j * im

    @property
    def n_observables_(self) -> int:
        return self._model().n_observables

    def lift(self, X) -> np.ndarray:
        """The observables ``z(x)`` of each state (``n x m``), the state first."""
        return self._model().lift(as_states(X, self._dim(), "X"))


class _Model(_Lifted):
    """An autonomous model: rollouts and scores."""

    def predict(self, x0, steps: int = 1, rollout: str = "reencode") -> np.ndarray:
        """``steps`` steps from each state of ``x0``: shape ``(n, steps + 1, d)``.

        ``rollout="reencode"`` lifts every predicted state again (the paper's evaluation);
        ``"linear"`` is ``z_t = A^t z(x_0)``.
        """
        x = as_states(x0, self._dim(), "x0")
        if len(x) == 0 and int(steps) >= 1:
            return np.empty((0, int(steps) + 1, self._dim()))
        return self._model().predict(x, int(steps), rollout)

    def score(self, X, Y) -> float:
        """The coefficient of determination R² of the one-step predictions of ``Y`` from
        ``X`` (1 is perfect), as scikit-learn's regressors and PyKoopman score."""
        d = self._dim()
        x, y = as_states(X, d, "X"), as_states(Y, d, "Y")
        pred = self.predict(x, 1)[:, 1, :]
        ss_res = float(np.sum((y - pred) ** 2))
        ss_tot = float(np.sum((y - y.mean(axis=0)) ** 2))
        return 1.0 - ss_res / ss_tot if ss_tot > 0 else float(ss_res == 0.0)

    def error(self, trajectories, rollout: str = "reencode") -> np.ndarray:
        """The mean absolute error of predictions from each trajectory's first state, per
        step and coordinate: shape ``(steps, d)`` for trajectories ``(n, steps, d)``."""
        d = self._dim()
        t = np.asarray(trajectories, dtype=np.float64)
        if t.ndim != 3 or t.shape[2] != d:
            raise ValueError(f"trajectories: expected shape (n, steps, {d}), got {t.shape}")
        pred = self.predict(t[:, 0, :], t.shape[1] - 1, rollout)
        return np.mean(np.abs(pred - t), axis=0)


def _pairs(X, Y, trajectories, d: Optional[int]):
    """``(x, y)`` as checked arrays from pairs or trajectories, or ``(None, None)``."""
    if trajectories is not None:
        if X is not None or Y is not None:
            raise ValueError("give pairs (X, Y) or trajectories, not both")
        t = np.asarray(trajectories, dtype=np.float64)
        if t.ndim != 3 or t.shape[1] < 2:
            raise ValueError(f"trajectories: expected shape (n, steps >= 2, d), got {t.shape}")
        X = t[:, :-1, :].reshape(-1, t.shape[2])
        Y = t[:, 1:, :].reshape(-1, t.shape[2])
    if (X is None) != (Y is None):
        raise ValueError("give both X and Y (pairs), or neither (the QMC pairs of system)")
    if X is None:
        return None, None
    if d is None:
        d = np.asarray(X).reshape(len(X), -1).shape[1]
    x, y = as_states(X, d, "X"), as_states(Y, d, "Y")
    if x.shape != y.shape:
        raise ValueError(f"X has shape {x.shape} and Y {y.shape}: one Y row per X row")
    return x, y


class EDMD(_Model):
    """EDMD / KDE with a fixed dictionary: ``A`` by exact least squares on the lifted pairs.

    Fitted on a system's Quasi-Monte Carlo pairs (``fit(system=...)``: Halton samples of
    its region stepped through its flow map, which is Koopman Direct Encoding with this
    dictionary) or on given pairs (``fit(X, Y)``, or ``fit(trajectories=T)``).

    Parameters
    ----------
    dictionary : ``"rbf"`` (Gaussian RBFs), ``"thin-plate"`` (thin-plate splines
        ``r² ln r`` at the RBF centres, no width), ``"legendre"`` or ``"chebyshev"``
        (orthogonal polynomials on the state box), or the unions ``"legendre+rbf"``,
        ``"legendre+thin-plate"``, ``"legendre+switch"`` (with a switched system's switch
        observables); the state is always in it.
    n_rbf, width_factor, width, centres : the RBFs: their count (centres at the first
        Halton points of the region, or ``centres`` given, ``n x d``), and their width,
        ``width_factor`` times the mean centre spacing or ``width`` in box-normalised units.
    degree, index_set : the polynomials: largest degree, ``"total"`` or ``"hyperbolic"``.
    angles : the coordinates that are angles (indices): the polynomial dictionaries take
        the trigonometric family ``1, cos k x, sin k x`` in them (2 pi-periodic).
    solver : ``"qr"`` (exact least squares on the rows) or ``"gram"`` (the paper's normal
        equations ``A = Q R^+``).
    rcond : relative cut-off on the singular values (default ``max(N, m) eps``).
    select : choose the dictionary and cut-off on held-out QMC pairs (never on data you
        score with): the grid is Legendre degrees and 100/200/400 RBFs, each with several
        cut-offs; ``select_degrees`` (the basis: ``"chebyshev"``'s when that is the
        dictionary, else Legendre), ``select_rbf``, ``select_rcond`` replace parts of it,
        ``select_union`` adds Legendre + RBF unions as ``(degree, n_rbf)`` pairs. The table
        is ``selection_`` after the fit.
    encoder, encoder_seed : add an encoder (an MLP with Mish, hidden widths ``[..., m]``:
        ``m`` observables) to the dictionary, trained by ``train_steps`` with the rest fixed:
        it learns what the fixed dictionary misses.
    train_steps, train_lr : train the RBFs' centres and width (an ``"rbf"`` or
        ``"thin-plate"`` dictionary, or a union's RBF part) and an ``encoder``'s weights by
        variable projection for at most ``train_steps`` L-BFGS steps before the fit,
        early-stopped on held-out pairs (``train_lr``: the largest change of a parameter a
        step); the record is ``training_``. It helps where the exact solve is well
        conditioned (narrow RBFs, low-degree polynomials with an encoder), not where it is
        at the rounding floor (the default 4x width).
    switch_form, switch_times, switch_degree : the switch observables
        (``"legendre+switch"`` only; ``None``: ``"integrals"``, 9, 1) of each switching
        function ``s_i`` at the states drifted by ``0, dt / (n - 1), ..., dt`` (``n =
        switch_times``), times Legendre polynomials ``q_k`` up to ``switch_degree``:
        ``"integrals"``, the two moments
        ``int (1 - u)^m max(s_i, 0) du`` (``m = 0, 1``) over the RK4-drifted path, or
        ``"values"``, ``max(s_i(x_j), 0)`` at each midpoint-drifted time.
    sampler, sampler_seed, shift : the points of the QMC pairs: ``"halton"`` (the paper's,
        unscrambled), ``"scrambled-halton"`` (random digit permutations), ``"sobol"``
        (Owen-scrambled, Joe-Kuo direction numbers) or ``"random"`` (plain Monte Carlo),
        randomised by ``sampler_seed``; ``shift`` adds a Cranley-Patterson random shift.
        Fits with seeds ``0, 1, ...`` are independent replicates: their spread estimates the
        sampling error of ``A``.
    replicates : fit on this many randomisations of a randomised sampler (seeds
        ``sampler_seed, +1, ...``) and report the mean ± standard error of the one-step
        error, the MAE on the seeded validation trajectories (``bkde edmd``'s), the leading
        eigenvalues and the spread of ``A`` (``replicates_``); the model is replicate 0's.
    target_error, target_on, max_raw : double every replicate's samples (appended, not
        refitted; 4 replicates unless ``replicates`` says otherwise) until the relative
        standard error of the held-out one-step MAE (``target_on="one-step"``) or of ``A``
        (``"a"``) is below ``target_error``, at most ``max_raw`` raw indices (default 2^24);
        ``target_`` is the trail, ``n_samples_`` the N chosen.
    integrator, substeps : the flow map of the QMC pairs (``"rk4"`` or ``"rk8"``).
    device : ``"cpu"`` (f64 reference), ``"gpu"`` or ``"auto"``, the GPU kernels' precision
        after a colon: ``"gpu:f64"`` (the CPU's model), ``"gpu:df64"``, ``"gpu:f32"``
        (``"gpu"``: f64 where the adapter has it, else df64).
    progress : ``None`` (silent), or ``callback(phase, done, total)``.

    Attributes (after ``fit``)
    --------------------------
    A, eigenvalues_, diagnostics_ (rank, cut-off, condition, training error),
    selection_, training_, dictionary_, n_observables_, n_samples_, system_, model_.
    """

    def __init__(
        self,
        dictionary: str = "rbf",
        *,
        n_rbf: int = _bkde.DEFAULT_N_RBF,
        width_factor: float = _bkde.DEFAULT_WIDTH_FACTOR,
        width: Optional[float] = None,
        centres=None,
        degree: int = _bkde.DEFAULT_DEGREE,
        index_set: str = "total",
        angles=(),
        solver: str = "qr",
        rcond: Optional[float] = None,
        select: bool = False,
        select_degrees: Optional[Sequence[int]] = None,
        select_rbf: Optional[Sequence[int]] = None,
        select_union: Optional[Sequence[Sequence[int]]] = None,
        select_rcond: Optional[Sequence[float]] = None,
        encoder: Optional[Sequence[int]] = None,
        encoder_seed: int = 0,
        train_steps: int = 0,
        train_lr: float = 1e-2,
        switch_form: Optional[str] = None,
        switch_times: Optional[int] = None,
        switch_degree: Optional[int] = None,
        sampler: str = "halton",
        sampler_seed: int = 0,
        shift: bool = False,
        replicates: int = 1,
        target_error: Optional[float] = None,
        target_on: str = "one-step",
        max_raw: Optional[int] = None,
        integrator: str = "rk4",
        substeps: Optional[int] = None,
        device: str = "cpu",
        progress: Optional[Progress] = None,
    ):
        self.dictionary = dictionary
        self.n_rbf = n_rbf
        self.width_factor = width_factor
        self.width = width
        self.centres = centres
        self.degree = degree
        self.index_set = index_set
        self.angles = angles
        self.solver = solver
        self.rcond = rcond
        self.select = select
        self.select_degrees = select_degrees
        self.select_rbf = select_rbf
        self.select_union = select_union
        self.select_rcond = select_rcond
        self.encoder = encoder
        self.encoder_seed = encoder_seed
        self.train_steps = train_steps
        self.train_lr = train_lr
        self.switch_form = switch_form
        self.switch_times = switch_times
        self.switch_degree = switch_degree
        self.sampler = sampler
        self.sampler_seed = sampler_seed
        self.shift = shift
        self.replicates = replicates
        self.target_error = target_error
        self.target_on = target_on
        self.max_raw = max_raw
        self.integrator = integrator
        self.substeps = substeps
        self.device = device
        self.progress = progress
        self.model_: Optional[_bkde.EdmdModel] = None

    def fit(
        self,
        X=None,
        Y=None,
        *,
        system: Optional[System] = None,
        trajectories=None,
        samples: Optional[int] = None,
        raw: bool = True,
        start: int = 0,
    ) -> "EDMD":
        """Fits ``A``.

        - ``fit(system=S)``: on ``S``'s QMC pairs (``samples`` Halton indices from ``start``,
          ``raw=False`` for that many accepted states; default: the paper's count for the
          built-ins, 20,000 accepted states otherwise);
        - ``fit(X, Y)``: on the pairs ``Y[i] = F(X[i])`` (``n x d`` each); the box of the
          dictionary is ``system``'s when given, else the data's;
        - ``fit(trajectories=T)``: on every consecutive pair of states of ``T``
          (``n x steps x d``).
        """
        x, y = _pairs(X, Y, trajectories, None if system is None else system.dim)
        if x is None and system is None:
            raise ValueError("fit needs a system (its QMC pairs) or data (X, Y)")
        if system is None:
            system = _data_system(x, y)
        self.model_ = _bkde.fit_edmd(
            system,
            x,
            y,
            samples=samples,
            raw=raw,
            start=int(start),
            progress=self.progress,
            **self._native_params(system),
        )
        return self

    def _native_params(self, system: System) -> dict:
        """The estimator's parameters as the extension's ``fit_edmd`` takes them (without the
        samples and the progress callback): what ``bkde.dask`` sends to every shard."""
        centres = None if self.centres is None else as_states(self.centres, system.dim, "centres")
        return dict(
            dictionary=self.dictionary,
            n_rbf=int(self.n_rbf),
            width_factor=float(self.width_factor),
            width=self.width,
            centres=centres,
            degree=int(self.degree),
            index_set=self.index_set, angles=_ints(self.angles),
            solver=self.solver,
            rcond=self.rcond,
            select=bool(self.select),
            select_degrees=_ints(self.select_degrees),
            select_rbf=_ints(self.select_rbf),
            select_union=None if self.select_union is None else [
                (int(p), int(m)) for p, m in self.select_union
            ],
            select_rcond=None if self.select_rcond is None else [float(r) for r in self.select_rcond],
            encoder=_ints(self.encoder),
            encoder_seed=int(self.encoder_seed),
            train_steps=int(self.train_steps),
            train_lr=float(self.train_lr),
            switch_form=self.switch_form,
            switch_times=self.switch_times,
            switch_degree=self.switch_degree,
            sampler=self.sampler,
            sampler_seed=int(self.sampler_seed),
            shift=bool(self.shift),
            replicates=int(self.replicates),
            target_error=None if self.target_error is None else float(self.target_error),
            target_on=self.target_on,
            max_raw=None if self.max_raw is None else int(self.max_raw),
            integrator=self.integrator,
            substeps=self.substeps,
            device=self.device,
        )

    @property
    def diagnostics_(self) -> dict:
        return self._model().diagnostics()

    @property
    def selection_(self) -> Optional[dict]:
        return self._model().selection()

    @property
    def replicates_(self) -> Optional[dict]:
        """The replicates' mean ± standard error (``replicates > 1``), else ``None``."""
        return self._model().replicates()

    @property
    def target_(self) -> Optional[dict]:
        """What ``target_error`` tried and chose, else ``None``."""
        return self._model().target()

    @property
    def training_(self) -> Optional[dict]:
        """The training of the dictionary's parameters: objective and held-out error per step."""
        return self._model().training()

    @property
    def config_(self) -> dict:
        return self._model().config()

    @property
    def timings_(self) -> dict:
        return self._model().timings()

    @property
    def dictionary_(self) -> str:
        return self._model().dictionary

    @property
    def n_samples_(self) -> int:
        return self._model().n_samples

    @property
    def system_(self) -> System:
        return self._model().system

    def save(self, path) -> str:
        """Writes the directory ``path`` atomically: ``model/`` (the dictionary and ``A``,
        as ``bkde edmd`` saves it) and ``config.json``. ``bkde predict --model path``,
        ``bkde fit-inputs --model path`` and :func:`load` read it and predict the same
        numbers, bit for bit. Returns where it is."""
        return str(self._model().save(path))

    def __repr__(self) -> str:
        fitted = "" if self.model_ is None else f", fitted: {self.model_.dictionary}"
        return f"EDMD(dictionary={self.dictionary!r}{fitted})"


def _toml_value(v) -> str:
    """A Python value as the TOML value of a ``key=value`` override."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float, np.integer, np.floating)):
        return repr(float(v)) if isinstance(v, (float, np.floating)) else str(int(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"cannot write {v!r} as a configuration value")


class BKDE(_Model):
    """B-KDE (Algorithm 1 of the paper): an MLP encoder of observables trained with its
    Koopman matrix, ``A`` solved exactly from the Quasi-Monte Carlo pairs.

    The configuration is a ``bkde run`` configuration: ``preset`` (``"pendulum"``, Table I;
    ``"pendulum-quick"``, seconds; ``"pendulum-tuned"``; ``"cable3"``, Table II), then
    ``config`` (a TOML text, any subset of the keys), then ``set`` (``{"pretrain.epochs":
    40, ...}``, or ``["pretrain.epochs=40", ...]``): the keys of docs/cli.md. ``device``
    is where sampling, the flow map, the reductions and the training run.

    The fitted model's run directory is written by ``save(path)``, in the format of ``bkde
    run --output-dir`` (``bkde predict --model path`` reads it); :func:`load` reads one back.
    """

    def __init__(
        self,
        preset: Optional[str] = None,
        *,
        config: Optional[str] = None,
        set=None,
        device: str = "cpu",
        progress: Optional[Progress] = None,
    ):
        self.preset = preset
        self.config = config
        self.set = set
        self.device = device
        self.progress = progress
        self.model_ = None

    def _sets(self) -> list:
        if self.set is None:
            return []
        if isinstance(self.set, dict):
            return [f"{k}={_toml_value(v)}" for k, v in self.set.items()]
        return [str(s) for s in self.set]

    def fit(self, X=None, Y=None, *, system: Optional[System] = None, trajectories=None) -> "BKDE":
        """Trains on ``system``'s QMC pairs (default: the configuration's system), or on the
        pairs ``Y[i] = F(X[i])`` (or ``trajectories``) of ``system``, which then gives the
        box, the names and the validation truth."""
        x, y = _pairs(X, Y, trajectories, None if system is None else system.dim)
        if x is not None and system is None:
            raise ValueError("B-KDE on data needs the system it came from (its box and validation)")
        self.model_ = _bkde.fit_bkde(
            system,
            x,
            y,
            preset=self.preset,
            config=self.config,
            set=self._sets(),
            device=self.device,
            progress=self.progress,
        )
        return self

    def _dim(self) -> int:
        return len(self._model().state_names)

    @property
    def A_stable_(self) -> Optional[np.ndarray]:
        """The stable ``A`` saved beside the kept one (``stabilize`` in the configuration)."""
        return self._model().A_stable

    @property
    def info_(self) -> dict:
        """``model.json``: the system, the state names, the architecture, the method."""
        return self._model().info()

    @property
    def metrics_(self) -> Optional[dict]:
        """The run's ``metrics.json`` (validation errors per method, timings, the solves)."""
        return self._model().metrics()

    @property
    def config_(self) -> Optional[str]:
        """The run's configuration as TOML (``config.toml`` of its run directory)."""
        return self._model().config_toml()

    def predict(self, x0, steps: int = 1, rollout: str = "reencode", stable: bool = False, u=None) -> np.ndarray:
        """As :meth:`EDMD.predict`; ``stable=True`` rolls out ``A_stable_``. A model with
        inputs (:meth:`fit_inputs`) rolls out under the input sequences ``u`` (``n x steps
        x p``, or one ``steps x p`` for all; ``steps`` is then ``u``'s)."""
        x = as_states(x0, self._dim(), "x0")
        if u is None:
            if len(x) == 0 and int(steps) >= 1:
                return np.empty((0, int(steps) + 1, self._dim()))
            return self._model().predict(x, int(steps), rollout, stable)
        ua = np.asarray(u, dtype=np.float64)
        if ua.ndim == 2:
            ua = np.broadcast_to(ua, (x.shape[0],) + ua.shape)
        if len(x) == 0 and ua.ndim == 3 and ua.shape[0] == 0 and ua.shape[1] >= 1:
            return np.empty((0, ua.shape[1] + 1, self._dim()))
        return self._model().predict(x, ua.shape[1], rollout, stable, np.ascontiguousarray(ua))

    @property
    def B(self) -> Optional[np.ndarray]:
        """``B`` of a model with inputs (:meth:`fit_inputs`), else ``None``."""
        return self._model().B

    @property
    def inputs_(self) -> Optional[list]:
        """Per method of a fit with inputs made here: its training error and MAE per step."""
        return self._model().inputs()

    @property
    def system_(self) -> Optional[System]:
        return self._model().system

    def fit_inputs(self, X=None, U=None, Y=None, *, system: Optional[System] = None,
                   samples: Optional[int] = None, raw: bool = True, start: int = 0,
                   solver: str = "qr", rcond: Optional[float] = None,
                   model_class: str = "linear", varpro_steps: int = 0,
                   edmd_rbf: int = 0, stabilize: Optional[float] = None,
                   n_val: Optional[int] = None, steps: Optional[int] = None,
                   integrator: str = "rk4", substeps: Optional[int] = None) -> "BKDE":
        """A model with inputs ``z' = A z + B u`` on this model's encoder, as ``bkde
        fit-inputs`` makes it: KDE with inputs on the system's QMC pairs over state × input
        (or the triples ``Y[i] = F(X[i], U[i])``), B-KDE with inputs when ``varpro_steps >
        0``, an EDMD-with-inputs baseline of ``edmd_rbf`` RBFs, ``stabilize=rho``; validated
        under random input sequences. Returns a new fitted :class:`BKDE` (``save`` writes a
        ``fit-inputs`` run directory; :class:`MPC` controls with it)."""
        model = self._model()
        sys = system if system is not None else model.system
        x = u = y = None
        given = [a is None for a in (X, U, Y)]
        if any(given) and not all(given):
            raise ValueError("give X, U and Y together, or none (the QMC pairs of the system)")
        if X is not None:
            if sys is None:
                raise ValueError("give the system the model was made on")
            x, y = as_states(X, sys.dim, "X"), as_states(Y, sys.dim, "Y")
            u = as_states(U, sys.n_inputs, "U")
        out = BKDE(self.preset, config=self.config, set=self.set, device=self.device, progress=self.progress)
        out.model_ = _bkde.fit_inputs(
            model, system, x, u, y, samples=samples, raw=raw, start=int(start), solver=solver,
            rcond=rcond, model_class=model_class, varpro_steps=int(varpro_steps), edmd_rbf=int(edmd_rbf),
            stabilize=stabilize, n_val=n_val, steps=steps, integrator=integrator,
            substeps=substeps, device=self.device, progress=self.progress,
        )
        return out

    def save(self, path) -> str:
        """Writes the run directory ``path`` (atomically, as ``bkde run`` does); returns it."""
        return str(self._model().save(path))

    def __repr__(self) -> str:
        fitted = "" if self.model_ is None else f", fitted: {self.model_.n_observables} observables"
        return f"BKDE(preset={self.preset!r}{fitted})"


def load(path, system: Optional[System] = None) -> BKDE:
    """The model of a directory written by ``bkde run``, ``bkde edmd``, ``bkde
    fit-inputs``, :meth:`BKDE.save`, :meth:`EDMD.save` or :meth:`EDMDc.save` (or its
    ``model/``), checked as ``bkde predict`` checks it; it predicts the same numbers as
    ``bkde predict``, bit for bit. Every kind loads into a :class:`BKDE` (``predict``,
    ``lift``, ``fit_inputs``, :class:`MPC`); ``info_["observables"]`` says whether it lifts
    with a learned encoder (absent) or a fixed dictionary (``"dictionary"``). A model of a
    system of Python functions needs that system again (``system=``): its ``model.json``
    names it but cannot rebuild it."""
    est = BKDE()
    est.model_ = _bkde.load_model(path, system)
    return est


class EDMDc(_Lifted):
    """EDMD with inputs: ``z(x') ≈ A z(x) + B u`` by exact least squares, on the system's
    QMC pairs over state × input (Halton points of the region with an input from the same
    point's further coordinates, stepped with the input held) or on given triples.

    The dictionary parameters are :class:`EDMD`'s (the switch observables' drift follows
    the unforced right-hand side); ``stabilize=rho`` projects ``A`` onto
    ``rho(A) <= rho`` and refits ``B`` (what horizon predictions, MPC, want).
    ``model_class="bilinear"`` fits ``z' = A z + Σ_i u_i B_i z + B u`` on the rows
    ``[z | u ⊗ z | u]``: the input acting through the state, which a constant ``B`` cannot
    represent (``B`` is then ``[B_0 … B_{p-1} B]``, ``m x p (m + 1)``);
    ``"quadratic"`` adds each input's square (``[u ⊗ z, u² ⊗ z, u, u²]``).
    ``sampler``, ``sampler_seed``, ``shift``: the point set over state × input, as
    :class:`EDMD`'s.
    """

    def __init__(
        self,
        dictionary: str = "rbf",
        *,
        n_rbf: int = _bkde.DEFAULT_N_RBF,
        width_factor: float = _bkde.DEFAULT_WIDTH_FACTOR,
        width: Optional[float] = None,
        degree: int = _bkde.DEFAULT_DEGREE,
        index_set: str = "total",
        angles=(),
        rcond: Optional[float] = None,
        stabilize: Optional[float] = None,
        switch_form: Optional[str] = None,
        switch_times: Optional[int] = None,
        switch_degree: Optional[int] = None,
        model_class: str = "linear",
        sampler: str = "halton",
        sampler_seed: int = 0,
        shift: bool = False,
        integrator: str = "rk4",
        substeps: Optional[int] = None,
        device: str = "cpu",
    ):
        self.model_class = model_class
        self.sampler = sampler
        self.sampler_seed = sampler_seed
        self.shift = shift
        self.switch_form = switch_form
        self.switch_times = switch_times
        self.switch_degree = switch_degree
        self.dictionary = dictionary
        self.n_rbf = n_rbf
        self.width_factor = width_factor
        self.width = width
        self.degree = degree
        self.index_set = index_set
        self.angles = angles
        self.rcond = rcond
        self.stabilize = stabilize
        self.integrator = integrator
        self.substeps = substeps
        self.device = device
        self.model_ = None

    def fit(self, X=None, U=None, Y=None, *, system: System, samples: Optional[int] = None,
            raw: bool = True, start: int = 0) -> "EDMDc":
        """Fits ``[A B]`` on ``system``'s QMC pairs over state × input (``samples``), or
        on the triples ``Y[i] = F(X[i], U[i])`` (the box and names are ``system``'s)."""
        given = [a is None for a in (X, U, Y)]
        if any(given) and not all(given):
            raise ValueError("give X, U and Y together, or none (the QMC pairs of system)")
        x = u = y = None
        if X is not None:
            x, y = as_states(X, system.dim, "X"), as_states(Y, system.dim, "Y")
            u = as_states(U, system.n_inputs, "U")
        self.model_ = _bkde.fit_edmdc(
            system, x, u, y,
            dictionary=self.dictionary, n_rbf=int(self.n_rbf),
            width_factor=float(self.width_factor), width=self.width, degree=int(self.degree),
            index_set=self.index_set, angles=_ints(self.angles), rcond=self.rcond,
            stabilize=self.stabilize,
            switch_form=self.switch_form,
            switch_times=self.switch_times,
            switch_degree=self.switch_degree,
            model_class=self.model_class,
            samples=samples, raw=raw, start=int(start), sampler=self.sampler,
            sampler_seed=int(self.sampler_seed), shift=bool(self.shift),
            integrator=self.integrator, substeps=self.substeps, device=self.device,
        )
        return self

    @property
    def B(self) -> np.ndarray:
        """``B`` (``m x p``)."""
        return self._model().B

    def save(self, path) -> str:
        """Writes the directory ``path`` atomically: ``model/`` (the dictionary, ``A``,
        ``B`` and the inputs' names, box and class, as ``bkde fit-inputs`` saves a model)
        and ``config.json``. ``bkde predict --input-sequence``, ``bkde control`` and
        :func:`load` (then :class:`MPC`) read it. Returns where it is."""
        return str(self._model().save(path))

    @property
    def diagnostics_(self) -> dict:
        return self._model().diagnostics()

    @property
    def system_(self) -> System:
        return self._model().system

    def predict(self, x0, u, rollout: str = "reencode") -> np.ndarray:
        """Rollouts from each state of ``x0`` under the input sequences ``u`` (``n x steps
        x p``, or one ``steps x p`` sequence for all): ``(n, steps + 1, d)``."""
        m = self._model()
        x = as_states(x0, m.system.dim, "x0")
        ua = np.asarray(u, dtype=np.float64)
        if ua.ndim == 2:
            ua = np.broadcast_to(ua, (x.shape[0],) + ua.shape)
        return m.predict(x, np.ascontiguousarray(ua), rollout)


class MPC:
    """Offset-free model predictive control with a model with inputs (:class:`EDMDc`, or a
    :class:`BKDE` after ``fit_inputs``, or one loaded from a ``bkde fit-inputs`` run).

    ``MPC(model, target, horizon=20, q=None, r=None, bounds=None, u_ref="model",
    disturbance="lifted", sqp_iterations=3, sqp_tol=1e-6, prediction="auto")``: the
    condensed QP of each step (clarabel) over ``horizon`` steps, state weights ``q`` (default 1 on the positions, 0.1
    on the velocities), input weights ``r`` (default 1e-2), the input box (``bounds``, else
    the box a loaded model was fitted on, else the model's system's), the input reference (``"model"``: the input that holds the
    target in the model; ``"zero"``; or values) and the lifted disturbance estimate that
    removes offsets. ``target`` is one state, or a reference to track (``T x d``, row ``t``
    the state wanted at step ``t``, the last row held).

    ``prediction``: ``"lifted"`` (``z' = f(z, u)``), ``"reencoded"`` (``x' = C f(z(x), u)``,
    the state lifted again each step: far more accurate over a horizon) or ``"auto"``
    (lifted for a linear model, reencoded for a bilinear or quadratic one). A nonlinear
    prediction is solved by SQP: each step linearises it along the last plan, solves that
    QP, and repeats, at most ``sqp_iterations`` QPs, stopping when no input moves by more
    than ``sqp_tol`` of its box.

    ``step(x)`` returns the input to apply now (and the plan); ``closed_loop(x0, steps)``
    drives the model's system (or ``system=``), as ``bkde control`` does.
    """

    def __init__(self, model, target, *, horizon: int = 20, q=None, r=None, bounds=None,
                 u_ref="model", disturbance: str = "lifted", sqp_iterations: int = 3,
                 sqp_tol: float = 1e-6, prediction: str = "auto"):
        inner = model.model_ if hasattr(model, "model_") else model
        if inner is None:
            raise ValueError("the model is not fitted yet: call fit first")
        self._mpc = _bkde.MPC(
            inner, [float(v) for v in np.ravel(target)], horizon=int(horizon),
            q=None if q is None else [float(v) for v in q],
            r=None if r is None else [float(v) for v in r],
            bounds=bounds, u_ref=u_ref, disturbance=disturbance,
            sqp_iterations=int(sqp_iterations), sqp_tol=float(sqp_tol), prediction=prediction,
        )

    def step(self, x):
        """The input to apply now from the measured state ``x``, and the plan (a dict of
        the horizon's ``inputs`` and ``predicted`` states, interior-point ``iterations``,
        ``qps`` solved, ``seconds``)."""
        return self._mpc.step([float(v) for v in np.ravel(x)])

    def closed_loop(self, x0, steps: int, *, system: Optional[System] = None,
                    integrator: str = "rk4", substeps: Optional[int] = None) -> dict:
        """``steps`` steps on the true system from ``x0``: ``states``, ``inputs``,
        ``solve_seconds``, ``iterations``, ``qps`` and ``prediction_error`` per step."""
        return self._mpc.closed_loop([float(v) for v in np.ravel(x0)], int(steps), system=system,
                                     integrator=integrator, substeps=substeps)

    def reset(self) -> None:
        """Forgets the disturbance estimate (a new run)."""
        self._mpc.reset()

    def save(self, path) -> str:
        """Writes the directory ``path`` atomically: ``model/`` (the controller's model with
        inputs and the input box it controls in; :func:`load` and ``bkde control --model``
        read it) and ``config.json`` (the horizon, the weights, the target, the input
        reference). Returns where it is."""
        return str(self._mpc.save(path))
