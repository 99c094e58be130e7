"""Helpers shared by the config files (``configs/*.py``), in big_vision's style.

A config file exposes ``get_config(arg=None)``; the launch scripts load it with
``ml_collections.config_flags`` as ``--config=configs/pretrain.py:tiny,total_steps=20`` and
every field can still be overridden with ``--config.a.b=value``. ``parse_arg`` turns the
string after the ``:`` into a typed ``ConfigDict``::

    def get_config(arg=None):
      arg = common.parse_arg(arg, variant="tiny", total_steps=100, lr=1e-4, runlocal=False)
      config = ml_collections.ConfigDict()
      config.total_steps = arg.total_steps
      ...

A section read by a config dataclass (``DataConfig.from_dict(config.data)``) is built with
``section(DataConfig, dataset_dir=..., ...)``: every field of the dataclass under its own
name (``None`` defaults become typed placeholders), so each one can be set from the command
line. ``define_config_flag`` defines a launcher's ``--config`` flag with list fields settable
whole: ``--config.data.cameras=corner4,behindGripper`` (or a Python literal,
``--config.sharding.rules="[['act_batch', 'data']]"``). ``run(main)`` is ``absl.app.run`` with
config errors a person can read: an unknown key names the closest known ones, an index past
the end of a list says how to set the whole list, a schedule that cannot run (warm-up >=
total steps) is refused, all before anything heavy starts.
"""

from __future__ import annotations

import ast
import collections.abc
import dataclasses
import difflib
import importlib.util
import re
import sys
import typing
from collections.abc import Callable
from typing import Any

import ml_collections
from absl import app, flags
from ml_collections import config_flags

from rmjax.train import optim

_TRUE = ("1", "true", "yes", "y", "on")
_FALSE = ("0", "false", "no", "n", "off")


