from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.evaluation.episode_recorder import EpisodeRecorder
from torchrl_cpf.evaluation.evaluate_policy import evaluate_policy


def random_walk() -> TensorDictModule:
    return TensorDictModule(lambda obs: torch.rand(*obs.shape[:-1], 2) * 2 - 1,
                            in_keys=["observation"], out_keys=["action"])


@pytest.mark.parametrize("num_envs, episodes, max_steps", [(1, 3, 1000), (3, 7, 1000), (2, 5, 9)])
def test_kept_episodes_match_the_evaluation(num_envs, episodes, max_steps):
    env = ToyNavigationEnv(num_envs=num_envs, horizon=15, seed=0)
    recorder = EpisodeRecorder(["observation", "action", ("next", "observation"),
                                ("next", "cost"), ("next", "reward")])
    results = evaluate_policy(env, random_walk(), episodes, seed=2, max_steps=max_steps,
                              progress=False, step_callback=recorder)
    kept = recorder.kept(results)
    assert [(e, i) for e, i, _ in kept] == list(zip(results.env_index.tolist(),
                                                   results.episode_in_env.tolist()))
    for (_, _, steps), length, cost, reward in zip(kept, results.length, results.cost_return,
                                                   results.reward_return):
        assert steps.batch_size[0] == int(length)  # cut at max_steps too (9 < horizon 15)
        assert float(steps["next", "cost"].sum()) == pytest.approx(float(cost))
        assert float(steps["next", "reward"].sum()) == pytest.approx(float(reward), abs=1e-4)
    # consecutive steps of an episode chain: the next observation is the next step's observation
    for *_, steps in kept:
        assert torch.equal(steps["next", "observation"][:-1], steps["observation"][1:])
    # and an episode starts where the one before ended only after a reset: the first
    # observation of each kept episode is not the previous episode's last next-observation
    # (the toy env resets to a fresh start), so no two episodes were merged
    by_row = {}
    for e, i, steps in recorder.episodes():
        by_row.setdefault(e, []).append(steps)
    for episodes_of_row in by_row.values():
        for before, after in zip(episodes_of_row, episodes_of_row[1:]):
            assert not torch.equal(before["next", "observation"][-1], after["observation"][0])


def test_the_recorder_does_not_change_the_evaluation():
    env = ToyNavigationEnv(num_envs=2, horizon=10)
    plain = evaluate_policy(env, random_walk(), 4, seed=5, progress=False)
    recorded = evaluate_policy(env, random_walk(), 4, seed=5, progress=False,
                               step_callback=EpisodeRecorder(["observation"]))
    assert torch.equal(plain.cost_return, recorded.cost_return)
    assert torch.equal(plain.reward_return, recorded.reward_return)


def test_clear_errors():
    with pytest.raises(ValueError, match="at least one key"):
        EpisodeRecorder([])
    env = ToyNavigationEnv(num_envs=1, horizon=5, seed=0)
    with pytest.raises(KeyError, match=r"the step has no \[.*infeasible.*\]; it has .*observation"):
        evaluate_policy(env, random_walk(), 1, progress=False,
                        step_callback=EpisodeRecorder([("cpf", "infeasible")]))
    with pytest.raises(TypeError, match="step_callback must be callable"):
        evaluate_policy(env, random_walk(), 1, progress=False, step_callback=3)
    other = evaluate_policy(env, random_walk(), 2, progress=False)
    lone = EpisodeRecorder(["observation"])
    evaluate_policy(env, random_walk(), 1, progress=False, step_callback=lone)
    with pytest.raises(ValueError, match=r"episode 1 of env 0 \(5 steps\) was not recorded"):
        lone.kept(other)
    evaluate_policy(env, random_walk(), 1, progress=False, step_callback=lone)  # reused
    with pytest.raises(ValueError, match="only its"):
        lone.kept(evaluate_policy(env, random_walk(), 1, max_steps=3, progress=False))
    assert EpisodeRecorder(["observation"]).episodes() == []
