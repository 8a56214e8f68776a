"""Type stubs of the extension module ``bkde._bkde`` (the Rust side of the package)."""

from typing import Any, Callable, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str
DEFAULT_N_RBF: int
DEFAULT_DEGREE: int
DEFAULT_WIDTH_FACTOR: float

Array = npt.NDArray[np.float64]
Progress = Callable[[str, int, Optional[int]], Any]

class System:
    """A dynamical system: a built-in, a system file, or Python functions."""

    @staticmethod
    def builtin(
        name: str,
        *,
        dt: Optional[float] = None,
        damping: Optional[float] = None,
        u_max: Optional[float] = None,
    ) -> "System":
        """A built-in system, ``"pendulum"`` or ``"cable3"``, with optional overrides."""
    @staticmethod
    def from_toml(path: str, *, dt: Optional[float] = None, damping: Optional[float] = None) -> "System":
        """A system file (the format of docs/systems.md), compiled."""
    @staticmethod
    def from_function(
        *,
        states: Sequence[str],
        bounds: Sequence[tuple[float, float]],
        dt: float,
        flow_map: Optional[Callable[..., Array]] = None,
        rhs: Optional[Callable[..., Array]] = None,
        energy: Optional[Callable[[Array], Array]] = None,
        h_max: Optional[float] = None,
        inputs: Optional[Sequence[str]] = None,
        input_bounds: Optional[Sequence[tuple[float, float]]] = None,
        substeps: int = 10,
        block_size: int = 4096,
        name: str = "python",
    ) -> "System":
        """A system of vectorised Python functions, called on blocks of at most
        ``block_size`` states.

        - ``flow_map(X) -> Y`` (``F(X, U)`` with ``inputs``): the state one ``dt`` later,
          e.g. one step of a simulator; or
        - ``rhs(X) -> dX/dt`` (``f(X, U)``): bkde integrates it with ``substeps`` RK4 (or
          RK8) steps per ``dt``; or neither: a data-only system (fitted from data).

        ``X`` is ``n x d`` float64, ``U`` ``n x p``; each must return a float64 array of
        ``n x d``. ``energy(X) -> H`` (``n`` values) with ``h_max`` bounds the sampling
        region ``{x in bounds : H(x) <= h_max}``; without it the region is the box. A
        function that raises, or returns the wrong shape, dtype or a non-finite value, is a
        ``RuntimeError`` naming the block of states (its exception is the ``__cause__``).
        """
    @property
    def kind(self) -> str:
        """``"builtin"``, ``"file"`` or ``"function"``."""
    @property
    def name(self) -> str: ...
    @property
    def state_names(self) -> list[str]: ...
    @property
    def input_names(self) -> list[str]: ...
    @property
    def dim(self) -> int: ...
    @property
    def n_inputs(self) -> int: ...
    @property
    def dt(self) -> float: ...
    @property
    def h_max(self) -> float: ...
    @property
    def substeps(self) -> int: ...
    @property
    def has_dynamics(self) -> bool: ...
    @property
    def bounds(self) -> list[tuple[float, float]]: ...
    @property
    def input_bounds(self) -> list[tuple[float, float]]: ...
    def params(self) -> dict[str, Any]: ...
    def energy(self, x: Array) -> Array:
        """``H(x)`` of each state (``n x d`` in, ``n`` out)."""

class EdmdModel:
    """A fitted model with a fixed dictionary (what :class:`bkde.EDMD` holds)."""

    def save(self, path: str) -> str:
        """Writes ``model/`` (the dictionary and ``A``) and ``config.json``; returns the path."""

    @property
    def A(self) -> Array: ...
    @property
    def eigenvalues(self) -> tuple[Array, Array]:
        """Real and imaginary parts of the eigenvalues of ``A``."""
    def diagnostics(self) -> dict[str, Any]: ...
    def selection(self) -> Optional[dict[str, Any]]: ...
    def training(self) -> Optional[dict[str, Any]]: ...
    def replicates(self) -> Optional[dict[str, Any]]: ...
    def target(self) -> Optional[dict[str, Any]]: ...
    def config(self) -> dict[str, Any]: ...
    def timings(self) -> dict[str, Any]: ...
    @property
    def dictionary(self) -> str: ...
    @property
    def n_observables(self) -> int: ...
    @property
    def n_samples(self) -> int: ...
    @property
    def system(self) -> System: ...
    def lift(self, x: Array) -> Array: ...
    def predict(self, x0: Array, steps: int, rollout: str = "reencode") -> Array: ...

