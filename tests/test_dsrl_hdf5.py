from __future__ import annotations

import os

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_cpf.data.dsrl_hdf5 import (
    DSRL_KEYS,
    dsrl_hdf5_length,
    iter_dsrl_hdf5_chunks,
    read_dsrl_attrs,
    read_dsrl_hdf5,
    write_dsrl_hdf5,
)

OBS_DIM = 5


def make_transitions(lengths=(4, 7, 3), obs_dim=OBS_DIM, seed=0, trailing=2) -> TensorDict:
    """Episodes laid end to end: the first ends by termination, the others by timeout."""
    g = torch.Generator().manual_seed(seed)
    n = sum(lengths) + trailing
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    truncated = torch.zeros(n, 1, dtype=torch.bool)
    end = -1
    for i, length in enumerate(lengths):
        end += length
        (terminated if i == 0 else truncated)[end] = True
    raw_cost = torch.rand(n, 1, generator=g) * (torch.rand(n, 1, generator=g) < 0.4)
    raw_cost[3] = 2.0  # a step with cost above 1 is still one unsafe step
    return TensorDict(
        {
            "observation": torch.randn(n, obs_dim, generator=g),
            "action": torch.rand(n, 2, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, obs_dim, generator=g),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "cost"): raw_cost,
            ("next", "terminated"): terminated,
            ("next", "truncated"): truncated,
        },
        batch_size=[n],
    )


def write_raw(path, **overrides):
    """Write a DSRL file with h5py directly (independent of write_dsrl_hdf5)."""
    n = 10
    rng = np.random.default_rng(1)
    data = {
        "observations": rng.normal(size=(n, OBS_DIM)),
        "next_observations": rng.normal(size=(n, OBS_DIM)),
        "actions": rng.uniform(-1, 1, size=(n, 2)),
        "rewards": rng.normal(size=n),
        "costs": (rng.uniform(size=n) < 0.3).astype(np.float64),
        "terminals": np.zeros(n),
        "timeouts": np.eye(1, n, n - 1)[0],
    }
    data.update(overrides)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if value is not None:
                f.create_dataset(key, data=value)
    return data


def test_round_trip_and_file_layout(tmp_path):
    td = make_transitions()
    path = tmp_path / "d.hdf5"
    write_dsrl_hdf5(path, td, attrs={"task": "PointGoal1", "seed": 7})
    # the file, read with h5py alone, holds DSRL's layout
    with h5py.File(path) as f:
        assert set(f.keys()) == set(DSRL_KEYS)
        n = td.batch_size[0]
        for key in ("observations", "next_observations", "actions", "rewards", "costs"):
            assert f[key].dtype == np.float32 and f[key].shape[0] == n
        assert f["terminals"].dtype == np.bool_ and f["timeouts"].dtype == np.bool_
        assert f["rewards"].shape == (n,)
        np.testing.assert_array_equal(f["observations"][:], td["observation"].numpy())
        np.testing.assert_array_equal(f["costs"][:], td["next", "cost"].squeeze(-1).numpy())
        np.testing.assert_array_equal(
            f["timeouts"][:], td["next", "truncated"].squeeze(-1).numpy()
        )
    rb = read_dsrl_hdf5(path, expected_obs_dim=OBS_DIM, expected_action_dim=2)
    assert isinstance(rb, TensorDictReplayBuffer)
    assert isinstance(rb.storage, LazyTensorStorage) and len(rb) == td.batch_size[0]
    out = rb[:]
    for key in ["observation", "action", ("next", "observation"), ("next", "reward"),
                ("next", "terminated"), ("next", "truncated")]:
        assert out[key].dtype == td[key].dtype
        torch.testing.assert_close(out[key], td[key], rtol=0, atol=0)
    raw = td["next", "cost"]
    torch.testing.assert_close(out["next", "cost_raw"], raw, rtol=0, atol=0)
    expected_binary = torch.tensor([[1.0] if c > 0 else [0.0] for c in raw.flatten().tolist()])
    torch.testing.assert_close(out["next", "cost"], expected_binary, rtol=0, atol=0)
    assert out["next", "cost"].dtype == torch.float32 and out["next", "cost"].shape == (len(rb), 1)
    torch.testing.assert_close(
        out["next", "done"], td["next", "terminated"] | td["next", "truncated"]
    )
    assert read_dsrl_attrs(path) == {"task": "PointGoal1", "seed": 7}
    assert dsrl_hdf5_length(path) == len(rb)


