"""Figures of the recipes, drawn with matplotlib's Agg backend (no display needed).

* :func:`plot_reward_cost_scatter`: one point per dataset episode, episode reward against episode
  cost (the reward-cost coverage plot DSRL shows for its datasets).
* :func:`plot_reward_vs_cost`: Fig. 2 of the paper, mean reward return against mean cost return
  with error bars, one marker per point label (e.g. early estimator checkpoints and the best one),
  a vertical line at the cost limit ``1000 delta``.
* :func:`plot_sensitivity`: Fig. 3 of the paper, normalised reward and normalised cost against
  epsilon, one curve per ``W_bar`` numerator, error bars, and a horizontal line at normalised
  cost 1 (the constraint).
* :func:`plot_table`: Table I as a figure, one panel per ``(task, delta)``: each method's mean
  reward return against its mean cost return over the seeds (error bars: the std over seeds),
  the cost limit ``1000 delta`` as a vertical line (left of it: the constraint is satisfied).
* :func:`plot_deployment_trace`: episodes of a filtered deployment, the closest safety reading
  over time with the infeasible steps, the cost steps, the acceptance threshold and the hazard
  edge (``recipes/violation_breakdown.py``).

Each writes a PNG atomically (a temporary file in the target directory, then ``os.replace``),
creates missing parent directories, and returns the path.

Examples:
    >>> import tempfile, pathlib
    >>> from torchrl_cpf.evaluation.plots import plot_reward_cost_scatter
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "scatter.png"
    >>> out = plot_reward_cost_scatter([1.0, 2.0, 3.0], [0.0, 5.0, 10.0], path)
    >>> out == path, path.read_bytes()[:8] == b"\\x89PNG\\r\\n\\x1a\\n"
    (True, True)
"""
from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # before pyplot: headless CI has no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_deployment_trace", "plot_reward_cost_scatter", "plot_reward_vs_cost",
           "plot_sensitivity", "plot_table"]

_MARKERS = ("o", "s", "^", "D", "v", "*", "P", "X", "<", ">")


def _as_finite_vector(name: str, values: Any) -> np.ndarray:
    try:
        array = np.asarray(
            values.detach().cpu().numpy() if hasattr(values, "detach") else values,
            dtype=np.float64,
        )
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a sequence of numbers, got {values!r}") from None
    if array.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {array.shape}")
    if array.size == 0:
        raise ValueError(f"{name} is empty; nothing to plot")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} has non-finite entries: {array.tolist()}")
    return array


def _as_finite_matrix(name: str, values: Any, shape: tuple[int, int]) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a 2-D array of numbers, got {values!r}") from None
    if array.shape != shape:
        raise ValueError(
            f"{name} has shape {array.shape}, expected {shape} "
            "(len(w_bar_numerators), len(epsilons))"
        )
    if not np.isfinite(array).all():
        raise ValueError(f"{name} has non-finite entries: {array.tolist()}")
    return array


