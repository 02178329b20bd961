"""Every measured number the README and results/*/README.md report comes from a
committed results file, and is checked against it here.

A section of results names its sources in a comment under its heading (for a results
README, anywhere in the file):

    <!-- numbers from: results/paper_h200/results.json results/paper_h200/report.md -->

Each number in that section (a decimal, a percentage, or an integer of 10 or more;
code spans, link targets and comments aside) must appear in one of the sources: as
text in a text source, or as a JSON value in one of the usual renderings (0.855 ->
85.5%, 16384 -> 16,384, 422123 -> 422k).  A typed-in number with no file behind it
fails here.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SOURCES = re.compile(r"<!--\s*numbers from:\s*(.*?)\s*-->", re.S)
# A number: optional sign (only where it cannot be a range's dash), digits with
# thousands separators, decimals, an exponent, then an optional k/M/% unit.
NUMBER = re.compile(r"(?:(?<=[\s(=])[-\u2212])?(?<![\w.])(?:\d{1,3}(?:,\d{3})+|\d+)"
                    r"(?:\.\d+)?(?:e-?\d+)?(?:[kM%](?![\w]))?(?![\w])")


def _numbers(text: str, every: bool = False) -> list[str]:
    """The numbers a text reports (``every``: all of them, as a source)."""
    if not every:
        text = SOURCES.sub(" ", text)
        text = re.sub(r"<!--.*?-->", " ", text, flags=re.S)
        # A goal is not a measurement: "target 300k", "target <= 10%".
        text = re.sub(r"targets? (?:of |is |<= |>= |< |> )?\S+", " ", text)
        text = re.sub(r"`[^`\n]*`", " ", text)
        text = re.sub(r"\]\([^)]*\)", "]", text)
        text = re.sub(r"(?m)^    .*$", " ", text)  # indented code blocks
    out = []
    for m in NUMBER.finditer(text):
        tok = _norm(m.group(0))
        bare = tok.rstrip("kM")
        if every or "%" in m.group(0) or "." in bare or "e" in bare or abs(float(bare)) >= 10:
            out.append(tok)
    return out


def _norm(tok: str) -> str:
    return tok.replace("\u2212", "-").replace(",", "").rstrip("%")


def _renderings(v: float) -> set[str]:
    """How a report may print ``v``: as is, as a percentage, in thousands or millions,
    in minutes (from seconds), in millimetres (from metres); 0-3 decimals; either sign
    (a drop of 2.4 mm is stored as -0.0024)."""
    if not math.isfinite(v):
        return set()
    out = set()
    for x in (v, -v):
        for scale, unit in ((1, ""), (100, ""), (1e-3, "k"), (1e-6, "M"), (1 / 60, ""),
                            (1e3, "")):
            y = x * scale
            for nd in range(4):
                out.add(f"{y:.{nd}f}{unit}")
        out.add(f"{x:.1e}".replace("e-0", "e-").replace("e+0", "e"))
    if float(v).is_integer():
        out.add(str(int(v)))
    return out


def _json_numbers(obj) -> list[float]:
    if isinstance(obj, bool):
        return []
    if isinstance(obj, (int, float)):
        return [float(obj)]
    if isinstance(obj, dict):
        return [x for v in obj.values() for x in _json_numbers(v)]
    if isinstance(obj, list):
        return [x for v in obj for x in _json_numbers(v)]
    return []


def _source_values(paths: list[str]) -> set[str]:
    values: set[str] = set()
    for rel in paths:
        path = REPO / rel
        assert path.is_file(), f"named source {rel} is not a committed file"
        if path.suffix in (".json", ".jsonl"):
            lines = path.read_text().splitlines() if path.suffix == ".jsonl" else [
                path.read_text()]
            for line in lines:
                if line.strip():
                    for v in _json_numbers(json.loads(line)):
                        values |= _renderings(v)
        else:
            for tok in _numbers(path.read_text(), every=True):
                values.add(tok)
                values |= _renderings(float(tok.rstrip("kM")) * (
                    1e3 if tok.endswith("k") else 1e6 if tok.endswith("M") else 1))
    return values


def _sections(md: str) -> list[tuple[str, str]]:
    """(heading, text) for each ### section under '## Results so far'."""
    start = md.index("## Results so far")
    end = md.find("\n## ", start + 1)
    body = md[start:end if end > 0 else len(md)]
    parts = re.split(r"(?m)^(### .*)$", body)
    return list(zip(parts[1::2], parts[2::2], strict=True))


def _check(name: str, text: str) -> None:
    found = SOURCES.findall(text)
    numbers = _numbers(text)
    if not numbers:
        return
    assert found, f"{name}: reports numbers ({', '.join(numbers[:5])}...) but names no source"
    values = _source_values(" ".join(found).split())
    missing = [n for n in numbers if n not in values]
    assert not missing, f"{name}: not in its sources {found}: {missing}"


@pytest.mark.parametrize("heading, text", _sections((REPO / "README.md").read_text()),
                         ids=lambda x: x[:40] if x.startswith("###") else "")
def test_readme_results_come_from_results_files(heading, text):
    _check(f"README.md {heading}", text)


@pytest.mark.parametrize("path", sorted(REPO.glob("results/*/README.md")),
                         ids=lambda p: p.parent.name)
def test_results_readmes_come_from_their_files(path):
    _check(str(path.relative_to(REPO)), path.read_text())


def test_the_checker_catches_a_typed_in_number(tmp_path):
    with pytest.raises(AssertionError, match=r"\['97.3'\]"):
        _check("example", "<!-- numbers from: results/paper_h200/timing.json -->\n"
                          "success 97.3% in 7.4 min")
