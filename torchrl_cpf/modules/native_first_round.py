r"""The first round of :class:`~torchrl_cpf.modules.cpf_filter.CPFFilter`'s fast path on a
Gaussian grid as one native call.

In a state where most of the base mass is predicted safe the fast path decides with its first
round: 16 draws from the grid's mass (RANDOM) or the 64 highest masses (DETERMINISTIC), one
estimator evaluation of them, the first safe one. In PyTorch that is about 400 small operators,
each a few microseconds of dispatch around almost no arithmetic, so the decision costs about
1 ms against 10-12 ms for the whole 10,201-candidate grid. This module does the round in one C
function (``native/gaussian_first_round.c``) called through :mod:`ctypes` with the tensors'
pointers: the per-axis masses and squashed points come from the grid's own methods, the draws
from ``torch.rand``, the estimator's layers are read in place (float32, the module's order of
operations), and the statistics are those of the eager round.

Exactness: the kernel computes the eager first round itself (RANDOM: ``k`` i.i.d. draws from
the renormalised base mass, by inverse CDF per axis, the first predicted-safe one is the
answer; DETERMINISTIC: the highest-mass safe candidate of the ``k`` highest masses, when its
mass exceeds the ``k``-th, ties to the lowest index, evaluated 16 candidates at a time in
descending mass until that is settled; first the centre cell alone, the grid's strictly heaviest,
which needs no other mass when it is safe). Where it leaves rows undecided, the filter's eager path
continues from this round instead of drawing its own: the same steps on the same kind of draws,
so the law of the decisions is eq. (3)'s, and nothing is evaluated twice.
The estimator's float32 sums run in another order than PyTorch's matrix products, so ``d``
may differ in its last bits (as it does in PyTorch between batch sizes); the calibration's
biases lie strictly between breakpoints and the filter's interval bounds hold for any order.

Rows the round leaves undecided (every draw rejected, or a first chunk that did not settle the
answer: infeasible states, states near the rejection boundary, little mass on the safe set)
are decided in the same call over the whole grid (``sweep=True``, :meth:`GaussianFirstRound.
grid_decide`): along each line of the grid (every action axis fixed but the last) the first
layer is affine in the last coordinate, so each ReLU unit switches at most once on the line,
the second layer is affine between switches, and with two trunk layers each head is affine
between the second layer's switches. A candidate then costs a few products instead of a
forward pass (the benchmark's barely infeasible BEAR state, 10,201 candidates: 1.4-2.8 ms for
the whole decision against 8.6-14.4 ms for PyTorch's full grid, ``benchmarks/filter_latency.py``,
session 26). The decision is eq. (3) over the whole grid from the grid's own float64 log
masses (DETERMINISTIC's order and ties exactly the full grid's), the statistics exact; the
rejected first round followed by the full grid's law is eq. (3)'s law. The sweep runs the
second layer and the heads in float64 and compares each head with a threshold instead of
computing its ``tanh``, so, as above, a candidate with ``d + b`` within float32 rounding of 0
may go the other way. It declines (the eager path continues from the round) non-finite trunk
weights or biases, values beyond 1e30 (where PyTorch's float32 sums could overflow), and grids
above ``SWEEP_MAX_CANDIDATES``.

Boxes (two trunk layers, session 27). Over a box of the action space each first-layer unit is
affine, so its range there is exact: the units active on the whole box fold into an affine
part of the second layer, the inactive ones drop, and only the units that cross the box stay
ReLUs; the second layer's units are then bounded the same way and the settled ones fold into
each head. A box whose heads' bounds put every point beyond (or within) the threshold, by a
guard of float32 rounding, is unsafe (or safe) without visiting a point; otherwise it is split
in two along every axis longer than 16 points, and a leaf's points go through its reduced
network. On the trained PointGoal1 estimator an infeasible state settles in about 3 boxes, a
feasible one in about 34 with about 14% of its points evaluated (a scratch count over 400
states that one filtered evaluation swept).
The first round evaluates its candidates through the grid's own root box where that reduced
network is the cheaper (a trained estimator's; not an untrained one's, where more than a fifth
of the first layer crosses the grid). The decisions are as above: the same except within
float32 rounding of a threshold. RANDOM's swept rows read the cells' log masses from the
kernel (``log Phi`` in C) and weigh the safe set per line and per point (one ``exp`` each),
equal to the grid's to float64 rounding; DETERMINISTIC reads the grid's own.

One call (session 28). The sweep runs inside the round's call, each left row right after its
round, so the row's root box, already built for the round, is the sweep's first box; the swept
rows' decisions are merged into the round's outputs once every left row is swept (where one
row declines, every left row goes to the eager path, as before), and an infeasible row gets
the actor's action (``keep_action``) there too. Adjacent cells share an edge, so each per-axis
CDF or log-mass pass computes ``Phi`` (or ``log Phi``) once per new edge where its two
roundings agree: the same values, about 125 calls per axis of the paper's grid instead of 202.
A residual estimator's current margins are computed by the round from the observation
(:meth:`GaussianFirstRound._current_layout`). The outputs are the two-call version's bit for
bit (1,000 recorded batches, both modes, with the same seeds).

The kernel's float64 copies of the weights and its scratch (``cpf_sweep_new``) are kept across
calls: every call compares the estimator's weights and biases with the copy they were made
from, bit for bit, and sets them up again where any changed (an optimiser
step, ``load_state_dict``, writes through ``.data`` or numpy as TorchRL's target updates make;
the calibration bias is read in place by every call); one thread at a time uses them, another
sets up its own for the call.

The library (this source and ``native/linear_relaxation_bounds.c``, the native
:func:`~torchrl_cpf.modules.linear_relaxation_bounds.split_mlp_bounds`) is compiled once per
machine with the C compiler (``cc``, ``-O3 -march=native``, with OpenMP where it has it) into
``$TORCHRL_CPF_NATIVE_DIR`` (default ``~/.cache/torchrl_cpf``), in a few seconds; without a
compiler, or with ``TORCHRL_CPF_NATIVE=0``, :func:`native_library`
returns ``None`` and the filter stays on its eager path (the same decisions).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
    >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
    >>> from torchrl_cpf.modules.native_first_round import GaussianFirstRound
    >>> _ = torch.manual_seed(0)
    >>> est = SafetyMarginEstimator(4, 2, [0, 1], hidden_sizes=[16, 16])
    >>> est.set_calibration_bias(10.0)  # every candidate predicted unsafe
    >>> grid = GaussianGridCandidates(2)
    >>> td = TensorDict({"observation": torch.rand(3, 4), "loc": torch.zeros(3, 2),
    ...                  "scale": torch.ones(3, 2)}, [3])
    >>> round1 = GaussianFirstRound(grid, est)
    >>> round1.supported
    True
    >>> inputs = td["observation"], td["loc"], td["scale"]
    >>> result = round1(*inputs, random=True, k=16)
    >>> result.decided.tolist(), result.safe.any().item()  # the eager rounds continue
    ([False, False, False], False)
    >>> est.set_calibration_bias(-10.0)  # every candidate predicted safe
    >>> result = round1(*inputs, random=True, k=16)
    >>> result.decided.tolist(), result.accepted_mass_fraction.tolist()
    ([True, True, True], [1.0, 1.0, 1.0])
    >>> actions = grid.candidate_actions(td, result.index.unsqueeze(-1))[:, 0]
    >>> bool(torch.equal(result.action, actions))
    True
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

__all__ = ["FirstRound", "GaussianFirstRound", "SWEEP_MAX_CANDIDATES", "native_library",
           "native_threads"]

# one library from every source: the first round and sweep, the linear-relaxation bounds
# (native/linear_relaxation_bounds.c, bound in linear_relaxation_bounds.py), BCQ's candidate
# actions (native/bcq_candidate_actions.c, bound in native_bcq_candidates.py) and the parts
# that those kernels' calls run on threads (native/parallel_parts.c and its header)
_NATIVE = Path(__file__).with_name("native")
_SOURCES = (_NATIVE / "gaussian_first_round.c", _NATIVE / "linear_relaxation_bounds.c",
            _NATIVE / "bcq_candidate_actions.c", _NATIVE / "parallel_parts.c")
_HEADERS = (_NATIVE / "parallel_parts.h",)
_FLAGS = ["-O3", "-march=native", "-fPIC", "-shared", "-pthread"]
# the kernels' parts on the process's OpenMP threads: torch's own pool (the same libgomp.so.1,
# loaded once), so that they never compete with torch's spinning workers for the cores (POSIX
# threads of their own did, and on two torch threads made the BCQ filter 10% slower, not
# faster); a compiler without OpenMP builds the POSIX-thread version instead
_OPENMP_FLAGS = ["-fopenmp"]
_CPU_FIELDS = ("flags", "Features", "model name", "vendor_id", "CPU part", "CPU implementer")
_LIBRARY: ctypes.CDLL | None | bool = False  # False: not tried yet
# the filter sweeps grids of at most this many candidates (the paper's BEAR grid has 10,201):
# a larger grid's sweep needs O(n) memory per row and costs more than the eager path's proofs
SWEEP_MAX_CANDIDATES = 65_536
_BUILD_LOCK = threading.Lock()


class _Estimator(ctypes.Structure):
    _fields_ = [
        ("obs_dim", ctypes.c_int64), ("action_dim", ctypes.c_int64),
        ("num_layers", ctypes.c_int64), ("widths", ctypes.c_void_p),
        ("obs_loc", ctypes.c_void_p), ("obs_scale", ctypes.c_void_p),
        ("w_state", ctypes.c_void_p), ("w_action", ctypes.c_void_p), ("b_first", ctypes.c_void_p),
        ("weights", ctypes.c_void_p), ("biases", ctypes.c_void_p),
        ("max_change", ctypes.c_float), ("bias", ctypes.c_void_p),
    ]


def _compiler() -> str:
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise RuntimeError("no C compiler (cc or gcc) on PATH")
    return compiler


def _machine_key(compiler: str) -> str:
    """What the compiled code depends on: the source, the compiler and its flags, and this
    CPU (``-march=native``: its architecture, model and feature lines)."""
    cpu = [platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            lines = [line for line in cpuinfo if line.split(":")[0].strip() in _CPU_FIELDS]
        cpu += sorted(set(lines))
    except OSError:
        pass
    version = subprocess.run([compiler, "--version"], check=True, capture_output=True,
                             text=True).stdout
    text = "\n".join([compiler, version, " ".join([*_FLAGS, *_OPENMP_FLAGS]), *cpu])
    sources = b"".join(source.read_bytes() for source in (*_SOURCES, *_HEADERS))
    return hashlib.sha256(sources + text.encode()).hexdigest()[:16]


def _build(compiler: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as scratch:
        built = Path(scratch) / target.name
        command = [compiler, *_FLAGS, *map(str, _SOURCES), "-o", str(built), "-lm"]
        try:
            subprocess.run([*command, *_OPENMP_FLAGS], check=True, capture_output=True,
                           text=True)
        except subprocess.CalledProcessError as error:  # no OpenMP: POSIX threads
            subprocess.run(command, check=True, capture_output=True, text=True)
            detail = (error.stderr or "").strip().splitlines()[-1:] or [str(error)]
            warnings.warn(f"torchrl_cpf: the C compiler built the native kernels without OpenMP "
                          f"({detail[0]}); they split their calls on threads of their own, which "
                          "compete with torch's OpenMP threads for the cores (slower on more "
                          f"than one torch thread). Delete {target} to build it again",
                          stacklevel=4)
        os.replace(built, target)  # atomic: concurrent builders leave one complete library


def native_threads() -> int:
    """How many threads a call of the kernels that split their work (BCQ's candidate actions,
    the latent and margin bounds, the estimator's evaluations) may use: torch's intra-op thread
    count (``torch.set_num_threads``, the recipes' ``threads``), so that the filter keeps to
    the cores that the rest of the process is given. Their results do not depend on it.

    Examples:
        >>> native_threads() == torch.get_num_threads()
        True
    """
    return torch.get_num_threads()


def native_library() -> ctypes.CDLL | None:
    """The compiled kernel (built on first use), or ``None`` where it is disabled
    (``TORCHRL_CPF_NATIVE=0``) or cannot be built (a warning says why, once).

    Examples:
        >>> lib = native_library()
        >>> lib is None or hasattr(lib, "cpf_gaussian_first_round")
        True
    """
    global _LIBRARY
    if _LIBRARY is not False:
        return _LIBRARY
    with _BUILD_LOCK:
        if _LIBRARY is False:
            _LIBRARY = _load()
    return _LIBRARY


def _load() -> ctypes.CDLL | None:
    if os.environ.get("TORCHRL_CPF_NATIVE", "1") == "0":
        return None
    try:
        compiler = _compiler()
        directory = os.environ.get("TORCHRL_CPF_NATIVE_DIR")
        root = Path(directory) if directory else Path.home() / ".cache" / "torchrl_cpf"
        target = root / f"gaussian_first_round-{_machine_key(compiler)}.so"
        if not target.exists():
            _build(compiler, target)
        library = ctypes.CDLL(str(target))
    except (OSError, RuntimeError, subprocess.CalledProcessError) as error:
        detail = getattr(error, "stderr", "") or error
        warnings.warn(f"torchrl_cpf: the native filter kernel is unavailable ({detail}); the "
                      "filter uses its eager path (the same decisions, slower)", stacklevel=3)
        return None
    function = library.cpf_gaussian_first_round
    function.restype = ctypes.c_int
    function.argtypes = [ctypes.c_int64] * 4 + [ctypes.POINTER(_Estimator)] + [
        ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_double,
        ctypes.c_void_p, ctypes.c_void_p] + [ctypes.c_void_p] * 12 + [
        ctypes.c_int64] + [ctypes.c_void_p] * 10 + [ctypes.c_int64]
    safe = library.cpf_predicted_safe
    safe.restype = ctypes.c_int
    safe.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.POINTER(_Estimator),
                     ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p,
                     ctypes.c_int64, ctypes.c_void_p]
    grid_safe = library.cpf_grid_predicted_safe
    grid_safe.restype = ctypes.c_int
    grid_safe.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.POINTER(_Estimator)] + [
        ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64] + [ctypes.c_void_p] * 4
    decide = library.cpf_grid_decide
    decide.restype = ctypes.c_int
    decide.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64,
                       ctypes.POINTER(_Estimator), ctypes.c_void_p, ctypes.c_void_p,
                       ctypes.c_int64] + [ctypes.c_void_p] * 3 + [ctypes.c_double] + [
                       ctypes.c_void_p] * 8
    library.cpf_sweep_new.restype = ctypes.c_void_p
    library.cpf_sweep_new.argtypes = [ctypes.POINTER(_Estimator), ctypes.c_int64]
    library.cpf_sweep_free.restype = None
    library.cpf_sweep_free.argtypes = [ctypes.c_void_p]
    bounds = library.cpf_split_mlp_bounds
    bounds.restype = ctypes.c_int
    bounds.argtypes = [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 4 + [ctypes.c_int64] + [
        ctypes.c_void_p] * 6 + [ctypes.c_int64] + [ctypes.c_void_p] * 5 + [
        ctypes.c_int, ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_int,
        ctypes.c_void_p, ctypes.c_void_p]
    interval = library.cpf_interval_mlp_bounds
    interval.restype = ctypes.c_int
    interval.argtypes = [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 3 + [ctypes.c_int64] + [
        ctypes.c_void_p] * 6 + [ctypes.c_int64] + [ctypes.c_void_p] * 5 + [
        ctypes.c_int, ctypes.c_double, ctypes.c_double, ctypes.c_int64, ctypes.c_double,
        ctypes.c_double, ctypes.c_double, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
    candidates = library.cpf_bcq_candidate_actions
    candidates.restype = ctypes.c_int
    candidates.argtypes = [ctypes.c_int64] * 5 + [ctypes.c_void_p] * 2 + [ctypes.c_int64] + [
        ctypes.c_void_p] * 3 + [ctypes.c_int64] + [ctypes.c_void_p] * 4 + [ctypes.c_int64] + [
        ctypes.c_void_p] * 3 + [ctypes.c_int64] + [ctypes.c_void_p] * 5 + [
        ctypes.c_int, ctypes.c_float, ctypes.c_float, ctypes.c_int64, ctypes.c_void_p]
    boxes = library.cpf_latent_action_boxes
    boxes.restype = ctypes.c_int
    boxes.argtypes = [ctypes.c_int64] * 5 + [ctypes.c_void_p] * 5 + [
        ctypes.c_int, ctypes.c_double, ctypes.c_double, ctypes.c_int64] + [
        ctypes.c_double] * 5 + [ctypes.c_int64] + [ctypes.c_void_p] * 2
    margins = library.cpf_margin_bounds
    margins.restype = ctypes.c_int
    margins.argtypes = [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 5 + [
        ctypes.c_int64, ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_void_p,
        ctypes.c_double, ctypes.c_double, ctypes.c_int64, ctypes.c_double, ctypes.c_int64] + [
        ctypes.c_void_p] * 2
    library.cpf_parallel_parts_backend.restype = ctypes.c_int
    library.cpf_parallel_parts_backend.argtypes = []
    library.cpf_tanh_float.restype = None
    library.cpf_tanh_float.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p]
    return library


_ESTIMATOR_CLASS: type | None = None


def _estimator_class() -> type:
    """``SafetyMarginEstimator``, imported at first use (it imports this module's users)."""
    global _ESTIMATOR_CLASS
    if _ESTIMATOR_CLASS is None:
        from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

        _ESTIMATOR_CLASS = SafetyMarginEstimator
    return _ESTIMATOR_CLASS


def _pointer(tensor: torch.Tensor | None) -> int | None:
    return None if tensor is None else tensor.data_ptr()


@dataclass
class FirstRound:
    """The native first round of a flat batch of ``N`` states (``k`` candidates each).

    ``decided`` (bool ``[N]``) says which rows it decided; for those, ``index`` ``[N]``,
    ``action`` ``[N, A]`` and the float32 statistics as the filter reports them
    (``accepted_mass_fraction``, ``safe_mass``: the safe share of the draws and that times
    ``1 - alpha``, NaN under DETERMINISTIC), ``alpha`` ``[N]`` for every row, and
    ``num_evaluated`` ``[N]``. ``candidates`` ``[N, k]`` (flat indices: RANDOM's draws in
    order, DETERMINISTIC's ``k`` highest masses in descending order) and ``safe`` ``[N, k]``
    are the round itself, from which the eager path continues for the other rows
    (DETERMINISTIC's candidates that a decided row did not need read unsafe). With
    ``accept_rate_samples`` uniform grid draws, ``accept_rate`` is their safe share per row
    (``num_evaluated`` does not count them). ``complete``: every row decided. Where the sweep
    decided the rows the round left (``sweep=True``), ``swept`` and ``infeasible`` say which
    rows it decided and which of them have no safe candidate; their statistics are over the
    whole grid (``accept_rate`` the grid's safe share, NaN in the other rows without uniform
    draws) and ``num_evaluated`` adds the grid's candidates."""

    decided: torch.Tensor
    index: torch.Tensor
    action: torch.Tensor
    accepted_mass_fraction: torch.Tensor
    safe_mass: torch.Tensor
    alpha: torch.Tensor
    num_evaluated: torch.Tensor
    candidates: torch.Tensor
    safe: torch.Tensor
    accept_rate: torch.Tensor | None = None  # float32 [N]: the uniform draws' safe share
    swept: torch.Tensor | None = None  # bool [N]: rows decided over the whole grid (sweep)
    infeasible: torch.Tensor | None = None  # bool [N], with ``swept``
    complete: bool = False  # every row decided (``decided`` all true)


class _HeldSweep:
    """``with``: the first round's cached sweep state (or ``None``) for one kernel call, its
    lock held meanwhile (a plain class: a generator context costs microseconds per call)."""

    __slots__ = ("owner", "struct", "held")

    def __init__(self, owner: GaussianFirstRound, struct: _Estimator) -> None:
        self.owner = owner
        self.struct = struct
        self.held = False

    def __enter__(self) -> int | None:
        self.held = self.owner._sweep_lock.acquire(blocking=False)
        if not self.held:
            return None
        try:
            return self.owner._sweep_state(self.struct)
        except BaseException:
            self.owner._sweep_lock.release()
            self.held = False
            raise

    def __exit__(self, *exc: object) -> None:
        if self.held:
            self.owner._sweep_lock.release()


class GaussianFirstRound:
    """The fast path's first round for a :class:`GaussianGridCandidates` grid and a
    :class:`SafetyMarginEstimator` with a ReLU trunk and ``output_mode="max"`` (module
    docstring), and the same estimator's decisions on any candidates (:meth:`predicted_safe`,
    for every grid); :attr:`supported` and :attr:`estimator_supported` say which applies.

    Args:
        grid: the filter's candidate grid.
        estimator: the filter's estimator.
    """

    def __init__(self, grid: nn.Module, estimator: nn.Module) -> None:
        self.grid = grid
        self.estimator = estimator
        self._struct: tuple | None = None
        self._layout: tuple | None = None
        self._current: tuple | None = None  # _current_layout's
        # the kernel's per-estimator sweep state (float64 weights, scratch), kept across calls
        # for one struct (the kernel checks it against the weights at every call); one caller
        # at a time (another thread meanwhile gets a state of its own per call)
        self._sweep: tuple | None = None
        self._sweep_lock = threading.Lock()
        self._built = native_library() is not None
        self._grid_fits = self._grid_qualifies()
        # DETERMINISTIC tries the centre cell first where the grid has one: an odd number of
        # points whose middle offset is the unique smallest in magnitude (the strictly
        # heaviest cell of a Gaussian centred on it)
        self._has_centre = False
        if self._grid_fits and self.grid.points_per_axis % 2 == 1:
            magnitude = self.grid.offsets.abs()
            middle = self.grid.points_per_axis // 2
            self._has_centre = bool((magnitude > magnitude[middle]).sum()
                                    == magnitude.numel() - 1)

    @property
    def estimator_supported(self) -> bool:
        """The estimator qualifies now (:meth:`predicted_safe` applies) and the kernel is
        built; checked again when the estimator's layers or settings change."""
        layout = self._estimator_layout()
        if self._layout is None or self._layout[0] != layout:
            self._layout = (layout, self._built and self._estimator_qualifies())
            self._struct = None
        return self._layout[1]

    @property
    def grid_supported(self) -> bool:
        """The grid is a ``GaussianGridCandidates`` of the estimator's action width with
        float64 CPU offsets (a cheap check, without the estimator's)."""
        if not self._grid_fits:
            return False
        offsets = self.grid.offsets
        return offsets.dtype == torch.float64 and offsets.device.type == "cpu"

    @property
    def supported(self) -> bool:
        """The round applies: :attr:`grid_supported` and :attr:`estimator_supported`."""
        return self.grid_supported and self.estimator_supported

    def _estimator_layout(self) -> tuple:
        """What the kernel's view of the estimator depends on besides the tensors' values:
        its settings and the identity of its modules (a layer replaced, or the activation).
        (Read through the modules' ``_modules``: ``nn.Module`` attribute lookups cost about
        a microsecond each, and this runs at every call.)"""
        est = self.estimator
        if type(est) is not _estimator_class():
            return (type(est),)
        net = est._modules["module"]
        first = net._modules["first_layer"]
        # the objects themselves, not their ids: held here, no replaced module can reuse an
        # id, and the first layer's weight list is checked too (found by a review)
        return (type(est), est.output_mode, est.residual, est._change_is_bounded,
                est._max_change_value, net, type(net), first, first._modules["weights"],
                tuple(net._modules["trunk"]._modules.values()))

    def _grid_qualifies(self) -> bool:
        from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates

        return (type(self.grid) is GaussianGridCandidates
                and self.grid.action_dim == getattr(self.estimator, "action_dim", None))

    def _estimator_qualifies(self) -> bool:
        from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

        est = self.estimator
        if type(est) is not SafetyMarginEstimator or est.output_mode != "max":
            return False
        if len(est.module.first_layer.weights) != 2:  # the state's and the action's
            return False
        if est.residual and est._change_is_bounded and not (
                0 < est._max_change_value < float("inf")):
            return False  # a NaN bound: the eager path's NaN margins
        trunk = list(est.module.trunk)
        kinds = [type(layer) for layer in trunk]
        # ReLU, (Linear, ReLU)*, Linear
        expected = [nn.ReLU] + [nn.Linear, nn.ReLU] * ((len(trunk) - 2) // 2) + [nn.Linear]
        return kinds == expected

    def _slots(self) -> list[tuple[dict, str]]:
        """Where the kernel's tensors live: ``(module._parameters or _buffers, name)``."""
        est = self.estimator
        net = est.module
        linears = [layer for layer in net.trunk if isinstance(layer, nn.Linear)]
        first = net.first_layer
        weights = [(first.weights._parameters, name) for name in first.weights._parameters]
        return ([(net._buffers, "observation_loc"), (net._buffers, "observation_scale")]
                + weights + [(first._parameters, "bias")]
                + [(layer._parameters, name) for layer in linears for name in ("weight", "bias")]
                + [(est._buffers, "calibration_bias")])

    def _estimator_struct(self) -> _Estimator | None:
        """The kernel's view of the estimator; ``None`` where a tensor is not a contiguous
        float32 CPU tensor. Rebuilt when a tensor is replaced or reallocated (in-place updates,
        e.g. ``load_state_dict`` or a new calibration bias, are read through the same
        pointers)."""
        cached = self._struct
        est = self.estimator
        # the bounded change applies to residual estimators only (as the eager path)
        change = (est._max_change_value if est.residual and est._change_is_bounded
                  else float("inf"))
        if cached is not None:
            slots, tensors, pointers, cached_change = cached[:4]
            if (change == cached_change
                    and all(slot[0].get(slot[1]) is t for slot, t in zip(slots, tensors))
                    and all(t.data_ptr() == p for t, p in zip(tensors, pointers))):
                return cached[4]
        slots = self._slots()
        tensors = [slot[0].get(slot[1]) for slot in slots]
        pointers = [None if t is None else t.data_ptr() for t in tensors]
        if any(t is None or t.dtype != torch.float32 or t.device.type != "cpu"
               or not t.is_contiguous() for t in tensors):
            self._struct = (slots, tensors, pointers, change, None)
            return None
        loc, scale, w_state, w_action, b_first, *layers, bias = tensors
        weights, biases = layers[0::2], layers[1::2]
        widths = torch.tensor([w_state.shape[0]] + [w.shape[0] for w in weights],
                              dtype=torch.int64)
        weight_array = (ctypes.c_void_p * len(weights))(*[w.data_ptr() for w in weights])
        bias_array = (ctypes.c_void_p * len(biases))(*[b.data_ptr() for b in biases])
        struct = _Estimator(
            est.obs_dim, est.action_dim, len(weights), widths.data_ptr(), loc.data_ptr(),
            scale.data_ptr(), w_state.data_ptr(), w_action.data_ptr(), b_first.data_ptr(),
            ctypes.cast(weight_array, ctypes.c_void_p), ctypes.cast(bias_array, ctypes.c_void_p),
            float(change), bias.data_ptr(),
        )
        # the tensors and arrays the pointers point into live as long as the struct: it holds
        # them itself, so a call or a kept sweep state that holds the struct keeps them valid
        # while another thread replaces the cache (found by a flaky concurrency test: a reset
        # cache freed the widths and layer arrays under a running call)
        struct._owns = (tensors, widths, weight_array, bias_array)
        self._struct = (slots, tensors, pointers, change, struct)
        return struct

    def _sweep_state(self, struct: _Estimator) -> int | None:
        """The kept sweep state for ``struct`` (``cpf_sweep_new``; set up again for another
        struct or grid size). The kernel compares it with the estimator's tensors at every
        call, bit for bit, and sets it up again where any changed (in-place writes of every
        kind: an optimiser step, ``load_state_dict``, ``.data`` or numpy writes as TorchRL's
        target updates make). ``None`` where the kernel declines it (each call then sets up its
        own, and declines the same way). The caller holds ``_sweep_lock``."""
        points = self.grid.points_per_axis
        cached = self._sweep
        if cached is not None and cached[0] is struct and cached[1] == points:
            return cached[2]
        self._free_sweep()
        handle = native_library().cpf_sweep_new(ctypes.byref(struct), points)
        self._sweep = (struct, points, handle)
        return handle

    def _free_sweep(self) -> None:
        cached, self._sweep = self._sweep, None
        if cached is not None and cached[2]:
            native_library().cpf_sweep_free(cached[2])

    def __del__(self) -> None:
        try:
            self._free_sweep()
        except Exception:  # noqa: BLE001 (interpreter shutdown: the library may be gone)
            pass

    def _sweep_for_call(self, struct: _Estimator) -> _HeldSweep:
        """The kept sweep state for one kernel call on ``struct``, as a context (``None``: the
        call sets up its own, as while another thread holds the cache)."""
        return _HeldSweep(self, struct)

    def _prepared(self, observation: torch.Tensor, kernel_current: bool = False
                  ) -> tuple | None:
        """``(struct, keep, observation, current)`` for a kernel call on ``observation``
        ``[R, obs]``: the estimator's struct, what its pointers point into (held during the
        call), the contiguous observation and its current margins (``None`` without the
        residual, or with ``kernel_current``: the caller has the kernel compute them from
        :meth:`_current_layout`); ``None`` where a tensor is not a contiguous float32 CPU
        tensor."""
        struct = self._estimator_struct()
        if struct is None:
            return None
        observation = observation.contiguous()
        current = None
        if self.estimator.residual and not kernel_current:
            current = self.estimator._current_margins(observation).contiguous()
        return struct, struct._owns, observation, current

    def _current_layout(self) -> tuple | None:
        """``(index, threshold, segments)`` from which the first round computes a residual
        estimator's current margins itself (``_current_margins``: each head the largest
        ``o_i - m_i`` over its components, ``bins`` one head per component), read in place;
        ``None`` where the buffers are not contiguous CPU tensors of the kernel's dtypes (the
        margins then come from PyTorch)."""
        est = self.estimator
        index, threshold = est.safety_indices, est.margin_thresholds
        # what the layout depends on besides the values (read in place, the indices' range
        # checked by the kernel at every call): found by the session-28 review, the pointer
        # alone missed a `.data` view of another shape or stride, a resize or a dtype view
        key = (index.data_ptr(), threshold.data_ptr(), index.dtype, threshold.dtype,
               tuple(index.shape), tuple(threshold.shape), index.stride(), threshold.stride(),
               est.heads, tuple(est.component_sizes))
        cached = self._current
        if (cached is not None and cached[0] is index and cached[1] is threshold
                and cached[2] == key):
            return cached[3]
        layout = None
        if (index.dtype == torch.int64 and threshold.dtype == torch.float32
                and index.device.type == "cpu" and threshold.device.type == "cpu"
                and index.is_contiguous() and threshold.is_contiguous()
                and index.ndim == 1 and threshold.shape == index.shape):
            sizes = list(est.component_sizes)
            segments, start = [], 0
            for size in sizes:
                segments.append((start, size))
                start += size
            if est.heads == "max" and len(sizes) == 1:  # as PyTorch: every component
                segments = [(0, index.numel())]
            bins = [(i, 1) for i in range(index.numel())]
            segments = {"max": segments, "bins": bins, "bins_and_max": bins + segments}.get(
                est.heads)
            fits = (sum(sizes) == index.numel() and all(
                isinstance(size, int) and size > 0 for size in sizes))
            if segments is not None and fits:  # else PyTorch (which names a mismatch)
                layout = (index, threshold, torch.tensor(segments, dtype=torch.int64))
        self._current = (index, threshold, key, layout)
        return layout

    def _grid_inputs(self, observation: torch.Tensor, loc: torch.Tensor,
                     scale: torch.Tensor | None = None, kernel_current: bool = False
                     ) -> tuple | None:
        """``(struct, keep, observation, current, table)`` for a call on the grid at
        ``observation [R, obs]`` with pre-squash means ``loc`` (and ``scale``) ``[R, D]``:
        :meth:`_prepared`'s parts and the squashed points of each axis ``[R, D, P]``. ``None``
        where the kernel declines (see :attr:`supported`; other shapes, dtypes or devices, an
        empty batch)."""
        if not self.supported:
            return None
        rows = observation.shape[0]
        shape = (rows, self.grid.action_dim)
        if (observation.dtype != torch.float32 or observation.device.type != "cpu"
                or observation.shape != (rows, self.estimator.obs_dim) or rows == 0):
            return None
        for tensor in (loc,) if scale is None else (loc, scale):
            if (tensor.shape != shape or tensor.dtype != torch.float32
                    or tensor.device.type != "cpu"):
                return None
        prepared = self._prepared(observation, kernel_current)
        if prepared is None:
            return None
        points = self.grid.axis_points_of_loc(loc.contiguous())  # a new tensor [R, D, P]
        table = points.tanh_() if self.grid.squash == "tanh" else points.contiguous()
        return (*prepared, table)

    def predicted_safe(self, observation: torch.Tensor, actions: torch.Tensor
                       ) -> torch.Tensor | None:
        """``d + b <= 0`` (bool ``[R, m]``) of candidates ``actions [R, m, A]`` at
        ``observation [R, obs]``, computed by the kernel's estimator (the filter's other
        evaluations on the fast path); ``None`` where it declines (dtypes, shapes, a
        non-finite observation: the eager evaluation decides and checks).

        Examples:
            >>> import torch
            >>> from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
            >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
            >>> est = SafetyMarginEstimator(4, 2, [0, 1], hidden_sizes=[16, 16])
            >>> kernel = GaussianFirstRound(GaussianGridCandidates(2), est)
            >>> s, a = torch.rand(3, 4), torch.rand(3, 50, 2) * 2 - 1
            >>> safe = kernel.predicted_safe(s, a)
            >>> safe is None or bool(torch.equal(safe, ~est.predicted_unsafe_for_candidates(s, a)))
            True
        """
        if not self.estimator_supported:
            return None
        est = self.estimator
        if (observation.dtype != torch.float32 or actions.dtype != torch.float32
                or observation.device.type != "cpu" or actions.device.type != "cpu"
                or observation.ndim != 2 or actions.ndim != 3
                or observation.shape[-1] != est.obs_dim or actions.shape[-1] != est.action_dim
                or actions.shape[0] != observation.shape[0]):
            return None
        prepared = self._prepared(observation)
        if prepared is None:
            return None
        struct, keep, observation, current = prepared
        actions = actions.contiguous()
        safe = torch.empty(actions.shape[:2], dtype=torch.bool)
        status = native_library().cpf_predicted_safe(
            actions.shape[0], actions.shape[1], ctypes.byref(struct), observation.data_ptr(),
            _pointer(current), 0 if current is None else current.shape[-1], actions.data_ptr(),
            native_threads(), safe.data_ptr())
        del keep
        return safe if status == 0 else None

    def grid_predicted_safe(
        self, observation: torch.Tensor, loc: torch.Tensor, logit: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor] | None:
        """``d + b <= 0`` (bool ``[R, n]``) of every candidate of the grid at ``observation
        [R, obs]`` with pre-squash means ``loc [R, D]``, by the kernel's sweep along the grid's
        last axis (module docstring); with ``logit``, also ``d`` (float32 ``[R, n]``). ``None``
        where it declines (see :attr:`supported`; dtypes, shapes, non-finite inputs or weights:
        the eager evaluation decides and checks).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
            >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
            >>> est = SafetyMarginEstimator(4, 2, [0, 1], hidden_sizes=[16, 16])
            >>> grid = GaussianGridCandidates(2)
            >>> kernel = GaussianFirstRound(grid, est)
            >>> td = TensorDict({"observation": torch.rand(3, 4), "loc": torch.zeros(3, 2),
            ...                  "scale": torch.ones(3, 2)}, [3])
            >>> result = kernel.grid_predicted_safe(td["observation"], td["loc"], logit=True)
            >>> if result is not None:  # no compiler: None
            ...     safe, d = result
            ...     eager = est.unsafe_logit_for_candidates(td["observation"],
            ...                                             grid.candidate_actions(td))
            ...     assert safe.shape == (3, grid.num_candidates)
            ...     assert torch.allclose(d, eager, atol=1e-5)
        """
        inputs = self._grid_inputs(observation, loc)
        if inputs is None:
            return None
        struct, keep, observation, current, table = inputs
        grid, rows = self.grid, observation.shape[0]
        safe = torch.empty(rows, grid.num_candidates, dtype=torch.bool)
        d = torch.empty(rows, grid.num_candidates, dtype=torch.float32) if logit else None
        with self._sweep_for_call(struct) as sweep:
            status = native_library().cpf_grid_predicted_safe(
                rows, grid.points_per_axis, ctypes.byref(struct), observation.data_ptr(),
                _pointer(current), 0 if current is None else current.shape[-1],
                table.data_ptr(), safe.data_ptr(), _pointer(d), sweep)
        del keep
        if status != 0:
            return None
        return (safe, d) if logit else safe

    def grid_decide(
        self, observation: torch.Tensor, loc: torch.Tensor, axis_log_mass: torch.Tensor,
        random: bool,
    ) -> tuple[torch.Tensor, ...] | None:
        """The full grid's decision (eq. 3) of each state from the kernel's sweep:
        ``(index [R], action [R, A], accept_rate, safe_mass, accepted_mass_fraction)`` (the
        statistics float32 ``[R]`` as the filter reports them, exact over the grid; an infeasible row has index -1, the
        highest-mass candidate's action and zero safe mass). ``axis_log_mass [R, D, P]``: the
        grid's own float64 log masses, so DETERMINISTIC's ties and order are the full grid's
        bit for bit; RANDOM draws one ``torch.rand`` per row and takes the first candidate
        whose running safe mass exceeds it times the total. ``None`` where the kernel declines.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_cpf.modules.gaussian_grid_candidates import GaussianGridCandidates
            >>> from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator
            >>> est = SafetyMarginEstimator(4, 2, [0, 1], hidden_sizes=[16, 16])
            >>> est.set_calibration_bias(-10.0)  # every candidate predicted safe
            >>> grid = GaussianGridCandidates(2)
            >>> kernel = GaussianFirstRound(grid, est)
            >>> td = TensorDict({"observation": torch.rand(1, 4), "loc": torch.zeros(1, 2),
            ...                  "scale": torch.ones(1, 2)}, [1])
            >>> lm = grid.axis_log_mass_of_scale(td["scale"])
            >>> result = kernel.grid_decide(td["observation"], td["loc"], lm, random=False)
            >>> result is None or result[0].tolist() == [grid.num_candidates // 2]  # the mode
            True
        """
        grid = self.grid
        shape = (observation.shape[0], grid.num_axes, grid.points_per_axis)
        if (axis_log_mass.shape != shape or axis_log_mass.dtype != torch.float64
                or axis_log_mass.device.type != "cpu"):
            return None
        inputs = self._grid_inputs(observation, loc)
        if inputs is None:
            return None
        struct, keep, observation, current, table = inputs
        decided = self._decide_rows(struct, observation, current, table, None, axis_log_mass,
                                    None, random)
        del keep
        return decided

    def _decide_rows(
        self, struct: _Estimator, observation: torch.Tensor, current: torch.Tensor | None,
        table: torch.Tensor, rows: torch.Tensor | None, axis_log_mass: torch.Tensor | None,
        scale: torch.Tensor | None, random: bool,
    ) -> tuple[torch.Tensor, ...] | None:
        """:meth:`grid_decide` of the batch ``rows`` (every row where ``None``) of prepared
        inputs; ``axis_log_mass`` and the outputs have one row per decided row. Without
        ``axis_log_mass`` (RANDOM), the kernel computes the cells' log masses from ``scale``
        ``[N, D]`` (every batch row) as the grid's ``log_normal_cell_mass`` does, to float64
        rounding."""
        grid = self.grid
        count = observation.shape[0] if rows is None else rows.numel()
        if axis_log_mass is not None:
            axis_log_mass = axis_log_mass.contiguous()
        uniforms = torch.rand(count, dtype=torch.float64) if random else None
        index = torch.empty(count, dtype=torch.int64)
        action = torch.empty(count, grid.action_dim, dtype=torch.float32)
        accept_rate, safe_mass, fraction = torch.empty(3, count, dtype=torch.float32)
        with self._sweep_for_call(struct) as sweep:
            status = native_library().cpf_grid_decide(
                count, _pointer(rows), grid.points_per_axis, ctypes.byref(struct),
                observation.data_ptr(), _pointer(current),
                0 if current is None else current.shape[-1], table.data_ptr(),
                _pointer(axis_log_mass), grid.offsets.data_ptr(), 0.5 * grid.step,
                _pointer(scale), _pointer(uniforms), index.data_ptr(), action.data_ptr(),
                accept_rate.data_ptr(), safe_mass.data_ptr(), fraction.data_ptr(), sweep)
        if status != 0:
            return None
        return index, action, accept_rate, safe_mass, fraction

    def __call__(
        self, observation: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, random: bool,
        k: int, accept_rate_samples: int = 0, sweep: bool = False,
        keep_action: torch.Tensor | None = None,
    ) -> FirstRound | None:
        """The round (:class:`FirstRound`) of the flat batch ``observation [N, obs]``,
        ``loc``, ``scale`` ``[N, D]``: RANDOM's ``k`` draws, or DETERMINISTIC's ``k`` highest
        masses evaluated 16 at a time until the answer is fixed. With ``sweep`` (grids of at
        most ``SWEEP_MAX_CANDIDATES``), the rows the round leaves are decided over the whole
        grid in the same call (:meth:`grid_decide`'s decisions; ``swept`` and ``infeasible``
        say which, every row then ``decided``; where the sweep declines, the result stays the
        round for the eager path to continue from); ``keep_action`` (float32 ``[N, A]``, the
        actor's action) is then the action of the infeasible rows. ``None`` for inputs the
        eager path must check (other shapes or dtypes, non-finite values) or a grid of fewer
        than about ``k`` candidates."""
        # a residual estimator's current margins from the kernel, where it reads them
        segments = self._current_layout() if self.estimator.residual else None
        inputs = self._grid_inputs(observation, loc, scale, kernel_current=segments is not None)
        if inputs is None:
            return None
        struct, keep, observation, current, table = inputs
        grid, rows = self.grid, observation.shape[0]
        loc, scale = loc.contiguous(), scale.contiguous()
        uniforms = torch.rand(rows, grid.num_axes, k, dtype=torch.float64) if random else None
        # one tensor each: unpacking torch.empty(2, rows) iterates in Python (microseconds)
        index = torch.empty(rows, dtype=torch.int64)  # the kernel sets both
        evaluated = torch.empty(rows, dtype=torch.int64)
        candidates = torch.empty(rows, k, dtype=torch.int64)
        safe = torch.empty(rows, k, dtype=torch.bool)
        decided = torch.empty(rows, dtype=torch.bool)
        uniform = accept_rate = None
        if accept_rate_samples:  # as the eager filter's uniform draws
            uniform = torch.randint(grid.num_candidates, (rows, accept_rate_samples))
        action = torch.empty(rows, grid.action_dim, dtype=torch.float32)
        fraction = torch.empty(rows, dtype=torch.float32)
        safe_mass = torch.empty(rows, dtype=torch.float32)
        alpha = torch.empty(rows, dtype=torch.float32)
        sweep = sweep and grid.num_candidates <= SWEEP_MAX_CANDIDATES
        swept = infeasible = sweep_uniforms = None
        if sweep:  # the sweep's draws: one per left row, in row order
            swept = torch.empty(rows, dtype=torch.bool)
            infeasible = torch.empty(rows, dtype=torch.bool)
            sweep_uniforms = torch.rand(rows, dtype=torch.float64) if random else None
            if keep_action is not None and (keep_action.dtype != torch.float32
                                            or keep_action.device.type != "cpu"
                                            or keep_action.shape != action.shape):
                keep_action = None
            elif keep_action is not None:
                keep_action = keep_action.contiguous()
        if accept_rate_samples or sweep:
            accept_rate = torch.empty(rows, dtype=torch.float32)

        current_args = ((None, None, None, 0) if segments is None else (
            segments[0].data_ptr(), segments[1].data_ptr(), segments[2].data_ptr(),
            segments[2].shape[0]))

        def call(axis_log_mass: torch.Tensor | None) -> int:
            with self._sweep_for_call(struct) as cached:
                return native_library().cpf_gaussian_first_round(
                    rows, grid.num_axes, grid.points_per_axis, k, ctypes.byref(struct),
                    observation.data_ptr(), _pointer(current),
                    0 if current is None else current.shape[-1], grid.offsets.data_ptr(),
                    0.5 * grid.step, loc.data_ptr(), scale.data_ptr(),
                    _pointer(axis_log_mass), table.data_ptr(), _pointer(uniforms),
                    index.data_ptr(), action.data_ptr(), fraction.data_ptr(),
                    safe_mass.data_ptr(), alpha.data_ptr(), evaluated.data_ptr(),
                    candidates.data_ptr(), safe.data_ptr(), decided.data_ptr(),
                    accept_rate_samples, _pointer(uniform), _pointer(accept_rate), cached,
                    _pointer(sweep_uniforms), _pointer(keep_action), _pointer(swept),
                    _pointer(infeasible), *current_args,
                )

        # DETERMINISTIC compares masses with the full grid's, so beyond the centre cell it
        # reads the grid's own float64 log masses
        status = 3 if not random and not self._has_centre else call(None)
        if status == 3:
            status = call(grid.axis_log_mass_of_scale(scale).contiguous())
        del keep
        if status not in (0, 1, 4):
            return None
        result = FirstRound(decided, index, action, fraction, safe_mass, alpha, evaluated,
                            candidates, safe, accept_rate if accept_rate_samples else None,
                            complete=status != 0)
        if sweep and status != 0:  # every row decided, the rows the round left by the sweep
            result.accept_rate, result.swept, result.infeasible = accept_rate, swept, infeasible
        return result
