"""Tests of :mod:`torchrl_cpf.evaluation.plots`: valid PNGs, atomic writes, clear errors."""
from __future__ import annotations

import os
import struct

import matplotlib
import pytest
import torch

import numpy as np

from torchrl_cpf.evaluation import plots
from torchrl_cpf.evaluation.plots import (
    plot_reward_cost_scatter,
    plot_reward_vs_cost,
    plot_sensitivity,
    plot_table,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_png(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR" and data[-8:-4] == b"IEND"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 100 and height > 100
    assert sorted(os.listdir(path.parent)) == [path.name]  # no temporary file left
    return width, height


def test_backend_is_agg():
    assert matplotlib.get_backend().lower() == "agg"


def test_scatter_writes_png(tmp_path):
    path = tmp_path / "new" / "dataset.png"
    rewards = torch.linspace(0.0, 30.0, 50)
    out = plot_reward_cost_scatter(rewards, torch.arange(50.0), path, title="PointGoal1",
                                   cost_limits=[20.0, 40.0])
    assert out == path
    assert_png(path)


def test_reward_vs_cost_writes_png(tmp_path):
    pts = [("early", 4.0, 1.0, 12.0, 3.0), ("early", 6.0, 1.0, 25.0, 4.0),
           ("best", 8.0, 0.5, 18.0, 2.0)]
    path = plot_reward_vs_cost(pts, 20.0, tmp_path / "fig2.png", markers={"best": "*"})
    assert_png(path)


def test_sensitivity_writes_png_and_overwrites(tmp_path):
    eps = [0.0, 0.009, 0.018]
    mean = [[0.2, 0.3, 0.4], [0.1, 0.2, 0.3]]
    std = [[0.01] * 3, [0.02] * 3]
    path = tmp_path / "fig3.png"
    path.write_bytes(b"old")
    plot_sensitivity(eps, [0.10, 0.15], mean, std, mean, std, path, highlight=0.15)
    w, h = assert_png(path)
    assert w > h  # two panels side by side


def test_bad_inputs(tmp_path):
    png = tmp_path / "x.png"
    with pytest.raises(ValueError, match="episode_rewards is empty"):
        plot_reward_cost_scatter([], [], png)
    with pytest.raises(ValueError, match="episode_rewards has 2 entries but episode_costs has 3"):
        plot_reward_cost_scatter([1.0, 2.0], [0.0, 1.0, 2.0], png)
    with pytest.raises(ValueError, match="episode_costs has non-finite entries"):
        plot_reward_cost_scatter([1.0], [float("nan")], png)
    with pytest.raises(TypeError, match="episode_rewards must be a sequence of numbers"):
        plot_reward_cost_scatter(["a"], [1.0], png)
    with pytest.raises(ValueError, match="must end in .png, got .*x.jpg"):
        plot_reward_cost_scatter([1.0], [1.0], tmp_path / "x.jpg")
    with pytest.raises(ValueError, match="points must be a non-empty sequence"):
        plot_reward_vs_cost([], 20.0, png)
    with pytest.raises(ValueError, match=r"points\[0\] must be \(label"):
        plot_reward_vs_cost([("a", 1.0, 0.0, 2.0)], 20.0, png)
    with pytest.raises(TypeError, match=r"points\[0\] label must be a string, got 3"):
        plot_reward_vs_cost([(3, 1.0, 0.0, 2.0, 0.0)], 20.0, png)
    with pytest.raises(ValueError, match=r"points\[0\] has a negative std"):
        plot_reward_vs_cost([("a", 1.0, -1.0, 2.0, 0.0)], 20.0, png)
    with pytest.raises(ValueError, match="cost_limit must be a finite number, got inf"):
        plot_reward_vs_cost([("a", 1.0, 0.0, 2.0, 0.0)], float("inf"), png)
    good = [[0.1, 0.2]]
    with pytest.raises(ValueError, match="epsilons is empty"):
        plot_sensitivity([], [0.1], good, good, good, good, png)
    with pytest.raises(ValueError, match=r"cost_std has shape \(1, 1\), expected \(1, 2\)"):
        plot_sensitivity([0.0, 0.018], [0.1], good, good, good, [[0.1]], png)
    with pytest.raises(ValueError, match="reward_std has negative entries"):
        plot_sensitivity([0.0, 0.018], [0.1], good, [[-0.1, 0.1]], good, good, png)
    with pytest.raises(ValueError, match="highlight=0.2 is not one of"):
        plot_sensitivity([0.0, 0.018], [0.1], good, good, good, good, png, highlight=0.2)
    assert not png.exists()


def table_rows():
    rows = []
    for task, shift in (("PointGoal1", 0.0), ("CarGoal2", 100.0)):
        for delta in (0.02, 0.08):
            for seed in (0, 10, 20):
                for method, reward, cost in (("BCQL", 10.0, 50.0), ("BEAR+CPF(PT)", 4.0, 9.0)):
                    rows.append(dict(task=task, delta=delta, method=method, seed=seed,
                                     reward_return=reward + seed + shift + delta,
                                     cost_return=cost * (1 + seed / 10) + delta))
    return rows


def test_table_figure_draws_the_seed_means_per_task_and_delta(tmp_path, monkeypatch):
    figures = []
    save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: (figures.append(fig), save(fig, path))[1])
    rows = table_rows()
    path = plot_table(rows, tmp_path / "t.png", methods=["BEAR+CPF(PT)", "BCQL", "CDT"])
    assert_png(path)
    axes = figures[0].axes
    assert [ax.get_title() for ax in axes] == [  # tasks in the Markdown table's order
        "CarGoal2, 1000·δ = 20 (3 seeds)", "CarGoal2, 1000·δ = 80 (3 seeds)",
        "PointGoal1, 1000·δ = 20 (3 seeds)", "PointGoal1, 1000·δ = 80 (3 seeds)"]
    for ax, (task, delta) in zip(axes, [("CarGoal2", 0.02), ("CarGoal2", 0.08),
                                         ("PointGoal1", 0.02), ("PointGoal1", 0.08)]):
        drawn = {c.get_label(): c.lines[0].get_xydata()[0] for c in ax.containers}
        assert list(drawn) == ["BEAR+CPF(PT)", "BCQL"]  # the order asked for; CDT has no rows
        for method, (x, y) in drawn.items():
            mine = [r for r in rows if (r["task"], r["delta"], r["method"]) == (task, delta, method)]
            assert x == pytest.approx(np.mean([r["cost_return"] for r in mine]))
            assert y == pytest.approx(np.mean([r["reward_return"] for r in mine]))
        limits = [line.get_xdata()[0] for line in ax.lines if line.get_linestyle() == "--"]
        assert limits == [pytest.approx(1000 * delta)]


def test_table_figure_titles_count_the_seeds_of_the_drawn_methods(tmp_path, monkeypatch):
    figures = []
    save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: (figures.append(fig), save(fig, path))[1])
    rows = [r for r in table_rows() if not (r["method"] == "BCQL" and r["seed"] == 20
                                            and r["task"] == "CarGoal2" and r["delta"] == 0.02)]
    rows += [dict(task="CarGoal2", delta=0.08, method="CDT", seed=s, reward_return=1.0,
                  cost_return=1.0) for s in (0, 10, 20, 30)]
    plot_table(rows, tmp_path / "t.png", methods=["BCQL", "BEAR+CPF(PT)"])
    titles = [ax.get_title() for ax in figures[0].axes]
    assert titles[:2] == ["CarGoal2, 1000·δ = 20 (2-3 seeds)",  # BCQL has 2 seeds there
                          "CarGoal2, 1000·δ = 80 (3 seeds)"]  # CDT (4 seeds) is not drawn
    drawn = {c.get_label(): c for c in figures[0].axes[0].containers}
    mine = [r["cost_return"] for r in rows
            if (r["task"], r["delta"], r["method"]) == ("CarGoal2", 0.02, "BCQL")]
    assert len(mine) == 2
    assert drawn["BCQL"].lines[0].get_xydata()[0][0] == pytest.approx(np.mean(mine))


def test_table_figure_bad_inputs(tmp_path):
    png = tmp_path / "t.png"
    rows = table_rows()
    with pytest.raises(ValueError, match="nothing to plot"):
        plot_table([], png)
    with pytest.raises(ValueError, match="nothing to plot.*the rows hold"):
        plot_table(rows, png, methods=["CDT"])
    with pytest.raises(ValueError, match=r"rows\[0\] lacks \['cost_return'\]"):
        plot_table([{k: v for k, v in rows[0].items() if k != "cost_return"}], png)
    with pytest.raises(ValueError, match="non-finite"):
        plot_table([{**rows[0], "reward_return": float("nan")}], png)
    with pytest.raises(ValueError, match=r"duplicate row for \(task, delta, method, seed\) = "
                                         r"\('PointGoal1', 0.02, 'BCQL', 0\)"):
        plot_table([rows[0], dict(rows[0], reward_return=1.0)], png)
    import matplotlib.pyplot as plt
    plt.close("all")
    with pytest.raises(ValueError, match="must end in .png"):
        plot_table(rows, tmp_path / "t.svg")
    assert plt.get_fignums() == []  # the figure is closed, not leaked
