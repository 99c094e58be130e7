"""rmjax.train: sharded train step, frozen parameters, optimizer, config args, distributed.

Driven through the same set-up as the launch scripts (``rmjax.train.setup`` via ``tests/toy_run.py``).
"""

from __future__ import annotations

import dataclasses
import json
import math

import flax.linen as nn
import jax
import numpy as np
import optax
import pytest

import toy_run as toy
from configs import common
from rmjax import sharding
from rmjax.train import distributed, optim, state, step


def _run_steps(config, num_steps: int):
    """(losses, final params as numpy, setup) after ``num_steps`` train steps from init."""
    mesh = toy.make_mesh(config)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(config.sharding_rules)):
        built = toy.build(config, mesh)
        run = built.run
        train_state = state.init_train_state(built.init_params, run.optimizer.tx, built.rng, run.shardings)
        train_step = run.train_step(toy.make_loss_fn(built.model, train=True))
        losses, all_metrics = [], []
        for index in range(num_steps):
            batch = step.shard_batch(toy.toy_batch(index, config.batch_size), run.batch_sharding)
            train_state, metrics = train_step(train_state, batch)
            losses.append(float(metrics["loss"]))
            all_metrics.append(jax.device_get(metrics))
    return losses, all_metrics, train_state, run


def test_one_device_and_eight_device_mesh_agree():
    config = toy.get_config()
    losses_1, _, state_1, _ = _run_steps(config, 3)

    config.num_devices = 8
    config.mesh.data, config.mesh.fsdp = 2, 4
    losses_8, _, state_8, run_8 = _run_steps(config, 3)

    # The 8-device run really is sharded: FSDP splits `embed` 4 ways (`mlp` -> the size-1 tensor axis), the batch 8 ways.
    hidden_kernel = state_8.params["hidden"]["kernel"]
    assert hidden_kernel.sharding.spec == jax.sharding.PartitionSpec("tensor", "fsdp")
    assert len(hidden_kernel.addressable_shards) == 8
    assert hidden_kernel.addressable_shards[0].data.shape == (32, 8)
    mu = state_8.opt_state.inner_states["trainable"].inner_state[1][0].mu["hidden"]["kernel"]
    assert mu.sharding.spec == hidden_kernel.sharding.spec  # moments sharded like the params
    assert run_8.batch_sharding.spec == jax.sharding.PartitionSpec(("data", "fsdp"))

    np.testing.assert_allclose(losses_8, losses_1, rtol=0, atol=1e-5)
    for (path, leaf_1), leaf_8 in zip(
        jax.tree_util.tree_flatten_with_path(state_1.params)[0], jax.tree.leaves(state_8.params)
    ):
        np.testing.assert_allclose(
            np.asarray(leaf_8), np.asarray(leaf_1), rtol=0, atol=1e-5, err_msg=sharding.path_str(path)
        )


