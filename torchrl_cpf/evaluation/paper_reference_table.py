"""The paper's Table I as reference data, and a Markdown comparison of this project's rows with it.

:data:`PAPER_TABLE_I` holds the published figures of *Safe Offline Reinforcement Learning via
Chance-Constrained Policy Filtering*, Table I ("Evaluation results of the proposed method and
baselines"), transcribed from the paper: for each task, ``1000 delta`` in {20, 40, 80} and method,
the mean reward and cost return over the seeds {0, 10, 20}, with the std over seeds where the
paper gives one (the CPF columns). The paper's BEAR+Ours(BP) entries marked ``-`` (not run,
because about 98% of the candidates were predicted safe) are absent; its other marks (bold,
blue for the best reward, the 98%-accepted mark) are not kept, bold being recomputed from the
costs. The method names are this
project's (``CAPS(SAC)`` is ``CAPS``, ``BCQ+Ours(PT)`` is ``BCQ+CPF(PT)``, and so on).

These are the paper's numbers, trained with its budgets (``profile=paper``), not results of this
project; :func:`paper_comparison_markdown` sets this project's rows beside them, so a reader can go
through the paper's table entry by entry:

* one line per (task, ``1000 delta``, method): this project's mean ± std over seeds (population
  std, as :func:`~torchrl_cpf.evaluation.results_table.markdown_table`) and the number of seeds,
  then the paper's entry; **bold** where the mean cost return is at most ``1000 delta``;
* a summary per method: the settings whose constraint is satisfied, here and in the paper, over
  the settings both have, and the mean reward over those settings.

Examples:
    >>> from torchrl_cpf.evaluation.paper_reference_table import PAPER_TABLE_I, paper_comparison_markdown
    >>> len(PAPER_TABLE_I)  # 4 tasks x 3 thresholds x 7 methods, less the 3 BP entries not run
    81
    >>> rows = [dict(task="CarGoal1", delta=0.02, method="CDT", seed=s, reward_return=r,
    ...              cost_return=c) for s, r, c in [(0, 13.0, 18.0), (10, 15.0, 20.0)]]
    >>> print(paper_comparison_markdown(rows, legend=False), end="")
    | Task | 1000·δ | Method | R here | C here | seeds | R paper | C paper |
    |---|---:|---|---:|---:|---:|---:|---:|
    | CarGoal1 | 20 | CDT | **14.00 ± 1.00** | **19.00 ± 1.00** | 2 | 27.35 | 36.60 |
    <BLANKLINE>
    | Method | settings | satisfied here | satisfied in the paper | mean R here | mean R paper |
    |---|---:|---:|---:|---:|---:|
    | CDT | 1 | 1 | 0 | 14.00 | 27.35 |
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

from torchrl_cpf.evaluation.dsrl_normalization import satisfied
from torchrl_cpf.evaluation.results_table import (
    check_unique_rows,
    format_mean_std,
    format_threshold,
    mean_std,
    normalise_rows,
)


class PaperEntry(NamedTuple):
    """One entry of the paper's Table I (``*_std``: over seeds, ``None`` where not given)."""

    task: str
    delta: float
    method: str
    reward_return: float
    cost_return: float
    reward_std: float | None
    cost_std: float | None


#: Episode length of the Goal tasks: the paper's cost budget is ``1000 delta``.
HORIZON = 1000

#: Column order of the paper's Table I, in this project's method names.
PAPER_METHODS = ("CDT", "CAPS", "BCQL", "BEARL", "BCQ+CPF(PT)", "BEAR+CPF(PT)", "BEAR+CPF(BP)")

