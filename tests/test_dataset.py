"""Dataset format: round trip, atomic writes, and clear errors for bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from train.dataset import (
    DatasetError,
    Pair,
    load_dataset,
    load_pairs,
    make_dataset,
    save_dataset,
    save_pairs,
    synthetic_dataset,
)
from train.pairs import random_pairs


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    return save_dataset(synthetic_dataset(n=8, horizon=12, seed=3), tmp_path / "ds")


def test_round_trip(saved: Path) -> None:
    ds = synthetic_dataset(n=8, horizon=12, seed=3)
    back = load_dataset(saved)
    assert back.ids == ds.ids == [f"t{i:05d}" for i in range(8)]
    assert set(back.arrays) == set(ds.arrays)
    for k, v in ds.arrays.items():
        np.testing.assert_array_equal(back.arrays[k], v)
    assert back.horizon == 12 and back.reward_terms == ["distance", "success"]
    assert back.trajectory("t00003")["obs"].shape == (13, 12)
    assert not list(saved.parent.glob(".ds.*")), "temporary directory left behind"


def test_refuses_to_overwrite_unless_asked(saved: Path) -> None:
    other = synthetic_dataset(n=4, horizon=12, seed=9)
    with pytest.raises(DatasetError, match="already exists"):
        save_dataset(other, saved)
    assert load_dataset(saved).n == 8
    save_dataset(other, saved, overwrite=True)
    assert load_dataset(saved).n == 4


def test_truncated_npz(saved: Path) -> None:
    f = saved / "trajectories.npz"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(DatasetError, match="corrupt or truncated") as e:
        load_dataset(saved)
    assert str(f) in str(e.value)


def test_flipped_byte_is_detected(saved: Path) -> None:
    f = saved / "trajectories.npz"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"trajectories\.npz"):
        load_dataset(saved)


def test_npz_from_another_collection(saved: Path, tmp_path: Path) -> None:
    other = save_dataset(synthetic_dataset(n=8, horizon=12, seed=4), tmp_path / "other")
    (saved / "trajectories.npz").write_bytes((other / "trajectories.npz").read_bytes())
    with pytest.raises(DatasetError, match="SHA-256"):
        load_dataset(saved)
    other2 = save_dataset(synthetic_dataset(n=8, horizon=20, seed=4), tmp_path / "other2")
    (saved / "trajectories.npz").write_bytes((other2 / "trajectories.npz").read_bytes())
    with pytest.raises(DatasetError, match="shape"):
        load_dataset(saved)


@pytest.mark.parametrize("edit, words", [
    (lambda m: m.pop("ids"), "missing ids"),
    (lambda m: m.update(format_version=7), "format_version 7"),
    (lambda m: m.update(seeds=m["seeds"][:-1]), "seeds must list one entry"),
    (lambda m: m.update(ids=["t00000"] * len(m["ids"])), "not unique"),
    (lambda m: m.update(horizon=m["horizon"] + 1), "shape"),
])
def test_bad_manifest(saved: Path, edit, words: str) -> None:
    path = saved / "manifest.json"
    man = json.loads(path.read_text())
    edit(man)
    path.write_text(json.dumps(man))
    with pytest.raises(DatasetError, match=words) as e:
        load_dataset(saved)
    assert "manifest.json" in str(e.value) or "trajectories.npz" in str(e.value)


def test_truncated_manifest(saved: Path) -> None:
    path = saved / "manifest.json"
    path.write_text(path.read_text()[:50])
    with pytest.raises(DatasetError, match="not valid JSON") as e:
        load_dataset(saved)
    assert str(path) in str(e.value)


def test_missing_files(tmp_path: Path, saved: Path) -> None:
    with pytest.raises(DatasetError, match="missing"):
        load_dataset(tmp_path / "nothing")
    (saved / "trajectories.npz").unlink()
    with pytest.raises(DatasetError, match="trajectories.npz: missing"):
        load_dataset(saved)


def test_make_dataset_checks_shapes() -> None:
    ds = synthetic_dataset(n=4, horizon=6)
    arrays = dict(ds.arrays)
    arrays["actions"] = arrays["actions"][:, :-1]
    with pytest.raises(DatasetError, match="'actions' has shape"):
        make_dataset(arrays, ds.manifest)


def test_pairs_round_trip_and_checks(saved: Path) -> None:
    ids = load_dataset(saved).ids
    pairs = random_pairs(ids, seed=1)
    assert len(pairs) == 4
    assert sorted(t for p in pairs for t in (p.a, p.b)) == ids  # each trajectory once
    assert random_pairs(ids, seed=1) == pairs and random_pairs(ids, seed=2) != pairs
    save_pairs(saved, pairs, meta={"seed": 1})
    assert load_pairs(saved) == pairs
    with pytest.raises(DatasetError, match="different pairing"):
        save_pairs(saved, random_pairs(ids, seed=2))
    with pytest.raises(DatasetError, match="not in the dataset"):
        save_pairs(saved, [Pair("p00000", "t00000", "t00099")], overwrite=True)
    with pytest.raises(ValueError, match="at most 4"):
        random_pairs(ids, n_pairs=5)
    assert load_pairs(saved) == pairs