def sample(system: System, n: int, *, raw: bool = False, start: int = 0, device: str = "cpu") -> Array: ...
def flow_map(
    system: System,
    x: Array,
    u: Optional[Array] = None,
    *,
    integrator: str = "rk4",
    substeps: Optional[int] = None,
    device: str = "cpu",
) -> Array: ...
def simulate(
    system: System,
    x0: Array,
    steps: int,
    u: Optional[Array] = None,
    *,
    integrator: str = "rk4",
    substeps: Optional[int] = None,
    device: str = "cpu",
) -> Array: ...
def fit_edmd(
    system: System,
    x: Optional[Array] = None,
    y: Optional[Array] = None,
    *,
    dictionary: str = "rbf",
    n_rbf: int = 100,
    width_factor: float = 4.0,
    width: Optional[float] = None,
    centres: Optional[Array] = None,
    degree: int = 10,
    index_set: str = "total",
    angles: Sequence[int] = (),
    solver: str = "qr",
    rcond: Optional[float] = None,
    select: bool = False,
    select_degrees: Optional[list[int]] = None,
    select_rbf: Optional[list[int]] = None,
    select_union: Optional[list[tuple[int, int]]] = None,
    select_rcond: Optional[list[float]] = None,
    encoder: Optional[list[int]] = None,
    encoder_seed: int = 0,
    train_steps: int = 0,
    train_lr: float = 1e-2,
    switch_form: Optional[str] = None,
    switch_times: Optional[int] = None,
    switch_degree: Optional[int] = None,
    samples: Optional[int] = None,
    raw: bool = True,
    start: int = 0,
    sampler: str = "halton",
    sampler_seed: int = 0,
    shift: bool = False,
    integrator: str = "rk4",
    substeps: Optional[int] = None,
    device: str = "cpu",
    progress: Optional[Progress] = None,
    shard: Optional[tuple[int, int]] = None,
    factors: Optional[list[bytes]] = None,
    replicates: int = 1,
    target_error: Optional[float] = None,
    target_on: str = "one-step",
    max_raw: Optional[int] = None,
) -> Union[EdmdModel, bytes]:
    """With ``shard=(k, n)``: shard ``k`` (0-based) of ``n`` of the QMC pairs' raw index
    range, as a factor file's bytes; with ``factors``: the model solved from those shards'
    factors (every shard of the run, merged); else the model."""
    ...

def merge_factors(files: list[bytes]) -> bytes:
    """Factor files of consecutive shards of one run (any order) merged into one."""
    ...

def merge_plan(count: int) -> Union[int, tuple]:
    """The fixed tree that merges ``count`` shards: an int, or ``(earlier, later)``."""
    ...

def factor_info(file: bytes) -> dict[str, Any]:
    """A factor file's header: shards, rows, identity, each shard's range and seconds."""
    ...

def rebuild_system(spec: str, dt: Optional[float] = None, damping: Optional[float] = None,
                   u_max: Optional[float] = None) -> System:
    """A pickled System rebuilt (a built-in's name or a system file's path)."""
    ...

class KoopmanModel:
    """A saved kind of model: a B-KDE run or a fit with inputs made here, or a loaded model directory (learned observables or a fixed dictionary)."""

    @property
    def A(self) -> Array: ...
    @property
    def A_stable(self) -> Optional[Array]: ...
    @property
    def B(self) -> Optional[Array]: ...
    @property
    def eigenvalues(self) -> tuple[Array, Array]: ...
    def info(self) -> dict[str, Any]: ...
    def metrics(self) -> Optional[dict[str, Any]]: ...
    def config_toml(self) -> Optional[str]: ...
    @property
    def n_observables(self) -> int: ...
    @property
    def state_names(self) -> list[str]: ...
    @property
    def path(self) -> Optional[str]: ...
    def lift(self, x: Array) -> Array: ...
    def inputs(self) -> Optional[list[dict[str, Any]]]: ...
    @property
    def system(self) -> Optional[System]: ...
    @property
    def has_inputs(self) -> bool: ...
    def predict(
        self,
        x0: Array,
        steps: int,
        rollout: str = "reencode",
        stable: bool = False,
        u: Optional[npt.NDArray[np.float64]] = None,
    ) -> Array: ...
    def save(self, path: str) -> str:
        """Writes the run directory as ``bkde run --output-dir`` does; returns it."""

