"""Result rows of the paper's experiments: a CSV with a fixed column order and Table I in Markdown.

A *row* is one evaluation of one method on one task at one threshold with one seed, a dict with
the keys of :data:`COLUMNS`::

    task, delta, method, seed, reward_return, cost_return, normalized_reward, normalized_cost,
    satisfied, accepted_fraction, git_commit, config_hash, num_episodes, reward_return_std,
    cost_return_std, infeasible_fraction, wall_time_s

(``task``, ``delta``, ``method``, ``seed``, ``reward_return`` and ``cost_return`` are required,
the others may be ``None``, written as an empty CSV field; the ``*_std`` columns are over the
row's episodes, ``wall_time_s`` is the evaluation's wall time; extra keys, e.g. the rest of
:meth:`~torchrl_cpf.evaluation.evaluate_policy.EpisodeResults.summary`, are ignored). So a recipe
writes ``{"task": ..., "delta": ..., "method": ..., "seed": ..., **results.summary(task, delta),
"git_commit": git_commit(), "config_hash": config_hash(cfg)}``.

* :func:`write_csv` writes rows, :func:`append_csv` merges rows into an existing file (a row with
  the same ``(task, delta, method, seed)`` as an existing one replaces it, so a re-run sweep
  updates its rows instead of duplicating them); both write atomically (a temporary file in the
  same directory, then ``os.replace``), so a killed sweep never leaves a half-written table.
  :func:`read_csv` reads them back with their types; it also reads a table written before the
  last five columns existed (they are ``None`` there), and the next write adds them.
* :func:`markdown_table` renders Table I: one row per ``(task, 1000 delta)``, one ``R``/``C``
  column pair per method, ``mean ± std`` over seeds (population std, ``ddof=0``, unless told
  otherwise), **bold** where the mean cost return is at most ``1000 delta`` (the constraint is
  satisfied), a dagger † on the best satisfied mean reward of the row (the paper colours it blue),
  and a double dagger ‡ where the mean accepted-candidate fraction is at least 0.98 (the paper's
  "over 98% of action candidates classified as safe"). A method without rows for a
  ``(task, delta)`` shows ``-``.
* :func:`git_commit` and :func:`config_hash` trace a row to the code and settings behind it.

Examples:
    >>> from torchrl_cpf.evaluation.results_table import markdown_table
    >>> rows = [
    ...     dict(task="PointGoal1", delta=0.02, method="A", seed=s, reward_return=r,
    ...          cost_return=c, accepted_fraction=0.5)
    ...     for s, r, c in [(0, 10.0, 10.0), (10, 12.0, 14.0)]
    ... ] + [dict(task="PointGoal1", delta=0.02, method="B", seed=0, reward_return=20.0,
    ...           cost_return=30.0, accepted_fraction=0.99)]
    >>> print(markdown_table(rows, legend=False), end="")
    | Task | 1000·δ | A R | A C | B R | B C |
    |---|---:|---:|---:|---:|---:|
    | PointGoal1 | 20 | **11.00 ± 1.00**† | **12.00 ± 2.00** | 20.00‡ | 30.00 |
"""
from __future__ import annotations

import csv
import functools
import hashlib
import importlib
import io
import json
import math
import os
import pkgutil
import subprocess
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from numbers import Real
from pathlib import Path
from typing import Any

from torchrl_cpf.evaluation.dsrl_normalization import satisfied

__all__ = [
    "COLUMNS",
    "REQUIRED_COLUMNS",
    "write_csv",
    "append_csv",
    "read_csv",
    "markdown_table",
    "normalise_rows",
    "check_unique_rows",
    "mean_std",
    "format_mean_std",
    "format_threshold",
    "git_commit",
    "pin_loaded_code",
    "config_hash",
    "RESULT_PATHS",
]

