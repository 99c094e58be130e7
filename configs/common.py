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
"""

from __future__ import annotations

from typing import Any

import ml_collections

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
