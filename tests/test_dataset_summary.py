from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_cpf.data.dataset_summary import DatasetSummary, dataset_summary
from torchrl_cpf.data.dsrl_hdf5 import read_dsrl_hdf5, write_dsrl_hdf5


def hand_dataset() -> TensorDict:
    """Three complete episodes (lengths 3, 1, 4) and two trailing rows.

    rewards   1 2 3 | 10 | -1 0.5 0.5 2 | 7 7
    raw cost  0 .5 0| 3  |  0 0   0   0 | 1 0
    ends         T    T               T
    episode rewards: 6, 10, 2; unsafe steps: 1, 1, 0; raw costs: 0.5, 3, 0
    """
    reward = torch.tensor([1, 2, 3, 10, -1, 0.5, 0.5, 2, 7, 7])
    cost = torch.tensor([0, 0.5, 0, 3, 0, 0, 0, 0, 1, 0])
    terminated = torch.zeros(10, dtype=torch.bool)
    truncated = torch.zeros(10, dtype=torch.bool)
    terminated[3] = True
    truncated[[2, 7]] = True
    n = 10
    return TensorDict(
        {
            "observation": torch.zeros(n, 2),
            "action": torch.zeros(n, 2),
            ("next", "observation"): torch.zeros(n, 2),
            ("next", "reward"): reward[:, None],
            ("next", "cost"): cost[:, None],
            ("next", "terminated"): terminated[:, None],
            ("next", "truncated"): truncated[:, None],
        },
        batch_size=[n],
    )


def check_hand(summary: DatasetSummary, raw: bool) -> None:
    assert summary.n_transitions == 10
    assert summary.n_episodes == 3
    assert summary.n_trailing_steps == 2
    assert summary.episode_rewards.tolist() == [6.0, 10.0, 2.0]
    assert summary.episode_costs.tolist() == [1.0, 1.0, 0.0]
    assert summary.episode_costs_raw.tolist() == ([0.5, 3.0, 0.0] if raw else [1.0, 1.0, 0.0])
    assert summary.episode_lengths.tolist() == [3, 1, 4]


@pytest.mark.parametrize("chunk_size", [1, 2, 3, 4, 100])
def test_summary_of_a_path_matches_hand_computation(tmp_path, chunk_size):
    path = tmp_path / "hand.hdf5"
    write_dsrl_hdf5(path, hand_dataset())
    check_hand(dataset_summary(path, chunk_size=chunk_size), raw=True)


def test_summary_of_buffer_and_tensordict(tmp_path):
    path = tmp_path / "hand.hdf5"
    write_dsrl_hdf5(path, hand_dataset())
    check_hand(dataset_summary(read_dsrl_hdf5(path), chunk_size=3), raw=True)
    check_hand(dataset_summary(read_dsrl_hdf5(path, keep_raw_cost=False)), raw=False)
    td = hand_dataset()
    td["next", "cost"] = (td["next", "cost"] > 0).float()
    check_hand(dataset_summary(td, chunk_size=4), raw=False)


def test_as_dict():
    d = dataset_summary(hand_dataset()).as_dict()
    assert d["n_episodes"] == 3 and d["n_trailing_steps"] == 2
    assert d["reward_min"] == 2.0 and d["reward_max"] == 10.0
    assert d["reward_mean"] == pytest.approx(6.0)
    assert d["cost_raw_max"] == 3.0 and d["length_mean"] == pytest.approx(8 / 3)
    empty = dataset_summary(hand_dataset()[8:]).as_dict()
    assert empty["n_episodes"] == 0 and empty["reward_mean"] is None


def test_random_dataset_against_a_row_by_row_loop():
    g = torch.Generator().manual_seed(0)
    n = 503
    done = torch.rand(n, generator=g) < 0.05
    reward = torch.randn(n, generator=g).double()
    cost = (torch.rand(n, generator=g) < 0.3).double() * torch.rand(n, generator=g).double()
    td = TensorDict(
        {("next", "reward"): reward[:, None], ("next", "cost"): cost[:, None],
         ("next", "done"): done[:, None]},
        batch_size=[n],
    )
    eps_r, eps_c, eps_len, r, c, length = [], [], [], 0.0, 0.0, 0
    for i in range(n):
        r, c, length = r + float(reward[i]), c + float(cost[i] > 0), length + 1
        if done[i]:
            eps_r.append(r), eps_c.append(c), eps_len.append(length)
            r, c, length = 0.0, 0.0, 0
    for chunk_size in (7, 64, 1000):
        s = dataset_summary(td, chunk_size=chunk_size)
        torch.testing.assert_close(s.episode_rewards, torch.tensor(eps_r, dtype=torch.float64))
        assert s.episode_costs.tolist() == eps_c
        assert s.episode_lengths.tolist() == eps_len
        assert s.n_trailing_steps == length


def test_summary_errors(tmp_path):
    with pytest.raises(TypeError, match="list"):
        dataset_summary([1, 2])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="chunk_size"):
        dataset_summary(hand_dataset(), chunk_size=0)
    with pytest.raises(ValueError, match=r"\('next', 'cost'\)"):
        dataset_summary(hand_dataset().exclude(("next", "cost")))
    with pytest.raises(ValueError, match="'done'"):
        dataset_summary(hand_dataset().exclude(("next", "terminated"), ("next", "truncated")))
    missing = tmp_path / "absent.hdf5"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        dataset_summary(missing)
