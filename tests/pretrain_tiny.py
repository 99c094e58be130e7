"""The stage-1 test setup shared by test_pretrain_train.py and test_pretrain_resume.py: the
``tiny`` pre-training config with one layer per module, and its small synthetic RLDS dataset
(data_pipelines/synthetic.py: 2 cameras at 64 px, state 8, action 4; ``train`` and
``validation`` splits)."""

from __future__ import annotations

from configs import pretrain as pretrain_configs
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset

TEST_OVERRIDES = {  # the tiny config, one layer per module (CPU time is scarce here)
    "qwen.vision_config.depth": 1,
    "model.context_layers": 1,
    "model.predictor_layers": 1,
    "batch_size": 8,
    "optim.warmup_steps": 1,
    "tensorboard": False,
    "progress": False,
}


def tiny_config(data_path, **overrides):
    """configs/pretrain.py:tiny with TEST_OVERRIDES, ``data.dataset_dir`` and ``overrides``."""
    config = pretrain_configs.get_config("tiny")
    for name, value in {**TEST_OVERRIDES, "data.dataset_dir": data_path, **overrides}.items():
        *parents, leaf = name.split(".")
        node = config
        for parent in parents:
            node = node[parent]
        node[leaf] = value
    return config


def write_tiny_dataset(parent_dir) -> str:
    """6 train + 2 validation unlabelled episodes of 16 steps under ``parent_dir``; its path."""
    splits = {
        "train": make_synthetic_episodes(6, T=16, image_size=64, labelled=False, seed=0),
        "validation": make_synthetic_episodes(2, T=16, image_size=64, labelled=False, seed=1, id_prefix="val"),
    }
    return write_synthetic_dataset(parent_dir, splits=splits, image_size=64, labelled=False)