def _parse_bool(name: str, text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in _TRUE:
        return True
    if lowered in _FALSE:
        return False
    raise ValueError(f"config argument {name}={text!r}: expected a boolean ({_TRUE} / {_FALSE})")


def _parse_value(name: str, text: str, default: Any) -> Any:
    """Parses ``text`` into the type of ``default`` (str when the default is None)."""
    if default is None or isinstance(default, str):
        return text
    if isinstance(default, bool):  # before int: bool is a subclass of int
        return _parse_bool(name, text)
    try:
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
    except ValueError:
        raise ValueError(
            f"config argument {name}={text!r}: expected {type(default).__name__} "
            f"(default {default!r})"
        ) from None
    raise TypeError(
        f"config argument {name}: defaults must be str, int, float, bool or None, "
        f"got {type(default).__name__} ({default!r})"
    )


def parse_arg(arg: str | None, **defaults: Any) -> ml_collections.ConfigDict:
    """Parses a big_vision style config argument ``"variant,key=value,flag"``.

    A bare token (no ``=``) naming a boolean default sets it to True; the first other bare
    token is the variant and goes to ``variant`` (which must be among the defaults).
    ``key=value`` tokens are parsed with the type of ``defaults[key]``; keys missing from the
    defaults are an error, so a typo never passes silently.

    Example: ``parse_arg("tiny,total_steps=20,lr=1e-3", variant="qwen3vl_4b",
    total_steps=100, lr=1e-4)`` -> ``{variant: "tiny", total_steps: 20, lr: 0.001}``.

    Args:
      arg: the string after ``:`` in ``--config=file.py:arg`` (None or "" for all defaults).
      **defaults: every accepted key with its default value (str, int, float, bool or None).
    Returns:
      A ``ConfigDict`` with exactly the keys of ``defaults``.
    """
    values = dict(defaults)
    seen: set[str] = set()
    variant_given = False
    tokens = [token.strip() for token in (arg or "").split(",") if token.strip()]
    for token in tokens:
        if "=" in token:
            name, text = (part.strip() for part in token.split("=", 1))
        elif isinstance(defaults.get(token), bool):
            name, text = token, "true"
        elif "variant" in defaults and not variant_given:
            name, text = "variant", token
            variant_given = True
        else:
            flags = sorted(key for key, value in defaults.items() if isinstance(value, bool))
            raise ValueError(
                f"config argument {token!r} in {arg!r} has no value: bare tokens are the "
                f"variant (once) or boolean flags {flags}"
            )
        if name not in defaults:
            raise ValueError(
                f"unknown config argument {name!r} in {arg!r}; known: {sorted(defaults)}"
            )
        if name in seen:
            raise ValueError(f"config argument {name!r} given twice in {arg!r}")
        seen.add(name)
        values[name] = _parse_value(name, text, defaults[name])
    return ml_collections.ConfigDict(values)


# --------------------------------------------------------------------------------------------
# Sections of config dataclasses, and list fields on the command line
# --------------------------------------------------------------------------------------------


def _placeholder_type(hint) -> type:
    """The ConfigDict type of an ``X | None`` field (nested dataclasses: ConfigDict)."""
    args = [arg for arg in typing.get_args(hint) if arg is not type(None)] or [hint]
    kind = args[0]
    if dataclasses.is_dataclass(kind) or typing.get_origin(kind) in (dict, collections.abc.Mapping):
        return ml_collections.ConfigDict
    if typing.get_origin(kind) in (tuple, list):
        return list
    return kind


def section(dataclass_type, **values) -> ml_collections.ConfigDict:
    """A ConfigDict holding every field of ``dataclass_type``: ``values`` (FieldReferences
    stay linked), else the dataclass default; ``None`` becomes a placeholder of the field's
    type and tuples become lists, so every field is settable with ``--config.<section>.<field>``."""
    hints = typing.get_type_hints(dataclass_type)
    unknown = sorted(set(values) - {field.name for field in dataclasses.fields(dataclass_type)})
    if unknown:
        raise ValueError(f"section({dataclass_type.__name__}): unknown fields {unknown}")
    fields = {}
    for field in dataclasses.fields(dataclass_type):
        if field.name in values:
            value = values[field.name]
        elif field.default is not dataclasses.MISSING:
            value = field.default
        elif field.default_factory is not dataclasses.MISSING:
            value = field.default_factory()
        else:
            raise ValueError(f"section({dataclass_type.__name__}): give {field.name} (it has no default)")
        if value is None:
            value = ml_collections.config_dict.placeholder(_placeholder_type(hints[field.name]))
        elif isinstance(value, tuple):
            value = list(value)
        fields[field.name] = value
    return ml_collections.ConfigDict(fields)


class ListParser(flags.ArgumentParser):
    """A list field from the command line: ``a,b,c`` (strings) or a Python literal ``[...]``."""

    def parse(self, argument):
        if isinstance(argument, (list, tuple)):
            return list(argument)
        text = str(argument).strip()
        if text.startswith("["):
            try:
                value = ast.literal_eval(text)
            except (ValueError, SyntaxError) as error:
                raise ValueError(f"{text!r} is not a Python list literal: {error}") from None
            if not isinstance(value, list):
                raise ValueError(f"{text!r} is not a list")
            return value
        return [item.strip() for item in text.split(",") if item.strip()]

    def flag_type(self) -> str:
        return "list"


def define_config_flag(name: str = "config", help_string: str = "config file: FILE.py:VARIANT,key=value",
                       flag_values: flags.FlagValues = flags.FLAGS, sys_argv: list[str] | None = None
                       ) -> flags.FlagHolder:
    """``--config`` (``config_flags.DEFINE_config_file``, locked) with list fields settable whole.
    ``sys_argv``: the command line the overrides are read from (default ``sys.argv``)."""
    config_flags.register_flag_parser_for_type(list, ListParser())
    return config_flags.DEFINE_config_file(name, None, help_string, flag_values=flag_values, lock_config=True,
                                           sys_argv=sys_argv)



def resolve_config(argv: list[str], name: str = "config") -> ml_collections.ConfigDict:
    """The ConfigDict a launcher's command line ``argv`` gives its ``--<name>`` flag (the file,
    its ``:variant,key=value`` argument and every ``--<name>.KEY=VALUE`` override), parsed in
    its own ``FlagValues``: many command lines resolve in one process. Other flags are ignored."""
    own = [argument for argument in argv if argument.startswith((f"--{name}=", f"--{name}."))]
    flag_values = flags.FlagValues()
    define_config_flag(name, flag_values=flag_values, sys_argv=["resolve", *own])
    flag_values(["resolve", *own])
    if flag_values[name].value is None:
        raise ValueError(f"the command line has no --{name}=FILE.py[:arg]: {argv}")
    return flag_values[name].value

# --------------------------------------------------------------------------------------------
# Config errors a person can read
# --------------------------------------------------------------------------------------------

_PATH_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(-?\d+)\]")