def test_frozen_params_and_grad_norm():
    """Frozen leaves: gradient exactly 0, bit-identical after steps, no Adam moments; the
    logged grad_norm is the NumPy global norm of the trainable gradients."""
    config = toy.get_config()
    config.dropout = 0.0  # deterministic loss, so the step's gradient can be recomputed
    mesh = toy.make_mesh(config)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(None)):
        built = toy.build(config, mesh)
        run = built.run
        train_state = state.init_train_state(built.init_params, run.optimizer.tx, built.rng, run.shardings)
        initial_params = jax.device_get(train_state.params)
        loss_fn = toy.make_loss_fn(built.model, train=True)
        batch = step.shard_batch(toy.toy_batch(0, config.batch_size), run.batch_sharding)
        _, step_rng = jax.random.split(train_state.rng)  # the key the train step will use
        grads = jax.device_get(
            jax.jit(lambda params: step.value_and_trainable_grad(
                loss_fn, params, run.optimizer.trainable_mask, batch, step_rng)[1])(train_state.params)
        )
        train_step = run.train_step(loss_fn)
        train_state, first_metrics = train_step(train_state, batch)
        for index in range(1, 4):
            batch = step.shard_batch(toy.toy_batch(index, config.batch_size), run.batch_sharding)
            train_state, _ = train_step(train_state, batch)

    mask = run.optimizer.trainable_mask
    assert mask["frozen_embed"] == {"bias": False, "kernel": False}
    for name in ("kernel", "bias"):
        assert np.all(grads["frozen_embed"][name] == 0.0)
        np.testing.assert_array_equal(
            np.asarray(train_state.params["frozen_embed"][name]), initial_params["frozen_embed"][name]
        )
    assert np.any(grads["hidden"]["kernel"] != 0.0)
    assert not np.array_equal(np.asarray(train_state.params["hidden"]["kernel"]), initial_params["hidden"]["kernel"])

    # No optimizer moments for frozen leaves: opt-state arrays are trainable moments or counts.
    opt_paths = [sharding.path_str(p) for p, _ in jax.tree_util.tree_flatten_with_path(train_state.opt_state)[0]]
    assert not [p for p in opt_paths if "frozen_embed" in p]
    moments = [p for p in opt_paths if "/mu/" in p or "/nu/" in p]
    assert len(moments) == 2 * sum(jax.tree.leaves(mask)) == 12

    expected_norm = math.sqrt(
        sum(
            float(np.sum(np.square(g.astype(np.float64))))
            for g, trains in zip(jax.tree.leaves(grads), jax.tree.leaves(mask))
            if trains
        )
    )
    np.testing.assert_allclose(float(first_metrics["grad_norm"]), expected_norm, rtol=1e-5)
    assert float(first_metrics["learning_rate"]) == 0.0  # step 0 of a linear warm-up from 0


def test_schedule_matches_numpy_formula():
    schedule = optim.warmup_cosine_schedule(peak_lr=1e-3, total_steps=100, warmup_steps=10, end_lr_factor=0.1)

    def reference(count):
        if count < 10:
            return 1e-3 * count / 10
        progress = min((count - 10) / 90, 1.0)
        return 1e-4 + (1e-3 - 1e-4) * 0.5 * (1 + math.cos(math.pi * progress))

    for count in (0, 1, 5, 10, 11, 50, 99, 100, 150):
        np.testing.assert_allclose(float(schedule(count)), reference(count), rtol=1e-5, atol=1e-12)


def test_weight_decay_skips_vectors_and_clipping_bounds_update():
    params = {"dense": {"kernel": np.full((2, 3), 2.0, np.float32), "bias": np.full((3,), 2.0, np.float32)}}
    config = {"lr": 0.1, "warmup_steps": 0, "weight_decay": 0.5, "clip_norm": 1.0, "trainable": [".*"]}
    optimizer = optim.make_optimizer(config, params, total_steps=10)
    opt_state = optimizer.tx.init(params)
    zero_grads = jax.tree.map(np.zeros_like, params)
    updates, _ = optimizer.tx.update(zero_grads, opt_state, params)
    # Zero gradient: Adam part is 0, decoupled decay is -lr * wd * p on matrices only.
    np.testing.assert_allclose(np.asarray(updates["dense"]["kernel"]), -0.1 * 0.5 * 2.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(updates["dense"]["bias"]), 0.0)

    # Clipping: Adam's first step is lr * g / (|g| + eps) per element whatever the scale, so
    # check the clipped gradient itself: norm 1 after clip_by_global_norm(1).
    huge = jax.tree.map(lambda p: np.full_like(p, 100.0), params)
    clipped, _ = optax.clip_by_global_norm(1.0).update(huge, optax.EmptyState())
    np.testing.assert_allclose(float(optax.tree.norm(clipped)), 1.0, rtol=1e-6)


