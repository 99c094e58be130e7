"""A mixin for rmjax's frozen config dataclasses: a JSON-friendly dict form both ways.

``from_dict`` names unknown fields (with the closest known names) instead of failing inside
``__init__``, so a saved config from another version, a typo in a config section or a sweep
gets a clear error.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping
from typing import Any


def check_fields(cls, values: Mapping[str, Any]) -> None:
    """Raises ValueError naming every key of ``values`` that is not a field of the dataclass
    ``cls``, each with the closest field names."""
    known = [field.name for field in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(known))
    if unknown:
        hints = "; ".join(f"{key!r} (closest: {difflib.get_close_matches(key, known, n=3, cutoff=0.5) or 'none'})"
                          for key in unknown)
        raise ValueError(f"{cls.__name__}: unknown fields {hints}; known: {sorted(known)}")


class DictConfig:
    """``to_dict()`` / ``from_dict(values)`` for a ``@dataclasses.dataclass`` subclass."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]):
        """From a plain dict or a ConfigDict section (``config.model``) using the field names."""
        values = values.to_dict() if hasattr(values, "to_dict") else dict(values)
        check_fields(cls, values)
        return cls(**values)
