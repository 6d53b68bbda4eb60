"""README's quickstart snippet runs as written and does what its comments say.

The snippet leaves three objects to the reader (a trained BEAR actor, estimator and dataset);
here they are small random networks and a generated two-episode PointGoal1 dataset, so the
test checks the wiring and the calibration, not trained behaviour."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5, write_dsrl_hdf5
from torchrl_cpf.data.generate_dataset import generate_dataset
from torchrl_cpf.envs import make_env
from torchrl_cpf.envs.task_defaults import task_defaults
from torchrl_cpf.modules import BEARActor, GaussianPolicyNet, SafetyMarginEstimator
from torchrl_cpf.modules.cpf_filter import INFEASIBLE_KEY

pytestmark = pytest.mark.usefixtures("one_thread")

README = Path(__file__).resolve().parents[1] / "README.md"


def quickstart_code() -> str:
    match = re.search(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    assert match is not None, "README has no ```python block"
    return match.group(1)


def test_readme_quickstart_runs_and_recalibrates(tmp_path):
    torch.manual_seed(0)
    defaults = task_defaults("PointGoal1")
    probe = make_env("PointGoal1")
    layout = probe.layout
    probe.close()
    components = list(defaults.safety_components)
    estimator = SafetyMarginEstimator(
        defaults.obs_dim, defaults.action_dim, layout.indices(components), 0.9,
        hidden_sizes=(32, 32), residual=True, heads="max", max_change=0.144,
        component_sizes=[len(layout.indices(name)) for name in components])
    path = tmp_path / "PointGoal1.hdf5"
    write_dsrl_hdf5(path, generate_dataset("PointGoal1", 2, seed=0, max_steps=500, workers=1,
                                           progress=False))
    namespace = {
        "bear_actor": BEARActor(GaussianPolicyNet(defaults.obs_dim, defaults.action_dim, (32, 32))),
        "estimator": estimator,
        "replay_buffer": read_dsrl_hdf5(path, task="PointGoal1", batch_size=64),
    }
    exec(compile(quickstart_code(), str(README), "exec"), namespace)  # noqa: S102
    namespace["env"].close()

    rollout, calibrator = namespace["rollout"], namespace["calibrator"]
    assert rollout.ndim == 1 and 0 < rollout.shape[0] <= 1000
    bias_08 = float(estimator.calibration_bias)
    assert bias_08 >= -0.02  # the floor the snippet passes (here it binds at both deltas)
    # without the floor a smaller delta is strictly more conservative on these data
    assert calibrator.calibrate(delta=0.02).bias > calibrator.calibrate(delta=0.08).bias
    calibrator.calibrate(delta=0.02, min_bias=-0.02)
    assert float(estimator.calibration_bias) >= bias_08
    # every step the filter called feasible applied a candidate that is predicted safe under
    # the delta = 0.02 bias it was deployed with (checked again by the estimator itself)
    feasible = ~rollout[INFEASIBLE_KEY].squeeze(-1)
    assert feasible.any()
    unsafe = estimator.predicted_unsafe_for_candidates(
        rollout["observation"][feasible], rollout["action"][feasible].unsqueeze(-2))
    assert not unsafe.any()
