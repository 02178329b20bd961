"""Multi-process (multi-host) start-up: one SAC run over the devices of several processes.

JAX runs a program over several machines "multi-controller": every process runs the
same Python program, `jax.distributed.initialize` connects them through a
coordinator (process 0), and afterwards ``jax.devices()`` lists the devices of *all*
processes while ``jax.local_devices()`` lists this process's own.  `train.sac`
builds its 1-D 'data' mesh from ``jax.devices()``, so once `initialize` has run the
very same jitted epoch shards envs, replay and minibatches over every device of
every process and XLA's gradient all-reduce crosses processes (NCCL between GPUs,
gloo over TCP between CPU processes).  Nothing else in the loop changes; see
docs/MULTIHOST.md for the whole picture.

Per host (or per GPU), the same command with its own process id::

    python -m train.distributed --coordinator=10.0.0.1:1234 --num_processes=2 \
        --process_id=0 -- study.baseline --preset=gpu
    # or: JAX_COORDINATOR_ADDRESS=10.0.0.1:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 \
    #     python -m train.distributed -- study.baseline --preset=gpu

Under Slurm or Open MPI (``srun`` / ``mpirun``) the three values may be left out:
jax reads them from the job's environment.  To try a multi-process run on one
machine (CPU processes, loopback coordinator)::

    python -m train.distributed --spawn=2 -- study.baseline --preset=cpu

After ``--`` comes a module (run as ``python -m`` would) or a path to a ``.py``
script, then its arguments.  The wrapper calls `initialize` before the target
imports anything that touches a JAX backend, which is why it exists: targets need
no start-up code of their own.  They must still follow the host-side rules in
docs/MULTIHOST.md (one shared run directory, see `shared_run_dir`; process 0
alone writes files; nothing placed on ``jax.devices()[0]``, which is process 0's).
"""

from __future__ import annotations

import dataclasses
import os
import runpy
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import jax
import numpy as np

from common import net

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
# Launchers whose environment jax's own cluster detection understands.
_CLUSTER_SIZE_VARS = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")


class DistributedError(RuntimeError):
    """The multi-process start-up cannot go ahead; the message names what is wrong."""


@dataclasses.dataclass(frozen=True)
class ProcessGroup:
    """How this process joined (or did not join) a multi-process run."""

    coordinator: str | None
    num_processes: int
    process_id: int
    auto: bool = False  # values left to jax's Slurm / Open MPI detection


# --------------------------------------------------------------------------------------
# Argument checking
# --------------------------------------------------------------------------------------
def parse_address(address: str) -> tuple[str, int]:
    """``(host, port)`` of ``host:port`` / ``[v6addr]:port``, or `DistributedError`.

    Checked here because a bad coordinator address otherwise surfaces as a gRPC
    connection timeout minutes later, on every process but the coordinator.
    """
    text = address.strip()
    host, sep, port_text = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port_text:
        raise DistributedError(
            f"coordinator address {address!r} is not host:port (e.g. 10.0.0.1:1234, "
            "[::1]:1234): process 0's address and a free port every process can reach")
    if ":" in host and not text.startswith("["):
        raise DistributedError(
            f"coordinator address {address!r}: write an IPv6 host in brackets, [{host}]:port")
    try:
        port = int(port_text)
    except ValueError:
        raise DistributedError(
            f"coordinator address {address!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536:
        raise DistributedError(f"coordinator address {address!r}: port {port} is not in "
                               "1..65535")
    return host, port


def _int_value(value: int | str | None, name: str) -> int | None:
    if value is None or isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, str):
        try:
            return int(value.strip())
        except ValueError:
            pass
    raise DistributedError(f"{name} must be an integer, got {value!r}")