def fit_bkde(
    system: Optional[System] = None,
    x: Optional[Array] = None,
    y: Optional[Array] = None,
    *,
    preset: Optional[str] = None,
    config: Optional[str] = None,
    set: Sequence[str] = (),
    device: str = "cpu",
    progress: Optional[Progress] = None,
) -> KoopmanModel: ...
def load_model(path: str, system: Optional[System] = None) -> KoopmanModel: ...
def fit_inputs(
    model: KoopmanModel,
    system: Optional[System] = None,
    x: Optional[Array] = None,
    u: Optional[Array] = None,
    y: Optional[Array] = None,
    *,
    samples: Optional[int] = None,
    raw: bool = True,
    start: int = 0,
    solver: str = "qr",
    rcond: Optional[float] = None,
    model_class: str = "linear",
    varpro_steps: int = 0,
    edmd_rbf: int = 0,
    stabilize: Optional[float] = None,
    n_val: Optional[int] = None,
    steps: Optional[int] = None,
    seed: int = ...,
    integrator: str = "rk4",
    substeps: Optional[int] = None,
    device: str = "cpu",
    progress: Optional[Progress] = None,
) -> KoopmanModel: ...

class InputModel:
    """A fitted model with inputs ``z' = A z + B u`` and its fixed dictionary."""

    def save(self, path: str) -> str:
        """Writes ``model/`` (the dictionary, ``A``, ``B``, the inputs) and ``config.json``; returns the path."""

    @property
    def A(self) -> Array: ...
    @property
    def B(self) -> Array: ...
    @property
    def eigenvalues(self) -> tuple[Array, Array]: ...
    def diagnostics(self) -> dict[str, Any]: ...
    def stable(self) -> Optional[dict[str, Any]]: ...
    @property
    def dictionary(self) -> str: ...
    @property
    def n_observables(self) -> int: ...
    @property
    def n_samples(self) -> int: ...
    @property
    def n_inputs(self) -> int: ...
    @property
    def model_class(self) -> str:
        """``"linear"``, ``"bilinear"`` or ``"quadratic"``."""
    @property
    def system(self) -> System: ...
    def lift(self, x: Array) -> Array: ...
    def predict(self, x0: Array, u: npt.NDArray[np.float64], rollout: str = "reencode") -> Array: ...

def fit_edmdc(
    system: System,
    x: Optional[Array] = None,
    u: Optional[Array] = None,
    y: Optional[Array] = None,
    *,
    dictionary: str = "rbf",
    n_rbf: int = 100,
    width_factor: float = 4.0,
    width: Optional[float] = None,
    degree: int = 10,
    index_set: str = "total",
    angles: Sequence[int] = (),
    rcond: Optional[float] = None,
    stabilize: Optional[float] = None,
    switch_form: Optional[str] = None,
    switch_times: Optional[int] = None,
    switch_degree: Optional[int] = None,
    model_class: str = "linear",
    samples: Optional[int] = None,
    raw: bool = True,
    start: int = 0,
    sampler: str = "halton",
    sampler_seed: int = 0,
    shift: bool = False,
    integrator: str = "rk4",
    substeps: Optional[int] = None,
    device: str = "cpu",
) -> InputModel: ...

class MPC:
    """Offset-free MPC of an :class:`InputModel` (the condensed QP of each step; SQP for a
    bilinear or quadratic model)."""

    def __init__(
        self,
        model: "InputModel | KoopmanModel",
        target: Sequence[float],
        *,
        horizon: int = 20,
        q: Optional[Sequence[float]] = None,
        r: Optional[Sequence[float]] = None,
        bounds: Optional[Sequence[tuple[float, float]]] = None,
        u_ref: Any = None,
        disturbance: str = "lifted",
        sqp_iterations: int = 3,
        sqp_tol: float = 1e-6,
        prediction: str = "auto",
    ) -> None: ...
    def step(self, x: Sequence[float]) -> tuple[Array, dict]: ...
    def closed_loop(
        self,
        x0: Sequence[float],
        steps: int,
        *,
        system: Optional[System] = None,
        integrator: str = "rk4",
        substeps: Optional[int] = None,
    ) -> dict: ...
    def reset(self) -> None: ...
    def save(self, path: str) -> str:
        """Writes ``model/`` (the model with inputs, the input box) and ``config.json`` (the settings); returns the path."""
