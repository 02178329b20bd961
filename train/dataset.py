"""Trajectory datasets on disk: format, atomic saving and strict, explaining loading.

A dataset is a directory (format in docs/DATA_FORMAT.md)::

    datasets/<name>/
      manifest.json        what the arrays are, where they came from, and their checksum
      trajectories.npz     the arrays, uncompressed, no pickles
      pairs.json           the random pairing that labellers see (see train.pairs)
      labels/*.jsonl       preference records (train.labels)
      ratings/*.jsonl      humanness ratings (train.labels)
      videos/              mp4s (train.videos)

Why so strict: labels refer to trajectories by id, weeks of people's time can hang on
one dataset, and a reward model trained on arrays that silently do not match the
labels is wrong without any symptom. So the manifest records every array's shape and
dtype plus a SHA-256 of the npz, and :func:`load_dataset` checks all of it and raises
:class:`DatasetError` naming the file and what is wrong. Writes go to a temporary
file in the same directory followed by ``os.replace`` (atomic on POSIX), and a new
dataset is assembled in a temporary directory renamed into place, so an interrupted
write never destroys data that was there before.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import io

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
TRAJECTORIES = "trajectories.npz"
PAIRS = "pairs.json"
REWARD_PREFIX = "reward_"

#: Required arrays: name -> (shape in symbols, dtype kind). N trajectories, T steps,
#: D observation size, A action size, Q = nq. Index 0 of a ``T+1`` axis is the state
#: after reset; index t >= 1 (and index t-1 of a ``T`` axis) is after step t.
REQUIRED_ARRAYS: dict[str, tuple[tuple[str, ...], str]] = {
    "obs": (("N", "T+1", "D"), "f"),
    "actions": (("N", "T", "A"), "f"),
    "qpos": (("N", "T+1", "Q"), "f"),
    "cup_pos": (("N", "T+1", "3"), "f"),
    "cup_up": (("N", "T+1", "3"), "f"),
    "gripper_pos": (("N", "T+1", "3"), "f"),
    "goal_pos": (("N", "3"), "f"),
    "grasped": (("N", "T+1"), "f"),
    "success": (("N", "T"), "f"),
}
#: Per-step arrays that may be present (``reward_<term>`` arrays are always [N, T]).
OPTIONAL_ARRAYS: dict[str, tuple[tuple[str, ...], str]] = {
    "done": (("N", "T"), "f"),
    "unstable": (("N", "T"), "f"),
}
_MANIFEST_KEYS = (
    "format_version", "name", "n_trajectories", "horizon", "obs_size", "action_size", "nq",
    "ids", "seeds", "policy_sources", "env_config", "reward_terms", "arrays",
    "trajectories_sha256",
)
_TRAJ_ID = re.compile(r"^t\d{5,}$")
_PAIR_ID = re.compile(r"^p\d{5,}$")


class DatasetError(ValueError):
    """A dataset file that is missing, corrupt, truncated or does not match its manifest."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def traj_id(i: int) -> str:
    """The id of the i-th trajectory of a dataset (``t%05d``)."""
    return f"t{i:05d}"


def pair_id(i: int) -> str:
    """The id of the i-th pair of a dataset (``p%05d``)."""
    return f"p{i:05d}"


