"""RoboMonitor's frozen-branch context computed once per timestep (rmjax.models.branch_context).

The reference is the branch itself: the monitor run on a batch's frames (the frozen tower on its
distinct frames, C_phi on each window position's pair). With the table's entries instead, the
outputs of every window position (padded ones included) and the loss and gradients of a
training batch agree within atol 1e-5 (the same per-image computation in another batch
shape); ``launch.monitor`` trains to the same losses within rtol 1e-4 either way.
"""

from __future__ import annotations

import json
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import monitor as monitor_configs
from configs import pretrain as pretrain_configs
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from launch import monitor as launch
from rmjax.data.distinct import BRANCH_FRAME_KEYS, distinct_inputs
from rmjax.data.pipeline import make_eval_iterator, make_sft_iterator
from rmjax.losses.monitor import MonitorLossWeights
from rmjax.models import branch_context, monitor, pretrain
from rmjax.serve.untrained import random_params
from rmjax.tree import unboxed
from tiny_monitor import tiny_monitor

SIZE, H, DELTA = 32, 4, 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    splits = {"train": make_synthetic_episodes(4, T=(9, 13), image_size=SIZE, seed=0),
              "validation": make_synthetic_episodes(2, T=(9, 11), image_size=SIZE, seed=1, id_prefix="val")}
    return write_synthetic_dataset(tmp_path_factory.mktemp("branch_context_data"), splits=splits, image_size=SIZE)


@pytest.fixture(scope="module")
def tiny(dataset):
    """The tiny RoboMonitor (random params, its zero-init fusion residuals random too, so the
    branch reaches the heads) and its data configs on the synthetic set."""
    untrained = tiny_monitor(image_size=SIZE, window=H, delta=DELTA)
    untrained.config.data.dataset_dir = dataset
    untrained.config.data.batch_size = 4
    return untrained


@pytest.fixture(scope="module")
def tables(tiny):
    train_config, val_config = launch.data_configs(tiny.config)
    branch = monitor.frozen_branch_leaves(tiny.params)
    return {split: branch_context.build_branch_context(tiny.model, branch, make_eval_iterator(config), name=split,
                                                       pair_chunk=8, progress=False)
            for split, config in (("train", train_config.held_out("train")), ("validation", val_config))}


def _forward(tiny):
    return jax.jit(lambda params, batch: tiny.model.apply({"params": params}, *monitor.model_inputs(batch)))


def test_table_covers_every_timestep(tiny, tables):
    table = tables["train"]
    lengths = [length for _, length in table.spans.values()]
    assert len(table.spans) == 4 and sum(lengths) == len(table.summary) and all(9 <= n <= 13 for n in lengths)
    tokens = tiny.model.layout.tokens_per_image
    assert table.context_tokens.shape[1:] == (2 * 2 * tokens, 32) and table.summary.dtype == np.float32
    # The table reads each row's newest frame only: a pass over windows of one frame (what
    # launch.monitor builds the training table from) gives the same table, bit for bit.
    train_config, _ = launch.data_configs(tiny.config)
    newest_only = branch_context.build_branch_context(
        tiny.model, monitor.frozen_branch_leaves(tiny.params),
        make_eval_iterator(train_config.held_out("train", **branch_context.TABLE_PASS_WINDOW)), name="train",
        pair_chunk=8, progress=False)
    assert newest_only.spans == table.spans
    np.testing.assert_array_equal(newest_only.context_tokens, table.context_tokens)
    np.testing.assert_array_equal(newest_only.summary, table.summary)


def test_ordered_windows_give_the_outputs_of_the_branch(tiny, tables):
    """Every position of every window of the validation pass (the episodes' first windows padded
    with frame 0 included) and of invalid padding rows' neighbours: outputs with the table equal
    the branch's on the frames (atol 1e-5)."""
    forward = _forward(tiny)
    for host in make_eval_iterator(launch.data_configs(tiny.config)[1]):
        batch = tiny.encoder.device_batch(host)
        reference = forward(tiny.params, batch)
        assert float(jnp.max(jnp.abs(reference["fused_fail"] - reference["readout"]))) > 1e-3  # the branch counts
        looked_up = forward(tiny.params, {**batch, **tables["validation"].batch_entries(host)})
        valid = host["valid"]
        for key in ("phase_logits", "fail_logits", "comp_logits", "fused_prog", "fused_fail"):
            np.testing.assert_allclose(np.asarray(looked_up[key])[valid], np.asarray(reference[key])[valid],
                                       atol=1e-5, rtol=1e-5, err_msg=key)


def test_training_pairs_give_the_loss_and_gradients_of_the_branch(tiny, tables):
    """Shuffled training pairs (the VLM tower on its distinct frames either way): the table's
    entries give the loss and every trainable gradient of the branch on the frames (atol 1e-5
    relative to the largest entry)."""
    weights = MonitorLossWeights.from_dict(tiny.config.loss)

    def loss(params, batch):
        return monitor.monitor_loss(params, batch, tiny.model, weights)[0]

    grad = jax.jit(jax.value_and_grad(loss))
    train = make_sft_iterator(launch.data_configs(tiny.config)[0])
    for _ in range(2):
        host = next(train)
        batch = tiny.encoder.device_batch(host)
        window_only = distinct_inputs(batch["frames"], DELTA, use_branch=False, ordered=False)
        loss_branch, grads_branch = grad(tiny.params, {**batch, **window_only})
        loss_table, grads_table = grad(tiny.params, {**batch, **window_only, **tables["train"].batch_entries(host)})
        np.testing.assert_allclose(float(loss_table), float(loss_branch), rtol=1e-5)
        for name in ("fusion_prog", "fusion_fail", "fail_head", "readout_embedding"):
            for reference, ours in zip(jax.tree.leaves(grads_branch[name]), jax.tree.leaves(grads_table[name])):
                scale = max(float(jnp.max(jnp.abs(reference))), 1e-6)
                np.testing.assert_allclose(np.asarray(ours) / scale, np.asarray(reference) / scale, atol=1e-5,
                                           err_msg=name)
    train.close()


