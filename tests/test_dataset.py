"""FailureDataset: the files round-trip, join and split; every kind of damaged input gets a clear error."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from advgym import FailureDataset
from advgym.data.dataset import FORMAT_VERSION, atomic_write_bytes, write_shard

META = {
    "env_id": "advgym/CartPole-v0",
    "env_config": {"horizon": 200, "hard_fraction": 0.05},
    "initial_condition_names": ["x", "x_dot", "theta", "theta_dot"],
    "theta_names": ["progress", "noise"],
    "versions": {"advgym": "0.1.0"},
    "total_timesteps": 1000,
}


def _dataset(n: int, seed: int = 0, failure_rate: float = 0.3, **meta: Any) -> FailureDataset:
    rng = np.random.default_rng(seed)
    return FailureDataset(
        x=rng.normal(size=(n, 4)),
        theta=np.column_stack([np.sort(rng.random(n)), rng.choice([0.0, 0.2, 0.4], n)]),
        failure=rng.random(n) < failure_rate,
        meta={**META, **meta},
        episode_return=rng.normal(size=n) * 10,
        length=rng.integers(1, 201, n),
        timestep=np.arange(n) * 7,  # unique per episode: identifies rows after a split
        env_index=rng.integers(0, 4, n),
    )


def _assert_same(a: FailureDataset, b: FailureDataset) -> None:
    for name, value in a.arrays().items():
        other = b.arrays()[name]
        assert other.dtype == value.dtype, name
        np.testing.assert_array_equal(other, value, err_msg=name)


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    """A dataset directory with three shards, as AVFDataCallback writes them."""
    ds = _dataset(30)
    directory = tmp_path / "ds"
    ds.save(directory)
    (directory / "shard-000000.npz").unlink()
    for k in range(3):
        write_shard(directory / f"shard-{k:06d}.npz", ds.subset(slice(10 * k, 10 * (k + 1))).arrays())
    return directory


def test_save_load_round_trip(tmp_path: Path) -> None:
    ds = _dataset(50)
    directory = ds.save(tmp_path / "ds")
    loaded = FailureDataset.load(directory)
    _assert_same(ds, loaded)
    assert loaded.meta == {**META, "format_version": FORMAT_VERSION}
    assert len(loaded) == 50
    assert loaded.env_id == "advgym/CartPole-v0"
    assert loaded.initial_condition_names == ("x", "x_dot", "theta", "theta_dot")
    assert loaded.theta_names == ("progress", "noise")
    # The files are readable with numpy and json alone, without unpickling.
    with np.load(directory / "shard-000000.npz", allow_pickle=False) as data:
        np.testing.assert_array_equal(data["x"], ds.x)
    assert json.loads((directory / "meta.json").read_text())["format_version"] == FORMAT_VERSION


def test_save_replaces_earlier_shards(saved: Path) -> None:
    small = _dataset(4, seed=9)
    small.save(saved)
    assert [p.name for p in saved.glob("shard-*.npz")] == ["shard-000000.npz"]
    _assert_same(small, FailureDataset.load(saved))


def test_shards_load_in_order_and_hidden_temp_files_are_ignored(saved: Path) -> None:
    # What a crash mid-write leaves behind: atomic_write_bytes's temp file beside the shards.
    (saved / ".shard-000003.npz.abc123.tmp").write_bytes(b"PK\x03\x04 half a zip")
    loaded = FailureDataset.load(saved)
    _assert_same(_dataset(30), loaded)


def test_atomic_write_leaves_the_old_file_when_the_writer_fails(tmp_path: Path) -> None:
    path = tmp_path / "shard-000000.npz"
    path.write_bytes(b"old")

    def fail_half_way(f: Any) -> None:
        f.write(b"new, but only the first ha")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write_bytes(path, fail_half_way)
    assert path.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["shard-000000.npz"]


def test_defaults_and_construction_checks() -> None:
    ds = FailureDataset(x=np.zeros((3, 2)), theta=np.ones((3, 2)), failure=[1, 0, 1])
    assert ds.failure.dtype == np.bool_ and ds.failure.tolist() == [True, False, True]
    for name in ("episode_return", "length", "timestep", "env_index"):
        np.testing.assert_array_equal(getattr(ds, name), np.zeros(3))
    assert ds.initial_condition_names == ("x0", "x1") and ds.theta_names == ("progress", "noise")
    with pytest.raises(ValueError, match=r"x must have shape \(N, d\), got \(3,\)"):
        FailureDataset(x=np.zeros(3), theta=np.zeros((3, 2)), failure=np.zeros(3))
    with pytest.raises(ValueError, match=r"length must have shape \(3,\), got \(2,\)"):
        FailureDataset(x=np.zeros((3, 2)), theta=np.zeros((3, 2)), failure=np.zeros(3), length=[1, 2])
    with pytest.raises(ValueError, match="meta lists 4 initial_condition_names but x has 2 columns"):
        FailureDataset(x=np.zeros((3, 2)), theta=np.zeros((3, 2)), failure=np.zeros(3), meta=META)


def test_concatenate_keeps_order_and_first_meta() -> None:
    a, b = _dataset(5, seed=1), _dataset(7, seed=2, total_timesteps=99)
    joined = FailureDataset.concatenate([a, b])
    assert len(joined) == 12
    _assert_same(joined.subset(slice(0, 5)), a)
    _assert_same(joined.subset(slice(5, 12)), b)
    assert joined.meta["total_timesteps"] == 1000
    with pytest.raises(ValueError, match="at least one dataset"):
        FailureDataset.concatenate([])
    other = FailureDataset(x=np.zeros((2, 3)), theta=np.zeros((2, 2)), failure=np.zeros(2))
    with pytest.raises(ValueError, match="different initial_condition_names"):
        FailureDataset.concatenate([a, other])
    one_theta = FailureDataset(x=np.zeros((2, 4)), theta=np.zeros((2, 1)), failure=np.zeros(2), meta=META)
    one_theta.meta["theta_names"] = ["progress"]
    with pytest.raises(ValueError, match="theta_names"):
        FailureDataset.concatenate([a, one_theta])


def test_split_is_stratified_disjoint_and_seeded() -> None:
    ds = _dataset(1000, failure_rate=0.1)
    n_fail = int(ds.failure.sum())
    train, held = ds.split(0.2, seed=3)
    assert len(held) == round(0.2 * n_fail) + round(0.2 * (1000 - n_fail))
    assert held.failure.sum() == round(0.2 * n_fail)  # failures are split in proportion
    assert len(train) + len(held) == 1000
    assert set(train.timestep).isdisjoint(held.timestep)
    assert set(train.timestep) | set(held.timestep) == set(ds.timestep)
    assert train.meta == ds.meta and held.meta == ds.meta
    again_train, again_held = ds.split(0.2, seed=3)
    _assert_same(held, again_held)
    _assert_same(train, again_train)
    assert set(ds.split(0.2, seed=4)[1].timestep) != set(held.timestep)
    # A rare class still reaches both parts.
    rare = _dataset(200, failure_rate=0.0)
    rare.failure[:5] = True
    rare_train, rare_held = rare.split(0.2, seed=0)
    assert rare_held.failure.sum() == 1 and rare_train.failure.sum() == 4
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="held_out_fraction must be in"):
            ds.split(bad)


# -- damaged inputs: each error names the file and says what is wrong ---------------------------


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nowhere'? does not exist"):
        FailureDataset.load(tmp_path / "nowhere")


def test_a_file_is_not_a_dataset_directory(saved: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"shard-000000\.npz' is a file, not a dataset directory"):
        FailureDataset.load(saved / "shard-000000.npz")


def test_a_run_directory_points_to_its_dataset(saved: Path) -> None:
    # AVFDataCallback writes <run>/dataset/; loading <run> itself says where to look.
    run = saved.parent
    saved.rename(run / "dataset")
    with pytest.raises(FileNotFoundError, match=r"has no meta\.json.*load .*dataset' instead"):
        FailureDataset.load(run)


def test_missing_meta(saved: Path) -> None:
    (saved / "meta.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"has no meta\.json") as err:
        FailureDataset.load(saved)
    assert str(saved) in str(err.value)


def test_invalid_json_meta(saved: Path) -> None:
    (saved / "meta.json").write_text('{"env_id": "advgym/CartPole-v0", ')
    with pytest.raises(ValueError, match="not valid JSON") as err:
        FailureDataset.load(saved)
    assert str(saved / "meta.json") in str(err.value)


@pytest.mark.parametrize("version", [None, 0, 2, "1"])
def test_unknown_format_version(saved: Path, version: object) -> None:
    meta = json.loads((saved / "meta.json").read_text())
    if version is None:
        del meta["format_version"]
    else:
        meta["format_version"] = version
    (saved / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=f"unknown dataset format_version {version!r}") as err:
        FailureDataset.load(saved)
    assert str(saved / "meta.json") in str(err.value)


def test_meta_without_names(saved: Path) -> None:
    meta = json.loads((saved / "meta.json").read_text())
    del meta["initial_condition_names"]
    (saved / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="missing or malformed 'initial_condition_names'"):
        FailureDataset.load(saved)


def test_no_shards(saved: Path) -> None:
    for shard in saved.glob("shard-*.npz"):
        shard.unlink()
    with pytest.raises(ValueError, match=r"holds no shard-\*.npz shards"):
        FailureDataset.load(saved)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "flip_bytes", "empty"])
def test_corrupt_shard(saved: Path, damage: str) -> None:
    shard = saved / "shard-000001.npz"
    data = shard.read_bytes()
    if damage == "truncate":
        shard.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        shard.write_bytes(np.random.default_rng(0).bytes(len(data)))
    elif damage == "flip_bytes":  # a zip whose directory is intact but whose payload is not (CRC fails)
        middle = len(data) // 3
        shard.write_bytes(data[:middle] + bytes(b ^ 0xFF for b in data[middle : middle + 64]) + data[middle + 64 :])
    else:
        shard.write_bytes(b"")
    with pytest.raises(ValueError, match="corrupt or truncated shard") as err:
        FailureDataset.load(saved)
    assert str(shard) in str(err.value)


def test_shards_with_different_x_widths(saved: Path) -> None:
    wide = _dataset(5)
    arrays = {**wide.arrays(), "x": np.zeros((5, 5))}
    shard = saved / "shard-000003.npz"
    write_shard(shard, arrays)
    with pytest.raises(ValueError, match=r"x has shape \(5, 5\), meta.json names 4 components") as err:
        FailureDataset.load(saved)
    assert str(shard) in str(err.value)


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("theta", np.zeros((10, 3)), r"theta has shape \(10, 3\), expected \(10, 2\)"),
        ("failure", np.zeros(9, dtype=bool), r"failure has shape \(9,\), expected \(10,\)"),
        ("length", np.zeros((10, 1), dtype=np.int64), r"length has shape \(10, 1\), expected \(10,\)"),
    ],
)
def test_shard_with_a_misshapen_array(saved: Path, name: str, value: np.ndarray, message: str) -> None:
    shard = saved / "shard-000002.npz"
    write_shard(shard, {**_dataset(10).arrays(), name: value})
    with pytest.raises(ValueError, match=message) as err:
        FailureDataset.load(saved)
    assert str(shard) in str(err.value)


def test_shard_missing_an_array(saved: Path) -> None:
    shard = saved / "shard-000000.npz"
    arrays = _dataset(10).arrays()
    del arrays["failure"]
    write_shard(shard, arrays)
    with pytest.raises(ValueError, match=r"shard lacks arrays \['failure'\]") as err:
        FailureDataset.load(saved)
    assert str(shard) in str(err.value)


class _Payload:
    """Unpickling this object creates a directory: the proof that a loader unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return os.mkdir, (str(self.marker),)


