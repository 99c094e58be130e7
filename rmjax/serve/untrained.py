"""An untrained monitor with random params for a stage-2 config: serve a model size before training.

``random_monitor(config, stage1_heads)`` builds the monitor of ``config`` (a ``configs/monitor.py``
ConfigDict) with, when ``stage1_heads`` (a stage-1 ``config.model`` section) is given, a random
stage-1 branch that shares the VLM's vision tower, and params drawn with NumPy (an XLA init
would compile for a minute on a CPU) in which nothing is zero: the stage-2 LoRA ``B`` matrices
and the fusion output projections are random too, so LoRA merging and both fusion paths change
the outputs. ``benchmarks/serving_latency.py`` times its bundle; the serving tests
(``tests/tiny_monitor.py``) build their tiny bundle with it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.models import monitor
from rmjax.models.pretrain import PretrainConfig, qwen_config_from
from rmjax.serve.bundle import export_bundle
from rmjax.tree import unboxed


@dataclasses.dataclass
class RandomMonitor:
    """``config`` (ConfigDict), ``branch_document`` (None without a branch), ``model``, ``encoder``
    and unboxed ``params``."""

    config: Any
    branch_document: dict | None
    model: Any
    encoder: Any
    params: Any


def random_branch_document(config, stage1_heads: Mapping[str, Any]) -> dict:
    """A stage-1 export's ``config.json`` document for ``config``: the ``stage1_heads``
    (``PretrainConfig`` fields) for its cameras and the VLM's own vision tower, as
    ``monitor_from_config`` requires."""
    heads = dict(stage1_heads, num_cameras=len(config.data.cameras))
    return {"qwen3_vl": qwen_config_from(config).to_hf_dict(),
            "pretrain": PretrainConfig.from_dict(heads).to_dict(),
            "metadata": {"cameras": list(config.data.cameras), "image_size": config.data.image_size,
                         "delta": config.data.context_delta}}


def random_params(abstract, seed: int, scale: float = 0.05):
    """NumPy-random arrays of ``abstract``'s shapes and dtypes: norm scales (leaves named
    ``scale``) ``1 + scale * N(0, 1)``, every other leaf ``scale * N(0, 1)``."""
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        noise = scale * rng.standard_normal(leaf.shape).astype(leaf.dtype)
        return jnp.asarray(1.0 + noise if str(getattr(path[-1], "key", "")) == "scale" else noise)

    return jax.tree_util.tree_map_with_path(fill, abstract)


def random_monitor(config, stage1_heads: Mapping[str, Any] | None = None, seed: int = 0) -> RandomMonitor:
    """The monitor of ``config`` with random params (see the module docstring); without
    ``stage1_heads`` the Qwen3-VL baseline (no stage-1 branch, no fusion)."""
    document = None if stage1_heads is None else random_branch_document(config, stage1_heads)
    model, encoder = monitor.monitor_from_config(config, document)
    size = int(config.data.image_size)
    example = monitor.example_batch(model, (size, size))
    abstract = jax.eval_shape(lambda key: unboxed(monitor.init_monitor_params(model, key, example)),
                              jax.random.PRNGKey(seed))
    return RandomMonitor(config, document, model, encoder, random_params(abstract, seed))


def export_random_bundle(out_dir: str, untrained: RandomMonitor, **export_kwargs) -> str:
    """Exports ``untrained`` as a serving bundle at ``out_dir`` (step 0); returns its path."""
    return export_bundle(out_dir, model=untrained.model, encoder=untrained.encoder, params=untrained.params,
                         config=untrained.config, branch_document=untrained.branch_document, step=0,
                         source="rmjax.serve.untrained (random params)", **export_kwargs)