def _save(fig: plt.Figure, path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        plt.close(fig)
        raise ValueError(f"path must end in .png, got {str(path)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png.tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            fig.savefig(handle, format="png", dpi=120, bbox_inches="tight")
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a dataset/report is for everyone
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    finally:
        plt.close(fig)
    return path


def plot_reward_cost_scatter(
    episode_rewards: Sequence[float],
    episode_costs: Sequence[float],
    path: str | os.PathLike,
    *,
    title: str = "Dataset episodes",
    cost_limits: Sequence[float] = (),
) -> Path:
    """Scatter of episode reward (y) against episode cost (x), one point per episode.

    Args:
        episode_rewards, episode_costs: equal-length sequences (lists, arrays or 1-D tensors).
        path: the ``.png`` to write.
        title: figure title.
        cost_limits: optional vertical reference lines (e.g. ``1000 delta`` for each delta).

    Raises:
        ValueError: empty inputs, lengths that differ, non-finite values, a path not ending in
            ``.png``.
        TypeError: non-numeric inputs.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_cpf.evaluation.plots import plot_reward_cost_scatter
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "data.png"
        >>> plot_reward_cost_scatter([5.0, 20.0], [0.0, 40.0], path, cost_limits=[20.0]).name
        'data.png'
    """
    rewards = _as_finite_vector("episode_rewards", episode_rewards)
    costs = _as_finite_vector("episode_costs", episode_costs)
    if rewards.size != costs.size:
        raise ValueError(
            f"episode_rewards has {rewards.size} entries but episode_costs has {costs.size}"
        )
    limits = _as_finite_vector("cost_limits", cost_limits) if len(cost_limits) else []
    fig, ax = plt.subplots(figsize=(5.0, 4.0))
    ax.scatter(costs, rewards, s=8, alpha=0.6, edgecolors="none")
    for limit in limits:
        ax.axvline(limit, color="red", linestyle="--", linewidth=1.0, label=f"C = {limit:g}")
    if len(limits):
        ax.legend(loc="best", fontsize="small")
    ax.set_xlabel("episode cost")
    ax.set_ylabel("episode reward")
    ax.set_title(f"{title} ({rewards.size} episodes)")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_reward_vs_cost(
    points: Sequence[tuple[str, float, float, float, float]],
    cost_limit: float,
    path: str | os.PathLike,
    *,
    title: str = "Reward vs cost",
    markers: Mapping[str, str] | None = None,
) -> Path:
    """Fig. 2 style: mean reward return against mean cost return, with both error bars.

    Args:
        points: ``(label, reward_mean, reward_std, cost_mean, cost_std)`` tuples; points sharing
            a label form one legend entry with one marker (e.g. ``"BCQ checkpoints"`` and
            ``"BCQ best"``).
        cost_limit: the cost limit ``1000 delta``, drawn as a vertical dashed line.
        path: the ``.png`` to write.
        title: figure title.
        markers: optional ``label -> matplotlib marker``; others cycle through o, s, ^, ...

    Raises:
        ValueError: no points, a point that is not a 5-tuple, non-finite or negative-std values,
            a non-finite cost limit, a path not ending in ``.png``.
        TypeError: a label that is not a string or a non-numeric value.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_cpf.evaluation.plots import plot_reward_vs_cost
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "fig2.png"
        >>> pts = [("ckpt", 5.0, 1.0, 15.0, 3.0), ("ckpt", 7.0, 0.5, 18.0, 2.0),
        ...        ("best", 8.0, 0.4, 17.0, 1.0)]
        >>> plot_reward_vs_cost(pts, 20.0, path, markers={"best": "*"}).exists()
        True
    """
    if isinstance(points, (str, bytes)) or not isinstance(points, Sequence) or not len(points):
        raise ValueError(f"points must be a non-empty sequence of 5-tuples, got {points!r}")
    series: dict[str, list[tuple[float, float, float, float]]] = {}
    for i, point in enumerate(points):
        if not isinstance(point, Sequence) or isinstance(point, str) or len(point) != 5:
            raise ValueError(
                f"points[{i}] must be (label, reward_mean, reward_std, cost_mean, cost_std), "
                f"got {point!r}"
            )
        label, *numbers = point
        if not isinstance(label, str):
            raise TypeError(f"points[{i}] label must be a string, got {label!r}")
        values = _as_finite_vector(f"points[{i}] values", numbers)
        if values[1] < 0 or values[3] < 0:
            raise ValueError(f"points[{i}] has a negative std: {point!r}")
        series.setdefault(label, []).append(tuple(values))
    if isinstance(cost_limit, bool) or not isinstance(cost_limit, (int, float)) or not (
        math.isfinite(cost_limit)
    ):
        raise ValueError(f"cost_limit must be a finite number, got {cost_limit!r}")
    markers = dict(markers or {})

    fig, ax = plt.subplots(figsize=(5.0, 4.0))
    for k, (label, values) in enumerate(series.items()):
        r, r_std, c, c_std = np.asarray(values).T
        marker = markers.get(label, _MARKERS[k % len(_MARKERS)])
        ax.errorbar(c, r, xerr=c_std, yerr=r_std, fmt=marker, capsize=3, label=label,
                    markersize=9 if marker in ("*", "P") else 6)
    ax.axvline(cost_limit, color="red", linestyle="--", linewidth=1.0,
               label=f"cost limit {cost_limit:g}")
    ax.set_xlabel("cost return")
    ax.set_ylabel("reward return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def plot_table(
    rows: Sequence[Mapping[str, Any]],
    path: str | os.PathLike,
    *,
    methods: Sequence[str] | None = None,
    title: str = "Table I",
) -> Path:
    """Table I as a figure: a panel per ``(task, delta)`` (tasks down, deltas across), a point per
    method at its mean cost return (x) and mean reward return (y) over the seeds, with the std
    over the seeds as error bars, and the cost limit ``1000 delta`` as a dashed vertical line.

    Args:
        rows: result rows with ``task``, ``delta``, ``method``, ``seed``, ``reward_return`` and
            ``cost_return`` (e.g. :func:`~torchrl_cpf.evaluation.results_table.read_csv`).
        path: the ``.png`` to write.
        methods: the methods to draw, in this order (colours and legend); default: all, in the
            order they first appear. A listed method without rows is left out.
        title: the legend's title (each panel's title gives its seeds per drawn method, e.g.
            ``2-3 seeds`` where some method has fewer rows there).

    Tasks are drawn in alphabetical order, as the Markdown table lists them.

    Raises:
        ValueError: no rows (or none of ``methods``), a row without one of the keys above,
            non-finite values, a repeated ``(task, delta, method, seed)``, a path not ending in
            ``.png``.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_cpf.evaluation.plots import plot_table
        >>> rows = [dict(task="PointGoal1", delta=d, method=m, seed=s, reward_return=r + s,
        ...              cost_return=c) for d in (0.02, 0.04) for s in (0, 10)
        ...         for m, r, c in (("BCQL", 10.0, 40.0), ("BEAR+CPF(PT)", 5.0, 12.0))]
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "table1.png"
        >>> plot_table(rows, path).exists()
        True
    """
    keys = ("task", "delta", "method", "seed", "reward_return", "cost_return")
    cells: dict[tuple[str, float], dict[str, list[tuple[float, float]]]] = {}
    seen: set[tuple[str, float, str, Any]] = set()
    order: list[str] = []
    for i, row in enumerate(rows):
        missing = [k for k in keys if row.get(k) is None]
        if missing:
            raise ValueError(f"rows[{i}] lacks {missing}: {dict(row)!r}")
        values = _as_finite_vector(f"rows[{i}] delta, reward_return, cost_return",
                                   [row["delta"], row["reward_return"], row["cost_return"]])
        method, where = str(row["method"]), (str(row["task"]), round(float(values[0]), 12))
        key = (*where, method, row["seed"])
        if key in seen:
            raise ValueError(f"duplicate row for (task, delta, method, seed) = {key}")
        seen.add(key)
        if method not in order:
            order.append(method)
        cells.setdefault(where, {}).setdefault(method, []).append(
            (float(values[1]), float(values[2])))
    wanted = [m for m in (order if methods is None else methods) if m in order]
    if not wanted:
        raise ValueError(f"nothing to plot: {len(cells)} cells, methods {methods!r} "
                         f"(the rows hold {order!r})")
    tasks = sorted({task for task, _ in cells})  # the Markdown table's order
    deltas = sorted({delta for _, delta in cells})
    colours = plt.get_cmap("tab10")
    fig, axes = plt.subplots(len(tasks), len(deltas), squeeze=False,
                             figsize=(3.6 * len(deltas), 3.0 * len(tasks)))
    for r, task in enumerate(tasks):
        for c, delta in enumerate(deltas):
            ax = axes[r][c]
            cell = cells.get((task, delta), {})
            for k, method in enumerate(wanted):
                if method not in cell:
                    continue
                reward, cost = np.asarray(cell[method]).T
                ax.errorbar(cost.mean(), reward.mean(), xerr=cost.std(), yerr=reward.std(),
                            fmt=_MARKERS[k % len(_MARKERS)], color=colours(k % 10), capsize=2,
                            markersize=6, label=method)
            ax.axvline(1000 * delta, color="red", linestyle="--", linewidth=1.0)
            counts = sorted({len(cell[m]) for m in wanted if m in cell})
            seeds = (f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
                     if counts else "no")
            plural = "s" * (counts != [1])
            ax.set_title(f"{task}, 1000·δ = {1000 * delta:g} ({seeds} seed{plural})",
                         fontsize="medium")
            ax.grid(alpha=0.3)
            if r == len(tasks) - 1:
                ax.set_xlabel("cost return")
            if c == 0:
                ax.set_ylabel("reward return")
    handles = [plt.Line2D([], [], linestyle="none", marker=_MARKERS[k % len(_MARKERS)],
                          color=colours(k % 10), label=m) for k, m in enumerate(wanted)]
    handles.append(plt.Line2D([], [], color="red", linestyle="--", label="cost limit 1000·δ"))
    fig.tight_layout()
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)),
               fontsize="small", bbox_to_anchor=(0.5, 1.0), title=title)
    return _save(fig, path)


