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

# Files whose module fixtures run a whole study or online loop go first: with the
# suite split over workers by file (make test), the longest start at once instead of
# last, so they do not set the wall-clock alone.
FIRST = ("test_pipeline.py", "test_online.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(FIRST)))