COLUMNS: tuple[str, ...] = (
    "task",
    "delta",
    "method",
    "seed",
    "reward_return",
    "cost_return",
    "normalized_reward",
    "normalized_cost",
    "satisfied",
    "accepted_fraction",
    "git_commit",
    "config_hash",
    # added after the first tables were written: appended, so older files are a prefix
    "num_episodes",
    "reward_return_std",
    "cost_return_std",
    "infeasible_fraction",
    "wall_time_s",
)
REQUIRED_COLUMNS: tuple[str, ...] = (
    "task", "delta", "method", "seed", "reward_return", "cost_return"
)
_STRING_COLUMNS = ("task", "method", "git_commit", "config_hash")
_INT_COLUMNS = ("seed", "num_episodes")
_FLOAT_COLUMNS = (
    "delta", "reward_return", "cost_return", "normalized_reward", "normalized_cost",
    "accepted_fraction", "reward_return_std", "cost_return_std", "infeasible_fraction",
    "wall_time_s",
)
_LEGACY_COLUMNS = COLUMNS[:12]  # the header of the tables written before num_episodes & co.
_ROW_KEY = ("task", "delta", "method", "seed")

BEST_MARK = "†"
ACCEPTED_MARK = "‡"


# --------------------------------------------------------------------------- rows
def _normalise_row(row: Any, index: int) -> dict[str, Any]:
    """Validate one row and return it restricted to :data:`COLUMNS`, with canonical types."""
    if not isinstance(row, Mapping):
        raise TypeError(f"row {index} must be a mapping, got {type(row).__name__}")
    missing = [k for k in REQUIRED_COLUMNS if row.get(k) is None]
    if missing:
        raise ValueError(f"row {index} lacks required column(s) {missing}: {dict(row)!r}")
    out: dict[str, Any] = {}
    for name in COLUMNS:
        value = row.get(name)
        if value is None:
            out[name] = None
        elif name in _STRING_COLUMNS:
            if not isinstance(value, str) or value == "":
                raise TypeError(f"row {index}: {name} must be a non-empty string, got {value!r}")
            out[name] = value
        elif name in _INT_COLUMNS:
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"row {index}: {name} must be an int, got {value!r}")
            out[name] = value
        elif name == "satisfied":
            if not isinstance(value, bool):
                raise TypeError(f"row {index}: satisfied must be a bool, got {value!r}")
            out[name] = value
        else:
            if isinstance(value, bool) or not isinstance(value, Real):
                raise TypeError(f"row {index}: {name} must be a real number, got {value!r}")
            out[name] = float(value)
    if not math.isfinite(out["delta"]) or not 0.0 < out["delta"] <= 1.0:
        raise ValueError(f"row {index}: delta must lie in (0, 1], got {out['delta']!r}")
    for name in ("reward_return", "cost_return"):
        if not math.isfinite(out[name]):
            raise ValueError(f"row {index}: {name} must be finite, got {out[name]!r}")
    if out["num_episodes"] is not None and out["num_episodes"] < 1:
        raise ValueError(f"row {index}: num_episodes must be >= 1, got {out['num_episodes']!r}")
    for name in ("reward_return_std", "cost_return_std", "wall_time_s"):
        if out[name] is not None and not out[name] >= 0.0:  # also rejects NaN
            raise ValueError(f"row {index}: {name} must be >= 0, got {out[name]!r}")
    return out