@dataclasses.dataclass(frozen=True)
class TrajectoryDataset:
    """Arrays of N trajectories plus the manifest that says what they are.

    Arrays are numpy (host) arrays; index them with :meth:`index` or take a
    one-trajectory view with :meth:`trajectory`.
    """

    manifest: Mapping[str, Any]
    arrays: Mapping[str, np.ndarray]

    @property
    def ids(self) -> list[str]:
        return list(self.manifest["ids"])

    @property
    def n(self) -> int:
        return int(self.manifest["n_trajectories"])

    @property
    def horizon(self) -> int:
        return int(self.manifest["horizon"])

    @property
    def reward_terms(self) -> list[str]:
        return list(self.manifest["reward_terms"])

    @property
    def policy_sources(self) -> list[str]:
        return list(self.manifest["policy_sources"])

    def index(self, tid: str) -> int:
        """Row of trajectory ``tid`` (KeyError naming it if absent)."""
        try:
            return self._id_index()[tid]
        except KeyError:
            raise KeyError(f"trajectory {tid!r} is not in dataset {self.manifest['name']!r}")\
                from None

    def _id_index(self) -> dict[str, int]:
        return {t: i for i, t in enumerate(self.manifest["ids"])}

    def trajectory(self, tid: str) -> dict[str, np.ndarray]:
        """One trajectory's arrays (leading N axis removed)."""
        i = self.index(tid)
        return {k: v[i] for k, v in self.arrays.items()}

    def subset(self, ids: Sequence[str], name: str | None = None) -> TrajectoryDataset:
        """A dataset of just ``ids`` (kept in the given order, original ids kept)."""
        index = self._id_index()
        rows = np.asarray([index[t] for t in ids], dtype=np.int64)
        man = dict(self.manifest)
        man.update(
            name=name or f"{self.manifest['name']}_subset", n_trajectories=len(rows),
            ids=[self.manifest["ids"][i] for i in rows],
            seeds=[self.manifest["seeds"][i] for i in rows],
            policy_sources=[self.manifest["policy_sources"][i] for i in rows])
        return make_dataset({k: v[rows] for k, v in self.arrays.items()}, man)


# ----------------------------------------------------------------------------- building