def test_trainable_regex_typo_is_an_error():
    params = {"encoder": {"kernel": np.zeros((2, 2))}, "head": {"kernel": np.zeros((2, 2))}}
    with pytest.raises(ValueError, match="matches no parameter"):
        optim.trainable_mask(params, ["encodr/.*"])
    with pytest.raises(ValueError, match="no trainable parameter"):
        optim.trainable_mask(params, [])
    assert optim.trainable_mask(params, ["head/.*"]) == {"encoder": {"kernel": False}, "head": {"kernel": True}}


def test_shard_batch_rejects_indivisible_batch():
    mesh = sharding.make_mesh({"data": 2, "fsdp": 4})
    batch_sharding = step.batch_sharding(mesh)
    with pytest.raises(ValueError, match=r"batch\['images'\] has shape \(6, 3\)"):
        step.shard_batch({"images": np.zeros((6, 3))}, batch_sharding)
    with pytest.raises(ValueError, match=r"batch\['task'\] has dtype <U"):
        step.shard_batch({"task": np.array(["pick"] * 8)}, batch_sharding)
    global_batch = step.shard_batch({"images": np.arange(16.0).reshape(8, 2)}, batch_sharding)
    assert global_batch["images"].shape == (8, 2)
    assert len(global_batch["images"].addressable_shards) == 8


def test_parse_arg():
    arg = common.parse_arg(
        "tiny,total_steps=20,lr=1e-3", variant="qwen3vl_4b", total_steps=100, lr=1e-4, runlocal=False, name=None
    )
    assert arg.to_dict() == {"variant": "tiny", "total_steps": 20, "lr": 1e-3, "runlocal": False, "name": None}
    assert isinstance(arg.total_steps, int) and isinstance(arg.lr, float)

    defaults = dict(variant="tiny", total_steps=100, runlocal=False, name="x")
    assert common.parse_arg(None, **defaults).to_dict() == defaults
    assert common.parse_arg("", **defaults).to_dict() == defaults
    flagged = common.parse_arg("runlocal,qwen3vl_4b,name=run 1", **defaults)
    assert (flagged.variant, flagged.runlocal, flagged.name) == ("qwen3vl_4b", True, "run 1")
    assert common.parse_arg("runlocal=false", **defaults).runlocal is False

    with pytest.raises(ValueError, match="unknown config argument 'totl_steps'"):
        common.parse_arg("totl_steps=3", **defaults)
    with pytest.raises(ValueError, match="expected int"):
        common.parse_arg("total_steps=2.5", **defaults)
    with pytest.raises(ValueError, match="expected a boolean"):
        common.parse_arg("runlocal=maybe", **defaults)
    with pytest.raises(ValueError, match="given twice"):
        common.parse_arg("tiny,variant=big", **defaults)
    with pytest.raises(ValueError, match="has no value"):
        common.parse_arg("tiny,big", **defaults)


