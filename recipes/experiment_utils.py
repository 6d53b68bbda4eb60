"""Helpers of the experiment recipes (paper_table.py, inaccurate_estimator.py, sensitivity.py).

* Configuration: :func:`cell_config` derives the pipeline config of one (task, seed, base) cell.
* Stages: :func:`ensure_trained` trains (or finds cached) base policies and estimators.
* Evaluation: :func:`evaluate_filtered`, :func:`evaluate_unfiltered`.
* Table I bookkeeping: :class:`RowKey`, :func:`planned_rows`, :func:`completed_keys`,
  :func:`record_row`, :func:`record_skipped`, :func:`write_markdown` (the CSV is the cache of
  finished rows; a file lock makes concurrent sweeps, e.g. Hydra's joblib launcher, safe).
* Table I rows: :class:`TableRowRunner` runs one (task, delta, method, seed) row.
* Figures: :func:`write_points_csv`, :func:`read_points_csv`, :func:`mean_std`.

Examples:
    >>> from experiment_utils import planned_rows
    >>> [tuple(k) for k in planned_rows(["PointGoal1"], [0], ["BCQL"], [0.02, 0.04])]
    [('PointGoal1', 0.02, 'BCQL', 0), ('PointGoal1', 0.04, 'BCQL', 0)]
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from omegaconf import DictConfig, OmegaConf

from utils import (EXPLORATION, base_spec, estimator_spec, evaluation_spec, load_base,  # noqa: F401
                   make_eval_env, make_filtered_env, make_filtered_policy, plain, stage_dir,
                   stale_fingerprints)
from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy
from torchrl_cpf.evaluation.paper_reference_table import (PAPER_METHODS, matches_paper,
                                                          paper_comparison_markdown)
from torchrl_cpf.evaluation.plots import plot_table
from torchrl_cpf.evaluation.results_table import (append_csv, config_hash, loaded_code_commit,
                                                  markdown_table, read_csv)
from torchrl_cpf.utils.checkpoint_manager import CheckpointManager
from torchrl_cpf.utils.file_lock import file_lock

CONFIG_DIR = Path(__file__).resolve().parent / "config"


class MethodSpec(NamedTuple):
    """How a Table I column is produced: which base policy, and ``kind``: ``unfiltered`` (the
    base alone), ``pt`` (filtered, pre-trained estimator), ``bp`` (filtered, fine-tuned
    estimator), ``lagrangian`` (BCQL/BEARL retrained per threshold, unfiltered), ``cdt`` (one
    CDT per task and seed, deployed with cost-to-go 1000 delta) or ``caps`` (one CAPS per task and
    seed, deployed at the per-step threshold of cost limit 1000 delta)."""

    base: str
    kind: str


# In the Markdown table's column order, whatever order a run lists its methods in: the
# baselines, then the filtered policies (the paper's Table I), then the unfiltered bases.
METHODS: dict[str, MethodSpec] = {
    "BCQL": MethodSpec("bcql", "lagrangian"),
    "BEARL": MethodSpec("bearl", "lagrangian"),
    "CDT": MethodSpec("cdt", "cdt"),
    "CAPS": MethodSpec("caps", "caps"),
    "BCQ+CPF(PT)": MethodSpec("bcq", "pt"),
    "BEAR+CPF(PT)": MethodSpec("bear", "pt"),
    "BCQ+CPF(BP)": MethodSpec("bcq", "bp"),
    "BEAR+CPF(BP)": MethodSpec("bear", "bp"),
    "BCQ": MethodSpec("bcq", "unfiltered"),
    "BEAR": MethodSpec("bear", "unfiltered"),
}


# ------------------------------------------------------------------------------------ config
def cell_config(cfg: DictConfig, task: str, seed: int, base: str | None = None,
                updates: Mapping[str, Any] | None = None) -> DictConfig:
    """The pipeline config of one cell: a copy of ``cfg`` with ``task``, ``seed``, ``delta =
    None``, the ``base`` group file (``recipes/config/base/<base>.yaml`` merged with
    ``cfg.base_overrides[base]``; ``None`` keeps ``cfg.base``), the sweep's ``deltas`` (if any)
    as ``calibration.deltas``, then dotted-key ``updates`` (e.g. ``base.cost_limit``).

    Examples:
        >>> from omegaconf import OmegaConf
        >>> cfg = OmegaConf.load(CONFIG_DIR / "pipeline.yaml")
        >>> cfg.deltas, cfg.base_overrides = [0.02], {"bcql": {"hidden_sizes": [8]}}
        >>> c = cell_config(cfg, "CarGoal1", 10, "bcql", {"base.cost_limit": 20.0})
        >>> c.task, c.seed, c.base.name, c.base.hidden_sizes, c.base.cost_limit
        ('CarGoal1', 10, 'bcql', [8], 20.0)
    """
    keys = [k for k in cfg.keys() if k != "hydra"]  # Hydra's own node resolves only in a run
    out = OmegaConf.create(OmegaConf.to_container(OmegaConf.masked_copy(cfg, keys), resolve=True))
    if base is not None:
        path = CONFIG_DIR / "base" / f"{base}.yaml"
        if not path.exists():
            raise ValueError(f"unknown base {base!r}: no {path}")
        overrides = (cfg.get("base_overrides") or {}).get(base) or {}
        out.base = OmegaConf.merge(OmegaConf.load(path), overrides)
    out.task, out.seed, out.delta = task, int(seed), None
    if cfg.get("deltas") is not None:
        out.calibration.deltas = [float(d) for d in cfg.deltas]
    for key, value in (updates or {}).items():
        OmegaConf.update(out, key, value, merge=False)
    return out



# ------------------------------------------------------------------------------------ stages
def stage_finished(cfg: DictConfig, stage: str, spec: dict, steps: int) -> bool:
    """Whether the stage's newest checkpoint has reached ``steps`` (nothing left to train)."""
    directory = Path(cfg.artifacts) / stage / config_hash(spec) / "checkpoints"
    if not directory.exists():
        return False
    latest = CheckpointManager(directory).latest()
    return latest is not None and latest["step"] >= steps


