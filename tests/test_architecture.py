"""The code's shape: packages are layers whose imports go one way, and the README's
layout section lists what the tree holds.

The layers, bottom to top (docs/ARCHITECTURE.md): common -> mjx_stretch -> models ->
train -> eval -> study.  A module may import its own package and those below it,
never one above; inside train, RL (sac/, run_dir, distributed) knows nothing of human
feedback or reward training.  No module imports, even inside a function, a module
that imports it back.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYERS = ["common", "mjx_stretch", "models", "train", "eval", "study"]
RL = {"train.sac", "train.run_dir", "train.distributed", "train.toy_envs"}
RL_PACKAGES = ("train.sac",)  # and every module inside them (train.sac.config, ...)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in LAYERS:
        for f in sorted((REPO / pkg).rglob("*.py")):
            parts = f.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = f
    return out


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """Project modules ``path`` imports anywhere in it (top level or in a function)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: _imports(p, mods) - {m} for m, p in mods.items()}


def _layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def _upward(graph: dict[str, set[str]]) -> list[str]:
    return [f"{m} -> {d}" for m, deps in sorted(graph.items()) for d in sorted(deps)
            if _layer(d) > _layer(m)]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if d.startswith(m + "."):  # a package importing its own submodule
                continue
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    return cycles


def test_no_import_goes_up_a_layer():
    up = _upward(_graph())
    assert not up, "imports that go up a layer:\n  " + "\n  ".join(up)


def _rl(module: str) -> bool:
    return module in RL or module.startswith(tuple(f"{p}." for p in RL_PACKAGES))


def test_rl_knows_nothing_of_feedback_or_reward_training():
    graph = _graph()
    assert {"train.sac.config", "train.sac.loop"} <= {m for m in graph if _rl(m)}
    bad = [f"{m} -> {d}" for m, deps in graph.items() if _rl(m)
           for d in sorted(deps) if d.startswith("train.") and not _rl(d)]
    assert not bad, "\n  ".join(bad)


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles:\n  " + "\n  ".join(" -> ".join(c) for c in cycles)


def test_the_checks_find_what_they_look_for():
    """Not vacuous: the parser sees real imports, and the checks flag a planted cycle
    and a planted upward import."""
    graph = _graph()
    assert "train.sac" in graph["eval.evaluate"] and "mjx_stretch.env" in graph["study.rlhf"]
    planted = {**graph, "train.sac": graph["train.sac"] | {"eval.evaluate"}}
    assert _upward(planted) == ["train.sac -> eval.evaluate"]
    assert any(c[0] == c[-1] and "train.sac" in c for c in _cycles(planted))


def _readme_layout() -> str:
    md = (REPO / "README.md").read_text()
    block = md[md.index("## Layout"):]
    return block[block.index("```") + 3:block.index("```", block.index("```") + 3)]


def test_readme_layout_matches_the_tree():
    text = _readme_layout()
    rows: dict[str, str] = {}
    folder = None
    for line in text.splitlines():
        m = re.match(r"^(\w+)/\s+(.*)$", line)
        if m:
            folder = m.group(1)
            rows[folder] = m.group(2)
        elif folder and line.strip():
            rows[folder] += " " + line.strip()
    assert set(LAYERS) <= set(rows), f"layout misses packages: {set(LAYERS) - set(rows)}"
    for folder, desc in rows.items():
        assert (REPO / folder).is_dir(), f"README layout lists {folder}/, which does not exist"
        listed = set(re.findall(r"([\w/]+\.(?:py|md|xml))", desc))
        for name in listed:
            hits = list((REPO / folder).rglob(Path(name).name)) or (REPO / name).exists()
            assert hits, f"README layout lists {folder}/{name}, which does not exist"
        if folder in LAYERS:
            present = {f.name for f in (REPO / folder).glob("*.py") if f.name != "__init__.py"}
            missing = sorted(present - {Path(n).name for n in listed})
            assert not missing, f"README layout omits {folder}/: {missing}"
            subpkgs = {d.name for d in (REPO / folder).iterdir()
                       if (d / "__init__.py").exists()}
            assert all(f"{s}/" in desc for s in subpkgs), (folder, subpkgs)
