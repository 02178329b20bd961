"""Label files: round trip, append survives, malformed lines are named, views."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from train.labels import (
    LabelFormatError,
    PreferenceLabel,
    Rating,
    append_records,
    latest_per_pair,
    pairwise_view,
    per_trajectory_view,
    read_labels,
    read_ratings,
)

T0, T1 = "2024-05-01T10:00:00.000Z", "2024-05-01T10:00:12.500Z"


def pref(pair: str = "p00000", left: str = "t00000", right: str = "t00001",
         label: str = "left", who: str = "sim:r00") -> PreferenceLabel:
    return PreferenceLabel(pair_id=pair, left=left, right=right, label=label,  # type: ignore[arg-type]
                           labeller=who, source=who.split(":")[0],  # type: ignore[arg-type]
                           shown_at=T0, answered_at=T1)


def test_round_trip_both_kinds(tmp_path: Path) -> None:
    path = tmp_path / "labels" / "a.jsonl"
    recs = [pref(), pref("p00001", "t00003", "t00002", "tie", "human:alice"),
            Rating(traj_id="t00004", rating=5, labeller="human:bob", source="human",
                   answered_at=T1, shown_at=None)]
    assert append_records(path, recs) == 3
    assert read_labels(path) == recs[:2]
    assert read_ratings(path.parent) == recs[2:]
    line = json.loads(path.read_text().splitlines()[0])
    assert list(line)[:3] == ["format_version", "kind", "pair_id"]


def test_append_keeps_earlier_records(tmp_path: Path) -> None:
    path = tmp_path / "l.jsonl"
    append_records(path, [pref()])
    append_records(path, [pref("p00001", label="right")])
    assert [r.label for r in read_labels(path)] == ["left", "right"]


def test_append_after_a_torn_last_line_does_not_merge(tmp_path: Path) -> None:
    path = tmp_path / "l.jsonl"
    append_records(path, [pref()])
    with open(path, "a") as f:
        f.write('{"format_version": 1, "kind": "pref')  # a crash mid-write
    append_records(path, [pref("p00001")])
    with pytest.raises(LabelFormatError) as e:
        read_labels(path)
    assert e.value.line == 2 and str(path) in str(e.value)
    assert json.loads(path.read_text().splitlines()[2])["pair_id"] == "p00001"


@pytest.mark.parametrize("bad, words", [
    ("not json", "not valid JSON"),
    ('{"format_version": 1, "kind": "preference"}', "missing"),
    (json.dumps({**pref().to_json(), "label": "up"}), "label"),
    (json.dumps({**pref().to_json(), "format_version": 2}), "format_version"),
    (json.dumps({**pref().to_json(), "labeller": "human:x"}), "labeller"),
    (json.dumps({**pref().to_json(), "answered_at": "yesterday"}), "timestamp"),
    (json.dumps({**pref().to_json(), "answered_at": "2024-05-01T10:00:00"}), "UTC"),
    (json.dumps({"format_version": 1, "kind": "rating", "traj_id": "t00001", "rating": 6,
                 "labeller": "sim:r0", "source": "sim", "shown_at": None,
                 "answered_at": T1}), "rating"),
])
def test_malformed_line_named_with_file_and_line(tmp_path: Path, bad: str, words: str) -> None:
    path = tmp_path / "l.jsonl"
    append_records(path, [pref(), pref("p00001")])
    with open(path, "a") as f:
        f.write(bad + "\n")
    with pytest.raises(LabelFormatError) as e:
        read_labels(tmp_path)
    assert f"{path}:3:" in str(e.value)
    assert words in str(e.value)


def test_invalid_record_refused_before_writing(tmp_path: Path) -> None:
    path = tmp_path / "l.jsonl"
    with pytest.raises(LabelFormatError):
        append_records(path, [pref().to_json(), {**pref().to_json(), "label": "both"}])
    assert not path.exists()


def test_extra_keys_are_kept(tmp_path: Path) -> None:
    path = tmp_path / "l.jsonl"
    append_records(path, [{**pref().to_json(), "response_ms": 1234}])
    (lab,) = read_labels(path)
    assert lab.extra == {"response_ms": 1234}
    assert lab.to_json()["response_ms"] == 1234


def test_views_drop_skips_and_follow_what_was_shown() -> None:
    labels = [pref("p00000", "t00001", "t00000", "left"),      # t00001 preferred
              pref("p00001", "t00002", "t00003", "right"),     # t00003 preferred
              pref("p00002", "t00004", "t00005", "tie"),
              pref("p00003", "t00006", "t00007", "skip")]
    view = pairwise_view(labels)
    assert len(view) == 3 and view.mu == (1.0, 0.0, 0.5)
    assert view.first == ("t00001", "t00002", "t00004")
    assert len(pairwise_view(labels, include_ties=False)) == 2
    assert per_trajectory_view(labels) == {"t00000": False, "t00001": True,
                                           "t00002": False, "t00003": True}


def test_latest_per_pair_keeps_last_answer_per_labeller() -> None:
    labels = [pref(label="left"), pref(label="right"), pref(label="tie", who="sim:r01")]
    kept = latest_per_pair(labels)
    assert [(k.labeller, k.label) for k in kept] == [("sim:r00", "right"), ("sim:r01", "tie")]


def test_a_labelling_teams_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """pairs.json made without simulated labels; labels checked against it, the first
    bad one named by file and line; the trainer prints what it dropped."""
    from common import io
    from train import pairs as P
    from train.dataset import load_pairs, save_dataset, synthetic_dataset
    from train.labels import LabelFormatError, PreferenceLabel, append_records, check_against_pairs
    from train.reward.cli import main as reward_main

    ds_dir = tmp_path / "team"
    save_dataset(synthetic_dataset(n=16, horizon=8, name="team"), ds_dir)
    assert P.main([f"--dataset={ds_dir}", "--seed=3"]) == 0
    pairs = load_pairs(ds_dir)
    assert len(pairs) == 8 and not (ds_dir / "labels").exists()  # no simulated labels
    now = io.iso_ms()

    def lab(p, label="left", who="human:ann", **kw):
        return PreferenceLabel(pair_id=p.pair_id, left=kw.get("left", p.a),
                               right=kw.get("right", p.b), label=label, labeller=who,
                               source="human", answered_at=now)

    good = [lab(p, "left" if i % 2 else "right") for i, p in enumerate(pairs)]
    good += [lab(pairs[0], "tie"), lab(pairs[1], "skip", who="human:bob")]
    append_records(ds_dir / "labels" / "human_ann.jsonl", good)
    table = {p.pair_id: (p.a, p.b) for p in pairs}
    check_against_pairs(ds_dir / "labels", table, "pairs.json")  # all fine
    bad = ds_dir / "labels" / "human_cy.jsonl"
    append_records(bad, [lab(pairs[2]), lab(pairs[3], left=pairs[4].a)])
    with pytest.raises(LabelFormatError, match=r"human_cy\.jsonl:2.*compares"):
        check_against_pairs(ds_dir / "labels", table, "pairs.json")
    assert reward_main([f"--dataset={ds_dir}", f"--out={tmp_path / 'rm'}"]) == 1
    assert "human_cy.jsonl:2" in capsys.readouterr().err
    bad.unlink()
    assert reward_main([f"--dataset={ds_dir}", f"--out={tmp_path / 'rm'}",
                        "--max_epochs=2", "--model.ensemble=1"]) == 0
    out = capsys.readouterr().out
    assert "10 records: 1 superseded by a later answer, 1 skips, 1 ties (dropped)" in out, out
