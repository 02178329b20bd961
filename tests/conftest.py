"""The test session is an entry point: it sets the process defaults every command sets
(common.process), before any test runs JAX; subprocesses inherit them."""

from common.process import set_defaults

set_defaults()