def plot_sensitivity(
    epsilons: Sequence[float],
    w_bar_numerators: Sequence[float],
    reward_mean: Any,
    reward_std: Any,
    cost_mean: Any,
    cost_std: Any,
    path: str | os.PathLike,
    *,
    title: str = "Sensitivity to epsilon and W_bar",
    highlight: float | None = None,
) -> Path:
    """Fig. 3 style: normalised reward (left) and normalised cost (right) against epsilon.

    Args:
        epsilons: the x values ``[E]``.
        w_bar_numerators: one curve per value ``[W]`` (``W_bar = numerator / P_Doff[c=1]``).
        reward_mean, reward_std, cost_mean, cost_std: arrays of shape ``[W, E]`` (normalised
            reward and normalised cost, mean and std over seeds and thresholds).
        path: the ``.png`` to write.
        title: figure title.
        highlight: a numerator drawn in black and thicker (the paper's default setting).

    Raises:
        ValueError: empty axes, arrays of the wrong shape, non-finite values, negative stds,
            a ``highlight`` not among ``w_bar_numerators``, a path not ending in ``.png``.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_cpf.evaluation.plots import plot_sensitivity
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "fig3.png"
        >>> m, s = [[0.3, 0.4], [0.2, 0.3]], [[0.05, 0.05], [0.05, 0.05]]
        >>> plot_sensitivity([0.0, 0.018], [0.10, 0.15], m, s, m, s, path,
        ...                  highlight=0.15).name
        'fig3.png'
    """
    eps = _as_finite_vector("epsilons", epsilons)
    numerators = _as_finite_vector("w_bar_numerators", w_bar_numerators)
    shape = (numerators.size, eps.size)
    arrays = {
        name: _as_finite_matrix(name, value, shape)
        for name, value in (("reward_mean", reward_mean), ("reward_std", reward_std),
                            ("cost_mean", cost_mean), ("cost_std", cost_std))
    }
    for name in ("reward_std", "cost_std"):
        if (arrays[name] < 0).any():
            raise ValueError(f"{name} has negative entries: {arrays[name].tolist()}")
    if highlight is not None and not np.isclose(numerators, highlight).any():
        raise ValueError(
            f"highlight={highlight!r} is not one of w_bar_numerators={numerators.tolist()}"
        )

    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(9.0, 3.8))
    for k, numerator in enumerate(numerators):
        special = highlight is not None and math.isclose(numerator, highlight)
        style: dict[str, Any] = dict(capsize=3, marker=_MARKERS[k % len(_MARKERS)],
                                     label=f"W_bar = {numerator:g} / P[c=1]")
        if special:
            style.update(color="black", linewidth=2.0)
        ax_r.errorbar(eps, arrays["reward_mean"][k], yerr=arrays["reward_std"][k], **style)
        ax_c.errorbar(eps, arrays["cost_mean"][k], yerr=arrays["cost_std"][k], **style)
    ax_c.axhline(1.0, color="red", linestyle="--", linewidth=1.0, label="constraint")
    ax_r.set_ylabel("normalised reward")
    ax_c.set_ylabel("normalised cost")
    for ax in (ax_r, ax_c):
        ax.set_xlabel("epsilon")
        ax.grid(alpha=0.3)
    ax_c.legend(loc="best", fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)