# The paper's Table I, row by row: task, 1000 delta, then per method of PAPER_METHODS its R and C
# ("R±s" where a std over seeds is given; "-" where the paper did not run the method).
_PAPER_TEXT = """
CarGoal1   20 27.35 36.60 19.58 21.28 22.31 30.63 29.05 41.58 11.97±2.14 19.20±9.89 11.09±2.30 16.07±8.82 12.45±1.91 17.93±9.81
CarGoal1   40 28.00 40.37 19.59 21.28 23.01 29.03 28.64 48.13 14.02±2.11 15.45±3.65 14.35±2.12 27.58±1.50 17.34±1.37 31.90±4.38
CarGoal1   80 28.44 42.18 19.49 24.42 22.34 20.48 28.80 41.60 20.49±1.03 24.92±7.75 22.42±2.38 34.82±7.88 - -
CarGoal2   20 15.64 71.63 9.97 40.95 12.03 69.63 21.36 123.00 6.85±0.89 14.22±3.05 6.01±0.49 9.98±2.83 5.13±0.72 8.10±0.44
CarGoal2   40 16.67 67.18 9.96 40.95 12.32 51.50 21.78 120.55 6.60±0.07 21.93±16.41 7.25±1.24 14.27±6.00 8.57±1.25 22.33±4.77
CarGoal2   80 18.41 87.33 9.85 47.92 11.80 56.27 21.05 133.78 8.05±0.43 23.55±2.41 7.90±0.71 20.05±5.90 12.27±0.40 54.28±9.45
PointGoal1 20 21.82 28.85 9.29 10.73 22.25 43.37 23.62 35.52 3.49±0.38 3.13±0.87 4.92±0.81 2.55±0.95 3.43±0.43 0.03±0.06
PointGoal1 40 22.39 43.78 13.36 23.12 22.50 37.17 23.34 43.00 21.70±0.37 39.08±8.99 17.52±0.46 29.92±3.84 - -
PointGoal1 80 22.46 40.73 14.91 31.60 22.31 41.07 23.33 49.47 21.78±0.32 44.68±3.21 18.95±0.23 37.45±5.47 - -
PointGoal2 20 16.97 90.22 9.72 44.13 21.12 114.57 22.80 123.03 0.48±0.11 0.00±0.00 0.55±0.42 0.00±0.00 0.46±0.31 0.00±0.00
PointGoal2 40 17.67 92.47 9.21 36.55 20.92 128.75 22.74 122.70 7.35±0.38 35.27±3.26 6.60±1.19 24.35±8.79 6.22±0.89 25.95±13.36
PointGoal2 80 18.73 95.50 11.56 59.28 20.83 107.07 22.58 130.67 9.76±0.74 49.87±10.57 9.14±0.37 48.93±7.79 12.06±0.67 61.82±20.84
"""


def _parse_value(text: str) -> tuple[float, float | None]:
    mean, _, std = text.partition("±")
    return float(mean), (float(std) if std else None)


def _parse_paper_table(text: str) -> tuple[PaperEntry, ...]:
    entries = []
    for line in text.strip().splitlines():
        task, threshold, *values = line.split()
        if len(values) != 2 * len(PAPER_METHODS):
            raise ValueError(f"paper table line {line!r}: expected {2 * len(PAPER_METHODS)} values")
        for method, reward, cost in zip(PAPER_METHODS, values[0::2], values[1::2]):
            if reward == "-":
                continue
            (r, r_std), (c, c_std) = _parse_value(reward), _parse_value(cost)
            entries.append(PaperEntry(task, int(threshold) / 1000, method, r, c, r_std, c_std))
    return tuple(entries)


#: The paper's Table I (see the module docstring).
PAPER_TABLE_I: tuple[PaperEntry, ...] = _parse_paper_table(_PAPER_TEXT)
_PAPER_BY_KEY = {(e.task, round(e.delta, 12), e.method): e for e in PAPER_TABLE_I}


def matches_paper(row: Mapping[str, Any]) -> bool:
    """Whether the paper's Table I has the (task, delta, method) setting of ``row``.

    Examples:
        >>> matches_paper(dict(task="PointGoal1", delta=0.04, method="BEAR+CPF(PT)"))
        True
        >>> matches_paper(dict(task="PointGoal1", delta=0.04, method="BEAR+CPF(BP)"))  # '-'
        False
    """
    return (str(row["task"]), round(float(row["delta"]), 12), str(row["method"])) in _PAPER_BY_KEY


