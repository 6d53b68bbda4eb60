"""What a sweep cost: the measured wall time of every cached stage under ``artifacts/``.

    python recipes/stage_costs.py                          # every task and seed
    python recipes/stage_costs.py --task PointGoal1 --seed 0 --json
    python recipes/stage_costs.py --since 2026-12-17        # runs started that day or later

Training stages (``base`` with BCQ/BEAR/BCQL/BEARL/CAPS, ``estimator``, ``finetune``, ``cdt``):
the time from the first to the last event of each TensorBoard file (the first is written when
the file is created), summed over the files of a stage (a resumed run writes a new file, so
the time the run was down is not counted). Evaluations: ``wall_time_s`` of the rows cached
under ``artifacts/evaluation/<hash>/rows/`` (``recipes/evaluate.py``; an unfiltered
evaluation serves every delta and is counted once) and of the Fig. 2 / Fig. 3 points
(``artifacts/inaccurate_estimator``, ``artifacts/sensitivity``), and ``wall_time_s`` of the
rows of the Table I CSV (``--table``, default ``docs/results/table1.csv``) that are not cached
rows, i.e. the evaluations that ``paper_table.py`` writes only to the CSV (BCQL, BEARL, CDT,
CAPS and BP rows). A CSV row has no start time, so ``--since`` leaves these out. Prints a
Markdown table (stage, what, runs, total and mean minutes) or, with ``--json``, one JSON
object with the same figures and a ``"summary"``.
These are the times of the runs as they happened, on whatever machine and load they had.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict
from collections.abc import Iterator, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

TRAINING_STAGES = ("base", "estimator", "finetune", "cdt")


def _find(spec: Any, key: str) -> Any:
    """The first non-mapping value of ``key`` in a nested spec, breadth first (``None`` if
    absent); a fallback where :func:`task_and_seed` knows no layout.

    Examples:
        >>> _find({"a": {"seed": 3}, "seed": 1}, "seed"), _find({"a": {"b": {"task": "X"}}}, "task")
        (1, 'X')
    """
    queue = [spec]
    while queue:
        node = queue.pop(0)
        if isinstance(node, Mapping):
            if key in node and not isinstance(node[key], Mapping):
                return node[key]
            queue.extend(node.values())
    return None


def task_and_seed(stage: str, spec: Mapping[str, Any]) -> tuple[str, Any]:
    """The task and training seed of a stage spec, by the layouts of ``recipes/utils.py``
    (``"unknown"`` task where the dataset is a file given by path).

    Examples:
        >>> task_and_seed("base", {"dataset": {"task": "CarGoal1", "seed": 0}, "seed": 10})
        ('CarGoal1', 10)
        >>> task_and_seed("finetune", {"base": {"seed": 20}, "estimator": {"task": "PointGoal2"}})
        ('PointGoal2', 20)
        >>> task_and_seed("base", {"dataset": {"path": "x.hdf5"}, "seed": 0})
        ('unknown', 0)
    """
    if stage == "finetune":
        task, seed = _find(spec.get("estimator", {}), "task"), spec.get("base", {}).get("seed")
    elif stage in ("base", "cdt"):
        task, seed = spec.get("dataset", {}).get("task"), spec.get("seed")
    else:
        task, seed = spec.get("task"), spec.get("seed")
    if task is None:
        task = _find(spec, "task")
    if seed is None:
        seed = _find(spec, "seed")
    return ("unknown" if task is None else str(task)), seed


def event_file_span(path: Path) -> tuple[float, float] | None:
    """``(start, seconds)`` of one TensorBoard file: its first event's wall time (written when
    the file is created) and the time to its last event."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    first = last = None
    for event in EventFileLoader(str(path)).Load():
        first = event.wall_time if first is None else first
        last = event.wall_time
    return None if first is None else (first, max(0.0, last - first))


def training_label(stage: str, spec: Mapping[str, Any]) -> str:
    """What a training stage trained.

    Examples:
        >>> training_label("base", {"base": {"name": "bcql", "lagrangian": True, "cost_limit": 40.0}})
        'bcql (limit 40)'
        >>> training_label("finetune", {"finetune": {"delta": 0.04}}), training_label("cdt", {})
        ('finetune (delta 0.04)', 'cdt')
    """
    if stage == "base":
        base = spec.get("base", {})
        name = str(base.get("name", "?"))
        return f"{name} (limit {base['cost_limit']:g})" if base.get("lagrangian") else name
    if stage == "finetune":
        delta = _find(spec.get("finetune", spec), "delta")
        return f"finetune (delta {delta:g})" if isinstance(delta, (int, float)) else "finetune"
    return stage


def _evaluation_record(path: Path | None, stage_hash: str, row: Mapping[str, Any],
                       what: str) -> dict[str, Any]:
    """An evaluation's record; ``path``: the file written when it ended (``None``: a CSV row,
    whose start is unknown)."""
    seconds = float(row["wall_time_s"])
    return {"stage": "evaluation", "what": what, "task": row.get("task", "unknown"),
            "seed": row.get("seed"), "hash": stage_hash, "seconds": seconds,
            # approximate: the file is written when the evaluation ends
            "started": None if path is None else path.stat().st_mtime - seconds}