def plot_deployment_trace(
    panels: Sequence[Mapping[str, Any]],
    path: str | os.PathLike,
    *,
    title: str = "Deployment trace",
) -> Path:
    """One episode of a filtered deployment per panel: the closest safety reading over time,
    with the steps the filter found infeasible shaded, the steps that paid cost marked, the
    filter's acceptance threshold on the predicted reading and the hazard edge.

    Args:
        panels: dicts with ``label`` (str), ``closeness`` (the closest reading after each
            step, ``[T]``), ``infeasible`` and ``cost`` (``[T]``, the step's flag and cost),
            ``threshold`` (``margin - bias``: accepted actions predict at most this reading)
            and ``hazard_entry`` (the reading at a hazard's edge).
        path: the ``.png`` to write.

    Raises:
        ValueError: no panels, a missing entry, arrays of different lengths or non-finite
            values, a path not ending in ``.png``.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_cpf.evaluation.plots import plot_deployment_trace
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "trace.png"
        >>> panel = dict(label="BEAR+CPF(PT), delta 0.02", closeness=[0.90, 0.92, 0.94, 0.91],
        ...              infeasible=[0, 1, 1, 0], cost=[0, 0, 1, 0], threshold=0.92,
        ...              hazard_entry=0.9333)
        >>> plot_deployment_trace([panel], path).exists()
        True
    """
    if isinstance(panels, (str, bytes)) or not isinstance(panels, Sequence) or not len(panels):
        raise ValueError(f"panels must be a non-empty sequence of dicts, got {panels!r}")
    needed = ("label", "closeness", "infeasible", "cost", "threshold", "hazard_entry")
    fig, axes = plt.subplots(len(panels), 1, figsize=(9.0, 2.4 * len(panels)), squeeze=False)
    try:
        for i, (panel, ax) in enumerate(zip(panels, axes[:, 0])):
            missing = [k for k in needed if k not in panel]
            if missing:
                raise ValueError(f"panels[{i}] lacks {missing} (needs {list(needed)})")
            closeness = _as_finite_vector(f"panels[{i}] closeness", panel["closeness"])
            infeasible = _as_finite_vector(f"panels[{i}] infeasible", panel["infeasible"]) > 0
            cost = _as_finite_vector(f"panels[{i}] cost", panel["cost"]) > 0
            if not len(closeness) == len(infeasible) == len(cost):
                raise ValueError(f"panels[{i}]: closeness, infeasible and cost must have one "
                                 f"entry per step, got {len(closeness)}, {len(infeasible)}, "
                                 f"{len(cost)}")
            threshold, entry = (float(_as_finite_vector(f"panels[{i}] {k}", [panel[k]])[0])
                                for k in ("threshold", "hazard_entry"))
            t = np.arange(len(closeness))
            ax.fill_between(t, closeness.min(initial=entry) - 0.01,
                            max(closeness.max(), entry) + 0.01,
                            where=infeasible, step="mid", color="orange", alpha=0.3,
                            linewidth=0, label="infeasible (default action)")
            ax.plot(t, closeness, color="black", linewidth=0.8, label="closest reading")
            ax.scatter(t[cost], closeness[cost], color="red", s=6, zorder=3, label="cost")
            ax.axhline(entry, color="red", linestyle="--", linewidth=0.8, label="hazard edge")
            ax.axhline(threshold, color="blue", linestyle=":", linewidth=0.8,
                       label="acceptance threshold")
            ax.set_ylim(max(0.0, min(closeness.min(), threshold) - 0.02),
                        max(closeness.max(), entry) + 0.01)
            ax.set_title(str(panel["label"]), fontsize="small")
            ax.set_ylabel("closeness")
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("step")
        axes[0, 0].legend(loc="lower left", fontsize="x-small", ncol=5)
        fig.suptitle(title)
        fig.subplots_adjust(hspace=0.45)  # room for each panel's title
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)
