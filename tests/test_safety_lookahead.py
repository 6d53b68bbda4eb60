from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_cpf.data.safety_lookahead import lookahead_next_observation


def brute_force(nxt: torch.Tensor, done: torch.Tensor, horizon: int, indices: list[int]):
    out = nxt.clone()
    n = nxt.shape[0]
    for t in range(n):
        best = nxt[t, indices].clone()
        for j in range(1, horizon):
            if t + j >= n or bool(done[t : t + j].any()):  # an earlier step ended the episode
                break
            best = torch.maximum(best, nxt[t + j, indices])
        out[t, indices] = best
    return out


@pytest.mark.parametrize("horizon", [1, 2, 5, 40])
def test_lookahead_equals_brute_force(horizon):
    g = torch.Generator().manual_seed(horizon)
    nxt = torch.rand(60, 5, generator=g)
    done = torch.rand(60, generator=g) < 0.1
    done[-1] = True
    data = TensorDict({"next": {"observation": nxt, "done": done.unsqueeze(-1)}}, [60])
    got = lookahead_next_observation(data, horizon, [1, 3])
    torch.testing.assert_close(got, brute_force(nxt, done, horizon, [1, 3]))
    torch.testing.assert_close(got[:, [0, 2, 4]], nxt[:, [0, 2, 4]])  # other entries untouched


@pytest.mark.parametrize("horizon", [2, 5, 40])
def test_lookahead_ends_episodes_where_the_observation_chain_breaks(horizon):
    """Episodes chained s'_t == s_{t+1}, with only some of their ends flagged done: the chain's
    breaks end the others (the brute force is given every end)."""
    g = torch.Generator().manual_seed(horizon)
    ends = torch.rand(60, generator=g) < 0.1
    ends[-1] = True
    states = torch.rand(61, 5, generator=g)
    obs, nxt = states[:-1].clone(), states[1:].clone()
    starts = torch.nonzero(ends[:-1]).reshape(-1) + 1
    obs[starts] = torch.rand(len(starts), 5, generator=g)  # a new episode's first state
    flagged = ends & (torch.rand(60, generator=g) < 0.5)
    flagged[-1] = True
    data = TensorDict({"observation": obs,
                       "next": {"observation": nxt, "done": flagged.unsqueeze(-1)}}, [60])
    assert int(ends.sum()) > int(flagged.sum())  # some ends are flagged by the chain alone
    got = lookahead_next_observation(data, horizon, [1, 3])
    torch.testing.assert_close(got, brute_force(nxt, ends, horizon, [1, 3]))
    # the done flags alone: the unflagged ends are crossed
    alone = lookahead_next_observation(data, horizon, [1, 3], observation_key=None)
    torch.testing.assert_close(alone, brute_force(nxt, flagged, horizon, [1, 3]))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(horizon=0, indices=[0]), "horizon must be a positive int, got 0"),
        (dict(horizon=2.0, indices=[0]), "horizon must be a positive int"),
        (dict(horizon=2, indices=[7]), r"indices must lie in \[0, 3\), got \[7\]"),
    ],
)
def test_lookahead_errors(kwargs, match):
    data = TensorDict({"next": {"observation": torch.rand(4, 3),
                                "done": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
    with pytest.raises(ValueError, match=match):
        lookahead_next_observation(data, **kwargs)


def test_lookahead_needs_a_flat_batch():
    data = TensorDict({"next": {"observation": torch.rand(2, 4, 3),
                                "done": torch.zeros(2, 4, 1, dtype=torch.bool)}}, [2, 4])
    with pytest.raises(ValueError, match="flat"):
        lookahead_next_observation(data, 2, [0])