def resolve(
    coordinator: str | None = None,
    num_processes: int | str | None = None,
    process_id: int | str | None = None,
    environ: Mapping[str, str] | None = None,
) -> ProcessGroup:
    """The process group from arguments, else ``JAX_*`` env vars, else the cluster.

    Pure (no JAX calls), so every mistake is reported before any process blocks
    waiting for the others.  ``num_processes`` of 1 (or nothing set anywhere) is a
    single-process run.
    """
    env = os.environ if environ is None else environ
    sources = {}
    if coordinator is None and env.get(ENV_COORDINATOR):
        coordinator, sources["coordinator"] = env[ENV_COORDINATOR], ENV_COORDINATOR
    if num_processes is None and env.get(ENV_NUM_PROCESSES):
        num_processes, sources["num_processes"] = env[ENV_NUM_PROCESSES], ENV_NUM_PROCESSES
    if process_id is None and env.get(ENV_PROCESS_ID):
        process_id, sources["process_id"] = env[ENV_PROCESS_ID], ENV_PROCESS_ID
    n = _int_value(num_processes, sources.get("num_processes", "num_processes"))
    i = _int_value(process_id, sources.get("process_id", "process_id"))

    if coordinator is None and n is None and i is None:
        sizes = {v: _int_value(env[v], v) for v in _CLUSTER_SIZE_VARS if env.get(v)}
        size = max((s for s in sizes.values() if s is not None), default=1)
        if size > 1:  # srun / mpirun: jax reads address, count and rank itself
            return ProcessGroup(None, size, -1, auto=True)
        return ProcessGroup(None, 1, 0)

    if n is None:
        raise DistributedError(
            f"num_processes is not set (pass --num_processes or set {ENV_NUM_PROCESSES}); "
            f"got coordinator={coordinator!r}, process_id={i!r}")
    if n < 1:
        raise DistributedError(f"num_processes must be at least 1, got {n}")
    if n == 1:
        if i not in (None, 0):
            raise DistributedError(f"process_id {i} is out of range for 1 process (must be 0)")
        return ProcessGroup(coordinator, 1, 0)
    if i is None:
        raise DistributedError(
            f"process_id is not set for a {n}-process run (pass --process_id or set "
            f"{ENV_PROCESS_ID}; each process needs its own, 0..{n - 1})")
    if not 0 <= i < n:
        raise DistributedError(
            f"process_id {i} is out of range for {n} processes (must be 0..{n - 1})")
    if coordinator is None:
        raise DistributedError(
            f"coordinator address is not set for a {n}-process run (pass --coordinator or "
            f"set {ENV_COORDINATOR} to process 0's host:port)")
    parse_address(coordinator)
    return ProcessGroup(coordinator.strip(), n, i)


# --------------------------------------------------------------------------------------
# Start-up
# --------------------------------------------------------------------------------------
def initialize(
    coordinator: str | None = None,
    num_processes: int | str | None = None,
    process_id: int | str | None = None,
    *,
    timeout_s: int = 300,
) -> bool:
    """Join the multi-process run, once; returns whether this is a multi-process run.

    Values come from the arguments, else ``JAX_COORDINATOR_ADDRESS`` /
    ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``, else (none of them set) Slurm's or
    Open MPI's environment through jax's own detection.  With one process this does
    nothing, so single-machine commands may call it unconditionally.  Must run
    before anything touches a JAX backend (even ``jax.devices()``): the device list
    of every process is fixed when the backend starts.  A second call is a no-op
    when it asks for the same group and an error when it asks for another.

    CPU processes talk through gloo (TCP); it is selected here unless another CPU
    collectives implementation was configured, because without one a
    cross-process CPU program fails at its first all-reduce.  A loopback
    coordinator also binds the coordinator service to loopback only (jax binds
    every interface by default, which multi-machine runs need).
    """
    group = resolve(coordinator, num_processes, process_id)
    if jax.distributed.is_initialized():  # by an earlier call, or jax.distributed directly
        here = ProcessGroup(group.coordinator, jax.process_count(), jax.process_index())
        if group.num_processes > 1 and not group.auto and (
                (group.num_processes, group.process_id) != (here.num_processes,
                                                            here.process_id)):
            raise DistributedError(
                f"already joined as process {here.process_id} of {here.num_processes}; "
                f"cannot join as process {group.process_id} of {group.num_processes}")
        return True
    if group.num_processes == 1:
        return False
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs: dict[str, Any] = {"initialization_timeout": int(timeout_s)}
    if not group.auto:
        assert group.coordinator is not None
        host, _ = parse_address(group.coordinator)
        kwargs.update(coordinator_address=group.coordinator,
                      num_processes=group.num_processes, process_id=group.process_id)
        if net.is_loopback(host) and not os.environ.get("JAX_COORDINATOR_BIND_ADDRESS"):
            kwargs["coordinator_bind_address"] = group.coordinator
        if group.process_id != 0:
            wait_for_coordinator(group.coordinator, timeout_s)
    where = ("from the cluster environment" if group.auto else
             f"as process {group.process_id} of {group.num_processes} via {group.coordinator}")
    try:
        jax.distributed.initialize(**kwargs)
    except Exception as e:  # jax's RuntimeError, or gRPC/XLA errors (unreachable, timeout)
        hint = "" if "must be called before" in str(e) else (
            f" (waited up to {timeout_s}s). Check that process 0 runs, that the address is "
            "process 0's and reachable from here, and that every process got the same "
            "coordinator and num_processes")
        raise DistributedError(f"could not join the multi-process run {where}: "
                               f"{type(e).__name__}: {e}{hint}") from e
    return True


