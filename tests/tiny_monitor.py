"""The tiny random RoboMonitor of the serving tests (VLM + frozen stage-1 branch + fusion).

``tiny_monitor()`` is ``rmjax.serve.untrained.random_monitor`` of ``configs/monitor.py:tiny`` with
smaller frames and prompt (fast on CPU), one deepstack level and the stage-1 heads of
``configs/pretrain.py:tiny``; ``shared_tiny_bundle()`` exports it once per test process.
"""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import tempfile

from configs import pretrain as pretrain_configs
from configs import monitor as monitor_configs
from rmjax.serve.bundle import load_bundle
from rmjax.serve.untrained import RandomMonitor, export_random_bundle, random_monitor

TINY_CAMERAS = ("front", "wrist")


def tiny_config(*, image_size: int = 32, window: int = 4, delta: int = 2, cameras=TINY_CAMERAS,
                max_instruction_tokens: int = 64, tokenizer_dir: str = ""):
    """``configs/monitor.py:tiny`` with smaller frames and prompt and one deepstack level;
    ``tokenizer_dir``: HF tokenizer files (default: the byte-level fallback)."""
    config = monitor_configs.get_config("tiny")
    config.data.image_size = int(image_size)
    config.data.window = int(window)
    config.data.context_delta = int(delta)
    config.data.cameras = list(cameras)
    config.prompt.max_instruction_tokens = int(max_instruction_tokens)
    config.init.tokenizer_dir = tokenizer_dir
    config.prompt.tokenizer = "hf" if tokenizer_dir else "byte"
    config.init.pretrained_branch = "random tiny stage-1 branch (tests/tiny_monitor.py)"
    config.qwen.vision_config.deepstack_visual_indexes = [0]  # exercise the deepstack path too
    return config


def tiny_monitor(seed: int = 0, *, use_branch: bool = True, **config_kwargs) -> RandomMonitor:
    """The tiny monitor with random params; ``use_branch=False``: the Qwen3-VL baseline."""
    config = tiny_config(**config_kwargs)
    if not use_branch:
        config.init.pretrained_branch = ""
    heads = pretrain_configs.get_config("tiny").model.to_dict() if use_branch else None
    return random_monitor(config, heads, seed)


def export_tiny_bundle(out_dir: str, tiny: RandomMonitor | None = None, **export_kwargs) -> str:
    """Exports ``tiny`` (default: ``tiny_monitor()``) as a serving bundle at ``out_dir``."""
    return export_random_bundle(out_dir, tiny or tiny_monitor(), **export_kwargs)


@functools.lru_cache(maxsize=None)
def shared_tiny_bundle() -> tuple[RandomMonitor, str]:
    """``(tiny_monitor(), its bundle directory)``, exported once per process (tests share it;
    the directory is removed at exit). Treat both as read-only."""
    root = tempfile.mkdtemp(prefix="rmjax-tiny-bundle-")
    atexit.register(shutil.rmtree, root, True)
    tiny = tiny_monitor()
    return tiny, export_tiny_bundle(os.path.join(root, "bundle"), tiny)


@functools.lru_cache(maxsize=None)
def shared_loaded_tiny_bundle():
    """``load_bundle`` of ``shared_tiny_bundle()``, once per process, so tests share one compile."""
    return load_bundle(shared_tiny_bundle()[1])