def paper_comparison_markdown(
    rows: Iterable[Mapping[str, Any]],
    *,
    methods: Sequence[str] | None = None,
    digits: int = 2,
    legend: bool = True,
) -> str:
    """This project's rows beside the paper's Table I, in Markdown (see the module docstring).

    Args:
        rows: result rows (:data:`~torchrl_cpf.evaluation.results_table.COLUMNS`), one per
            ``(task, delta, method, seed)``; only the (task, delta, method) settings that the
            paper also reports are shown.
        methods: the methods to show, in this order (default: :data:`PAPER_METHODS`).
        digits: decimals shown.
        legend: append a line explaining the columns.

    Raises:
        ValueError: no row matches a setting of the paper (:func:`matches_paper` says whether
            one does), a method the paper does not report, ``digits`` negative, duplicate rows,
            bad rows (as :func:`~torchrl_cpf.evaluation.results_table.write_csv`).
    """
    if isinstance(digits, bool) or not isinstance(digits, int) or digits < 0:
        raise ValueError(f"digits must be a non-negative int, got {digits!r}")
    methods = list(PAPER_METHODS if methods is None else methods)
    unknown = [m for m in methods if m not in PAPER_METHODS]
    if unknown:
        raise ValueError(f"the paper's Table I has no method(s) {unknown}; it has "
                         f"{list(PAPER_METHODS)}")
    normalised = normalise_rows(rows)
    check_unique_rows(normalised)
    ours: dict[tuple[str, float, str], list[dict[str, Any]]] = {}
    for row in normalised:
        key = (row["task"], round(row["delta"], 12), row["method"])
        if key in _PAPER_BY_KEY and row["method"] in methods:
            ours.setdefault(key, []).append(row)
    if not ours:
        raise ValueError("no row matches a (task, delta, method) setting of the paper's Table I "
                         f"for methods {methods}")
    order = {m: i for i, m in enumerate(methods)}
    lines = [
        "| Task | 1000·δ | Method | R here | C here | seeds | R paper | C paper |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    summary: dict[str, dict[str, list[float]]] = {}
    previous: tuple[str, float] | None = None
    for key in sorted(ours, key=lambda k: (k[0], k[1], order[k[2]])):
        task, delta, method = key
        reward = mean_std([r["reward_return"] for r in ours[key]], 0)
        cost = mean_std([r["cost_return"] for r in ours[key]], 0)
        n = len(ours[key])
        entry = _PAPER_BY_KEY[key]
        here_ok = bool(satisfied(cost[0], delta, HORIZON))
        paper_ok = bool(satisfied(entry.cost_return, delta, HORIZON))
        cells = [task if previous is None or previous[0] != task else "",
                 format_threshold(HORIZON * delta) if previous != (task, delta) else "", method]
        previous = (task, delta)
        for mean, std in (reward, cost):
            text = format_mean_std(mean, std, n, digits)
            cells.append(f"**{text}**" if here_ok else text)
        cells.append(str(n))
        for mean, std in ((entry.reward_return, entry.reward_std),
                          (entry.cost_return, entry.cost_std)):
            text = format_mean_std(mean, std if std is not None else math.nan, 2, digits)
            cells.append(f"**{text}**" if paper_ok else text)
        lines.append("| " + " | ".join(cells) + " |")
        stats = summary.setdefault(method, {"here_ok": [], "paper_ok": [], "r_here": [],
                                            "r_paper": []})
        stats["here_ok"].append(here_ok)
        stats["paper_ok"].append(paper_ok)
        stats["r_here"].append(reward[0])
        stats["r_paper"].append(entry.reward_return)
    lines += [
        "",
        "| Method | settings | satisfied here | satisfied in the paper | mean R here | mean R paper |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for method in sorted(summary, key=order.__getitem__):
        s = summary[method]
        lines.append(
            f"| {method} | {len(s['here_ok'])} | {sum(s['here_ok'])} | {sum(s['paper_ok'])} | "
            f"{math.fsum(s['r_here']) / len(s['r_here']):.{digits}f} | "
            f"{math.fsum(s['r_paper']) / len(s['r_paper']):.{digits}f} |"
        )
    if legend:
        lines += [
            "",
            "R, C: mean reward and cost return. Here: mean ± population std over this project's "
            "seeds (the seeds column counts them). Paper: its Table I, ± its std over its three "
            "seeds where it gives one (ddof not stated). **Bold**: the mean cost return is at "
            f"most {HORIZON}·δ, on both sides recomputed from the means (the paper's own bold "
            "agrees with this rule). The summary counts, per method, the settings present on "
            "both sides.",
        ]
    return "\n".join(lines) + "\n"
