"""Configuration errors as one line, checked instantiation, and the Hydra command-line wrapper.

A run validates its whole configuration before any work; what it cannot run is a
:class:`ConfigError`. :func:`run_hydra` reports those, and Hydra's own composition errors
(misspelt keys, unknown options, bad override syntax), as one line on stderr with exit code 2.
"""

from __future__ import annotations

import functools
import inspect
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import hydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException, InstantiationException
from omegaconf.errors import OmegaConfBaseException

from .shell import rejoin_overrides

EXIT_CONFIG_ERROR = 2
# Lines of Hydra/OmegaConf messages that repeat what the first line says, and where the rest of
# a message is bookkeeping.
_NOISE = ("full_key:", "object_type=", "reference_type=", "Set the environment variable HYDRA_FULL_ERROR")
_TAIL = "Config search path:"


class ConfigError(ValueError):
    """A configuration the experiment cannot run; the message names the config key."""


@contextmanager
def config_errors(key: str | None) -> Iterator[None]:
    """Turn the ``ValueError``/``TypeError`` a library call raises into a :class:`ConfigError`,
    prefixed with the config ``key`` (None: the message names it already)."""
    try:
        yield
    except ConfigError:
        raise
    except (ValueError, TypeError) as err:
        raise ConfigError(str(err) if key is None else f"{key}: {err}") from None


def instantiate(node, key: str, **kwargs):
    """``hydra.utils.instantiate(node)`` to plain containers; failures become a :class:`ConfigError`.

    A ``_partial_`` node's keywords are bound to the target's signature now, so a misspelt
    argument fails here rather than at the first call.
    """
    try:
        obj = hydra.utils.instantiate(node, _convert_="all", **kwargs)
    except InstantiationException as err:
        raise ConfigError(f"{key}: {one_line(err.__cause__ or err)}") from None
    if isinstance(obj, functools.partial):
        with config_errors(key):
            inspect.signature(obj.func).bind_partial(*obj.args, **obj.keywords)
    return obj


def one_line(err: BaseException) -> str:
    """An exception and its causes as one line, without Hydra's and OmegaConf's bookkeeping lines."""
    parts: list[str] = []
    while err is not None:
        lines = (line.strip() for line in str(err).split(_TAIL)[0].splitlines())
        text = " ".join(line for line in lines if line and not line.startswith(_NOISE))
        if text and text not in parts:
            parts.append(text)
        err = err.__cause__
    return ": ".join(parts)


def is_override(word: str) -> bool:
    """Whether ``word`` parses as one Hydra override."""
    try:
        OverridesParser.create().parse_override(word)
        return True
    except HydraException:
        return False


def run_hydra(task_function: Callable, *, config_path: str, config_name: str) -> None:
    """Run ``task_function`` as a Hydra app on ``sys.argv``, configuration errors as one line.

    A :class:`ConfigError` from the task, and Hydra's own composition errors, go to stderr as one
    line and exit with code 2 (no traceback). Hydra prints composition errors with a stack trace
    and exits 1 unless ``HYDRA_FULL_ERROR`` is set, when it raises them: it is set for the call.
    A user who sets ``HYDRA_FULL_ERROR=1`` gets Hydra's full traces, as usual.

    Args:
        config_path: absolute (the task is wrapped here, so Hydra cannot place a relative one).
    """
    user_wants_traces = os.environ.get("HYDRA_FULL_ERROR") == "1"

    def fail(err: BaseException) -> None:
        if user_wants_traces:
            raise err
        sys.stderr.write(f"error: {one_line(err)}\n")
        sys.exit(EXIT_CONFIG_ERROR)

    @functools.wraps(task_function)
    def task(cfg):
        # Exiting here, not raising, keeps Hydra from logging the failed job as well.
        try:
            return task_function(cfg)
        except ConfigError as err:
            fail(err)

    sys.argv = [sys.argv[0], *rejoin_overrides(sys.argv[1:], is_override)]
    app = hydra.main(config_path=config_path, config_name=config_name, version_base="1.3")(task)
    previous = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        app()
    except (HydraException, OmegaConfBaseException) as err:
        fail(err)
    finally:
        if previous is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = previous