def test_buffer_written_back_reproduces_the_file(tmp_path):
    first = tmp_path / "a.hdf5"
    write_dsrl_hdf5(first, make_transitions(seed=3))
    rb = read_dsrl_hdf5(first)
    second = tmp_path / "b.hdf5"
    write_dsrl_hdf5(second, rb, chunk_size=4, compression="gzip")
    with h5py.File(first) as f, h5py.File(second) as g:
        for key in DSRL_KEYS:
            assert f[key].dtype == g[key].dtype
            np.testing.assert_array_equal(f[key][:], g[key][:])
        assert g["observations"].compression == "gzip"


def test_chunked_read_equals_single_chunk(tmp_path):
    path = tmp_path / "d.hdf5"
    write_dsrl_hdf5(path, make_transitions(lengths=(5, 5, 6), trailing=0))
    whole = read_dsrl_hdf5(path)[:]
    chunked = read_dsrl_hdf5(path, chunk_size=3)[:]
    assert (whole == chunked).all()
    sizes = [c.batch_size[0] for c in iter_dsrl_hdf5_chunks(path, chunk_size=3)]
    assert sizes == [3, 3, 3, 3, 3, 1]


def test_memmap_storage(tmp_path):
    path = tmp_path / "d.hdf5"
    td = make_transitions(lengths=(30, 40), trailing=0)
    write_dsrl_hdf5(path, td)
    mm = tmp_path / "mm"
    rb = read_dsrl_hdf5(path, memmap_dir=mm, chunk_size=16, batch_size=8)
    assert isinstance(rb.storage, LazyMemmapStorage)
    assert any(p.suffix == ".memmap" for p in mm.rglob("*"))
    stored = rb.storage._storage
    assert stored.is_memmap()
    torch.testing.assert_close(stored["observation"], td["observation"], rtol=0, atol=0)
    torch.testing.assert_close(stored["next", "cost_raw"], td["next", "cost"], rtol=0, atol=0)
    assert rb.sample()["observation"].shape == (8, OBS_DIM)
    # the memmap files are complete on disk: reopen them without the buffer
    reopened = TensorDict.load_memmap(mm)
    torch.testing.assert_close(reopened["action"], td["action"], rtol=0, atol=0)
    # a directory that already holds a storage is refused
    with pytest.raises(ValueError, match="memmap_dir"):
        read_dsrl_hdf5(path, memmap_dir=mm)


def test_reads_dsrl_style_file_written_by_h5py(tmp_path):
    """float64 columns, [N, 1] rewards, 0/1 float flags, gzip: what DSRL's files contain."""
    path = tmp_path / "dsrl.hdf5"
    data = write_raw(path, rewards=np.arange(10.0).reshape(10, 1))
    with h5py.File(path, "a") as f:
        del f["costs"]
        f.create_dataset("costs", data=data["costs"], compression="gzip")
    out = read_dsrl_hdf5(path, keep_raw_cost=False)[:]
    assert ("next", "cost_raw") not in out.keys(include_nested=True)
    assert out["observation"].dtype == torch.float32
    torch.testing.assert_close(
        out["observation"], torch.from_numpy(data["observations"]).float(), rtol=0, atol=0
    )
    assert out["next", "reward"].squeeze(-1).tolist() == list(range(10))
    assert out["next", "cost"].squeeze(-1).tolist() == data["costs"].tolist()
    assert out["next", "truncated"].squeeze(-1).tolist() == [False] * 9 + [True]
    assert out["next", "terminated"].dtype == torch.bool
    assert out["next", "done"].squeeze(-1).tolist() == [False] * 9 + [True]


def test_task_sets_expected_width(tmp_path):
    path = tmp_path / "d.hdf5"
    write_dsrl_hdf5(path, make_transitions(obs_dim=60))
    assert len(read_dsrl_hdf5(path, task="SafetyPointGoal1-v0")) > 0
    with pytest.raises(ValueError, match=r"observation width 60 .*expected_obs_dim=72"):
        read_dsrl_hdf5(path, task="CarGoal1")
    with pytest.raises(ValueError, match="contradicts"):
        read_dsrl_hdf5(path, task="PointGoal1", expected_obs_dim=59)


# ------------------------------------------------------------------------------ read errors


