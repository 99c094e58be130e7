"""A tiny random RoboMonitor (VLM + frozen stage-1 branch + fusion) for serving tests and benchmarks.

``tiny_monitor()`` builds the ``configs/sft.py:tiny`` monitor with a random stage-1 branch
document (no training, no files) and random params drawn with NumPy (an XLA init would
compile for a minute on this CPU) in which nothing is zero: the stage-2 LoRA ``B`` matrices
and the fusion output projections are random too, so LoRA merging and both fusion paths
change the outputs and a test can see them.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

TINY_CAMERAS = ("front", "wrist")


@dataclasses.dataclass
class TinyMonitor:
    """``config`` (ConfigDict), ``branch_document``, ``model``, ``encoder`` and unboxed ``params``."""

    config: Any
    branch_document: dict
    model: Any
    encoder: Any
    params: Any


def tiny_config(*, image_size: int = 32, window: int = 4, delta: int = 2, cameras=TINY_CAMERAS,
                max_instruction_tokens: int = 16, tokenizer_dir: str = ""):
    """``configs/sft.py:tiny`` with smaller frames and prompt (fast on CPU) and one deepstack level;
    ``tokenizer_dir``: HF tokenizer files (default: the byte-level fallback)."""
    from configs import sft

    config = sft.get_config("tiny")
    config.data.image_size = int(image_size)
    config.data.window = int(window)
    config.data.delta = int(delta)
    config.data.cameras = list(cameras)
    config.model.max_instruction_tokens = int(max_instruction_tokens)
    config.init.tokenizer_dir = tokenizer_dir
    config.init.pretrained_branch = "random tiny stage-1 branch (rmjax.serve.tiny)"
    config.qwen.vision_config.deepstack_visual_indexes = [0]  # exercise the deepstack path too
    return config


def tiny_branch_document(config) -> dict:
    """A stage-1 export's ``config.json`` document for ``config`` (tiny stage-1 heads, the
    VLM's vision tower, as ``monitor_from_config`` requires)."""
    from configs import pretrain as pretrain_configs
    from rmjax.models.pretrain import PretrainConfig, qwen_config_from

    stage1 = pretrain_configs.get_config("tiny")
    heads = dict(stage1.model.to_dict(), num_cameras=len(config.data.cameras))
    return {"qwen3_vl": qwen_config_from(config).to_hf_dict(),  # the VLM's vision tower
            "pretrain": PretrainConfig.from_dict(heads).to_dict(),
            "metadata": {"cameras": list(config.data.cameras), "image_size": config.data.image_size,
                         "delta": config.data.delta}}


def _random_params(abstract, seed: int, scale: float = 0.05):
    """NumPy-random params of ``abstract``'s shapes (no XLA compile: seconds faster than an init).

    Norm scales are ``1 + noise``, every other leaf (kernels, biases, embeddings, LoRA A and B,
    the zero-initialised fusion projections) is ``scale * N(0, 1)``.
    """
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        noise = scale * rng.standard_normal(leaf.shape).astype(leaf.dtype)
        return jnp.asarray(1.0 + noise if str(getattr(path[-1], "key", "")) == "scale" else noise)

    return jax.tree_util.tree_map_with_path(fill, abstract)


def tiny_monitor(seed: int = 0, *, use_branch: bool = True, **config_kwargs) -> TinyMonitor:
    """The tiny monitor with random params (see the module docstring); ``use_branch=False``:
    the Qwen3-VL baseline (no stage-1 branch, no fusion)."""
    from rmjax.models import monitor
    from rmjax.train.state import unboxed

    config = tiny_config(**config_kwargs)
    document = tiny_branch_document(config) if use_branch else None
    if not use_branch:
        config.init.pretrained_branch = ""
    model, encoder = monitor.monitor_from_config(config, document)
    size = int(config.data.image_size)
    example = monitor.example_batch(model, (size, size))
    abstract = jax.eval_shape(lambda key: unboxed(monitor.init_monitor_params(model, key, example)),
                              jax.random.PRNGKey(seed))
    return TinyMonitor(config, document, model, encoder, _random_params(abstract, seed))


def export_tiny_bundle(out_dir: str, tiny: TinyMonitor | None = None, **export_kwargs) -> str:
    """Exports ``tiny`` (default: ``tiny_monitor()``) as a serving bundle at ``out_dir``."""
    from rmjax.serve.bundle import export_bundle

    tiny = tiny or tiny_monitor()
    return export_bundle(out_dir, model=tiny.model, encoder=tiny.encoder, params=tiny.params, config=tiny.config,
                         branch_document=tiny.branch_document, step=0, source="rmjax.serve.tiny", **export_kwargs)


@functools.lru_cache(maxsize=None)
def shared_tiny_bundle() -> tuple[TinyMonitor, str]:
    """``(tiny_monitor(), its bundle directory)``, exported once per process (tests share it;
    the directory is removed at exit). Treat both as read-only."""
    import atexit
    import shutil
    import tempfile

    root = tempfile.mkdtemp(prefix="rmjax-tiny-bundle-")
    atexit.register(shutil.rmtree, root, True)
    tiny = tiny_monitor()
    return tiny, export_tiny_bundle(os.path.join(root, "bundle"), tiny)


@functools.lru_cache(maxsize=None)
def shared_loaded_tiny_bundle():
    """``load_bundle`` of ``shared_tiny_bundle()``, once per process, so tests share one compile."""
    from rmjax.serve.bundle import load_bundle

    return load_bundle(shared_tiny_bundle()[1])