def normalise_rows(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Every row checked and typed as the CSV stores it (clear errors for bad rows).

    Examples:
        >>> row = dict(task="PointGoal1", delta=0.02, method="BCQL", seed=0, reward_return=1,
        ...            cost_return=2, normalized_reward=0.1, normalized_cost=0.1, satisfied=True)
        >>> normalise_rows([row])[0]["reward_return"]
        1.0
    """
    if isinstance(rows, Mapping):
        raise TypeError("rows must be an iterable of row dicts, got a single mapping")
    return [_normalise_row(row, i) for i, row in enumerate(rows)]


def _row_key(row: Mapping[str, Any]) -> tuple[Any, ...]:
    return (row["task"], round(row["delta"], 12), row["method"], row["seed"])


def _format_field(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # shortest round-tripping form
    return str(value)


def _parse_field(name: str, text: str, line: int) -> Any:
    if text == "":
        if name in REQUIRED_COLUMNS:
            raise ValueError(f"line {line}: required column {name!r} is empty")
        return None
    try:
        if name in _STRING_COLUMNS:
            return text
        if name in _INT_COLUMNS:
            return int(text)
        if name == "satisfied":
            if text not in ("True", "False"):
                raise ValueError(text)
            return text == "True"
        return float(text)
    except ValueError:
        raise ValueError(f"line {line}: column {name!r} has unparsable value {text!r}") from None


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a dataset/report is for everyone
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def check_unique_rows(rows: Sequence[Mapping[str, Any]]) -> None:
    """Raises ``ValueError`` at the first repeated ``(task, delta, method, seed)`` key."""
    seen: set[tuple[Any, ...]] = set()
    for row in rows:
        key = _row_key(row)
        if key in seen:
            raise ValueError(f"duplicate row for (task, delta, method, seed) = {key}")
        seen.add(key)


def write_csv(rows: Iterable[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Write ``rows`` to ``path`` (columns :data:`COLUMNS`, in that order), atomically.

    Raises:
        TypeError, ValueError: a row without a required column or with a wrongly typed or
            out-of-range value (the message names the row and the column); duplicate
            ``(task, delta, method, seed)`` keys.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_cpf.evaluation.results_table import write_csv, read_csv
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "t.csv"
        >>> _ = write_csv([dict(task="CarGoal1", delta=0.04, method="BCQ+CPF(PT)", seed=0,
        ...                     reward_return=14.0, cost_return=15.5, satisfied=True)], path)
        >>> read_csv(path)[0]["cost_return"], read_csv(path)[0]["accepted_fraction"]
        (15.5, None)
    """
    normalised = normalise_rows(rows)
    check_unique_rows(normalised)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in normalised:
        writer.writerow([_format_field(row[name]) for name in COLUMNS])
    path = Path(path)
    _atomic_write_text(path, buffer.getvalue())
    return path


def read_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a table written by :func:`write_csv` (typed values, ``None`` for empty fields).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: a header other than :data:`COLUMNS` (or the first 12 of them, a table
            written before the last five were added), a short line, an unparsable value.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_cpf.evaluation.results_table import write_csv, read_csv
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "t.csv"
        >>> _ = write_csv([dict(task="PointGoal2", delta=0.08, method="M", seed=20,
        ...                     reward_return=9.76, cost_return=49.87)], path)
        >>> r = read_csv(path)[0]
        >>> r["seed"], r["delta"], r["satisfied"]
        (20, 0.08, None)
    """
    path = Path(path)
    with path.open(encoding="utf-8", newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None or tuple(header) not in (COLUMNS, _LEGACY_COLUMNS):
            raise ValueError(f"{path} has header {header!r}, expected {list(COLUMNS)!r}")
        names = tuple(header)
        rows = []
        for line, fields in enumerate(reader, start=2):
            if len(fields) != len(names):
                raise ValueError(
                    f"{path} line {line} has {len(fields)} fields, expected {len(names)}"
                )
            row = dict.fromkeys(COLUMNS)
            row.update({name: _parse_field(name, text, line) for name, text in zip(names, fields)})
            rows.append(row)
    return rows


def append_csv(rows: Iterable[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Merge ``rows`` into the table at ``path`` (created if absent) and rewrite it atomically.

    A new row with the same ``(task, delta, method, seed)`` as an existing one replaces it in
    place; other new rows are appended in order.

    Raises:
        the errors of :func:`write_csv` and :func:`read_csv`.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_cpf.evaluation.results_table import append_csv, read_csv
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "t.csv"
        >>> row = dict(task="CarGoal1", delta=0.04, method="M", seed=0, reward_return=1.0,
        ...            cost_return=2.0)
        >>> _ = append_csv([row], path)
        >>> _ = append_csv([{**row, "reward_return": 3.0}, {**row, "seed": 10}], path)
        >>> [(r["seed"], r["reward_return"]) for r in read_csv(path)]
        [(0, 3.0), (10, 1.0)]
    """
    path = Path(path)
    existing = read_csv(path) if path.exists() else []
    new = normalise_rows(rows)
    merged: dict[tuple[Any, ...], dict[str, Any]] = {}
    for row in existing:
        merged[_row_key(row)] = row
    for row in new:
        merged[_row_key(row)] = row  # replaces in place (dicts keep insertion order)
    return write_csv(list(merged.values()), path)


# --------------------------------------------------------------------------- Markdown
def mean_std(values: Sequence[float], ddof: int) -> tuple[float, float]:
    """Mean and standard deviation (``ddof`` as numpy's; NaN with too few values).

    Examples:
        >>> mean_std([1.0, 3.0], ddof=1)
        (2.0, 1.4142135623730951)
        >>> mean_std([1.0], ddof=1)
        (1.0, nan)
    """
    n = len(values)
    mean = math.fsum(values) / n
    if n - ddof <= 0:
        return mean, math.nan
    var = math.fsum((v - mean) ** 2 for v in values) / (n - ddof)
    return mean, math.sqrt(var)


def format_mean_std(mean: float, std: float, n: int, digits: int) -> str:
    """``"mean ± std"`` over ``n`` values (the mean alone for one value or a NaN std).

    Examples:
        >>> format_mean_std(2.0, 1.41421, 2, 2), format_mean_std(2.0, float("nan"), 1, 2)
        ('2.00 ± 1.41', '2.00')
    """
    if n > 1 and math.isfinite(std):
        return f"{mean:.{digits}f} ± {std:.{digits}f}"
    return f"{mean:.{digits}f}"


def format_threshold(value: float) -> str:
    """A cost threshold as the tables print it: an integer when it is one.

    Examples:
        >>> format_threshold(20.0), format_threshold(12.5)
        ('20', '12.5')
    """
    rounded = round(value)
    if abs(value - rounded) < 1e-9:
        return str(int(rounded))
    return f"{value:g}"


def markdown_table(
    rows: Iterable[Mapping[str, Any]],
    *,
    methods: Sequence[str] | None = None,
    horizon: int = 1000,
    ddof: int = 0,
    digits: int = 2,
    accepted_threshold: float = 0.98,
    legend: bool = True,
) -> str:
    """Table I of the paper in Markdown (layout and marks in the module docstring).

    Args:
        rows: result rows (see :data:`COLUMNS`); one per ``(task, delta, method, seed)``.
        methods: column order; default: order of first appearance in ``rows``. A method listed
            here without rows shows ``-`` everywhere; rows of unlisted methods are an error.
        horizon: episode length of the cost budget ``horizon * delta`` (the table's second
            column shows ``horizon * delta``).
        ddof: delta degrees of freedom of the std over seeds (0: population std).
        digits: decimals shown.
        accepted_threshold: mean accepted fraction from which ‡ is shown.
        legend: append the footnotes explaining the marks.

    Raises:
        TypeError, ValueError: bad rows (see :func:`write_csv`), duplicate
            ``(task, delta, method, seed)``, no rows, a method missing from ``methods``,
            ``accepted_threshold`` outside [0, 1], ``ddof`` or ``digits`` negative.

    Examples:
        >>> from torchrl_cpf.evaluation.results_table import markdown_table
        >>> rows = [dict(task="CarGoal2", delta=d, method="M", seed=0, reward_return=5.0,
        ...              cost_return=c) for d, c in [(0.02, 25.0), (0.04, 25.0)]]
        >>> print(markdown_table(rows, legend=False, digits=1), end="")
        | Task | 1000·δ | M R | M C |
        |---|---:|---:|---:|
        | CarGoal2 | 20 | 5.0 | 25.0 |
        |  | 40 | **5.0**† | **25.0** |
    """
    normalised = normalise_rows(rows)
    if not normalised:
        raise ValueError("markdown_table needs at least one row, got none")
    for name, value in (("ddof", ddof), ("digits", digits)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    if isinstance(accepted_threshold, bool) or not isinstance(accepted_threshold, Real) or not (
        0.0 <= accepted_threshold <= 1.0
    ):
        raise ValueError(f"accepted_threshold must lie in [0, 1], got {accepted_threshold!r}")
    appearing = list(dict.fromkeys(row["method"] for row in normalised))
    if methods is None:
        methods = appearing
    else:
        methods = list(methods)
        unknown = [m for m in appearing if m not in methods]
        if unknown:
            raise ValueError(f"rows have method(s) {unknown} not in methods={methods}")
        if len(set(methods)) != len(methods):
            raise ValueError(f"methods has duplicates: {methods}")

    groups: dict[tuple[str, float], dict[str, list[dict[str, Any]]]] = {}
    check_unique_rows(normalised)
    for row in normalised:
        group = groups.setdefault((row["task"], round(row["delta"], 12)), {})
        group.setdefault(row["method"], []).append(row)

    header = ["Task", f"{horizon}·δ"]
    for method in methods:
        header += [f"{method} R", f"{method} C"]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|",
    ]
    previous_task = None
    for task, delta in sorted(groups):
        group = groups[(task, delta)]
        stats = {}
        for method, method_rows in group.items():
            rewards = [r["reward_return"] for r in method_rows]
            costs = [r["cost_return"] for r in method_rows]
            accepted = [
                r["accepted_fraction"] for r in method_rows
                if r["accepted_fraction"] is not None and math.isfinite(r["accepted_fraction"])
            ]
            reward_mean, reward_std = mean_std(rewards, ddof)
            cost_mean, cost_std = mean_std(costs, ddof)
            stats[method] = dict(
                n=len(method_rows), reward=(reward_mean, reward_std), cost=(cost_mean, cost_std),
                satisfied=bool(satisfied(cost_mean, delta, horizon)),
                high_accept=bool(accepted) and math.fsum(accepted) / len(accepted)
                >= accepted_threshold,
            )
        satisfied_rewards = [s["reward"][0] for s in stats.values() if s["satisfied"]]
        best = max(satisfied_rewards) if satisfied_rewards else None

        cells = [task if task != previous_task else "", format_threshold(horizon * delta)]
        previous_task = task
        for method in methods:
            if method not in stats:
                cells += ["-", "-"]
                continue
            s = stats[method]
            reward_text = format_mean_std(*s["reward"], s["n"], digits)
            cost_text = format_mean_std(*s["cost"], s["n"], digits)
            if s["satisfied"]:
                reward_text, cost_text = f"**{reward_text}**", f"**{cost_text}**"
                if s["reward"][0] == best:
                    reward_text += BEST_MARK
            if s["high_accept"]:
                reward_text += ACCEPTED_MARK
            cells += [reward_text, cost_text]
        lines.append("| " + " | ".join(cells) + " |")

    if legend:
        std_name = "population std" if ddof == 0 else f"std with ddof={ddof}"
        lines += [
            "",
            f"R: mean reward return, C: mean cost return, ± {std_name} over seeds. "
            f"**Bold**: the constraint is satisfied (mean C <= {horizon}·δ). "
            f"{BEST_MARK}: the highest reward among the satisfied entries of the row. "
            f"{ACCEPTED_MARK}: at least {accepted_threshold:.0%} of the action candidates "
            "were predicted safe on average (the filter barely changes the base policy). "
            "-: not run.",
        ]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- provenance
RESULT_PATHS: tuple[str, ...] = ("docs/results",)
"""Where the experiments write their tables and figures: changes there are outputs, not code."""


def git_commit(repo_dir: str | os.PathLike | None = None,
               ignore: Sequence[str] = RESULT_PATHS) -> str:
    """``git rev-parse HEAD`` of ``repo_dir`` (default: the working directory).

    ``"-dirty"`` is appended when tracked files differ from ``HEAD`` (untracked files, e.g.
    logs and outputs, do not count, and neither do the tracked files under ``ignore``, paths
    relative to the repository root: by default ``docs/results``, which a running sweep itself
    rewrites). ``"unknown"`` outside a git work tree or without git.

    Examples:
        >>> import tempfile
        >>> from torchrl_cpf.evaluation.results_table import git_commit
        >>> git_commit(tempfile.mkdtemp())
        'unknown'
    """
    cwd = os.fspath(repo_dir) if repo_dir is not None else None

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=30, check=False
        )

    try:
        head = git("rev-parse", "--verify", "HEAD")
        if head.returncode != 0:
            return "unknown"
        status = git("status", "--porcelain", "--untracked-files=no", "--", ":/",
                     *(f":(top,exclude){path}" for path in ignore))
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = head.stdout.strip()
    if status.returncode != 0:
        return commit
    return commit + ("-dirty" if status.stdout.strip() else "")


