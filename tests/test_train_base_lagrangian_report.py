"""train_base reports, at each checkpoint of BCQL/BEARL, on how many steps the cost critic's
estimate exceeded the PID threshold and what the multiplier was, so a run whose constraint never
engaged is visible (docs/decisions.md, Base policies)."""
from __future__ import annotations

import re

import pytest

from test_paper_table import tiny  # puts recipes/ on sys.path

REPORT = re.compile(
    r"step (\d+): reward \S+ cost \S+; cost estimate above the threshold on (\d+)/(\d+) "
    r"steps \(now (\S+) vs (\S+)\), lambda mean (\S+) max (\S+)"
)
SMALL = ["base.hidden_sizes=[16]", "base.vae_hidden_size=16", "profile.base_steps=40",
         "profile.base_eval_every=20"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> str:
    """One generated tiny dataset for every run of this file."""
    return str(tmp_path_factory.mktemp("data"))


def reports(tmp_path, capsys, data_dir: str, extra: list[str]) -> list[tuple[str, ...]]:
    """The checkpoint lines' report fields, after checking every checkpoint printed a line."""
    import train_base

    cfg = tiny(tmp_path, "pipeline", [*SMALL, *extra])
    cfg.dataset.dir = data_dir
    train_base.train_base(cfg)
    out = capsys.readouterr().out
    assert re.findall(r"^step (\d+): reward", out, re.M) == ["20", "40"]
    return [m.groups() for m in REPORT.finditer(out)]


@pytest.mark.parametrize("base", ["bcql", "bearl"])
def test_report_counts_the_steps_above_the_threshold(tmp_path, capsys, monkeypatch, data_dir,
                                                     base):
    import train_base

    monkeypatch.setenv("TQDM_DISABLE", "1")
    # A limit no tiny run's estimate approaches (threshold 1e5 per step): never above it.
    high = reports(tmp_path / "high", capsys, data_dir, [f"base={base}", "base.cost_limit=1.0e6"])
    # A threshold below every estimate (a limit cannot be negative, so it is set on the built
    # loss): always above it, and the proportional term makes the multiplier positive.
    make = train_base.make_base_loss

    def below_every_estimate(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        loss = make(*args, **kwargs)
        loss.pid_lagrangian.threshold = -1.0e5
        return loss

    monkeypatch.setattr(train_base, "make_base_loss", below_every_estimate)
    low = reports(tmp_path / "low", capsys, data_dir, [f"base={base}"])
    assert [r[0] for r in low] == [r[0] for r in high] == ["20", "40"]
    assert all(r[2] == "20" for r in low + high)  # steps since the last checkpoint
    assert all(float(r[4]) == -1e5 for r in low) and all(float(r[4]) > 1e4 for r in high)
    assert all(r[1] == "20" for r in low) and min(float(r[5]) for r in low) > 1e3
    assert all(r[1] == "0" for r in high)


def test_unconstrained_bases_print_no_report(tmp_path, capsys, monkeypatch, data_dir):
    monkeypatch.setenv("TQDM_DISABLE", "1")
    assert reports(tmp_path, capsys, data_dir, ["base=bcq"]) == []


def test_bfloat16_training_judges_checkpoints_with_float32_products(tmp_path, capsys,
                                                                     monkeypatch, data_dir):
    # base.matmul_dtype=bfloat16 trains with bfloat16 products; every checkpoint's evaluation
    # runs the current weights with float32 products, as load_base deploys them
    import torch

    import train_base

    monkeypatch.setenv("TQDM_DISABLE", "1")
    evaluated, trained = [], []
    make, evaluate = train_base.make_base_loss, train_base.evaluate_policy

    def recording_make(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        loss = make(*args, **kwargs)
        (evaluated if kwargs.get("deploy") else trained).append(loss)
        return loss

    def recording_evaluate(env, actor, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        (deployed,) = evaluated
        assert actor is deployed.actor
        for a, b in zip(deployed.state_dict().values(), trained[0].state_dict().values()):
            assert torch.equal(a, b)  # the weights trained so far
        return evaluate(env, actor, *args, **kwargs)

    monkeypatch.setattr(train_base, "make_base_loss", recording_make)
    monkeypatch.setattr(train_base, "evaluate_policy", recording_evaluate)
    cfg = tiny(tmp_path, "pipeline", [*SMALL, "base=bear", "base.matmul_dtype=bfloat16"])
    cfg.dataset.dir = data_dir
    train_base.train_base(cfg)
    assert len(trained) == 1 and len(evaluated) == 1

    def dtypes(loss) -> set:  # noqa: ANN001
        return {m.matmul_dtype for m in loss.actor.modules() if hasattr(m, "matmul_dtype")}

    assert dtypes(trained[0]) == {torch.bfloat16} and dtypes(evaluated[0]) == {None}
