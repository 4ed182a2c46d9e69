"""Overrides Hydra would apply without effect or misread, refused in one line.

``key={}`` merges an empty dict into the configured value (which stays as it was); a dotted key
through an integer dict key (``cost.1.0.weight=1``) cannot be addressed (OmegaConf's path keys are
strings), and ``+cost.1...=`` adds a string key '1' beside the integer one, which the run ignores;
``+key=`` adds any key at all, even one the run never reads.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from pathlib import Path

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import OverrideType, ValueType
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf

from .config import ConfigError, one_line


def check_overrides(args: list[str], config_dir: str | None = None) -> None:
    """Refuse, before composing, overrides Hydra would apply without effect: ``key={}`` merges an
    empty dict into the configured one and leaves it as it was; and ``group=null`` for a config
    group of ``config_dir`` (Hydra raises a bare ValueError for it: ``~group`` deletes one)."""
    parser = OverridesParser.create()
    for word in args:
        try:
            override = parser.parse_override(word)
        except HydraException:
            continue  # Hydra reports it
        key = override.get_key_element()
        if (config_dir is not None and override.type == OverrideType.CHANGE and not override.is_sweep_override()
                and override.value() is None and (Path(config_dir) / override.key_or_group).is_dir()):  # fmt: skip
            raise ConfigError(f"{key}: a config group takes the name of one of its configs (in {Path(config_dir) / override.key_or_group}), "
                              "not null")
        if override.type not in (OverrideType.CHANGE, OverrideType.FORCE_ADD) or override.is_interval_sweep() or override.value_type == ValueType.GLOB_CHOICE_SWEEP:
            continue  # an interval (an Optuna search range) holds no values to check, a glob only config group names
        values = list(override.sweep_iterator()) if override.is_sweep_override() else [override.value()]
        if any(isinstance(v, dict) and not v for v in values):
            raise ConfigError(
                f"{key}: an empty dict {{}} changes nothing (Hydra merges a dict override into the configured value, "
                f"which stays as it was); give the values, e.g. '{key}={{1:[2,3],...}}' (quoted), or delete the key with ~{key}"
            )


# A word's value that is one entry of a brace-expanded dict: "a:1", "2:[2,3]".
_DICT_ENTRY = re.compile(r"[^\[\]{}:,]+:")


def override_key(word: str) -> str:
    """The key an override word sets: ``+a.b=1`` and ``~a.b`` set ``a.b``."""
    return word.split("=", 1)[0].lstrip("+~")


def check_brace_expanded(args: list[str]) -> None:
    """Refuse the words a shell makes of an unquoted dict override: bash and zsh brace-expand
    ``k={1:[2,2],2:[2,3]}`` into ``k=1:[2 k=2] k=2:[2 k=3]`` (values whose brackets do not balance)
    and ``k={a:1,b:2}`` into ``k=a:1 k=b:2`` (one key given twice)."""
    seen = {}
    for word in args:
        key, sep, value = word.partition("=")
        if not sep:
            continue
        name = override_key(word)
        if value.count("[") != value.count("]") or value.count("{") != value.count("}"):
            raise ConfigError(
                f"{name}: {value!r} is a piece of a dict override the shell brace-expanded into several words: "
                f"quote it, e.g. '{key}={{1:[2,2],2:[2,3],3:[4,5]}}'"
            )
        if name in seen and all(_DICT_ENTRY.match(v) for v in (seen[name], value)):
            raise ConfigError(
                f"{name} is given more than once; a dict override the shell brace-expanded gives one word per entry: "
                f"quote it, e.g. '{key}={{1:[2,2],2:[2,3],3:[4,5]}}'"
            )
        if name in seen:
            raise ConfigError(f"{name} is given more than once ({name}={seen[name]} and {name}={value}): give it once")
        seen[name] = value


def check_integer_keys(cfg, path: str = "") -> None:
    """Refuse a dict holding both an integer key and its string twin: ``+cost.1.0.weight=1`` adds
    the string key '1' beside agent 1 (dotted overrides cannot address integer keys) and is ignored."""
    node = OmegaConf.to_container(cfg, resolve=False) if OmegaConf.is_config(cfg) else cfg
    if not isinstance(node, (dict, list)):
        return
    items = node.items() if isinstance(node, dict) else enumerate(node)
    keys = set(node) if isinstance(node, dict) else set()
    for key, value in items:
        where = f"{path}.{key}" if path else str(key)
        if isinstance(node, dict) and isinstance(key, str) and key.lstrip("-").isdigit() and int(key) in keys:
            raise ConfigError(
                f"{where}: {path or 'the config'} has both the integer key {key} and the string key '{key}' (a dotted "
                f"override such as +{where}...= adds a new string key; it cannot change the integer one): give the "
                f"whole {path or 'value'} instead, e.g. {path}={{{key}:...}}"
            )
        check_integer_keys(value, where)


def check_known_keys(cfg, path: str = "") -> None:
    """Refuse a key that a structured config node (typed by a dataclass: the entry point's schema)
    has no field for: ``+episdoes=3`` adds one, as Hydra's own hint for a misspelt key says to, and
    the run would ignore it. Dicts of the user's own keys (``kernels``, ``starts``) take any key;
    ``_target_`` nodes refuse theirs when instantiated. The root's ``hydra`` node is Hydra's."""
    if not isinstance(cfg, DictConfig):
        return
    schema = OmegaConf.get_type(cfg)
    known = {f.name for f in dataclasses.fields(schema)} if dataclasses.is_dataclass(schema) else None
    for key in cfg:
        if not path and key == "hydra":
            continue
        where = f"{path}.{key}" if path else str(key)
        if known is not None and key not in known:
            close = difflib.get_close_matches(str(key), sorted(known), n=1)
            hint = f"did you mean {path + '.' if path else ''}{close[0]}?" if close else f"{path or 'the config'} has {', '.join(sorted(known))}"
            raise ConfigError(f"{where}: no such key ({hint}); +{where}=... adds a key the run would ignore (see every key with --cfg job)")
        if not OmegaConf.is_missing(cfg, key) and not OmegaConf.is_interpolation(cfg, key):
            check_known_keys(cfg[key], where)


def integer_key_hint(err: BaseException, args: list[str]) -> str | None:
    """One line for the composition errors of a dotted override through an integer key (OmegaConf
    reports them as "Key '1' is not in struct" or with its unformatted "$KEY ($KEY_TYPE)")."""
    text = one_line(err)
    if "$KEY" not in text and "is not in struct" not in text:
        return None
    for word in args:
        key = override_key(word)
        parts = key.split(".")
        digits = [i for i, part in enumerate(parts) if part.isdigit()]
        if "=" in word and digits and key in text:
            prefix = ".".join(parts[: digits[0]])
            return (
                f"{key}: a dotted override cannot address the integer key {parts[digits[0]]} of {prefix} (OmegaConf "
                f"keys in a path are strings); give the whole {prefix} instead, e.g. '{prefix}={{{parts[digits[0]]}:...}}' "
                f"(see its value with --cfg job), or put it in a config file"
            )
    return None