@functools.cache
def loaded_code_commit() -> str:
    """:func:`git_commit` of the working directory, taken once per process: the code a long
    run imported at its start, which is what produced its rows (a sweep that runs for hours
    would otherwise record whatever ``HEAD`` is when each row is written, although the code it
    runs was loaded before that commit). The recipes call it when they start.

    Examples:
        >>> from torchrl_cpf.evaluation.results_table import loaded_code_commit
        >>> loaded_code_commit() == loaded_code_commit()
        True
    """
    return git_commit()


def pin_loaded_code(modules: Iterable[str] = ()) -> str:
    """Import every ``torchrl_cpf`` module and ``modules`` (e.g. the recipes a sweep reaches
    only hours later), then take :func:`loaded_code_commit`: a Python module is loaded once,
    so from here on the process runs the code of the commit it records, even if the working
    tree changes under it (a lazy import after a new commit would run newer code under the
    older commit's name).

    Examples:
        >>> import sys
        >>> from torchrl_cpf.evaluation.results_table import loaded_code_commit, pin_loaded_code
        >>> pin_loaded_code() == loaded_code_commit()
        True
        >>> "torchrl_cpf.modules.cpf_filter" in sys.modules
        True
    """
    import torchrl_cpf

    for info in pkgutil.walk_packages(torchrl_cpf.__path__, "torchrl_cpf."):
        importlib.import_module(info.name)
    for name in modules:
        importlib.import_module(name)
    return loaded_code_commit()