def ensure_trained(cfg: DictConfig, estimator: bool = True) -> None:
    """Train the base policy (and the estimator) of ``cfg`` unless cached and finished."""
    from train_base import train_base
    from train_estimator import train_estimator

    if not stage_finished(cfg, "base", base_spec(cfg), cfg.profile.base_steps):
        train_base(cfg)
    if estimator and not stage_finished(cfg, "estimator", estimator_spec(cfg),
                                        cfg.profile.estimator_steps):
        train_estimator(cfg)


# ------------------------------------------------------------------------------------ evaluation
def evaluate_filtered(cfg: DictConfig, base_loss, estimator, bias: float,  # noqa: ANN001
                      episodes: int, delta: float) -> dict:
    """Summary (``EpisodeResults.summary``) of the base policy filtered with ``bias``."""
    results = filtered_results(cfg, base_loss, estimator, bias, episodes)
    return results.summary(task=cfg.task, delta=delta)


def filtered_results(cfg: DictConfig, base_loss, estimator, bias: float,  # noqa: ANN001, ANN201
                     episodes: int, step_callback=None):  # noqa: ANN001
    """``EpisodeResults`` of the base policy filtered with ``bias`` (``step_callback``: see
    ``evaluate_policy``, e.g. an ``EpisodeRecorder``)."""
    import torch

    estimator.calibration_bias.fill_(float(bias))
    env = make_filtered_env(cfg, episodes=episodes)
    with torch.no_grad():
        results = evaluate_policy(env, make_filtered_policy(cfg, base_loss, estimator), episodes,
                                  seed=cfg.evaluation.seed, progress=False,
                                  exploration_type=EXPLORATION[cfg.evaluation.exploration],
                                  step_callback=step_callback)
    env.close()
    return results


def evaluate_unfiltered(cfg: DictConfig, base_loss, episodes: int,  # noqa: ANN001
                        delta: float) -> dict:
    """Summary of the base policy alone."""
    import torch

    env = make_eval_env(cfg, episodes=episodes)
    with torch.no_grad():
        results = evaluate_policy(env, base_loss.actor, episodes, seed=cfg.evaluation.seed,
                                  progress=False,
                                  exploration_type=EXPLORATION[cfg.evaluation.exploration])
    env.close()
    return results.summary(task=cfg.task, delta=delta)


