"""What a sweep cost: the measured wall time of every cached stage under ``artifacts/``.

    python recipes/stage_costs.py                          # every task and seed
    python recipes/stage_costs.py --task PointGoal1 --seed 0 --json
    python recipes/stage_costs.py --since 2026-12-17        # runs started that day or later

Training stages (``base`` with BCQ/BEAR/BCQL/BEARL/CAPS, ``estimator``, ``finetune``, ``cdt``):
the time between the creation of each TensorBoard event file (its name holds it) and its last
event, summed over the files of a stage (a resumed run writes a new file, so the time the run
was down is not counted). Evaluations: ``wall_time_s`` of every row cached under
``artifacts/evaluation/<hash>/rows/``. Prints a Markdown table (stage, what, runs, total and
mean minutes) or, with ``--json``, one JSON object with the same figures and a ``"summary"``.
These are the times of the runs as they happened, on whatever machine and load they had.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from collections import defaultdict
from collections.abc import Iterator, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

TRAINING_STAGES = ("base", "estimator", "finetune", "cdt")
_EVENT_FILE = re.compile(r"events\.out\.tfevents\.(\d+)\.")


def _find(spec: Any, key: str) -> Any:
    """The first value of ``key`` in a nested spec, breadth first (``None`` if absent)."""
    queue = [spec]
    while queue:
        node = queue.pop(0)
        if isinstance(node, Mapping):
            if key in node and not isinstance(node[key], Mapping):
                return node[key]
            queue.extend(node.values())
    return None


def event_file_span_s(path: Path) -> float | None:
    """Seconds from the file's creation (the Unix time in its name) to its last event."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    match = _EVENT_FILE.search(path.name)
    if match is None:
        return None
    last = None
    for event in EventFileLoader(str(path)).Load():
        last = event.wall_time
    return None if last is None else max(0.0, last - int(match.group(1)))


def training_label(stage: str, spec: Mapping[str, Any]) -> str:
    """``bcql (limit 40)``, ``bear``, ``estimator``, ``finetune (delta 0.04)``, ``cdt``."""
    if stage == "base":
        base = spec.get("base", {})
        name = str(base.get("name", "?"))
        return f"{name} (limit {base['cost_limit']:g})" if base.get("lagrangian") else name
    if stage == "finetune":
        delta = _find(spec.get("finetune", spec), "delta")
        return f"finetune (delta {delta:g})" if isinstance(delta, (int, float)) else "finetune"
    return stage


def stage_records(artifacts: Path) -> Iterator[dict[str, Any]]:
    """One record per training stage directory and per cached evaluation row."""
    for stage in TRAINING_STAGES:
        for directory in sorted((artifacts / stage).glob("*/")):
            spec_path = directory / "spec.json"
            if not spec_path.exists():
                continue
            spec = json.loads(spec_path.read_text())
            files = sorted(directory.rglob("events.out.tfevents.*"))
            spans = [(f, event_file_span_s(f)) for f in files]
            spans = [(f, s) for f, s in spans if s is not None]
            if spans:
                yield {"stage": stage, "what": training_label(stage, spec),
                       "task": _find(spec, "task"), "seed": _find(spec, "seed"),
                       "hash": directory.name, "seconds": sum(s for _, s in spans),
                       "started": min(int(_EVENT_FILE.search(f.name).group(1)) for f, _ in spans)}
    for path in sorted(artifacts.glob("evaluation/*/rows/*.json")):
        row = json.loads(path.read_text())
        if isinstance(row.get("wall_time_s"), (int, float)):
            yield {"stage": "evaluation", "what": f"{row.get('method')} ({row.get('num_episodes')} ep)",
                   "task": row.get("task"), "seed": row.get("seed"),
                   "hash": path.parent.parent.name, "seconds": float(row["wall_time_s"]),
                   "started": path.stat().st_mtime - float(row["wall_time_s"])}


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
    records = [r for r in stage_records(args.artifacts)
               if (args.task is None or r["task"] == args.task)
               and (args.seed is None or r["seed"] == args.seed)
               and (since is None or r["started"] >= since)]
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