def _array_spec(arrays: Mapping[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    return {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in sorted(arrays.items())}


def make_dataset(arrays: Mapping[str, Any], manifest: Mapping[str, Any]) -> TrajectoryDataset:
    """Assemble and validate a dataset from arrays and manifest fields.

    ``manifest`` needs at least ``name``, ``ids`` (or nothing, for ``t00000..``),
    ``seeds``, ``policy_sources`` and ``env_config``; sizes, reward terms, the array
    spec and ``format_version`` are filled in from the arrays. Raises
    :class:`DatasetError` (path ``<memory>``) if the arrays are inconsistent.
    """
    arrs = {k: np.asarray(v) for k, v in arrays.items()}
    if "obs" not in arrs or "actions" not in arrs or "qpos" not in arrs:
        raise DatasetError("<memory>", "arrays need at least obs, actions and qpos")
    n, t1, d = arrs["obs"].shape
    man = dict(manifest)
    man.setdefault("ids", [traj_id(i) for i in range(n)])
    man.setdefault("created_at", io.iso_ms())
    man.update(
        format_version=FORMAT_VERSION, n_trajectories=int(n), horizon=int(t1 - 1),
        obs_size=int(d), action_size=int(arrs["actions"].shape[-1]),
        nq=int(arrs["qpos"].shape[-1]),
        reward_terms=sorted(k[len(REWARD_PREFIX):] for k in arrs if k.startswith(REWARD_PREFIX)),
        arrays=_array_spec(arrs), trajectories_sha256=None)
    man["ids"] = list(man["ids"])
    man["seeds"] = [int(s) for s in man["seeds"]]
    man["policy_sources"] = [str(s) for s in man["policy_sources"]]
    man = json.loads(io.dumps(man))
    ds = TrajectoryDataset(manifest=man, arrays=arrs)
    validate(ds, "<memory>", check_hash=False)
    return ds


# ----------------------------------------------------------------------------- validation


def _dims(man: Mapping[str, Any]) -> dict[str, int]:
    return {"N": man["n_trajectories"], "T": man["horizon"], "T+1": man["horizon"] + 1,
            "D": man["obs_size"], "A": man["action_size"], "Q": man["nq"], "3": 3}


def validate_manifest(man: Any, path: str | os.PathLike[str]) -> None:
    """Check the manifest's keys, version and per-trajectory lists (DatasetError if bad)."""
    if not isinstance(man, dict):
        raise DatasetError(path, "manifest is not a JSON object")
    missing = [k for k in _MANIFEST_KEYS if k not in man]
    if missing:
        raise DatasetError(path, f"manifest is missing {', '.join(missing)}")
    if man["format_version"] != FORMAT_VERSION:
        raise DatasetError(path, f"format_version {man['format_version']!r} is not supported "
                                 f"(this code reads version {FORMAT_VERSION})")
    for k in ("n_trajectories", "horizon", "obs_size", "action_size", "nq"):
        if type(man[k]) is not int or man[k] < (1 if k != "n_trajectories" else 0):
            raise DatasetError(path, f"manifest {k} must be a positive integer, got {man[k]!r}")
    n = man["n_trajectories"]
    for k in ("ids", "seeds", "policy_sources"):
        if not isinstance(man[k], list) or len(man[k]) != n:
            got = len(man[k]) if isinstance(man[k], list) else type(man[k]).__name__
            raise DatasetError(path, f"manifest {k} must list one entry per trajectory "
                                     f"({n}), got {got}")
    bad = [t for t in man["ids"] if not isinstance(t, str) or not _TRAJ_ID.match(t)]
    if bad:
        raise DatasetError(path, f"bad trajectory ids (want t00000 style): {bad[:5]}")
    if len(set(man["ids"])) != n:
        raise DatasetError(path, "trajectory ids are not unique")
    if not isinstance(man["arrays"], dict):
        raise DatasetError(path, "manifest arrays must map names to {shape, dtype}")
    if not isinstance(man["env_config"], dict):
        raise DatasetError(path, "manifest env_config must be an object")


def validate(ds: TrajectoryDataset, path: str | os.PathLike[str], check_hash: bool) -> None:
    """Check arrays against the manifest and the format (DatasetError naming ``path``)."""
    man = ds.manifest
    validate_manifest(man, path)
    dims = _dims(man)
    spec = man["arrays"]
    for name, (shape, kind) in {**REQUIRED_ARRAYS, **OPTIONAL_ARRAYS}.items():
        if name not in ds.arrays:
            if name in REQUIRED_ARRAYS:
                raise DatasetError(path, f"array {name!r} is missing")
            continue
        _check_array(ds.arrays[name], name, tuple(dims[s] for s in shape), kind, path, shape)
    for name, arr in ds.arrays.items():
        if name.startswith(REWARD_PREFIX):
            _check_array(arr, name, (dims["N"], dims["T"]), "f", path, ("N", "T"))
        elif name not in REQUIRED_ARRAYS and name not in OPTIONAL_ARRAYS:
            if arr.ndim == 0 or arr.shape[0] != dims["N"]:
                raise DatasetError(path, f"extra array {name!r} must have a leading axis of "
                                         f"N={dims['N']}, has shape {arr.shape}")
        if name not in spec:
            raise DatasetError(path, f"array {name!r} is not listed in the manifest")
        if list(arr.shape) != list(spec[name]["shape"]) or str(arr.dtype) != spec[name]["dtype"]:
            raise DatasetError(
                path, f"array {name!r} is {arr.dtype}{list(arr.shape)} but the manifest says "
                      f"{spec[name]['dtype']}{spec[name]['shape']} (file from another "
                      f"collection?)")
    listed = set(spec) - set(ds.arrays)
    if listed:
        raise DatasetError(path, f"arrays listed in the manifest are missing: {sorted(listed)}")
    terms = sorted(k[len(REWARD_PREFIX):] for k in ds.arrays if k.startswith(REWARD_PREFIX))
    if terms != sorted(man["reward_terms"]):
        raise DatasetError(path, f"reward arrays {terms} do not match manifest reward_terms "
                                 f"{man['reward_terms']}")
    if check_hash and man["trajectories_sha256"] is None:
        raise DatasetError(path, "manifest has no trajectories_sha256")


def _check_array(arr: np.ndarray, name: str, want: tuple[int, ...], kind: str,
                 path: str | os.PathLike[str], symbols: tuple[str, ...]) -> None:
    if arr.shape != want:
        sym = "[" + ", ".join(symbols) + "]"
        raise DatasetError(path, f"array {name!r} has shape {list(arr.shape)}, expected "
                                 f"{sym} = {list(want)}")
    if arr.dtype.kind != kind:
        raise DatasetError(path, f"array {name!r} has dtype {arr.dtype}, expected floating point")


# ----------------------------------------------------------------------------- atomic I/O


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> str:
    """Atomically write an uncompressed npz; return its SHA-256."""
    io.atomic_write(path, lambda tmp: np.savez(
        tmp, **{k: np.ascontiguousarray(v) for k, v in arrays.items()}))
    return _sha256(path)


def save_dataset(ds: TrajectoryDataset, directory: str | os.PathLike[str],
                 overwrite: bool = False) -> Path:
    """Write ``ds`` to ``directory`` atomically; return the directory.

    A new dataset is written into a temporary sibling directory that is renamed into
    place, so the target either does not exist or is complete. An existing dataset is
    refused unless ``overwrite``; then the npz and the manifest are each replaced
    atomically (npz first: until the new manifest lands, the checksum mismatch makes
    loading fail loudly rather than pair new arrays with old ids). Labels, ratings and
    videos already in the directory are left alone — remove them yourself if they
    belong to the old trajectories.
    """
    directory = Path(directory)
    validate(ds, directory, check_hash=False)
    if (directory / MANIFEST).exists() and not overwrite:
        raise DatasetError(directory, "a dataset already exists here (pass overwrite=True to "
                                      "replace its trajectories)")
    man = dict(ds.manifest)
    if not directory.exists():
        def fill(tmpdir: Path) -> None:
            man["trajectories_sha256"] = _write_npz(tmpdir / TRAJECTORIES, ds.arrays)
            io.write_json(tmpdir / MANIFEST, man, indent=1)

        io.publish_dir(directory, fill)
        return directory
    man["trajectories_sha256"] = _write_npz(directory / TRAJECTORIES, ds.arrays)
    io.write_json(directory / MANIFEST, man, indent=1)
    return directory


def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check ``manifest.json`` alone (cheap; no arrays)."""
    path = Path(directory) / MANIFEST
    if not path.exists():
        raise DatasetError(path, "missing — is this a dataset directory?")
    try:
        man = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(path, f"not valid JSON ({e}); the file is corrupt or truncated")\
            from None
    validate_manifest(man, path)
    return man


def load_dataset(directory: str | os.PathLike[str], check_hash: bool = True) -> TrajectoryDataset:
    """Load and fully validate a dataset directory.

    Raises :class:`DatasetError` naming the file for: a missing or unparsable
    manifest, a missing, truncated or corrupt npz, arrays whose names, shapes or
    dtypes differ from the manifest or the format, and (``check_hash``) an npz whose
    SHA-256 differs from the manifest's — i.e. arrays from another collection.
    """
    directory = Path(directory)
    man = read_manifest(directory)
    npz_path = directory / TRAJECTORIES
    if not npz_path.exists():
        raise DatasetError(npz_path, "missing")
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            for k in z.files:
                arrays[k] = z[k]
    except (zipfile.BadZipFile, EOFError, OSError) as e:
        raise DatasetError(npz_path, f"corrupt or truncated npz ({e})") from None
    except ValueError as e:
        raise DatasetError(npz_path, f"unreadable array ({e}); corrupt, truncated or "
                                     f"contains pickled objects") from None
    ds = TrajectoryDataset(manifest=man, arrays=arrays)
    validate(ds, npz_path, check_hash=check_hash)
    if check_hash:
        digest = _sha256(npz_path)
        if digest != man["trajectories_sha256"]:
            raise DatasetError(npz_path, f"SHA-256 {digest[:12]}… does not match the manifest's "
                                         f"{str(man['trajectories_sha256'])[:12]}… (modified, "
                                         f"or from another collection)")
    return ds


# ----------------------------------------------------------------------------- pairs


@dataclasses.dataclass(frozen=True)
class Pair:
    """Two trajectories to compare. ``a``/``b`` are the canonical order; a page may swap."""

    pair_id: str
    a: str
    b: str


def save_pairs(directory: str | os.PathLike[str], pairs: Sequence[Pair],
               meta: Mapping[str, Any] | None = None, overwrite: bool = False) -> Path:
    """Atomically write ``pairs.json`` after checking the pairs against the manifest.

    Refuses to replace an existing, different pairing unless ``overwrite``, because
    labels refer to pair ids and a new pairing would silently re-mean them.
    """
    directory = Path(directory)
    path = directory / PAIRS
    man = read_manifest(directory)
    _validate_pairs(pairs, man["ids"], path)
    if path.exists() and not overwrite:
        old = load_pairs(directory)
        if list(old) != list(pairs):
            raise DatasetError(path, "a different pairing already exists (labels refer to its "
                                     "pair ids); pass overwrite=True to replace it")
    obj: dict[str, Any] = {"format_version": FORMAT_VERSION}
    obj.update(dict(meta or {}))
    obj["pairs"] = [{"pair_id": p.pair_id, "a": p.a, "b": p.b} for p in pairs]
    io.write_json(path, obj, indent=1)
    return path


def load_pairs(directory: str | os.PathLike[str]) -> list[Pair]:
    """Read and check ``pairs.json`` (ids exist in the manifest, unique pair ids)."""
    directory = Path(directory)
    path = directory / PAIRS
    if not path.exists():
        raise DatasetError(path, "missing (make one with python -m train.label_sim or "
                                 "train.pairs.random_pairs)")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(path, f"not valid JSON ({e}); corrupt or truncated") from None
    if not isinstance(obj, dict) or obj.get("format_version") != FORMAT_VERSION:
        raise DatasetError(path, f"expected an object with format_version {FORMAT_VERSION}")
    raw = obj.get("pairs")
    if not isinstance(raw, list):
        raise DatasetError(path, "'pairs' must be a list")
    pairs = []
    for i, p in enumerate(raw):
        if not isinstance(p, dict) or not all(isinstance(p.get(k), str)
                                              for k in ("pair_id", "a", "b")):
            raise DatasetError(path, f"pair #{i} must have string pair_id, a and b: {p!r}")
        pairs.append(Pair(p["pair_id"], p["a"], p["b"]))
    _validate_pairs(pairs, read_manifest(directory)["ids"], path)
    return pairs


def _validate_pairs(pairs: Sequence[Pair], ids: Sequence[str], path: Path) -> None:
    known = set(ids)
    seen: set[str] = set()
    for p in pairs:
        if not _PAIR_ID.match(p.pair_id):
            raise DatasetError(path, f"bad pair id {p.pair_id!r} (want p00000 style)")
        if p.pair_id in seen:
            raise DatasetError(path, f"pair id {p.pair_id} is repeated")
        seen.add(p.pair_id)
        for t in (p.a, p.b):
            if t not in known:
                raise DatasetError(path, f"pair {p.pair_id} refers to {t!r}, which is not in "
                                         f"the dataset's manifest")
        if p.a == p.b:
            raise DatasetError(path, f"pair {p.pair_id} compares {p.a} with itself")


# ----------------------------------------------------------------------------- synthetic data


def synthetic_dataset(n: int = 16, horizon: int = 40, seed: int = 0, obs_size: int = 12,
                      nq: int = 10, name: str = "synthetic") -> TrajectoryDataset:
    """A small dataset of plausible fake trajectories, for tests and for building
    downstream code before (or without) the simulator.

    Each trajectory is one of four behaviours — ``lift`` (grasp, carry, place),
    ``push`` (drag along the table), ``knock`` (cup tips over), ``idle`` (wander, cup
    untouched) — with a random amount of jitter, so preference scores spread out the
    way real rollouts' should. Positions are metres in a table frame; the goal is
    ~0.3 m from the cup.
    """
    rng = np.random.default_rng(seed)
    t1 = horizon + 1
    s = np.linspace(0.0, 1.0, t1)[:, None]
    arrs: dict[str, list[np.ndarray]] = {k: [] for k in (
        "obs", "actions", "qpos", "cup_pos", "cup_up", "gripper_pos", "goal_pos", "grasped",
        "success", "reward_distance", "reward_success")}
    kinds = ("lift", "push", "knock", "idle")
    sources = []
    for i in range(n):
        kind = kinds[i % 4] if n >= 4 else kinds[int(rng.integers(4))]
        sources.append(f"synthetic:{kind}")
        jitter = float(rng.uniform(0.0, 0.004))
        cup0 = np.array([0.6, 0.0, 0.05]) + rng.normal(0, 0.02, 3) * [1, 1, 0]
        goal = cup0 + np.array([0.0, 0.3, 0.0]) + rng.normal(0, 0.02, 3) * [1, 1, 0]
        grip0 = cup0 + np.array([-0.2, -0.1, 0.15])
        cup = np.repeat(cup0[None], t1, 0)
        up = np.tile([0.0, 0.0, 1.0], (t1, 1))
        grasped = np.zeros(t1)
        reach = np.clip(s * 3, 0, 1)
        grip = grip0 + reach * (cup0 - grip0)
        move = np.clip(s * 3 - 1, 0, 1)  # 0 until 1/3, 1 after 2/3
        frac = float(rng.uniform(0.6, 1.0))
        if kind == "lift":
            lift = np.sin(np.pi * move) * 0.1
            cup = cup0 + frac * move * (goal - cup0) + lift * [0, 0, 1]
            grip = np.where(s < 1 / 3, grip, cup)
            grasped = ((s[:, 0] >= 1 / 3) & (s[:, 0] < 0.9)).astype(float)
        elif kind == "push":
            cup = cup0 + frac * move * (goal - cup0)
            grip = np.where(s < 1 / 3, grip, cup - [0, 0.04, 0])
        elif kind == "knock":
            tip = np.clip((s[:, 0] - 0.4) * 10, 0, 1)
            ang = tip * np.pi / 2
            up = np.stack([np.zeros(t1), np.sin(ang), np.cos(ang)], -1)
            cup = cup0 + tip[:, None] * [0.0, 0.05, -0.02]
        else:
            grip = grip0 + rng.normal(0, 0.05, (t1, 3)).cumsum(0) * 0.2
        grip = grip + rng.normal(0, jitter, (t1, 3))
        dist = np.linalg.norm((cup - goal)[:, :2], axis=-1)
        success = ((dist[1:] < 0.05) & (up[1:, 2] > 0.9)).astype(float)
        actions = np.clip(np.diff(grip, axis=0).repeat(2, -1) * 20
                          + rng.normal(0, jitter * 50, (horizon, 6)), -1, 1)
        qpos = np.concatenate([grip, cup, up, np.zeros((t1, max(nq - 9, 0)))], -1)[:, :nq]
        obs = np.concatenate([grip, cup, goal[None].repeat(t1, 0), up,
                              np.zeros((t1, max(obs_size - 12, 0)))], -1)[:, :obs_size]
        for k, v in (("obs", obs), ("actions", actions), ("qpos", qpos), ("cup_pos", cup),
                     ("cup_up", up), ("gripper_pos", grip), ("goal_pos", goal),
                     ("grasped", grasped), ("success", success),
                     ("reward_distance", -dist[1:]), ("reward_success", success)):
            arrs[k].append(np.asarray(v, dtype=np.float32))
    seeds = np.random.SeedSequence(seed).generate_state(n).tolist()
    return make_dataset({k: np.stack(v) for k, v in arrs.items()}, {
        "name": name, "seeds": seeds, "policy_sources": sources,
        "env_config": {"synthetic": True, "episode_length": horizon, "control_dt": 0.1},
        "policies": {"synthetic": {"kind": "synthetic"}}})
