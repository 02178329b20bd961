"""The test session is an entry point: it sets the process defaults every command sets
(common.process), before any test runs JAX; subprocesses inherit them."""

import os

from common.cli import compile_cache_dir, enable_compile_cache
from common.process import set_defaults

set_defaults()
# The commands' compilation cache (JAX_COMPILATION_CACHE_DIR or STRETCH_COMPILE_CACHE
# choose another or none), for this process and the subprocesses tests start.
if (_cache := compile_cache_dir()) is not None:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    enable_compile_cache()

# STRETCH_COMPILE_LOG=FILE appends one line per XLA compilation and per persistent-cache
# hit (worker, test, program, seconds): where a cold suite's time goes.
if (_compile_log := os.environ.get("STRETCH_COMPILE_LOG")):
    import logging

    import jax

    class _CompileLine(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            msg = record.getMessage()
            if "XLA compilation" not in msg and "cache hit" not in msg:
                return
            test = os.environ.get("PYTEST_CURRENT_TEST", "-")
            worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
            with open(_compile_log, "a") as f:
                f.write(f"{record.created:.1f}\t{worker}\t{test}\t{msg.splitlines()[0]}\n")

    jax.config.update("jax_log_compiles", True)
    logging.getLogger("jax").addHandler(_CompileLine())