def wait_for_coordinator(address: str, timeout_s: float) -> None:
    """Block until something listens on ``address``, or raise `DistributedError`.

    jax aborts the whole process (a C++ fatal error, no Python exception) when it
    cannot reach the coordinator in time, so this checks first and says which
    address did not answer.  Workers may start before process 0: it retries.
    """
    host, port = parse_address(address)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return
        except socket.gaierror as e:
            raise DistributedError(f"coordinator host {host!r} of {address!r} does not "
                                   f"resolve: {e}") from None
        except OSError as e:
            if time.monotonic() >= deadline:
                raise DistributedError(
                    f"no coordinator answered at {address} within {timeout_s:g}s ({e}); "
                    "start process 0 there, or fix the address/port (every process must "
                    "be given process 0's address)") from None
        time.sleep(0.2)


def is_primary() -> bool:
    """Whether this process writes run directories, metrics, plots and logs.

    Process 0 only, so one run directory gets one config.json and one metrics line
    per epoch.  (Checkpoints are different: every process takes part in an orbax
    save, which writes replicated arrays once and each process's shards itself.)
    """
    return jax.process_index() == 0


def process_count() -> int:
    """Processes in the run (1 unless `initialize` joined several)."""
    return jax.process_count()


# --------------------------------------------------------------------------------------
# Host-side agreement
# --------------------------------------------------------------------------------------
def _allgather_bytes(data: bytes) -> list[bytes]:
    from jax.experimental import multihost_utils

    lengths = multihost_utils.process_allgather(np.array([len(data)], np.int32))
    width = max(int(np.max(lengths)), 1)
    buf = np.zeros((width,), np.uint8)
    buf[:len(data)] = np.frombuffer(data, np.uint8)
    rows = np.asarray(multihost_utils.process_allgather(buf)).reshape(-1, width)
    lens = np.asarray(lengths).reshape(-1)
    return [bytes(rows[p, :lens[p]]) for p in range(rows.shape[0])]


def agree(value: str, what: str) -> None:
    """Raise on *every* process unless all processes pass the same ``value``.

    For host-side choices that must match (a run directory, a resume flag): a
    mismatch otherwise shows up as a hang in the next collective until the
    heartbeat timeout, on the processes that did not notice.
    """
    if jax.process_count() == 1:
        return
    values = [b.decode() for b in _allgather_bytes(value.encode())]
    if len(set(values)) > 1:
        listed = ", ".join(f"process {p}: {v!r}" for p, v in enumerate(values))
        raise DistributedError(f"processes disagree on {what} ({listed}); every process of "
                               "a run must be given the same one")


