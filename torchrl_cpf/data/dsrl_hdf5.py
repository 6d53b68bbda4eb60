"""Read and write DSRL's HDF5 dataset layout as TorchRL replay buffers.

DSRL (and D4RL before it) stores an offline dataset as seven datasets at the root of an HDF5
file, each with ``N`` rows, one per transition, episodes laid end to end:

=====================  ==================  ===============================================
HDF5 dataset           shape, dtype        TorchRL key (dtype, shape)
=====================  ==================  ===============================================
``observations``       ``[N, obs_dim]``    ``"observation"`` (float32 ``[N, obs_dim]``)
``next_observations``  ``[N, obs_dim]``    ``("next", "observation")``
``actions``            ``[N, act_dim]``    ``"action"`` (float32 ``[N, act_dim]``)
``rewards``            ``[N]`` or [N, 1]   ``("next", "reward")`` (float32 ``[N, 1]``)
``costs``              ``[N]`` or [N, 1]   ``("next", "cost")`` (float32 ``[N, 1]``, binary)
                                           and ``("next", "cost_raw")`` (the stored value)
``terminals``          ``[N]``, bool/0-1   ``("next", "terminated")`` (bool ``[N, 1]``)
``timeouts``           ``[N]``, bool/0-1   ``("next", "truncated")`` (bool ``[N, 1]``)
                                           ``("next", "done")`` = terminated | truncated
=====================  ==================  ===============================================

DSRL casts observations, actions, rewards and costs to float32 and accepts rewards, costs and
terminals as ``[N]`` or ``[N, 1]``; so does this reader. The cost the library learns from is
binary (a step with any positive cost is 1); the value stored in the file is kept as
``("next", "cost_raw")`` so that writing a buffer back reproduces the file. Costs must be
non-negative, flags must be boolean or 0/1, and every float must be finite.

Reading goes in chunks of rows, so a file of any size loads into a
:class:`~torchrl.data.LazyMemmapStorage` (``memmap_dir=...``) with bounded memory; small files
default to an in-memory :class:`~torchrl.data.LazyTensorStorage`. Writing is atomic: the file
is written next to its destination under a temporary name and moved into place with
:func:`os.replace`, so a crash never leaves a half-written dataset under the final name.

Every problem with a file raises an error whose message starts with the file's path.

Examples:
    >>> import tempfile, os, torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5, write_dsrl_hdf5
    >>> n = 6
    >>> td = TensorDict({
    ...     "observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
    ...     ("next", "observation"): torch.randn(n, 3),
    ...     ("next", "reward"): torch.randn(n, 1),
    ...     ("next", "cost"): torch.tensor([0., 1, 0, 0, 1, 1]).unsqueeze(-1),
    ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
    ...     ("next", "truncated"): torch.tensor([0, 0, 1, 0, 0, 1]).bool().unsqueeze(-1),
    ... }, batch_size=[n])
    >>> path = os.path.join(tempfile.mkdtemp(), "data.hdf5")
    >>> write_dsrl_hdf5(path, td, attrs={"task": "PointGoal1"})
    >>> rb = read_dsrl_hdf5(path, expected_obs_dim=3)
    >>> len(rb), rb[:]["next", "done"].squeeze(-1).tolist()
    (6, [False, False, True, False, False, True])
    >>> read_dsrl_attrs(path)["task"]
    'PointGoal1'
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import h5py
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer

from torchrl_cpf.utils.argument_checks import check_positive_int

__all__ = [
    "DSRL_KEYS",
    "read_dsrl_hdf5",
    "write_dsrl_hdf5",
    "read_dsrl_attrs",
    "iter_dsrl_hdf5_chunks",
    "dsrl_hdf5_length",
]

#: The seven root datasets of a DSRL file, in DSRL's order.
DSRL_KEYS: tuple[str, ...] = (
    "observations",
    "next_observations",
    "actions",
    "rewards",
    "costs",
    "terminals",
    "timeouts",
)
_VECTOR_KEYS = ("observations", "next_observations", "actions")
_FLOAT_KEYS = ("observations", "next_observations", "actions", "rewards", "costs")
_FLAG_KEYS = ("terminals", "timeouts")

DEFAULT_CHUNK_SIZE = 65_536

PathLike = str | os.PathLike


def _as_path(path: PathLike, name: str = "path") -> Path:
    if isinstance(path, bytes) or not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{name} must be a str or os.PathLike, got {path!r}")
    return Path(os.fspath(path))


@contextlib.contextmanager
def _open_for_read(path: Path) -> Iterator[h5py.File]:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a regular file (a directory or special file)")
    try:
        handle = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(
            f"{path}: cannot be opened as HDF5 (truncated, corrupt or not an HDF5 file): {err}"
        ) from err
    try:
        yield handle
    finally:
        handle.close()


def _validate_layout(
    path: Path,
    handle: h5py.File,
    expected_obs_dim: int | None,
    expected_action_dim: int | None,
) -> int:
    """Check keys, ranks, lengths and widths from metadata only; returns N."""
    missing = [k for k in DSRL_KEYS if k not in handle]
    if missing:
        present = sorted(handle.keys())
        raise ValueError(
            f"{path}: missing DSRL dataset(s) {missing}; the file has {present}"
        )
    for key in DSRL_KEYS:
        if not isinstance(handle[key], h5py.Dataset):
            raise ValueError(f"{path}: {key!r} is a group, expected a dataset at the file root")
    shapes = {key: handle[key].shape for key in DSRL_KEYS}
    for key in DSRL_KEYS:
        dtype = handle[key].dtype
        if not (np.issubdtype(dtype, np.number) or np.issubdtype(dtype, np.bool_)):
            raise ValueError(f"{path}: {key!r} has non-numeric dtype {dtype}")
    for key in _VECTOR_KEYS:
        if len(shapes[key]) != 2:
            raise ValueError(
                f"{path}: {key!r} must have shape [N, dim], got {list(shapes[key])}"
            )
    for key in ("rewards", "costs", "terminals", "timeouts"):
        shape = shapes[key]
        if not (len(shape) == 1 or (len(shape) == 2 and shape[1] == 1)):
            raise ValueError(f"{path}: {key!r} must have shape [N] or [N, 1], got {list(shape)}")
    lengths = {key: shapes[key][0] for key in DSRL_KEYS}
    n = lengths["observations"]
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: mismatched lengths (rows per dataset): {lengths}")
    if n == 0:
        raise ValueError(f"{path}: the dataset has no transitions (0 rows)")
    if shapes["next_observations"][1] != shapes["observations"][1]:
        raise ValueError(
            f"{path}: 'next_observations' width {shapes['next_observations'][1]} differs from "
            f"'observations' width {shapes['observations'][1]}"
        )
    obs_dim = shapes["observations"][1]
    if expected_obs_dim is not None and obs_dim != expected_obs_dim:
        raise ValueError(
            f"{path}: observation width {obs_dim} does not match the task's "
            f"expected_obs_dim={expected_obs_dim}"
        )
    act_dim = shapes["actions"][1]
    if expected_action_dim is not None and act_dim != expected_action_dim:
        raise ValueError(
            f"{path}: action width {act_dim} does not match "
            f"expected_action_dim={expected_action_dim}"
        )
    return n


def _check_int_option(name: str, value: int | None, allow_none: bool = True) -> None:
    if value is None and allow_none:
        return
    check_positive_int(name, value)


def _resolve_expected_dims(
    task: str | None, expected_obs_dim: int | None, expected_action_dim: int | None
) -> tuple[int | None, int | None]:
    _check_int_option("expected_obs_dim", expected_obs_dim)
    _check_int_option("expected_action_dim", expected_action_dim)
    if task is None:
        return expected_obs_dim, expected_action_dim
    from torchrl_cpf.envs.task_defaults import task_defaults

    defaults = task_defaults(task)
    if expected_obs_dim is not None and expected_obs_dim != defaults.obs_dim:
        raise ValueError(
            f"expected_obs_dim={expected_obs_dim} contradicts task {task!r} "
            f"(obs_dim {defaults.obs_dim})"
        )
    return defaults.obs_dim, expected_action_dim or defaults.action_dim


def _first_bad_row(bad: np.ndarray) -> int:
    return int(np.flatnonzero(bad.reshape(bad.shape[0], -1).any(axis=1))[0])


def _read_rows(path: Path, handle: h5py.File, key: str, start: int, stop: int) -> np.ndarray:
    try:
        rows = handle[key][start:stop]
    except (OSError, RuntimeError, KeyError) as err:
        raise ValueError(
            f"{path}: reading {key!r} rows {start}:{stop} failed (truncated or corrupt file): {err}"
        ) from err
    if rows.ndim == 2 and key not in _VECTOR_KEYS:
        rows = rows[:, 0]
    if key in _FLOAT_KEYS:
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(rows)
        if bad.any():
            row = _first_bad_row(bad)
            value = rows[row] if rows.ndim == 1 else rows[row][bad[row]][0]
            raise ValueError(
                f"{path}: {key!r} has a non-finite value ({value}) at row {start + row}"
            )
        if key == "costs" and (rows < 0).any():
            row = int(np.flatnonzero(rows < 0)[0])
            raise ValueError(
                f"{path}: 'costs' has a negative value ({rows[row]}) at row {start + row}; "
                "costs must be non-negative"
            )
        return rows.astype(np.float32, copy=False)
    # terminals / timeouts
    if rows.dtype != np.bool_:
        bad = (rows != 0) & (rows != 1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{path}: {key!r} must be boolean or 0/1, found {rows[row]} at row {start + row}"
            )
        rows = rows != 0
    return rows


def _arrays_to_tensordict(arrays: Mapping[str, np.ndarray], n: int) -> TensorDict:
    out = TensorDict({}, batch_size=[n])
    if "observations" in arrays:
        out["observation"] = torch.from_numpy(np.ascontiguousarray(arrays["observations"]))
    if "actions" in arrays:
        out["action"] = torch.from_numpy(np.ascontiguousarray(arrays["actions"]))
    if "next_observations" in arrays:
        out["next", "observation"] = torch.from_numpy(
            np.ascontiguousarray(arrays["next_observations"])
        )
    if "rewards" in arrays:
        out["next", "reward"] = torch.from_numpy(arrays["rewards"]).reshape(n, 1)
    if "costs" in arrays:
        raw = torch.from_numpy(arrays["costs"]).reshape(n, 1)
        out["next", "cost"] = (raw > 0).to(torch.float32)
        out["next", "cost_raw"] = raw
    if "terminals" in arrays:
        out["next", "terminated"] = torch.from_numpy(arrays["terminals"]).reshape(n, 1)
    if "timeouts" in arrays:
        out["next", "truncated"] = torch.from_numpy(arrays["timeouts"]).reshape(n, 1)
    if "terminals" in arrays and "timeouts" in arrays:
        out["next", "done"] = out["next", "terminated"] | out["next", "truncated"]
    return out


def dsrl_hdf5_length(path: PathLike) -> int:
    """Number of transitions of a DSRL file, after checking its layout (metadata only).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: not a readable HDF5 file, or a layout problem (see :func:`read_dsrl_hdf5`).

    Examples:
        >>> import tempfile, os
        >>> from torchrl_cpf.data.dsrl_hdf5 import dsrl_hdf5_length
        >>> try:
        ...     dsrl_hdf5_length(os.path.join(tempfile.mkdtemp(), "absent.hdf5"))
        ... except FileNotFoundError as err:
        ...     print("no such file" in str(err))
        True
    """
    path = _as_path(path)
    with _open_for_read(path) as handle:
        return _validate_layout(path, handle, None, None)


def iter_dsrl_hdf5_chunks(
    path: PathLike,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    columns: Sequence[str] = DSRL_KEYS,
    expected_obs_dim: int | None = None,
    expected_action_dim: int | None = None,
) -> Iterator[TensorDict]:
    """Yield a DSRL file as TensorDicts of at most ``chunk_size`` rows, in file order.

    Only the HDF5 datasets named in ``columns`` are read (all seven by default); each chunk
    holds the TorchRL keys of those columns (see the module table; ``("next", "done")`` when
    both flags are read). The whole layout is checked first, every chunk's values as it is read.

    Raises:
        FileNotFoundError, ValueError, TypeError: as :func:`read_dsrl_hdf5`; an unknown column.

    Examples:
        >>> import tempfile, os, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_cpf.data.dsrl_hdf5 import iter_dsrl_hdf5_chunks, write_dsrl_hdf5
        >>> td = TensorDict({"observation": torch.zeros(5, 2), "action": torch.zeros(5, 2),
        ...     ("next", "observation"): torch.zeros(5, 2), ("next", "reward"): torch.ones(5, 1),
        ...     ("next", "cost"): torch.zeros(5, 1),
        ...     ("next", "done"): torch.zeros(5, 1, dtype=torch.bool)}, [5])
        >>> path = os.path.join(tempfile.mkdtemp(), "d.hdf5")
        >>> write_dsrl_hdf5(path, td)
        >>> chunks = iter_dsrl_hdf5_chunks(path, chunk_size=2, columns=["rewards"])
        >>> [c.batch_size[0] for c in chunks]
        [2, 2, 1]
    """
    path = _as_path(path)
    _check_int_option("chunk_size", chunk_size, allow_none=False)
    if isinstance(columns, str):
        raise TypeError(f"columns must be a sequence of dataset names, got the string {columns!r}")
    unknown = [c for c in columns if c not in DSRL_KEYS]
    if unknown:
        raise ValueError(f"unknown DSRL column(s) {unknown}; the columns are {list(DSRL_KEYS)}")
    with _open_for_read(path) as handle:
        n = _validate_layout(path, handle, expected_obs_dim, expected_action_dim)
        for start in range(0, n, chunk_size):
            stop = min(start + chunk_size, n)
            arrays = {key: _read_rows(path, handle, key, start, stop) for key in columns}
            yield _arrays_to_tensordict(arrays, stop - start)


def read_dsrl_hdf5(
    path: PathLike,
    *,
    task: str | None = None,
    expected_obs_dim: int | None = None,
    expected_action_dim: int | None = None,
    memmap_dir: PathLike | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    keep_raw_cost: bool = True,
    **buffer_kwargs: Any,
) -> TensorDictReplayBuffer:
    """Load a DSRL HDF5 file into a :class:`~torchrl.data.TensorDictReplayBuffer`.

    Args:
        path: the ``.hdf5`` file.
        task: a task name (``"PointGoal1"``, ``"SafetyCarGoal2-v0"``, ...); sets
            ``expected_obs_dim`` and ``expected_action_dim`` from its
            :class:`~torchrl_cpf.envs.task_defaults.TaskDefaults`.
        expected_obs_dim: observation width the file must have (checked before any data
            is read).
        expected_action_dim: action width the file must have.
        memmap_dir: when given, the buffer uses a :class:`~torchrl.data.LazyMemmapStorage`
            whose files live in this directory (must not already hold a storage); the file is
            copied into it ``chunk_size`` rows at a time, so memory stays bounded. Otherwise a
            :class:`~torchrl.data.LazyTensorStorage` in memory.
        chunk_size: rows read per step.
        keep_raw_cost: keep the file's cost as ``("next", "cost_raw")`` next to the binary
            ``("next", "cost")``.
        **buffer_kwargs: passed to :class:`~torchrl.data.TensorDictReplayBuffer`
            (``batch_size``, ``sampler``, ``transform``, ...); not ``storage``.

    Returns:
        A buffer of capacity N holding the N transitions in file order.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: ``path`` is not a regular file; not a readable HDF5 file (truncated or
            corrupt); a missing dataset; mismatched lengths; wrong ranks or widths; a width
            other than the expected one; a non-finite float; a negative cost; flags that are not
            0/1; an empty dataset. Every message starts with the file's path.
        TypeError: ``path`` or ``memmap_dir`` of the wrong type.

    Examples:
        >>> import tempfile, os, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5, write_dsrl_hdf5
        >>> td = TensorDict({"observation": torch.zeros(4, 60), "action": torch.zeros(4, 2),
        ...     ("next", "observation"): torch.zeros(4, 60), ("next", "reward"): torch.ones(4, 1),
        ...     ("next", "cost"): torch.tensor([[0.0], [0.3], [0.0], [2.0]]),
        ...     ("next", "done"): torch.zeros(4, 1, dtype=torch.bool)}, [4])
        >>> folder = tempfile.mkdtemp()
        >>> path = os.path.join(folder, "d.hdf5")
        >>> write_dsrl_hdf5(path, td)
        >>> rb = read_dsrl_hdf5(path, task="PointGoal1", memmap_dir=os.path.join(folder, "mm"),
        ...                     batch_size=2)
        >>> rb[:]["next", "cost"].squeeze(-1).tolist()
        [0.0, 1.0, 0.0, 1.0]
        >>> rb.sample()["observation"].shape
        torch.Size([2, 60])
    """
    path = _as_path(path)
    if "storage" in buffer_kwargs:
        raise TypeError("read_dsrl_hdf5 builds its own storage; use memmap_dir instead of storage=")
    if not isinstance(keep_raw_cost, bool):
        raise TypeError(f"keep_raw_cost must be a bool, got {keep_raw_cost!r}")
    expected_obs_dim, expected_action_dim = _resolve_expected_dims(
        task, expected_obs_dim, expected_action_dim
    )
    n = dsrl_hdf5_length(path)
    if memmap_dir is None:
        storage = LazyTensorStorage(n)
    else:
        memmap_path = _as_path(memmap_dir, "memmap_dir")
        if memmap_path.exists() and (not memmap_path.is_dir() or any(memmap_path.iterdir())):
            raise ValueError(
                f"memmap_dir {str(memmap_path)!r} already exists and is not an empty directory"
            )
        storage = LazyMemmapStorage(n, scratch_dir=str(memmap_path))
    buffer = TensorDictReplayBuffer(storage=storage, **buffer_kwargs)
    for chunk in iter_dsrl_hdf5_chunks(
        path,
        chunk_size=chunk_size,
        expected_obs_dim=expected_obs_dim,
        expected_action_dim=expected_action_dim,
    ):
        if not keep_raw_cost:
            del chunk["next", "cost_raw"]
        buffer.extend(chunk)
    return buffer


# ------------------------------------------------------------------------------------ writing


def _source_length_and_getter(data: TensorDictBase | ReplayBuffer):
    if isinstance(data, ReplayBuffer):
        storage = data.storage
        n = len(storage)

        def get(start: int, stop: int) -> TensorDictBase:
            out = storage[start:stop]
            if not isinstance(out, TensorDictBase):
                raise TypeError(
                    f"the replay buffer's storage returns {type(out).__name__}, expected TensorDict"
                )
            return out

        return n, get
    if isinstance(data, TensorDictBase):
        flat = data.reshape(-1) if data.batch_dims != 1 else data
        return flat.batch_size[0], lambda start, stop: flat[start:stop]
    raise TypeError(
        f"data must be a TensorDict or a TorchRL ReplayBuffer, got {type(data).__name__}"
    )


def _leaf(td: TensorDictBase, key: str | tuple[str, ...], n: int, *, vector: bool) -> np.ndarray:
    value = td.get(key)
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{key!r} must be a tensor, got {type(value).__name__}")
    if vector:
        if value.dim() != 2:
            raise ValueError(
                f"{key!r} must have shape [N, dim] after flattening, got {list(value.shape)}"
            )
        return value.detach().cpu().numpy()
    if not (value.dim() == 1 or (value.dim() == 2 and value.shape[1] == 1)):
        raise ValueError(f"{key!r} must have shape [N] or [N, 1], got {list(value.shape)}")
    return value.detach().cpu().reshape(n).numpy()


def _pick(td: TensorDictBase, *keys: tuple[str, ...] | str) -> tuple[str, ...] | str | None:
    for key in keys:
        if key in td.keys(include_nested=True):
            return key
    return None


def _flags(
    td: TensorDictBase, flag_keys: Mapping[str, Any], n: int
) -> dict[str, np.ndarray]:
    """DSRL's terminals/timeouts from TorchRL's terminated/truncated/done."""
    get = lambda name: (  # noqa: E731
        None if flag_keys[name] is None else _leaf(td, flag_keys[name], n, vector=False) != 0
    )
    terminated, truncated, done = get("terminated"), get("truncated"), get("done")
    if truncated is None:
        truncated = np.zeros(n, dtype=np.bool_)
    if terminated is None:  # only "done": what is not a truncation is a termination
        terminated = done & ~truncated
    return {"terminals": terminated, "timeouts": truncated}


def write_dsrl_hdf5(
    path: PathLike,
    data: TensorDictBase | ReplayBuffer,
    attrs: Mapping[str, Any] | None = None,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    compression: str | None = None,
) -> None:
    """Write transitions in DSRL's HDF5 layout, atomically.

    ``data`` is a TensorDict (any batch shape; flattened row-major, so a ``[n_envs, T]``
    rollout becomes ``n_envs`` consecutive trajectories) or a TorchRL replay buffer (written in
    storage order, ``chunk_size`` rows at a time, so memory-mapped buffers stay on disk).

    Columns: ``observations``, ``next_observations``, ``actions`` and ``rewards`` as float32;
    ``costs`` from ``("next", "cost_raw")`` when present (what :func:`read_dsrl_hdf5` keeps),
    else ``("next", "cost")``; ``terminals`` from ``("next", "terminated")`` (else
    ``("next", "done")``) and ``timeouts`` from ``("next", "truncated")`` (else all False), both
    bool. ``attrs`` become HDF5 attributes of the file root (strings, numbers, arrays).

    Args:
        path: destination; its directory must exist. An existing file is replaced.
        data: the transitions.
        attrs: optional root attributes (e.g. task, seed, behaviour policy).
        chunk_size: rows copied per step.
        compression: h5py compression filter (``"gzip"``, as DSRL's files use, or ``None``).

    Raises:
        TypeError: ``data`` of the wrong type; an attribute value HDF5 cannot store.
        ValueError: a missing key (observation, action, ("next", "observation"),
            ("next", "reward"), ("next", "cost"), and ("next", "terminated") or
            ("next", "done")); wrong shapes; a non-finite or negative value; no rows.
            Messages name ``path``.
        FileNotFoundError: the destination directory does not exist.

    Examples:
        >>> import tempfile, os, torch, h5py
        >>> from tensordict import TensorDict
        >>> from torchrl_cpf.data.dsrl_hdf5 import write_dsrl_hdf5
        >>> td = TensorDict({"observation": torch.zeros(2, 3, 4), "action": torch.zeros(2, 3, 2),
        ...     ("next", "observation"): torch.zeros(2, 3, 4),
        ...     ("next", "reward"): torch.ones(2, 3, 1), ("next", "cost"): torch.zeros(2, 3, 1),
        ...     ("next", "terminated"): torch.zeros(2, 3, 1, dtype=torch.bool),
        ...     ("next", "truncated"): torch.tensor([0, 0, 1]).bool().expand(2, 3)[..., None]},
        ...     [2, 3])
        >>> path = os.path.join(tempfile.mkdtemp(), "rollout.hdf5")
        >>> write_dsrl_hdf5(path, td, compression="gzip")
        >>> with h5py.File(path) as f:
        ...     f["observations"].shape, f["timeouts"][:].tolist()
        ((6, 4), [False, False, True, False, False, True])
    """
    path = _as_path(path)
    _check_int_option("chunk_size", chunk_size, allow_none=False)
    if compression is not None and not isinstance(compression, str):
        raise TypeError(
            f"compression must be a filter name such as 'gzip' or None, got {compression!r}"
        )
    if attrs is not None and not isinstance(attrs, Mapping):
        raise TypeError(f"attrs must be a mapping of attribute names to values, got {attrs!r}")
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FileNotFoundError(f"{path}: the directory {str(directory)!r} does not exist")
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, expected a file path")

    n, get = _source_length_and_getter(data)
    if n == 0:
        raise ValueError(f"{path}: nothing to write, the data has no transitions")
    first = get(0, min(n, chunk_size))
    keys = {
        "observations": _pick(first, "observation"),
        "next_observations": _pick(first, ("next", "observation")),
        "actions": _pick(first, "action"),
        "rewards": _pick(first, ("next", "reward")),
        "costs": _pick(first, ("next", "cost_raw"), ("next", "cost")),
    }
    flag_keys = {
        "terminated": _pick(first, ("next", "terminated")),
        "truncated": _pick(first, ("next", "truncated")),
        "done": _pick(first, ("next", "done")),
    }
    required_names = {
        "observations": "'observation'",
        "next_observations": "('next', 'observation')",
        "actions": "'action'",
        "rewards": "('next', 'reward')",
        "costs": "('next', 'cost')",
    }
    missing = [required_names[k] for k in required_names if keys[k] is None]
    if flag_keys["terminated"] is None and flag_keys["done"] is None:
        missing.append("('next', 'terminated') or ('next', 'done')")
    if missing:
        raise ValueError(f"{path}: cannot write, the data lacks {', '.join(missing)}")

    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    os.close(fd)
    try:
        with h5py.File(tmp_name, "w") as handle:
            datasets: dict[str, h5py.Dataset] = {}
            for start in range(0, n, chunk_size):
                stop = min(start + chunk_size, n)
                chunk = first if start == 0 else get(start, stop)
                rows = stop - start
                try:
                    columns = {
                        name: _leaf(chunk, key, rows, vector=name in _VECTOR_KEYS)
                        for name, key in keys.items()
                    }
                    columns.update(_flags(chunk, flag_keys, rows))
                except (ValueError, TypeError) as err:
                    raise type(err)(f"{path}: {err}") from err
                for name in DSRL_KEYS:
                    key = keys.get(name, name)
                    array = columns[name]
                    if name not in _FLAG_KEYS:
                        array = array.astype(np.float32)
                        bad = ~np.isfinite(array)
                        if bad.any():
                            row = start + _first_bad_row(bad)
                            raise ValueError(
                                f"{path}: cannot write, {key!r} has a non-finite value at row {row}"
                            )
                        if name == "costs" and (array < 0).any():
                            row = start + int(np.flatnonzero(array < 0)[0])
                            raise ValueError(
                                f"{path}: cannot write, {key!r} has a negative cost at row {row}"
                            )
                    if name not in datasets:
                        obs_width = datasets["observations"].shape[1:] if datasets else None
                        if name == "next_observations" and array.shape[1:] != obs_width:
                            raise ValueError(
                                f"{path}: ('next', 'observation') width {array.shape[1]} differs "
                                f"from 'observation' width {obs_width[0]}"
                            )
                        datasets[name] = handle.create_dataset(
                            name,
                            shape=(n,) + array.shape[1:],
                            dtype=array.dtype,
                            compression=compression,
                            chunks=(min(n, chunk_size),) + array.shape[1:] if compression else None,
                        )
                    datasets[name][start:stop] = array
            for attr_name, value in (attrs or {}).items():
                try:
                    handle.attrs[attr_name] = value
                except (TypeError, ValueError) as err:
                    raise TypeError(
                        f"{path}: attribute {attr_name!r}={value!r} cannot be stored in HDF5: {err}"
                    ) from err
        os.chmod(tmp_name, 0o644)  # mkstemp creates 0600; a dataset/report is for everyone
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise


def read_dsrl_attrs(path: PathLike) -> dict[str, Any]:
    """The root attributes of a DSRL file (what ``write_dsrl_hdf5(..., attrs=...)`` stored).

    Strings come back as ``str``, numbers as Python/NumPy scalars, arrays as NumPy arrays.

    Raises:
        FileNotFoundError, ValueError: as :func:`read_dsrl_hdf5` for an unreadable file.

    Examples:
        >>> import tempfile, os, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_attrs, write_dsrl_hdf5
        >>> td = TensorDict({"observation": torch.zeros(1, 2), "action": torch.zeros(1, 2),
        ...     ("next", "observation"): torch.zeros(1, 2), ("next", "reward"): torch.ones(1, 1),
        ...     ("next", "cost"): torch.zeros(1, 1),
        ...     ("next", "done"): torch.ones(1, 1, dtype=torch.bool)}, [1])
        >>> path = os.path.join(tempfile.mkdtemp(), "d.hdf5")
        >>> write_dsrl_hdf5(path, td, attrs={"seed": 3, "task": "CarGoal1"})
        >>> sorted(read_dsrl_attrs(path).items())
        [('seed', 3), ('task', 'CarGoal1')]
    """
    path = _as_path(path)
    with _open_for_read(path) as handle:
        out: dict[str, Any] = {}
        for key, value in handle.attrs.items():
            if isinstance(value, bytes):
                value = value.decode()
            elif isinstance(value, np.generic):
                value = value.item()
            out[key] = value
        return out
