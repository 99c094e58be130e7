"""A mixin for rmjax's frozen config dataclasses: a JSON-friendly dict form both ways.

``from_dict`` names unknown fields instead of failing inside ``__init__``, so a saved config
from another version (or a typo in a sweep) gets a clear error.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any


class DictConfig:
    """``to_dict()`` / ``from_dict(values)`` for a ``@dataclasses.dataclass`` subclass."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]):
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown fields {unknown}; known: {sorted(known)}")
        return cls(**dict(values))
