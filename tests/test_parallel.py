"""`study.parallel`'s scheduler, with fake processes on a fake clock: the job cap, the
order, prerequisites (a failed one stops what needs it) and that no worker outlives it.
The study through real worker processes: tests/test_pipeline.py."""

from __future__ import annotations

import pytest

from study import parallel


class Fake:
    """A process that exits with ``status`` after ``polls`` polls."""

    def __init__(self, name: str, status: int, polls: int, world: World) -> None:
        self.name, self.status, self.left, self.world = name, status, polls, world
        self.terminated = False

    def poll(self) -> int | None:
        if self.terminated:
            return -15
        self.left -= 1
        return self.status if self.left <= 0 else None

    def terminate(self) -> None:
        self.terminated = True

    def kill(self) -> None:
        self.terminated = True

    def wait(self, timeout: float | None = None) -> int:
        return -15


class World:
    """Starts fakes and records, at every start, which runs are running."""

    def __init__(self, status: dict[str, int] | None = None, polls: dict[str, int] | None = None):
        self.status, self.polls = status or {}, polls or {}
        self.procs: dict[str, Fake] = {}
        self.starts: list[tuple[str, list[str]]] = []

    def start(self, name: str) -> Fake:
        running = [n for n, p in self.procs.items() if p.left > 0 and not p.terminated]
        self.starts.append((name, running))
        self.procs[name] = Fake(name, self.status.get(name, 0), self.polls.get(name, 2), self)
        return self.procs[name]


def _run(world: World, names, needs, jobs, **kw):
    return parallel.run(names, needs, jobs, world.start, log=lambda msg: None,
                        sleep=lambda s: None, **kw)


def test_at_most_jobs_at_once_in_the_given_order():
    world = World(polls={"a": 5, "b": 2, "c": 2, "d": 2})
    out = _run(world, ["a", "b", "c", "d"], {}, jobs=2)
    assert [s for s, _ in world.starts] == ["a", "b", "c", "d"]
    # At each start at most one other was running, and at some start one was.
    assert max(len(r) for _, r in world.starts) == 1
    assert all(o.status == 0 for o in out.values()) and set(out) == {"a", "b", "c", "d"}


def test_a_run_waits_for_what_it_needs_and_others_fill_the_slots():
    world = World(polls={"base": 4, "ft": 1, "x": 1, "y": 1})
    _run(world, ["base", "ft", "x", "y"], {"ft": ("base",)}, jobs=3)
    order = [s for s, _ in world.starts]
    assert order.index("ft") > order.index("x")  # x and y started while base ran
    ft_start = dict(world.starts)["ft"]
    assert "base" not in ft_start


def test_a_failed_prerequisite_stops_what_needs_it_not_the_rest():
    world = World(status={"base": 1})
    ended = {}
    out = _run(world, ["base", "ft", "ft2", "x"], {"ft": ("base",), "ft2": ("ft",)}, jobs=2,
               on_exit=lambda n, o: ended.setdefault(n, o))
    assert out["base"].status == 1 and out["x"].status == 0
    assert out["ft"].status == parallel.NOT_STARTED and "base failed" in out["ft"].why
    assert out["ft2"].status == parallel.NOT_STARTED and "ft failed" in out["ft2"].why
    assert {s for s, _ in world.starts} == {"base", "x"}
    assert set(ended) == {"base", "ft", "ft2", "x"}


def test_bad_plans_are_refused():
    with pytest.raises(ValueError, match="outside"):
        _run(World(), ["a"], {"a": ("b",)}, jobs=1)
    with pytest.raises(ValueError, match="need each other"):
        _run(World(), ["a", "b"], {"a": ("b",), "b": ("a",)}, jobs=2)
    with pytest.raises(ValueError, match="jobs"):
        _run(World(), ["a"], {}, jobs=0)


def test_no_worker_outlives_an_interrupted_scheduler():
    world = World(polls={"a": 100, "b": 100})

    def on_exit(name, outcome):
        raise AssertionError("nothing ends on its own here")

    calls = []

    def sleep(s):
        calls.append(s)
        if len(calls) == 3:
            raise KeyboardInterrupt  # as SIGTERM does, through SystemExit

    with pytest.raises(KeyboardInterrupt):
        parallel.run(["a", "b"], {}, 2, world.start, log=lambda m: None, on_exit=on_exit,
                     sleep=sleep)
    assert all(p.terminated for p in world.procs.values())