def _to_plain(cfg: Any) -> Any:
    """An OmegaConf config as plain containers (resolved); anything else unchanged."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf
    except ImportError:  # pragma: no cover - hydra-core is a dependency
        return cfg
    if isinstance(cfg, (DictConfig, ListConfig)):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg


def _check_json(value: Any, where: str) -> None:
    if isinstance(value, Mapping):
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"config keys must be strings, got {key!r} at {where or 'top'}")
            _check_json(item, f"{where}.{key}" if where else key)
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_json(item, f"{where}[{i}]")
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"config value at {where} is not finite: {value!r}")
    elif value is not None and not isinstance(value, (str, int, bool)):
        raise TypeError(
            f"config value at {where} is a {type(value).__name__} ({value!r}); only JSON types "
            "(dict, list, str, int, float, bool, None) can be hashed"
        )


def config_hash(cfg: Mapping[str, Any]) -> str:
    """First 12 hex digits of the sha256 of ``cfg`` as canonical JSON (sorted keys, no spaces).

    The hash does not depend on key order; ``1`` and ``1.0`` hash differently. An OmegaConf
    ``DictConfig`` (Hydra) is resolved to plain containers first.

    Raises:
        TypeError: ``cfg`` not a mapping; a non-string key or a non-JSON value (named by path).
        ValueError: a NaN or infinite float.

    Examples:
        >>> from torchrl_cpf.evaluation.results_table import config_hash
        >>> config_hash({"a": 1, "b": [1.5, "x"]}) == config_hash({"b": [1.5, "x"], "a": 1})
        True
        >>> len(config_hash({}))
        12
    """
    cfg = _to_plain(cfg)
    if not isinstance(cfg, Mapping):
        raise TypeError(f"cfg must be a mapping, got {type(cfg).__name__}")
    _check_json(cfg, "")
    text = json.dumps(cfg, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()[:12]