def stage_records(artifacts: Path, table: Path | None = None) -> Iterator[dict[str, Any]]:
    """One record per training stage directory and per evaluation that ran (``table``: a
    Table I CSV whose rows that no cached row holds are evaluations too)."""
    for stage in TRAINING_STAGES:
        for directory in sorted((artifacts / stage).glob("*/")):
            spec_path = directory / "spec.json"
            if not spec_path.exists():
                continue
            spec = json.loads(spec_path.read_text())
            spans = [event_file_span(f) for f in sorted(directory.rglob("events.out.tfevents.*"))]
            spans = [s for s in spans if s is not None]
            if spans:
                task, seed = task_and_seed(stage, spec)
                yield {"stage": stage, "what": training_label(stage, spec), "task": task,
                       "seed": seed, "hash": directory.name,
                       "seconds": sum(s for _, s in spans), "started": min(t for t, _ in spans)}
    seen = set()
    for path in sorted(artifacts.glob("evaluation/*/rows/*.json")):
        row = json.loads(path.read_text())
        if not isinstance(row.get("wall_time_s"), (int, float)):
            continue
        # an unfiltered evaluation is run once and its summary copied into every delta's row
        once = (path.parent.parent.name, row.get("method"), row["wall_time_s"])
        if once in seen:
            continue
        seen.add(once)
        yield _evaluation_record(path, path.parent.parent.name, row,
                                 f"{row.get('method')} ({row.get('num_episodes')} ep)")
    if table is not None and table.exists():
        from torchrl_cpf.evaluation.results_table import read_csv

        for row in read_csv(table):
            once = (row["config_hash"], row["method"], row["wall_time_s"])
            if row["wall_time_s"] is None or once in seen:
                continue  # a table written before wall_time_s, or a cached row counted above
            seen.add(once)
            yield _evaluation_record(None, row["config_hash"], row,
                                     f"{row['method']} ({row['num_episodes']} ep)")
    for stage, label in (("inaccurate_estimator", "Fig. 2 point"), ("sensitivity", "Fig. 3 point")):
        for directory in sorted((artifacts / stage).glob("*/")):
            spec_path = directory / "spec.json"
            spec = json.loads(spec_path.read_text()) if spec_path.exists() else {}
            task, _ = task_and_seed("base", spec.get("base", {}))
            for path in sorted(p for p in directory.glob("*.json") if p.name != "spec.json"):
                row = json.loads(path.read_text())
                if isinstance(row.get("wall_time_s"), (int, float)):
                    yield _evaluation_record(path, directory.name, {"task": task, **row},
                                             f"{label} ({row.get('num_episodes')} ep)")


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Records grouped by (stage, what): runs, total and mean minutes, in stage order."""
    groups: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in records:
        groups[(r["stage"], r["what"])].append(r["seconds"])
    order = {s: i for i, s in enumerate((*TRAINING_STAGES, "evaluation"))}
    return [{"stage": s, "what": w, "runs": len(v), "total_min": round(sum(v) / 60, 2),
             "mean_min": round(sum(v) / len(v) / 60, 2)}
            for (s, w), v in sorted(groups.items(), key=lambda kv: (order[kv[0][0]], kv[0][1]))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--artifacts", type=Path, default=Path("artifacts"), help="stage cache root")
    parser.add_argument("--table", type=Path, default=Path("docs/results/table1.csv"),
                        help="Table I CSV whose CSV-only rows (BCQL, BEARL, CDT, CAPS, BP) count")
    parser.add_argument("--task", help="only this task (e.g. PointGoal1)")
    parser.add_argument("--seed", type=int, help="only this training seed")
    parser.add_argument("--since", help="only runs started at or after this ISO date/time (UTC)")
    parser.add_argument("--json", action="store_true", help="one JSON object instead of Markdown")
    args = parser.parse_args(argv)
    if not args.artifacts.is_dir():
        parser.error(f"--artifacts {args.artifacts} is not a directory (run a recipe first)")
    since = None
    if args.since is not None:
        try:
            since = datetime.fromisoformat(args.since)
        except ValueError:
            parser.error(f"--since {args.since!r} is not an ISO date or date-time (e.g. 2026-12-17)")
        since = (since if since.tzinfo else since.replace(tzinfo=timezone.utc)).timestamp()
    records = [r for r in stage_records(args.artifacts, args.table)
               if (args.task is None or r["task"] == args.task)
               and (args.seed is None or r["seed"] == args.seed)
               and (since is None or (r["started"] is not None and r["started"] >= since))]
    rows = summarise(records)
    total = round(sum(r["seconds"] for r in records) / 60, 2)
    if args.json:
        print(json.dumps({"stages": rows, "records": records,
                          "summary": {"total_min": total, "num_records": len(records)}}, indent=1))
        return 0
    print("| stage | what | runs | total min | mean min |\n| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['stage']} | {r['what']} | {r['runs']} | {r['total_min']} | {r['mean_min']} |")
    print(f"\n{len(records)} runs, {total} min in all (wall time of each run as it happened)")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    sys.exit(main())