def shared_run_dir(root: str | os.PathLike[str], prefix: str) -> Path:
    """`train.run_dir.new_run_dir`, created by process 0 and the same on every process.

    A new run directory is named after the clock and made unique by ``mkdir``, so
    each process calling ``new_run_dir`` itself would get its own directory (and
    `train.sac.train` refuses processes that disagree on it).  Every process must
    call this; the root must be on a filesystem all processes share.
    """
    from train import run_dir as rd

    if jax.process_count() == 1:
        return rd.new_run_dir(root, prefix)
    mine = str(rd.new_run_dir(root, prefix)) if is_primary() else ""
    return Path(_allgather_bytes(mine.encode())[0].decode())


def any_process(flag: bool) -> bool:
    """Whether ``flag`` is true on any process (a collective: all must call it)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.array([bool(flag)]))))


def barrier(name: str) -> None:
    """Wait until every process reaches the barrier ``name`` (no-op with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


# --------------------------------------------------------------------------------------
# Command line: run a module in this process, or spawn several local processes
# --------------------------------------------------------------------------------------
_USAGE = """usage:
  python -m train.distributed [--coordinator=HOST:PORT --num_processes=N --process_id=I]
      [--timeout_s=300] -- MODULE_OR_SCRIPT [ARGS...]
  python -m train.distributed --spawn=N [--devices_per_process=1] [--platform=cpu]
      -- MODULE_OR_SCRIPT [ARGS...]"""


def run_target(target: str, args: Sequence[str]) -> None:
    """Run a module (like ``python -m``) or a ``.py`` script as ``__main__``."""
    sys.argv = [target, *args]
    if target.endswith(".py") or os.sep in target:
        runpy.run_path(target, run_name="__main__")
    else:
        runpy.run_module(target, run_name="__main__", alter_sys=True)


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 now (the coordinator binds it a moment later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _child_env(i: int, devices_per_process: int, platform: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in (ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID)}
    if platform == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
        flags = [f for f in env.get("XLA_FLAGS", "").split()
                 if not f.startswith("--xla_force_host_platform_device_count")]
        flags.append(f"--xla_force_host_platform_device_count={devices_per_process}")
        env["XLA_FLAGS"] = " ".join(flags)
    else:  # one process per group of local accelerators
        first = i * devices_per_process
        env["JAX_LOCAL_DEVICE_IDS"] = ",".join(
            str(d) for d in range(first, first + devices_per_process))
    return env


def _pump(stream: IO[str], prefix: str, out: IO[str]) -> None:
    for line in stream:
        out.write(prefix + line)
        out.flush()


def spawn(n: int, target: str, args: Sequence[str], *, devices_per_process: int = 1,
          platform: str = "cpu", timeout_s: int = 300, grace_s: float = 5.0) -> int:
    """Run ``target`` in ``n`` local processes joined through a loopback coordinator.

    Output lines are prefixed ``[p<i>]``.  When one process fails the others would
    wait in their next collective until jax's heartbeat timeout, so after
    ``grace_s`` they are terminated.  Returns the first non-zero exit code, else 0.
    """
    if n < 1:
        raise DistributedError(f"--spawn must be at least 1, got {n}")
    if devices_per_process < 1:
        raise DistributedError(f"--devices_per_process must be at least 1, got "
                               f"{devices_per_process}")
    coordinator = f"127.0.0.1:{free_loopback_port()}"
    procs: list[subprocess.Popen[str]] = []
    pumps: list[threading.Thread] = []
    for i in range(n):
        cmd = [sys.executable, "-m", "train.distributed", f"--coordinator={coordinator}",
               f"--num_processes={n}", f"--process_id={i}", f"--timeout_s={timeout_s}",
               "--", target, *args]
        p = subprocess.Popen(cmd, env=_child_env(i, devices_per_process, platform),
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             bufsize=1)
        procs.append(p)
        t = threading.Thread(target=_pump, args=(p.stdout, f"[p{i}] ", sys.stdout),
                             daemon=True)
        t.start()
        pumps.append(t)
    first_bad: int | None = None
    failed_at: float | None = None
    try:
        while any(p.poll() is None for p in procs):
            for p in procs:
                if p.returncode not in (None, 0) and first_bad is None:
                    first_bad, failed_at = p.returncode, time.monotonic()
            if failed_at is not None and time.monotonic() - failed_at > grace_s:
                for i, p in enumerate(procs):
                    if p.poll() is None:
                        print(f"[distributed] terminating process {i} (another one failed)",
                              flush=True)
                        p.terminate()
                failed_at = float("inf")
            time.sleep(0.1)
    finally:  # the launcher itself interrupted: take its children down with it
        for p in procs:
            if p.poll() is None:
                p.terminate()
    for t in pumps:
        t.join(timeout=5)
    codes = [p.returncode for p in procs]
    if first_bad is None:
        first_bad = next((c for c in codes if c), 0)
    if first_bad:
        print(f"[distributed] exit codes {codes}", flush=True)
    return first_bad if first_bad >= 0 else 128 - first_bad  # killed by a signal: 128+N


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``[flags] -- target [args]``; spawn local processes or join and run."""
    from common import cli

    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        print(_USAGE, file=sys.stderr)
        return 2
    cut = argv.index("--")
    flags, rest = cli.split_argv(argv[:cut])
    target_argv = argv[cut + 1:]
    known = {"coordinator", "num_processes", "process_id", "timeout_s", "spawn",
             "devices_per_process", "platform"}
    unknown = sorted(set(flags) - known)
    if unknown or rest or not target_argv:
        what = (f"unknown option(s) {', '.join('--' + u for u in unknown)}" if unknown else
                f"unexpected argument(s) {rest}" if rest else "no module or script after --")
        print(f"train.distributed: {what}\n{_USAGE}", file=sys.stderr)
        return 2
    timeout_s = int(flags.get("timeout_s", 300))
    if "spawn" in flags:
        return spawn(int(flags["spawn"]), target_argv[0], target_argv[1:],
                     devices_per_process=int(flags.get("devices_per_process", 1)),
                     platform=flags.get("platform", "cpu"), timeout_s=timeout_s)
    multi = initialize(flags.get("coordinator"), flags.get("num_processes"),
                       flags.get("process_id"), timeout_s=timeout_s)
    if multi and is_primary():
        print(f"[distributed] {process_count()} processes, {len(jax.devices())} devices "
              f"({len(jax.local_devices())} here)", flush=True)
    try:
        run_target(target_argv[0], target_argv[1:])
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 0 if e.code is None else 1
        if code and multi:
            if not isinstance(e.code, int):
                print(e.code, file=sys.stderr)
            _die(code, process_count())
        raise
    except BaseException:
        if multi:
            traceback.print_exc()
            _die(1, process_count())
        raise
    return 0


def _die(code: int, n: int) -> None:
    """Exit now, skipping jax's exit-time shutdown barrier.

    A normal exit waits there for every other process (up to 5 minutes); the others
    never arrive if they are blocked in a collective with this one, so a failure
    would hang the whole run.  Exiting hard makes the peers fail at jax's heartbeat
    timeout instead (or at once under ``--spawn``, which terminates them).
    """
    print(f"[distributed] process {jax.process_index()} of {n} failed (exit {code}); "
          "leaving without the shutdown barrier", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(code)


__all__ = [
    "DistributedError", "ProcessGroup", "parse_address", "resolve", "initialize",
    "is_primary", "process_count", "agree", "shared_run_dir", "any_process", "barrier",
    "wait_for_coordinator", "spawn", "main",
]


def _cli() -> int:
    try:
        return main()
    except DistributedError as e:
        print(f"train.distributed: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # Run the imported module's copy, not __main__'s: a target that imports
    # train.distributed must see the process group this process joined.
    from common.process import set_defaults
    from train import distributed as _module

    set_defaults()  # before any JAX computation
    sys.exit(_module._cli())