def override_problem(config, path: str) -> str | None:
    """What is wrong with the override ``--config.<path>=...`` of ``config`` (None: nothing).

    ``path`` is ``a.b.c`` or ``a.b[2]``: an unknown key names the closest known ones, an index
    past the end says how many items the list has and how to set it whole."""
    node, walked = config, "config"
    for match in _PATH_TOKEN.finditer(path):
        key, index = match.group(1), match.group(2)
        if key is not None:
            if not isinstance(node, (ml_collections.ConfigDict, collections.abc.Mapping)):
                return f"{walked} is a {type(node).__name__}, it has no field {key!r}"
            if key not in node:
                known = sorted(node.keys())
                close = difflib.get_close_matches(key, known, n=3, cutoff=0.5)
                hint = f" Did you mean {' or '.join(close)}?" if close else ""
                return f"{walked} has no field {key!r}.{hint} Its fields: {', '.join(known)}"
            node, walked = node[key], f"{walked}.{key}"
        else:
            position = int(index)
            if not isinstance(node, (list, tuple)):
                return f"{walked} is a {type(node).__name__}, not a list: it takes no [{position}]"
            if not -len(node) <= position < len(node):
                return (f"{walked} has {len(node)} items ({list(node)}), so [{position}] is past the end; "
                        f"set the whole list instead: --{walked}=a,b,c")
            node, walked = node[position], f"{walked}[{position}]"
    return None


def check_schedule(config) -> None:
    """Refuses a schedule that cannot run (``rmjax.train.optim``'s checks: a warm-up that does
    not end before ``total_steps``), before anything heavy starts."""
    optim.warmup_cosine_schedule(float(config.optim.lr), int(config.total_steps),
                                 int(config.optim.get("warmup_steps", 0)))


def _load_config_file(spec: str):
    """``get_config(arg)`` of ``FILE.py[:arg]`` (what ``--config=FILE.py:arg`` loads)."""
    path, _, arg = spec.partition(":")
    module_spec = importlib.util.spec_from_file_location("_rmjax_config_file", path)
    if module_spec is None or module_spec.loader is None:
        return None
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module.get_config(arg) if arg else module.get_config()


def _config_problem(argv: list[str], name: str) -> str | None:
    """The first override in ``argv`` that does not fit the ``--<name>`` config file it loads
    (ml_collections applies the overrides while it loads the file, so its own value is unset)."""
    specs = [argument.split("=", 1)[1] for argument in argv[1:] if argument.startswith(f"--{name}=")]
    if not specs:
        return None
    try:
        config = _load_config_file(specs[-1])
    except Exception as error:  # noqa: BLE001 - the config file's own error is the message then
        return f"--{name}={specs[-1]}: {type(error).__name__}: {error}"
    if config is None:
        return None
    prefix = f"--{name}."
    for argument in argv[1:]:
        if argument.startswith(prefix):
            path = argument[len(prefix):].split("=", 1)[0]
            problem = override_problem(config, path)
            if problem:
                return f"{argument}: {problem}"
    return None


def parse_flags(argv: list[str], config_flag: str = "config") -> list[str]:
    """``absl.app``'s flag parsing, with config override and schedule errors as one readable line
    (exit 2) instead of an ml_collections traceback."""
    try:
        remaining = flags.FLAGS(argv)
        if config_flag in flags.FLAGS and flags.FLAGS[config_flag].value is not None:
            config = flags.FLAGS[config_flag].value
            if "total_steps" in config and "optim" in config:
                check_schedule(config)
        return remaining
    except flags.Error as error:
        sys.stderr.write(f"FATAL Flags parsing error: {error}\nPass --helpshort or --helpfull to see help on flags.\n")
        sys.exit(1)
    except (AttributeError, KeyError, IndexError, TypeError, ValueError) as error:
        problem = _config_problem(argv, config_flag) or str(error).strip("'\"")
        sys.stderr.write(f"FATAL config error: {problem}\n")
        sys.exit(2)


def run(main: Callable[[list[str]], Any], config_flag: str = "config") -> None:
    """``absl.app.run(main)`` with ``parse_flags`` (readable config errors)."""
    app.run(main, flags_parser=lambda argv: parse_flags(argv, config_flag))

