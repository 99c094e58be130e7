"""Label-budget manifests: which labelled episodes a run at a given annotation budget may use.

The generator writes ``BUDGET_MANIFEST`` beside the RLDS data::

  {"budgets": {"13": ["pick_place_0001", ...], "25": [...]},
   "nested": ["13", "25"]}

``budgets`` maps a budget name to episode ids; ``nested`` (optional) lists budget names from
small to large whose sets must each contain the previous one (the paper's 52- and
100-episode budgets: the small set inside the large one). ``DataConfig.label_budget`` names
the budget a pipeline filters to.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence

from rmjax import paths

BUDGET_MANIFEST = "label_budgets.json"


def check_budgets(budgets: Mapping[str, Sequence[str]], nested: Sequence[str] = ()) -> None:
    """Raises ValueError on duplicate ids in a budget, unknown nested names or a broken nesting."""
    for name, ids in budgets.items():
        if len(set(ids)) != len(ids):
            raise ValueError(f"label budget {name!r} lists an episode id twice")
    unknown = [name for name in nested if name not in budgets]
    if unknown:
        raise ValueError(f"nested budgets {unknown} are not in the manifest's {sorted(budgets)}")
    for small, large in zip(nested, nested[1:]):
        outside = sorted(set(budgets[small]) - set(budgets[large]))
        if outside:
            raise ValueError(f"label budget {small!r} is not inside {large!r}: {outside[:5]} are only in {small!r}")


def write_budget_manifest(dataset_dir: str | os.PathLike, budgets: Mapping[str, Sequence[str]], nested: Sequence[str] = ()) -> str:
    """Writes the manifest beside the data after checking it; returns its path."""
    budgets = {str(name): [str(i) for i in ids] for name, ids in budgets.items()}
    check_budgets(budgets, nested)
    path = paths.as_path(dataset_dir, "dataset_dir") / BUDGET_MANIFEST
    path.write_text(json.dumps({"budgets": budgets, "nested": [str(n) for n in nested]}, indent=1))
    return str(path)


def load_budget(dataset_dir: str | os.PathLike, name: str) -> frozenset[str]:
    """The episode ids of budget ``name`` (errors name the manifest path and the budgets)."""
    path = paths.as_path(dataset_dir, "dataset_dir") / BUDGET_MANIFEST
    if not path.exists():
        raise FileNotFoundError(f"label budget {name!r} requested but {path} does not exist")
    manifest = json.loads(path.read_text())
    budgets = manifest.get("budgets")
    if not isinstance(budgets, dict):
        raise ValueError(f"{path}: expected {{'budgets': {{name: [episode ids]}}}}")
    check_budgets(budgets, manifest.get("nested", ()))
    if name not in budgets:
        raise KeyError(f"label budget {name!r} is not in {path}; it has {sorted(budgets)}")
    return frozenset(budgets[name])
