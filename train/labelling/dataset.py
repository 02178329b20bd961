"""What the labelling page needs of a dataset (ids and videos), and the sides a
labeller sees."""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Mapping
from pathlib import Path

from train.dataset import DatasetError, Pair, load_pairs, read_manifest


@dataclasses.dataclass(frozen=True)
class LabelDataset:
    """What the page needs of a dataset: ids and the videos folder, nothing heavier.

    The server never loads ``trajectories.npz``: a labelling session must start in a
    second and must not need JAX. Manifest and pairs are read and checked by
    :mod:`train.dataset`, the one owner of the format.
    """

    root: Path  # resolved
    name: str
    pairs: tuple[Pair, ...]
    traj_ids: tuple[str, ...]
    _pair_index: Mapping[str, Pair] = dataclasses.field(repr=False, compare=False,
                                                        default_factory=dict)
    _traj_set: frozenset[str] = dataclasses.field(repr=False, compare=False,
                                                  default=frozenset())

    @property
    def videos_dir(self) -> Path:
        return self.root / "videos"

    def pair(self, pair_id: str) -> Pair | None:
        return self._pair_index.get(pair_id)

    def has_traj(self, traj_id: str) -> bool:
        return traj_id in self._traj_set

    def video_url(self, video_id: str) -> str:
        return f"/videos/{video_id}.mp4"


def load_label_dataset(path: str | os.PathLike[str], mode: str | None = "pairs") -> LabelDataset:
    """Read manifest.json and pairs.json of a dataset and check its videos for ``mode``.

    ``mode=None`` checks no videos (export). Missing videos are refused at start-up,
    not discovered by a labeller halfway through a session.
    """
    given = Path(path)
    if not given.is_dir():
        raise DatasetError(given, "no such dataset directory")
    root = given.resolve()
    manifest = read_manifest(root)
    pairs = tuple(load_pairs(root))
    traj_ids = tuple(manifest["ids"])
    name = str(manifest.get("name") or root.name)
    ds = LabelDataset(root, name, pairs, traj_ids, {p.pair_id: p for p in pairs},
                      frozenset(traj_ids))
    if mode is not None:
        _check_videos(ds, mode)
    return ds


def _check_videos(ds: LabelDataset, mode: str) -> None:
    vdir = ds.videos_dir.resolve()
    if not vdir.is_relative_to(ds.root):
        raise DatasetError(ds.videos_dir, f"points outside the dataset; the server only "
                                          f"serves files inside {ds.root}")
    if mode == "pairs":
        if not ds.pairs:
            raise DatasetError(ds.root / "pairs.json", "no pairs to label")
        needed = list(dict.fromkeys(t for p in ds.pairs for t in (p.a, p.b)))
    else:
        if not ds.traj_ids:
            raise DatasetError(ds.root / "manifest.json", "no trajectories to rate")
        needed = list(ds.traj_ids)
    missing = [t for t in needed if not (vdir / f"{t}.mp4").is_file()]
    if missing:
        shown = ", ".join(f"{t}.mp4" for t in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise DatasetError(vdir, f"{len(missing)} of {len(needed)} videos missing ({shown}); "
                                 f"render the dataset's videos first")


def sides(labeller: str, pair: Pair) -> tuple[str, str]:
    """(left, right) trajectory ids that ``labeller`` sees for ``pair``.

    A pure function of both ids (a hash, not a random draw) so that a reload, a second tab
    or a restarted server shows the same sides without storing anything, while different
    labellers see different sides and a position bias averages out.
    """
    digest = hashlib.sha256(f"{labeller}\x00{pair.pair_id}".encode()).digest()
    return (pair.b, pair.a) if digest[0] & 1 else (pair.a, pair.b)
