"""Several runs of a study at once, each in a process of its own (``--jobs=N``).

Why processes on one GPU: a single SAC run at the GPU preset's 1024 envs leaves the
card idle between its small kernels (the env steps 4x the envs in 1.6x the time,
BENCHMARKS.md), and a second process fills those gaps. Each worker is the study's own
command restricted to one run (``--only=NAME``), so a run trains exactly as it does in a
sequential call; its output goes to ``<root>/logs/NAME.log``.

The scheduler is here and knows nothing of what a run is: the study gives it the runs
in priority order, what each needs finished first, and the command line of each.
"""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

# A run whose prerequisite failed is never started; its status says so.
NOT_STARTED = -1000


class RunsFailed(Exception):
    """Some runs of a parallel call did not finish (the others did and are reported)."""


class Process(Protocol):
    def poll(self) -> int | None: ...
    def terminate(self) -> None: ...
    def kill(self) -> None: ...
    def wait(self, timeout: float | None = None) -> int: ...


@dataclasses.dataclass(frozen=True)
class Outcome:
    """How one run ended: ``status`` is its exit status (0: finished) or `NOT_STARTED`;
    ``seconds`` its wall-clock from start to exit."""
    status: int
    seconds: float = 0.0
    why: str = ""


def start_process(argv: Sequence[str], log: Path, env: Mapping[str, str] | None = None
                  ) -> subprocess.Popen[Any]:
    """Start ``argv`` with stdout and stderr appended to ``log``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as f:
        return subprocess.Popen(list(argv), stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=None if env is None else dict(env))


def run(names: Sequence[str], needs: Mapping[str, Sequence[str]], jobs: int,
        start: Callable[[str], Process], log: Callable[[str], None],
        on_exit: Callable[[str, Outcome], None] = lambda name, outcome: None,
        poll_s: float = 1.0, clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep) -> dict[str, Outcome]:
    """Run ``names`` at most ``jobs`` at a time, each once everything it ``needs`` (among
    ``names``) has finished; among the ready ones, the earliest in ``names`` first.

    A run whose prerequisite failed is not started. SIGTERM (a time limit's ``timeout``)
    and KeyboardInterrupt stop every worker before this returns or raises, so none
    outlives the study's command. Returns each run's `Outcome`.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    unknown = {n: [d for d in needs.get(n, ()) if d not in names] for n in names}
    if any(unknown.values()):
        raise ValueError(f"prerequisites outside the runs: {unknown}")
    pending = list(names)
    running: dict[str, tuple[Process, float]] = {}
    done: dict[str, Outcome] = {}

    def stop(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        while pending or running:
            for name, (proc, t0) in list(running.items()):
                status = proc.poll()
                if status is not None:
                    del running[name]
                    done[name] = Outcome(status, clock() - t0)
                    on_exit(name, done[name])
            for name in list(pending):
                failed = [d for d in needs.get(name, ()) if d in done and done[d].status]
                if failed:
                    pending.remove(name)
                    done[name] = Outcome(NOT_STARTED, why=f"{', '.join(failed)} failed")
                    on_exit(name, done[name])
            for name in list(pending):
                if len(running) >= jobs:
                    break
                if all(d in done for d in needs.get(name, ())):
                    pending.remove(name)
                    running[name] = (start(name), clock())
                    log(f"{name}: started ({len(running)} running, {len(pending)} waiting)")
            if pending and not running:
                raise ValueError(f"runs that need each other: {pending}")
            if running:
                sleep(poll_s)
    finally:
        for proc, _ in running.values():
            proc.terminate()
        for proc, _ in running.values():
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        signal.signal(signal.SIGTERM, previous)
    return done
