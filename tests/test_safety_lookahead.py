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