def test_bad_tables_and_batches_are_named(tiny, tables):
    host = next(iter(make_eval_iterator(launch.data_configs(tiny.config)[1])))
    with pytest.raises(KeyError, match="has no episode"):
        tables["train"].batch_entries(host)                       # validation episodes, training table
    late = dict(host, timestep=host["timestep"] + 100)
    with pytest.raises(ValueError, match="asks for timestep"):
        tables["validation"].batch_entries(late)
    with pytest.raises(KeyError, match="'timestep'"):
        tables["validation"].batch_entries({key: value for key, value in host.items() if key != "timestep"})
    shuffled = make_sft_iterator(launch.data_configs(tiny.config)[0])
    with pytest.raises(ValueError, match="ordered pass"):
        branch_context.build_branch_context(tiny.model, monitor.frozen_branch_leaves(tiny.params), [next(shuffled)],
                                            name="pairs", progress=False)
    shuffled.close()
    with pytest.raises(ValueError, match="augmentation"):
        branch_context.check_usable(True, "config.precompute_branch")
    batch = tiny.encoder.device_batch(host)
    entries = tables["validation"].batch_entries(host)
    frames = distinct_inputs(batch["frames"], DELTA, use_branch=True, ordered=True)
    with pytest.raises(ValueError, match="pass one or the other"):
        tiny.model.apply({"params": tiny.params}, *monitor.model_inputs({**batch, **frames, **entries}))
    short = {key: value[:, :-1] for key, value in entries.items()}
    with pytest.raises(ValueError, match=r"must be \[B, H, ...\]"):
        tiny.model.apply({"params": tiny.params}, *monitor.model_inputs({**batch, **short}))
    assert not set(BRANCH_FRAME_KEYS) & set(monitor.model_inputs({**batch, **entries})[4])


def _stage1_export(directory: str, config) -> str:
    """A random stage-1 export of ``configs/pretrain.py:tiny`` (LoRA B non-zero, so E_theta differs
    from its base) for ``config``'s data."""
    model, qwen_config = pretrain.model_from_config(pretrain_configs.get_config("tiny"))
    size = config.data.image_size
    images = np.zeros((1, 2, 2, size, size, 3), np.uint8)
    example = {"context_images": images, "future_images": images, "state": np.zeros((1, 8), np.float32),
               "actions": np.zeros((1, 4, 4), np.float32), "action_mask": np.ones((1, 4), bool),
               "tau": np.ones((1,), np.int32)}
    abstract = jax.eval_shape(lambda rng: unboxed(pretrain.init_params(model, rng, example)), jax.random.PRNGKey(0))
    metadata = {"cameras": list(config.data.cameras), "image_size": size, "delta": config.data.context_delta}
    return pretrain.export_pretrained_branch(directory, random_params(abstract, 3), model, qwen_config,
                                             metadata=metadata)


@pytest.mark.slow  # 87 s on 2 idle cores (2026-12-23): two tiny runs
def test_launch_trains_alike_with_and_without_the_tables(dataset, tmp_path, caplog):
    """``launch.monitor`` from a stage-1 export, 4 steps with validations at 2 and 4: the training
    losses and validation figures with ``precompute_branch`` (both tables built, as its log says)
    equal those without (rtol 1e-4)."""
    config = monitor_configs.get_config(f"tiny,data_path={dataset},total_steps=4")
    config.init.pretrained_branch = _stage1_export(str(tmp_path / "export"), config)  # at its 64 px frames
    config.qwen.text_config.num_hidden_layers = 1
    config.update(num_devices=1, eval_every=2, log_every=1, checkpoint_every=1000, tensorboard=False, progress=False,
                  batch_size=4)
    assert config.precompute_branch
    records = {}
    for precompute in (True, False):
        config.precompute_branch = precompute
        workdir = str(tmp_path / f"run_{precompute}")
        caplog.clear()
        with caplog.at_level(logging.INFO):
            launch.train(config, workdir)
        built = {split for split in ("train", "validation")
                 if any(f"branch context (split {split!r})" in record.getMessage() for record in caplog.records)}
        assert built == ({"train", "validation"} if precompute else set())
        with open(os.path.join(workdir, "metrics.jsonl")) as f:
            records[precompute] = [json.loads(line) for line in f]
    assert [r["step"] for r in records[True]] == [r["step"] for r in records[False]]
    compared = 0
    for ours, reference in zip(records[True], records[False]):
        for key in ("loss", "loss_fail", "loss_overlap", "val_loss", "val_phase_accuracy"):
            if key in reference:
                np.testing.assert_allclose(ours[key], reference[key], rtol=1e-4, atol=1e-6, err_msg=key)
                compared += 1
    assert compared >= 4 * 3 + 2 * 2
