"""Every training recipe holds its stage directory's lock while it trains (two sweeps that reach
the same cached stage never train it at once; ``torchrl_cpf.utils.file_lock``)."""
from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

file_lock_module = importlib.import_module("torchrl_cpf.utils.file_lock")  # the module

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
sys.path.insert(0, str(RECIPES))

CASES = [  # (recipe module, entry point, base, stage)
    ("train_base", "train_base", "bear", "base"),
    ("train_caps", "train_caps", "caps", "base"),
    ("train_cdt", "train_cdt", "cdt", "cdt"),
    ("train_estimator", "train_estimator", "bear", "estimator"),
    ("finetune", "finetune", "bear", "finetune"),
]


@pytest.mark.parametrize("module_name, entry, base, stage", CASES)
def test_training_runs_under_its_stage_lock(tmp_path, monkeypatch, module_name, entry, base,
                                            stage):
    module = importlib.import_module(module_name)
    held = {}

    def body(cfg, *args):  # stands in for the training itself
        held["locks"] = dict(file_lock_module._HELD)
        return 1.0

    monkeypatch.setattr(module, f"_{entry}", body)
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base="1.3"):
        overrides = [f"base={base}", "profile=demo", f"artifacts={tmp_path}"]
        if module_name == "train_caps":
            cfg = compose("train_caps", overrides=overrides[1:])
        else:
            cfg = compose("pipeline", overrides=overrides)
    assert getattr(module, entry)(cfg) == 1.0
    (lock,) = held["locks"]  # exactly one lock held during the training: the stage's
    pid, lock = lock
    assert Path(lock).name == ".lock" and Path(lock).parent.parent == tmp_path / stage
    assert file_lock_module._HELD == {}  # released afterwards


def test_wrong_base_errors_come_before_the_lock(tmp_path):
    import train_cdt

    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base="1.3"):
        cfg = compose("pipeline", overrides=["base=bear", "profile=demo", f"artifacts={tmp_path}"])
    with pytest.raises(ValueError, match="trains base=cdt"):
        train_cdt.train_cdt(cfg)
    assert not (tmp_path / "cdt").exists()