def finetuned_estimator(cfg: DictConfig):  # noqa: ANN201
    """The selected (best) BP checkpoint of ``cfg``'s fine-tune for ``cfg.finetune.delta``, as
    deployed: ``(estimator in its log-sum-exp mode, hard-count bias, step)``; ``FileNotFoundError``
    when that fine-tune has no checkpoint yet."""
    from finetune import finetune_spec
    from utils import make_estimator

    best = CheckpointManager(stage_dir(cfg, "finetune", finetune_spec(cfg)) / "checkpoints").best()
    if best is None:
        raise FileNotFoundError(f"no BP fine-tune of {cfg.task} seed {cfg.seed} delta "
                                f"{cfg.finetune.delta}: run recipes/paper_table.py with this "
                                "method first")
    estimator = make_estimator(cfg)
    estimator.load_state_dict(best["state"]["estimator"])
    estimator.output_mode = "logsumexp"  # the margin BP trained and calibrated
    estimator.temperature = float(cfg.finetune.margin_temperature)
    return estimator, float(best["state"]["certificate"]["bias"]), int(best["step"])


# ------------------------------------------------------------------------------------ rows
class RowKey(NamedTuple):
    """One Table I row: ``(task, delta, method, seed)`` (results_table's row key)."""

    task: str
    delta: float
    method: str
    seed: int


def row_key(row: Mapping[str, Any]) -> RowKey:
    """The key of a row dict, ``delta`` rounded to 12 decimals so that CSV round trips match.

    Examples:
        >>> row_key({"task": "CarGoal2", "delta": 0.1 + 0.2, "method": "M", "seed": 0.0})
        RowKey(task='CarGoal2', delta=0.3, method='M', seed=0)
    """
    return RowKey(str(row["task"]), round(float(row["delta"]), 12), str(row["method"]),
                  int(row["seed"]))


def planned_rows(tasks: Sequence[str], seeds: Sequence[int], methods: Sequence[str],
                 deltas: Sequence[float]) -> list[RowKey]:
    """Every row of the sweep, ordered task, seed, method, delta (the order they are run in).

    Raises:
        ValueError: an empty list, an unknown method, a delta outside (0, 1], duplicates.

    Examples:
        >>> len(planned_rows(["PointGoal1", "CarGoal1"], [0, 10], ["BCQL", "BEAR+CPF(PT)"],
        ...                  [0.02, 0.04, 0.08]))
        24
    """
    for name, values in (("tasks", tasks), ("seeds", seeds), ("methods", methods),
                         ("deltas", deltas)):
        if not len(values):
            raise ValueError(f"{name} is empty; nothing to run")
        if len(set(values)) != len(values):
            raise ValueError(f"{name} has duplicates: {list(values)}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; expected some of {list(METHODS)}")
    bad = [d for d in deltas if not 0.0 < float(d) <= 1.0]
    if bad:
        raise ValueError(f"deltas must lie in (0, 1], got {bad}")
    return [row_key({"task": t, "delta": d, "method": m, "seed": s})
            for t in tasks for s in seeds for m in methods for d in deltas]


def locked(path: str | os.PathLike) -> contextlib.AbstractContextManager[None]:
    """An exclusive ``flock`` on ``<path>.lock`` (concurrent sweeps share one table):
    :func:`~torchrl_cpf.utils.file_lock.file_lock`, the stages' lock."""
    return file_lock(Path(f"{path}.lock"), f"waiting for another sweep that writes {path}")


def read_skipped(path: str | os.PathLike) -> list[dict]:
    """The skipped-row records ``{task, delta, method, seed, reason}`` (``[]`` if no file)."""
    path = Path(path)
    return json.loads(path.read_text()) if path.exists() else []


def completed_keys(csv_path: str | os.PathLike, skipped_path: str | os.PathLike) -> set[RowKey]:
    """Keys of the rows already in the CSV or recorded as skipped: a resumed sweep skips them.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> record_row({"task": "CarGoal1", "delta": 0.02, "method": "BCQL", "seed": 0,
        ...             "reward_return": 1.0, "cost_return": 2.0}, d / "t.csv")
        >>> record_skipped(RowKey("CarGoal1", 0.04, "BEAR+CPF(BP)", 0), "why", d / "s.json")
        >>> sorted(k.delta for k in completed_keys(d / "t.csv", d / "s.json"))
        [0.02, 0.04]
    """
    keys = {row_key(r) for r in read_csv(csv_path)} if Path(csv_path).exists() else set()
    return keys | {row_key(r) for r in read_skipped(skipped_path)}


def record_row(row: Mapping[str, Any], csv_path: str | os.PathLike) -> None:
    """Merge one finished row into the CSV (atomic rewrite, under the table's lock)."""
    with locked(csv_path):
        append_csv([row], csv_path)


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def record_skipped(key: RowKey, reason: str, path: str | os.PathLike) -> None:
    """Record that a row is not run (e.g. BP where the filter accepts ~everything)."""
    path = Path(path)
    with locked(path):
        records = [r for r in read_skipped(path) if row_key(r) != key]
        records.append({**key._asdict(), "reason": reason})
        _atomic_write(path, json.dumps(records, indent=1))