@pytest.mark.parametrize(
    "overrides, pattern",
    [
        ({"timeouts": None}, r"missing DSRL dataset\(s\) \['timeouts'\]"),
        ({"costs": np.zeros(9)}, r"mismatched lengths.*'costs': 9"),
        ({"observations": np.zeros((10, OBS_DIM + 1))}, "'next_observations' width"),
        ({"actions": np.zeros(10)}, r"'actions' must have shape \[N, dim\]"),
        ({"rewards": np.zeros((10, 2))}, r"'rewards' must have shape \[N\] or \[N, 1\]"),
        ({"observations": np.full((10, OBS_DIM), 0.5) + np.eye(10, OBS_DIM) * np.nan},
         r"'observations' has a non-finite value \(nan\) at row 0"),
        ({"rewards": np.r_[np.zeros(6), np.inf, np.zeros(3)]},
         r"'rewards' has a non-finite value \(inf\) at row 6"),
        ({"costs": np.r_[np.zeros(4), -1.0, np.zeros(5)]}, "'costs' has a negative value"),
        ({"terminals": np.r_[np.zeros(2), 2.0, np.zeros(7)]}, "'terminals' must be boolean or 0/1"),
        ({k: np.zeros((0, OBS_DIM) if k.endswith("observations") else (0, 2) if k == "actions"
                      else 0) for k in DSRL_KEYS}, "no transitions"),
        ({"rewards": np.array([b"a"] * 10)}, "non-numeric dtype"),
    ],
)
def test_bad_files_name_the_file_and_problem(tmp_path, overrides, pattern):
    path = tmp_path / "bad.hdf5"
    write_raw(path, **overrides)
    with pytest.raises(ValueError, match=pattern) as info:
        read_dsrl_hdf5(path, chunk_size=4)
    assert str(info.value).startswith(str(path))


def test_non_finite_found_in_a_later_chunk(tmp_path):
    path = tmp_path / "late.hdf5"
    obs = np.zeros((10, OBS_DIM))
    obs[8, 2] = -np.inf
    write_raw(path, next_observations=obs)
    pattern = r"'next_observations' has a non-finite value \(-inf\) at row 8"
    with pytest.raises(ValueError, match=pattern):
        read_dsrl_hdf5(path, chunk_size=3)


def test_wrong_observation_width(tmp_path):
    path = tmp_path / "w.hdf5"
    write_raw(path)
    pattern = rf"{path}: observation width {OBS_DIM} .*expected_obs_dim=60"
    with pytest.raises(ValueError, match=pattern):
        read_dsrl_hdf5(path, expected_obs_dim=60)
    with pytest.raises(ValueError, match="action width 2"):
        read_dsrl_hdf5(path, expected_action_dim=3)


def test_truncated_file(tmp_path):
    path = tmp_path / "t.hdf5"
    write_dsrl_hdf5(path, make_transitions(lengths=(500, 500), obs_dim=60))
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(ValueError, match=r"cannot be opened as HDF5 \(truncated") as info:
        read_dsrl_hdf5(path)
    assert str(info.value).startswith(str(path))


def test_corrupt_data_found_while_reading(tmp_path):
    """Same size, garbage inside gzip-compressed chunks: the error comes from the data read."""
    path = tmp_path / "c.hdf5"
    write_dsrl_hdf5(path, make_transitions(lengths=(500, 500), obs_dim=60), compression="gzip",
                    chunk_size=256)
    with h5py.File(path) as f:
        offset = f["observations"].id.get_chunk_info(1).byte_offset
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(b"\xff" * 64)
    with pytest.raises(ValueError, match=r"reading 'observations' rows 0:300 failed") as info:
        read_dsrl_hdf5(path, chunk_size=300)
    assert str(info.value).startswith(str(path))


def test_not_an_hdf5_file_missing_file_and_directory(tmp_path):
    text = tmp_path / "notes.hdf5"
    text.write_text("not hdf5")
    with pytest.raises(ValueError, match=f"{text}: cannot be opened as HDF5"):
        read_dsrl_hdf5(text)
    missing = tmp_path / "absent.hdf5"
    with pytest.raises(FileNotFoundError, match=f"{missing}: no such file"):
        read_dsrl_hdf5(missing)
    with pytest.raises(ValueError, match=f"{tmp_path}: not a regular file"):
        read_dsrl_hdf5(tmp_path)