def test_object_array_shard_is_refused_without_unpickling(saved: Path, tmp_path: Path) -> None:
    marker = tmp_path / "unpickled"
    shard = saved / "shard-000001.npz"
    arrays: dict[str, np.ndarray] = dict(_dataset(10).arrays())
    payload = np.empty(10, dtype=object)
    payload[:] = [_Payload(marker)] + [False] * 9
    arrays["failure"] = payload
    np.savez(shard, **arrays)  # numpy pickles object arrays into the .npy member
    with np.load(shard, allow_pickle=True) as data:  # the payload is live: a pickle-loading reader runs it
        data["failure"]
    assert marker.is_dir()
    marker.rmdir()
    with pytest.raises(ValueError, match=r"corrupt or truncated shard.*never unpickles") as err:
        FailureDataset.load(saved)
    assert str(shard) in str(err.value)
    assert not marker.exists()


def test_latest_split_holds_out_the_newest_episodes_and_since_progress_drops_the_start() -> None:
    ds = _dataset(1000)
    shuffled = ds.subset(np.random.default_rng(0).permutation(1000))  # row order is not time order
    train, held = shuffled.split(0.1, latest=True)
    assert len(held) == 100 and len(train) == 900
    assert held.timestep.min() > train.timestep.max()  # the newest 100 by timestep
    assert sorted(held.timestep) == sorted(ds.timestep[-100:])
    late = ds.since_progress(0.5)
    assert (late.theta[:, 0] >= 0.5).all() and len(late) == int((ds.theta[:, 0] >= 0.5).sum())
    early = ds.subset(ds.theta[:, 0] < 0.2).since_progress(0.5)  # an early checkpoint's data: nothing left
    assert len(early) == 0 and early.theta.shape == (0, 2) and early.x.shape == (0, 4)
    with pytest.raises(ValueError, match="min_progress must be in"):
        ds.since_progress(1.0)
