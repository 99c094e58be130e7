"""Parameter trees: paths, one mismatch report, one graft (big_vision's ``merge_params``).

Every routine that compares or grafts parameter trees goes through here: the HF / orbax
converter (``rmjax.convert``), the checkpoint restore (``rmjax.train.checkpoint``), loading a
run (``rmjax.runs``) and initialising a model from another one's weights (both stages).

  path_str(key_path) -> "a/b/c"                      (``rmjax.sharding.path_str``)
  unboxed(tree)      -> the tree without ``nn.Partitioned`` boxes (no sharding constraint)
  flat(tree)         -> {"a/b/c": leaf}               (boxes removed)
  shapes(tree)       -> {"a/b/c": shape tuple}        (arrays or ShapeDtypeStructs)
  signatures(tree)   -> {"a/b/c": "float32(2, 3)"}    (shape and dtype)
  mismatch_report(expected, got, source=...) -> one message naming every missing,
      unexpected and mis-shaped path, or None
  merge_params(target, source, where=...) -> target with every leaf taken from source
      except the kept (LoRA) ones; any difference raises with the mismatch report
  check_finite(tree, what=...) -> raises naming the first leaf holding a NaN or inf
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from rmjax.lora import LORA_KEYS
from rmjax.sharding import path_str


def _is_box(leaf) -> bool:
    return isinstance(leaf, nn.meta.AxisMetadata)


def unboxed(tree):
    """Strips ``nn.Partitioned`` boxes without sharding constraints (safe on abstract trees)."""
    return jax.tree.map(lambda leaf: leaf.unbox(apply_constraint=False) if _is_box(leaf) else leaf, tree,
                        is_leaf=_is_box)


def flat(tree) -> dict[str, Any]:
    """``{"a/b/c": leaf}`` of a (possibly boxed) tree; ``None`` / empty nodes have no entry."""
    return {path_str(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(unboxed(tree))[0]}


def shapes(tree) -> dict[str, tuple[int, ...]]:
    """``{path: shape}`` of a tree of arrays or ``ShapeDtypeStruct``s (orbax metadata too)."""
    return {path: tuple(leaf.shape) for path, leaf in flat(tree).items()}


def signatures(tree) -> dict[str, str]:
    """``{path: "dtype(shape)"}``, e.g. ``"float32(32, 64)"``: shapes and dtypes compared at once."""
    return {path: f"{jnp.dtype(leaf.dtype).name}{tuple(leaf.shape)}" for path, leaf in flat(tree).items()}


def mismatch_report(
    expected: Mapping[str, Any],
    got: Mapping[str, Any],
    *,
    source: str,
    unexpected_extra: Collection[str] = (),
    name: Callable[[str], str] = str,
    what: str = "shape",
) -> str | None:
    """One message listing every missing, unexpected and mis-shaped entry (None if none)::

        SOURCE: 1 missing, 1 unexpected, 1 mis-shaped keys:
          missing     NAME expected shape (64,)
          unexpected  NAME
          mis-shaped  NAME: expected (64, 80), got (64, 81)

    Args:
      expected / got: path -> a comparable description (a ``shapes`` tuple, a ``signatures``
        string; ``what`` says which).
      source: what is being checked, the message's first words.
      unexpected_extra: further unexpected names (e.g. checkpoint keys no table knows).
      name: how a path is named in the message (e.g. with its Hugging Face key).
    """
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(unexpected_extra) + sorted(set(got) - set(expected))
    misshaped = sorted(path for path in set(expected) & set(got) if expected[path] != got[path])
    if not (missing or unexpected or misshaped):
        return None
    lines = [f"{source}: {len(missing)} missing, {len(unexpected)} unexpected, {len(misshaped)} mis-shaped keys:"]
    lines += [f"  missing     {name(path)} expected {what} {expected[path]}" for path in missing]
    lines += [f"  unexpected  {name(path)}" for path in unexpected]
    lines += [f"  mis-shaped  {name(path)}: expected {expected[path]}, got {got[path]}" for path in misshaped]
    return "\n".join(lines)


def check_fits(expected: Mapping[str, Any], got: Mapping[str, Any], *, source: str,
               error: type[Exception] = ValueError, **report_options) -> None:
    """Raises ``error`` with the ``mismatch_report`` when ``got`` differs from ``expected``."""
    report = mismatch_report(expected, got, source=source, **report_options)
    if report:
        raise error(report)


def _without(tree, keep: Collection[str]):
    if not isinstance(tree, Mapping):
        return tree
    return {key: _without(child, keep) for key, child in tree.items() if key not in keep}


def _replace(old, new):
    """``new``'s values in ``old``'s dtype (and box, if ``old`` is boxed)."""
    if _is_box(old):
        return old.replace_boxed(jnp.asarray(new, old.unbox(apply_constraint=False).dtype))
    return jnp.asarray(new, old.dtype)


def merge_params(target, source, *, where: str, keep: Collection[str] = LORA_KEYS):
    """``target`` with every leaf taken from ``source``, except the subtrees named in ``keep``.

    ``source`` must hold exactly the leaves of ``target`` without ``keep`` (default: the LoRA
    leaves, so a base checkpoint grafts under an adapted model and its LoRA stays), with the
    same shapes; values are cast to ``target``'s dtypes and boxes are kept. Raises ValueError
    naming ``where`` and every missing, unexpected and mis-shaped path.
    """
    check_fits(shapes(_without(target, keep)), shapes(source), source=f"{where}: the params do not fit")

    def graft(node, given):
        if isinstance(node, Mapping):
            return {key: child if key in keep else graft(child, given[key]) for key, child in node.items()}
        return _replace(node, given)

    return graft(target, source)


def check_finite(tree, *, what: str) -> None:
    """Raises ``ValueError`` naming the first leaf (in path order) of ``tree`` that holds a NaN
    or an inf, and how many leaves do; integer leaves are skipped. ``what`` says whose params
    these are (e.g. "the stage-1 export /runs/a/export"). One jitted reduction per float leaf."""
    bad = [path for path, leaf in flat(tree).items()
           if jnp.issubdtype(leaf.dtype, jnp.inexact) and not bool(_all_finite(leaf))]
    if bad:
        raise ValueError(f"{what}: {len(bad)} parameter leaves hold NaN or inf, the first is {bad[0]!r}; "
                         "refusing to start from them (a damaged file or a diverged run)")


@jax.jit
def _all_finite(leaf) -> jax.Array:
    return jnp.all(jnp.isfinite(leaf))

