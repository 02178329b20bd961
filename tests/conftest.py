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