@pytest.mark.parametrize(
    "kwargs, error, pattern",
    [
        ({"chunk_size": 0}, ValueError, "chunk_size must be a positive int, got 0"),
        ({"expected_obs_dim": -3}, ValueError, "expected_obs_dim"),
        ({"keep_raw_cost": 1}, TypeError, "keep_raw_cost"),
        ({"storage": None}, TypeError, "memmap_dir"),
        ({"task": "PointPush1"}, ValueError, "unknown task 'PointPush1'"),
    ],
)
def test_bad_read_arguments(tmp_path, kwargs, error, pattern):
    path = tmp_path / "d.hdf5"
    write_raw(path)
    with pytest.raises(error, match=pattern):
        read_dsrl_hdf5(path, **kwargs)


def test_bad_path_type():
    with pytest.raises(TypeError, match="42"):
        read_dsrl_hdf5(42)  # type: ignore[arg-type]


def test_unknown_column(tmp_path):
    path = tmp_path / "d.hdf5"
    write_raw(path)
    with pytest.raises(ValueError, match="'rewardz'"):
        next(iter_dsrl_hdf5_chunks(path, columns=["rewardz"]))


# ----------------------------------------------------------------------------- write errors


def test_failed_write_leaves_destination_untouched(tmp_path):
    path = tmp_path / "d.hdf5"
    good = make_transitions(seed=1)
    write_dsrl_hdf5(path, good)
    before = path.read_bytes()
    bad = make_transitions(seed=2)
    bad["action"][5, 1] = float("nan")
    pattern = rf"{path}: cannot write, 'action' has a non-finite value at row 5"
    with pytest.raises(ValueError, match=pattern):
        write_dsrl_hdf5(path, bad, chunk_size=4)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.hdf5"]  # no temp file left
    # a successful write replaces the file
    write_dsrl_hdf5(path, bad.exclude("action").update({"action": torch.zeros_like(bad["action"])}))
    assert (read_dsrl_hdf5(path)[:]["action"] == 0).all()


def test_write_done_only_and_truncated_split(tmp_path):
    """With only ("next", "done"), rows flagged truncated become timeouts, the rest terminals."""
    td = make_transitions(lengths=(3, 3), trailing=0)
    done = td["next", "terminated"] | td["next", "truncated"]
    td = td.exclude(("next", "terminated"))
    td["next", "done"] = done
    path = tmp_path / "d.hdf5"
    write_dsrl_hdf5(path, td)
    with h5py.File(path) as f:
        # episode 1 terminated at row 2, episode 2 timed out at row 5
        assert f["terminals"][:].tolist() == [False, False, True, False, False, False]
        assert f["timeouts"][:].tolist() == [False, False, False, False, False, True]
    td = td.exclude(("next", "truncated"))
    write_dsrl_hdf5(path, td)
    with h5py.File(path) as f:
        assert f["terminals"][:].tolist() == [False, False, True, False, False, True]
        assert not f["timeouts"][:].any()


@pytest.mark.parametrize(
    "mutate, error, pattern",
    [
        (lambda td: td.exclude(("next", "reward")), ValueError, r"lacks \('next', 'reward'\)"),
        (lambda td: td.exclude(("next", "terminated")), ValueError, "'terminated'"),
        (lambda td: td.set(("next", "cost"), -td["next", "cost"] - 1), ValueError, "negative cost"),
        (lambda td: td.set(("next", "reward"), torch.zeros(td.batch_size[0], 2)), ValueError,
         r"\[N\] or \[N, 1\]"),
        (lambda td: td.set(("next", "observation"), torch.zeros(td.batch_size[0], 3)), ValueError,
         "width 3 differs"),
        (lambda td: td[:0], ValueError, "no transitions"),
        (lambda td: {"observation": td["observation"]}, TypeError, "dict"),
    ],
)
def test_bad_write_data(tmp_path, mutate, error, pattern):
    path = tmp_path / "d.hdf5"
    with pytest.raises(error, match=pattern):
        write_dsrl_hdf5(path, mutate(make_transitions()))
    assert not path.exists() and not list(tmp_path.iterdir())


def test_bad_write_destination_and_attrs(tmp_path):
    td = make_transitions()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_dsrl_hdf5(tmp_path / "nope" / "d.hdf5", td)
    with pytest.raises(ValueError, match="is a directory"):
        write_dsrl_hdf5(tmp_path, td)
    with pytest.raises(TypeError, match="attribute 'note'=None"):
        write_dsrl_hdf5(tmp_path / "d.hdf5", td, attrs={"note": None})
    assert not list(tmp_path.iterdir())
    with pytest.raises(TypeError, match="attrs must be a mapping"):
        write_dsrl_hdf5(tmp_path / "d.hdf5", td, attrs=["task"])
