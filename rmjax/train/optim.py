"""AdamW with linear warm-up + cosine decay, gradient clipping and frozen parameters.

Configured by ``config.optim`` (see ``make_optimizer``). Which parameters train is data in the
config: ``config.optim.trainable = ["regex", ...]`` (``re.fullmatch`` on the ``'a/b/c'`` path
of each leaf, as ``rmjax.sharding.match_regex_rules``); every other leaf is frozen and gets
``optax.set_to_zero()`` through ``optax.multi_transform``, so no Adam moments are allocated for
it. Gradient clipping and its global norm see only the trainable leaves.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import jax
import optax

from rmjax import sharding
from rmjax.tree import unboxed

TRAINABLE = "trainable"
FROZEN = "frozen"


@dataclasses.dataclass(frozen=True)
class Optimizer:
    """The gradient transformation plus what the train step and the logs need.

    Attributes:
      tx: the optax transformation (multi_transform over trainable / frozen leaves).
      schedule: step -> learning rate (logged as ``learning_rate``).
      trainable_mask: params-shaped tree of Python bools (True = trained).
    """

    tx: optax.GradientTransformation
    schedule: optax.Schedule
    trainable_mask: Any


def warmup_cosine_schedule(
    peak_lr: float, total_steps: int, warmup_steps: int, end_lr_factor: float = 0.0
) -> optax.Schedule:
    """0 -> ``peak_lr`` linearly over ``warmup_steps``, then cosine to ``end_lr_factor * peak_lr``
    at ``total_steps``."""
    if total_steps <= 0:
        raise ValueError(f"config.total_steps must be positive, got {total_steps}")
    if not 0 <= warmup_steps < total_steps:  # the cosine needs decay_steps - warmup_steps > 0
        raise ValueError(f"config.optim.warmup_steps={warmup_steps} must be in [0, config.total_steps={total_steps}): "
                         "lower the warm-up or train longer")
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=peak_lr,
        warmup_steps=warmup_steps,
        decay_steps=total_steps,
        end_value=end_lr_factor * peak_lr,
    )


def with_branch_trainable(optim_config, use_branch: bool):
    """Stage 2's ``config.optim`` (a ``ConfigDict``) as ``make_optimizer`` reads it: its
    ``trainable_with_branch`` regexes (the fusion modules) join ``trainable`` iff the monitor has
    the stage-1 branch, and the key goes."""
    merged = type(optim_config)(optim_config.to_dict())
    merged.trainable = list(optim_config.trainable) + (list(optim_config.trainable_with_branch) if use_branch else [])
    del merged.trainable_with_branch
    return merged


def trainable_mask(params, trainable_regexes) -> Any:
    """Params-shaped tree of bools: True where some regex fullmatches the leaf path.

    Raises ValueError when a regex matches no leaf (a typo would silently freeze a module)
    or when nothing is trainable.
    """
    params = unboxed(params)
    regexes = list(trainable_regexes)
    mask = sharding.match_regex_rules(params, [(regex, True) for regex in regexes], default=False)
    paths = [sharding.path_str(path) for path, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
    for regex in regexes:
        if not any(re.fullmatch(regex, path) for path in paths):
            raise ValueError(
                f"config.optim.trainable regex {regex!r} matches no parameter; "
                f"parameter paths look like {paths[:5]}"
            )
    if not any(jax.tree.leaves(mask)):
        raise ValueError(f"config.optim.trainable={regexes} leaves no trainable parameter")
    return mask


def _decay_mask_fn(no_decay_regexes):
    """Weight decay on leaves with ndim >= 2 (kernels, embeddings) unless a regex excludes them."""
    compiled = [re.compile(regex) for regex in no_decay_regexes]

    def decay_mask(params):
        def decays(path, leaf):
            name = sharding.path_str(path)
            return leaf.ndim >= 2 and not any(regex.fullmatch(name) for regex in compiled)

        return jax.tree_util.tree_map_with_path(decays, params)

    return decay_mask


def make_optimizer(optim_config, params, total_steps: int) -> Optimizer:
    """Builds AdamW + schedule + clipping + freezing from ``config.optim``.

    ``optim_config`` fields: ``lr`` (peak), ``warmup_steps``, ``end_lr_factor`` (default 0),
    ``b1``, ``b2``, ``eps``, ``weight_decay``, ``clip_norm`` (global-norm clip of the trainable
    gradients; 0 or None disables), ``trainable`` (list of regexes; default everything),
    ``no_decay`` (regexes excluded from weight decay; default none beyond ndim < 2).

    Args:
      optim_config: a ConfigDict (or anything with ``.get``) as above.
      params: the params tree (boxed, unboxed or abstract; only paths/shapes are read).
      total_steps: length of the run (end of the cosine decay).
    """
    get = optim_config.get
    schedule = warmup_cosine_schedule(
        float(get("lr")), int(total_steps), int(get("warmup_steps", 0)), float(get("end_lr_factor", 0.0))
    )
    mask = trainable_mask(params, get("trainable", None) or [".*"])
    trained = [
        optax.adamw(
            schedule,
            b1=float(get("b1", 0.9)),
            b2=float(get("b2", 0.999)),
            eps=float(get("eps", 1e-8)),
            weight_decay=float(get("weight_decay", 0.0)),
            mask=_decay_mask_fn(get("no_decay", None) or []),
        )
    ]
    if get("clip_norm", None):
        trained.insert(0, optax.clip_by_global_norm(float(get("clip_norm"))))
    tx = optax.multi_transform(
        {TRAINABLE: optax.chain(*trained), FROZEN: optax.set_to_zero()},
        jax.tree.map(lambda trains: TRAINABLE if trains else FROZEN, mask),
    )
    return Optimizer(tx=tx, schedule=schedule, trainable_mask=mask)
