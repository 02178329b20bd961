"""Command-line overrides for config dataclasses.

Every config in the project is a (possibly nested) frozen dataclass with defaults.
A command line overrides any field as ``--field=value`` and a nested one as
``--env.episode_length=50``; ``--preset=NAME`` picks a named starting point first.
Unknown fields and unparsable values are refused with a message that names them,
because a silently ignored typo in a training config wastes a GPU run.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value or override that cannot be accepted."""


def _parse_value(text: str, annotation: Any, name: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if text.lower() in ("none", "null"):
            return None
        return _parse_value(text, non_none[0], name)
    if annotation is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"--{name}: expected a boolean, got {text!r}")
    if annotation in (int, float, str):
        try:
            return annotation(text)
        except ValueError:
            raise ConfigError(
                f"--{name}: expected {annotation.__name__}, got {text!r}"
            ) from None
    if origin in (tuple, list) or annotation in (tuple, list):
        kind = tuple if (origin or annotation) is tuple else list
        if args and args[0] is str and not text.startswith("["):
            # Names (``--stages=sac,eval``): split on commas; JSON would need quotes.
            return kind(part.strip() for part in text.split(",") if part.strip())
        try:
            value = json.loads(text if text.startswith("[") else f"[{text}]")
        except json.JSONDecodeError:
            raise ConfigError(f"--{name}: expected a list like 256,256, got {text!r}") from None
        return kind(value)
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def override(config: T, overrides: Mapping[str, str]) -> T:
    """Return ``config`` with dotted-path string overrides applied and type-checked.

    A nested config's own check (a ValueError from its ``__post_init__``, e.g.
    ``RewardModelError``) is a ConfigError here, naming the group: ``in --model.*: ...``.
    """
    nested: dict[str, dict[str, str]] = {}
    direct: dict[str, Any] = {}
    fields = {f.name: f for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    hints = typing.get_type_hints(type(config))
    for key, text in overrides.items():
        head, _, rest = key.partition(".")
        if head not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(
                f"unknown option --{key} for {type(config).__name__} (known: {known})")
        if rest:
            if not dataclasses.is_dataclass(getattr(config, head)):
                raise ConfigError(f"--{key}: {head} has no sub-fields")
            nested.setdefault(head, {})[rest] = text
        else:
            if dataclasses.is_dataclass(getattr(config, head)):
                raise ConfigError(f"--{key}: set its fields, e.g. --{key}.<field>=...")
            direct[head] = _parse_value(text, hints[head], key)
    for head, sub in nested.items():
        try:
            direct[head] = override(getattr(config, head), sub)
        except ValueError as e:  # ConfigError, or the nested config's own check
            raise ConfigError(f"in --{head}.*: {e}") from None
    return dataclasses.replace(config, **direct)  # type: ignore[type-var]


def split_argv(argv: Sequence[str]) -> tuple[dict[str, str], list[str]]:
    """Split ``--key=value`` / ``--key value`` / ``--flag`` into a dict; return leftovers."""
    out: dict[str, str] = {}
    rest: list[str] = []
    i = 0
    argv = list(argv)
    while i < len(argv):
        arg = argv[i]
        if arg.startswith("--"):
            key, eq, value = arg[2:].partition("=")
            if not eq:
                if i + 1 < len(argv) and not argv[i + 1].startswith("--"):
                    value = argv[i + 1]
                    i += 1
                else:
                    value = "true"
            out[key.replace("-", "_")] = value
        else:
            rest.append(arg)
        i += 1
    return out, rest


def parse_config(
    argv: Sequence[str],
    presets: Mapping[str, Callable[[], T]],
    default_preset: str = "cpu",
    passthrough: Sequence[str] = (),
) -> tuple[T, dict[str, str]]:
    """Build a config from ``--preset=`` plus overrides.

    Keys listed in ``passthrough`` (e.g. ``run_root``, ``resume``) are not config
    fields; they are returned separately for the command to use.
    """
    values, rest = split_argv(argv)
    if rest:
        raise ConfigError(f"unexpected positional arguments: {rest}")
    preset = values.pop("preset", default_preset)
    if preset not in presets:
        raise ConfigError(f"unknown preset {preset!r} (known: {', '.join(presets)})")
    extra = {k: values.pop(k) for k in list(values) if k in passthrough}
    return override(presets[preset](), values), extra


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) config dataclass."""
    from common import io

    return io.to_json(config)


def compile_cache_dir() -> str | None:
    """Where compiled XLA programs are kept between runs (None: off).

    JAX_COMPILATION_CACHE_DIR wins; STRETCH_COMPILE_CACHE=0 turns it off; otherwise
    ``$XDG_CACHE_HOME/stretch_rlhf/jax`` (default ``~/.cache/...``).  Safe to delete at
    any time: a missing entry is compiled again.
    """
    import os

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    if os.environ.get("STRETCH_COMPILE_CACHE", "1") == "0":
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "stretch_rlhf", "jax")


def enable_compile_cache() -> str | None:
    """Turn JAX's persistent compilation cache on (see `compile_cache_dir`): a second
    run of the same config skips XLA compilation, most of a short run's start."""
    import jax

    path = compile_cache_dir()
    if path is not None:
        jax.config.update("jax_compilation_cache_dir", path)
    return path


def run_main(main: Callable[[], Any], prog: str,
             user_errors: tuple[type[BaseException], ...] = ()) -> None:
    """Run an entry point: a user's mistake ends in one line naming it, exit status 2.

    ``user_errors`` (besides ConfigError, and WriteError for a full disk) are the
    exceptions that mean bad input or a bad environment, not a bug; their message is
    the whole story.  STRETCH_DEBUG=1 shows the traceback too.
    Every entry point runs with the compilation cache on (`enable_compile_cache`).
    """
    import os
    import sys

    from common.io import WriteError
    from common.process import set_defaults

    set_defaults()
    enable_compile_cache()
    try:
        status = main()
    except (ConfigError, WriteError, *user_errors) as e:
        if os.environ.get("STRETCH_DEBUG") == "1":
            raise
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    if isinstance(status, int) and not isinstance(status, bool):  # an exit status
        raise SystemExit(status)