def test_distributed_arguments_from_environment(monkeypatch):
    assert distributed.distributed_arguments({}) is None
    assert distributed.distributed_arguments({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}) is None
    assert distributed.distributed_arguments(
        {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "2"}
    ) == {"coordinator_address": "10.0.0.1:1234", "num_processes": 4, "process_id": 2}
    with pytest.raises(ValueError, match="JAX_PROCESS_ID"):
        distributed.distributed_arguments({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2"})
    slurm = {"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4", "SLURM_TASKS_PER_NODE": "1(x4)", "SLURM_GPUS_ON_NODE": "8"}
    assert distributed.distributed_arguments(slurm) == {"local_device_ids": list(range(8))}
    assert distributed.distributed_arguments({**slurm, "SLURM_TASKS_PER_NODE": "8(x4)"}) == {}
    assert distributed.distributed_arguments({"TPU_WORKER_HOSTNAMES": "w0,w1,w2,w3"}) == {}
    assert distributed.distributed_arguments({"TPU_WORKER_HOSTNAMES": "w0"}) is None
    assert distributed.distributed_arguments({**slurm, "RMJAX_DISTRIBUTED": "0"}) is None
    assert distributed.distributed_arguments({"RMJAX_DISTRIBUTED": "1"}) == {}

    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kwargs: calls.append(kwargs))
    assert distributed.maybe_initialize_distributed({}) is False
    assert calls == []


def test_state_from_given_params_and_eval_step():
    """A converted checkpoint enters through ``train_state_from_params``; the eval step is the
    loss function without gradients (checked against a direct, unjitted call)."""
    config = toy.get_config()
    mesh = toy.make_mesh(config)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(None)):
        built = toy.build(config, mesh)
        run = built.run
        params = jax.device_get(nn.meta.unbox(built.init_params(jax.random.PRNGKey(7))))
        train_state = state.train_state_from_params(params, run.optimizer.tx, built.rng, run.shardings)
        eval_step = run.eval_step(toy.make_loss_fn(built.model, train=False))
        batch = toy.toy_batch(0, config.batch_size, held_out=True)
        metrics = jax.device_get(eval_step(train_state.params, step.shard_batch(batch, run.batch_sharding), built.rng))
        expected_loss, expected_terms = toy.make_loss_fn(built.model, train=False)(params, batch, built.rng)
    assert int(train_state.step) == 0
    for leaf, given in zip(jax.tree.leaves(train_state.params), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(leaf), given)
    assert all(np.all(np.asarray(m) == 0) for m in jax.tree.leaves(train_state.opt_state) if np.ndim(m) > 0)
    np.testing.assert_allclose(metrics["loss"], float(expected_loss), rtol=1e-6)
    np.testing.assert_allclose(metrics["mse"], float(expected_terms["mse"]), rtol=1e-6)


def test_config_flag_sets_every_data_field_and_lists_whole(tmp_path):
    """Through the real absl flag path: ``--config.data.cameras=a,b`` sets the list whole (a
    Python literal too), ``--config.data.spec=SPEC.json`` names a spec file, None-default fields
    (label_budget) and the rest are settable, and the section builds its ``DataConfig`` by field
    name."""
    from absl import flags as absl_flags

    from configs import pretrain as pretrain_configs
    from rmjax.data.config import DataConfig

    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({"image_keys": {"corner4": "steps/observation/a", "behindGripper": "steps/b"}}))
    argv = [
        "prog", "--config=configs/pretrain.py:tiny", "--config.data.cameras=corner4,behindGripper",
        "--config.data.label_budget=13", "--config.data.prefetch=5", "--config.data.crop_scale=0.5",
        "--config.data.skip_bad_episodes=True", "--config.data.num_parallel_calls=3",
        f"--config.data.spec={spec_file}",
        "--config.optim.trainable=['visual/.*/lora_(a|b)', 'predictor/.*']", "--config.batch_size=4",
    ]
    flag_values = absl_flags.FlagValues()
    common.define_config_flag("config", flag_values=flag_values, sys_argv=argv)
    flag_values(argv)
    config = flag_values.config
    assert list(config.data.cameras) == ["corner4", "behindGripper"]
    assert list(config.optim.trainable) == ["visual/.*/lora_(a|b)", "predictor/.*"]
    data = DataConfig.from_dict(config.data)
    assert data.cameras == ("corner4", "behindGripper") and data.label_budget == "13"
    assert (data.prefetch, data.crop_scale, data.skip_bad_episodes, data.num_parallel_calls) == (5, 0.5, True, 3)
    assert data.spec.image_keys == {"corner4": "steps/observation/a", "behindGripper": "steps/b"}
    assert data.batch_size == 4  # the data section follows config.batch_size
    defaults = DataConfig.from_dict(pretrain_configs.get_config("tiny").data)
    assert set(pretrain_configs.get_config("tiny").data) == {f.name for f in dataclasses.fields(DataConfig)}
    assert defaults.spec is None and defaults.label_budget is None
    with pytest.raises(ValueError, match=r"unknown fields 'cameraz' \(closest: \['cameras'\]\)"):
        DataConfig.from_dict({**config.data.to_dict(), "cameraz": []})