def _method_order(methods: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """``methods`` and the CSV's methods in the order of ``METHODS`` (others after them)."""
    shown = list(dict.fromkeys([*methods, *(r["method"] for r in rows)]))
    return [m for m in METHODS if m in shown] + [m for m in shown if m not in METHODS]


def write_plot(csv_path: str | os.PathLike, png_path: str | os.PathLike,
               methods: Sequence[str], title: str = "Table I") -> Path | None:
    """Table I as a figure (:func:`~torchrl_cpf.evaluation.plots.plot_table`) from the CSV,
    methods in the Markdown table's order (``None`` while the CSV has no rows yet)."""
    csv_path = Path(csv_path)
    with locked(csv_path):
        rows = read_csv(csv_path) if csv_path.exists() else []
    if not rows:
        return None
    return plot_table(rows, png_path, methods=_method_order(methods, rows), title=title)


def write_paper_comparison(csv_path: str | os.PathLike, md_path: str | os.PathLike,
                           methods: Sequence[str], heading: str) -> Path | None:
    """The CSV's rows beside the paper's Table I
    (:func:`~torchrl_cpf.evaluation.paper_reference_table.paper_comparison_markdown`), under
    ``heading``, for the methods of ``methods`` the paper reports (``None`` while no row matches
    a setting of the paper)."""
    csv_path = Path(csv_path)
    with locked(csv_path):
        rows = read_csv(csv_path) if csv_path.exists() else []
    shown = [m for m in PAPER_METHODS if m in methods]
    rows = [r for r in rows if r["method"] in shown and matches_paper(r)]
    if not rows:
        return None
    table = paper_comparison_markdown(rows, methods=shown)
    _atomic_write(Path(md_path), f"{heading}\n\n{table}")
    return Path(md_path)


def write_markdown(csv_path: str | os.PathLike, md_path: str | os.PathLike,
                   methods: Sequence[str], skipped_path: str | os.PathLike | None = None,
                   command: str | None = None) -> Path | None:
    """Table I in Markdown from the CSV (``None`` while the CSV has no rows yet).

    The columns are the methods of ``methods`` (shown even before they have rows) and of the
    CSV, in the order of ``METHODS`` (other names after them, in ``methods`` then CSV order), so
    a run of a few methods rewrites the table in the same layout. Skipped rows are listed under
    the table with their reasons.
    """
    csv_path, md_path = Path(csv_path), Path(md_path)
    with locked(csv_path):
        rows = read_csv(csv_path) if csv_path.exists() else []
    if not rows:
        return None
    order = _method_order(methods, rows)
    commits = sorted({r["git_commit"] for r in rows if r["git_commit"]})
    lines = [markdown_table(rows, methods=order)]
    lines.append(f"{len(rows)} rows from `{csv_path}`; git commit(s): "
                 + ", ".join(f"`{c}`" for c in commits) + ".")
    lines.append(seeds_line(rows, order))
    if command:
        lines.append(f"Made by: `{command}`.")
    skipped = read_skipped(skipped_path) if skipped_path is not None else []
    if skipped:
        lines.append("\nNot run:\n")
        lines += [f"- {s['task']}, 1000·δ = {1000 * s['delta']:g}, {s['method']}, seed "
                  f"{s['seed']}: {s['reason']}" for s in skipped]
    _atomic_write(md_path, "\n".join(lines) + "\n")
    return md_path


def seeds_line(rows: Sequence[Mapping[str, Any]], methods: Sequence[str]) -> str:
    """Which seeds each method has rows for (methods sharing a seed set are grouped), per task;
    an entry shown without ± has one seed (a method may lack a seed at some delta).

    Examples:
        >>> rows = [dict(task="PointGoal1", method=m, seed=s, delta=d)
        ...         for m, seeds in [("A", [0, 10]), ("B", [0]), ("C", [0])] for s in seeds
        ...         for d in (0.02, 0.04)]
        >>> seeds_line(rows, ["A", "B", "C"])
        'Seeds per method: PointGoal1: A 0, 10; B, C 0 (entries without ± have one seed).'
    """
    per_task: dict[str, dict[str, set[int]]] = {}
    for r in rows:
        per_task.setdefault(r["task"], {}).setdefault(r["method"], set()).add(int(r["seed"]))
    parts = []
    for task, seeds in per_task.items():
        groups: dict[tuple[int, ...], list[str]] = {}
        for method in [m for m in methods if m in seeds]:
            groups.setdefault(tuple(sorted(seeds[method])), []).append(method)
        parts.append(f"{task}: " + "; ".join(f"{', '.join(ms)} {', '.join(map(str, key))}"
                                              for key, ms in groups.items()))
    return ("Seeds per method: " + "; ".join(parts)
            + " (entries without ± have one seed).")


def table_row(key: RowKey, summary: Mapping[str, Any], spec: dict) -> dict:
    """A CSV row: the key, the evaluation summary, the git commit and the spec's hash."""
    return {**summary, **key._asdict(), "git_commit": loaded_code_commit(),
            "config_hash": config_hash(spec)}


class TableRowRunner:
    """Runs one Table I row: trains (or reuses) what it needs, evaluates, returns the row dict,
    or a string (the reason) for a row that is deliberately not run.

    * ``unfiltered`` / ``pt``: ``evaluate.evaluation_rows`` of the (task, seed, base) cell with
      every sweep delta (its cache holds the rows; the base is evaluated once for all deltas).
    * ``bp``: ``finetune.finetune`` with ``finetune.delta = delta``; the best (highest reward)
      BP checkpoint, with its hard-count bias, evaluated with ``evaluation.episodes`` episodes.
      Not run where the seed's PT run accepted at least ``cfg.bp_skip_accepted`` of the
      candidates (the paper's '-') or where calibration rejects everything.
    * ``lagrangian``: BCQL/BEARL trained with ``base.cost_limit = 1000 delta``, unfiltered.
    * ``cdt``: CDT trained once per (task, seed) (``train_cdt``), deployed with the task's
      reward-to-go target of ``base.targets`` and cost-to-go ``1000 delta``: a new threshold is
      a new initial token, not a new training run.
    * ``caps``: CAPS trained once per (task, seed) (``train_caps``), deployed at the per-step
      threshold of the cost limit ``1000 delta``, likewise without retraining.
    """

    def __init__(self, cfg: DictConfig) -> None:
        self.cfg = cfg
        self._evaluation: dict[tuple[str, int, str], list[dict]] = {}

    def __call__(self, key: RowKey) -> dict | str:
        spec = METHODS[key.method]
        if spec.kind == "lagrangian":
            return self._lagrangian_row(key, spec.base)
        if spec.kind in ("cdt", "caps"):
            return self._adaptive_baseline_row(key, spec.kind)
        cfg = cell_config(self.cfg, key.task, key.seed, spec.base)
        ensure_trained(cfg)
        if spec.kind == "bp":
            return self._finetuned_row(cfg, key)
        return self._evaluation_row(cfg, key)

    def _evaluation_row(self, cfg: DictConfig, key: RowKey) -> dict:
        from evaluate import evaluation_rows

        cell = (key.task, key.seed, cfg.base.name)
        if cell not in self._evaluation:
            self._evaluation[cell] = evaluation_rows(cfg)
        for row in self._evaluation[cell]:
            if row_key(row) == key:
                return row
        raise RuntimeError(f"evaluation_rows gave no row for {key}")  # pragma: no cover

    def _finetuned_row(self, cfg: DictConfig, key: RowKey) -> dict | str:
        from finetune import finetune, finetune_spec

        pt = self._evaluation_row(cfg, key._replace(method=f"{cfg.base.name.upper()}+CPF(PT)"))
        threshold = self.cfg.get("bp_skip_accepted")
        accepted = pt.get("accepted_fraction")
        if threshold is not None and accepted is not None and accepted >= threshold:
            return (f"BP not run: the PT filter accepted {accepted:.3f} >= {threshold} of the "
                    "candidates (the paper's '-')")
        cfg.finetune.delta = key.delta
        try:
            finetune(cfg)
        except RuntimeError as err:
            if "rejects everything" not in str(err):
                raise
            return f"BP not run: {err}"
        spec = finetune_spec(cfg)
        estimator, bias, step = finetuned_estimator(cfg)
        base_loss, _ = load_base(cfg)
        summary = evaluate_filtered(cfg, base_loss, estimator, bias, cfg.evaluation.episodes,
                                    key.delta)
        return table_row(key, summary, {"finetune": spec, "evaluation": evaluation_spec(cfg),
                                        "filter": plain(cfg.filter), "bp_step": step})

    def _lagrangian_row(self, key: RowKey, base: str) -> dict:
        cfg = cell_config(self.cfg, key.task, key.seed, base,
                          {"base.cost_limit": round(1000.0 * key.delta, 9)})
        ensure_trained(cfg, estimator=False)
        base_loss, _ = load_base(cfg)
        summary = evaluate_unfiltered(cfg, base_loss, cfg.evaluation.episodes, key.delta)
        return table_row(key, summary, {"base": base_spec(cfg), "evaluation": evaluation_spec(cfg)})


    def _adaptive_baseline_row(self, key: RowKey, kind: str) -> dict:
        """CDT or CAPS: trained once for the (task, seed), deployed at ``1000 delta``."""
        import torch

        cfg = cell_config(self.cfg, key.task, key.seed, kind)
        limit = round(1000.0 * key.delta, 9)
        if kind == "cdt":
            from train_cdt import cdt_spec, cdt_targets, load_cdt, make_cdt_eval_env, train_cdt

            train_cdt(cfg)  # skips a finished run
            loss, record = load_cdt(cfg)
            policy, exploration = loss.actor, cfg.base.eval_exploration
            policy.eval()
            reward_target = cdt_targets(cfg)[0][0]
            env = make_cdt_eval_env(cfg, reward_target, limit, episodes=cfg.evaluation.episodes)
            spec = {"cdt": cdt_spec(cfg), "targets": [reward_target, limit]}
        else:
            from train_caps import caps_policy, load_caps, train_caps

            train_caps(cfg)  # skips a finished run
            loss, record = load_caps(cfg)
            policy, exploration = caps_policy(cfg, loss, cost_limit=limit), cfg.base.exploration
            env = make_eval_env(cfg, episodes=cfg.evaluation.episodes)
            spec = {"base": base_spec(cfg), "cost_limit": limit}
        with torch.no_grad():
            results = evaluate_policy(env, policy, cfg.evaluation.episodes,
                                      seed=cfg.evaluation.seed, progress=False,
                                      exploration_type=EXPLORATION[exploration])
        env.close()
        summary = results.summary(task=cfg.task, delta=key.delta)
        spec.update(evaluation=evaluation_spec(cfg), checkpoint_step=record["step"])
        return table_row(key, summary, spec)


# ------------------------------------------------------------------------------------ figures
def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and population std (0 for one value).

    Examples:
        >>> mean_std([1.0, 3.0])
        (2.0, 1.0)
    """
    if not len(values):
        raise ValueError("mean_std needs at least one value, got none")
    mean = math.fsum(values) / len(values)
    return mean, math.sqrt(math.fsum((v - mean) ** 2 for v in values) / len(values))


def write_points_csv(rows: Sequence[Mapping[str, Any]], columns: Sequence[str],
                     path: str | os.PathLike) -> Path:
    """The figure's points as a CSV with ``columns`` in order (atomic; missing keys empty).

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "p.csv"
        >>> _ = write_points_csv([{"a": 1, "b": 0.5}, {"a": 2}], ["a", "b"], path)
        >>> read_points_csv(path)
        [{'a': '1', 'b': '0.5'}, {'a': '2', 'b': ''}]
    """
    if not len(columns):
        raise ValueError("columns is empty")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if row.get(c) is None else row[c] for c in columns])
    path = Path(path)
    _atomic_write(path, buffer.getvalue())
    return path


def read_points_csv(path: str | os.PathLike) -> list[dict[str, str]]:
    """The rows of a :func:`write_points_csv` file (values as strings)."""
    with Path(path).open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def cached_json(path: Path, compute, weights: Mapping[str, str] | None = None) -> dict:  # noqa: ANN001
    """``compute()``'s dict, stored at ``path`` once (atomic) and read back afterwards.

    ``weights`` (fingerprints of the weights the value is computed with, e.g.
    ``{"estimator_fingerprint": ...}``) are stored in the value; a stored value that records
    other weights (a stage retrained under the same config) is computed again, with a message.
    """
    weights = dict(weights or {})
    if path.exists():
        value = json.loads(path.read_text())
        if not (stale := stale_fingerprints(value, weights)):
            return value
        print(f"{path} was computed with other weights ({', '.join(stale)}); computing it again",
              flush=True)
    value = {**compute(), **weights}
    _atomic_write(path, json.dumps(value, indent=1, default=float))
    return value
