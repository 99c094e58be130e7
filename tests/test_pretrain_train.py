"""Stage-1 training through launch/pretrain.py and rmjax.train: over-fitting, frozen params,
1-device vs 8-device mesh, streamed evaluation, config arguments (kill -9 + resume:
test_pretrain_resume.py).

Data and model: tests/pretrain_tiny.py (the ``tiny`` config with one layer per module).
Tolerances: mesh comparison 1e-5 (loss and every updated param).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import numpy as np
import optax
import pytest

from configs import pretrain as pretrain_configs
from launch import pretrain as launch
from pretrain_tiny import tiny_config
from pretrain_tiny import write_tiny_dataset
from rmjax import sharding
from rmjax.data.pipeline import make_pretrain_iterator
from rmjax.models import pretrain
from rmjax.train import step


@pytest.fixture(scope="module")
def data_path(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("rlds"))


def _build(config, mesh):
    """(run, initial TrainState, compiled train step) on ``mesh``; call under mesh + rules."""
    data = make_pretrain_iterator(launch.data_configs(config)[0])
    stage1 = launch.build(config, mesh, launch.model_batch(next(data)))
    train_state = launch.initial_state(config, stage1)
    loss_fn = pretrain.make_loss_fn(stage1.model, stage1.run.rules)
    return stage1.run, train_state, stage1.run.train_step(loss_fn)


@pytest.fixture(scope="module")
def one_batch(data_path):
    config = tiny_config(data_path)
    data = make_pretrain_iterator(launch.data_configs(config)[0])
    return launch.model_batch(next(data))


@pytest.fixture(scope="module")
def single_device(data_path):
    """The 1-device run; ``["state"]`` is the current state (train steps donate the old one)."""
    config = tiny_config(data_path)
    mesh = sharding.make_mesh({"data": 1}, devices=jax.devices()[:1])
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(config.sharding.rules)):
        run, train_state, train_step = _build(config, mesh)
    return {"config": config, "mesh": mesh, "run": run, "state": train_state, "train_step": train_step}


def _run_steps(setup, batch, num_steps):
    """``num_steps`` updates on ``batch`` (advances ``setup["state"]``); per-step metrics."""
    history = []
    rules = sharding.rules_from_config(setup["config"].sharding.rules)
    with jax.set_mesh(setup["mesh"]), nn.logical_axis_rules(rules):
        global_batch = step.shard_batch(batch, setup["run"].batch_sharding)
        for _ in range(num_steps):
            setup["state"], metrics = setup["train_step"](setup["state"], global_batch)
            history.append(jax.device_get(metrics))
    return history


@pytest.mark.slow  # 185 s on 2 idle cores (2026-12-16): the 8-device compile
def test_one_step_on_1_and_8_device_meshes_agree(data_path, single_device, one_batch):
    config = single_device["config"]
    initial_1 = jax.device_get(single_device["state"].params)
    metrics_1 = _run_steps(single_device, one_batch, 1)
    after_1 = jax.device_get(single_device["state"].params)

    mesh_8 = sharding.make_mesh({"data": 2, "fsdp": 4})
    with jax.set_mesh(mesh_8), nn.logical_axis_rules(sharding.rules_from_config(config.sharding.rules)):
        run_8, state_8, step_8 = _build(config, mesh_8)
    sharded = [leaf.sharding.spec for leaf in jax.tree.leaves(state_8.params) if leaf.ndim == 2]
    assert any("fsdp" in str(spec) for spec in sharded), "some kernels must be sharded over fsdp"
    jax.tree.map(np.testing.assert_array_equal, initial_1, jax.device_get(state_8.params))
    eight_devices = {"config": config, "mesh": mesh_8, "run": run_8, "state": state_8, "train_step": step_8}
    metrics_8 = _run_steps(eight_devices, one_batch, 1)
    np.testing.assert_allclose(metrics_8[0]["loss"], metrics_1[0]["loss"], rtol=1e-5, atol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5),
                 jax.device_get(eight_devices["state"].params), after_1)


def test_overfitting_one_batch_lowers_the_loss_and_frozen_params_stay(single_device, one_batch):
    run = single_device["run"]
    before = jax.device_get(single_device["state"].params)
    history = _run_steps(single_device, one_batch, 24)
    train_state = single_device["state"]
    losses = [float(m["loss"]) for m in history]
    assert losses[-1] < 0.7 * losses[0], losses
    for name in ("loss_future", "loss_inv", "loss_mask"):
        assert history[-1][name] < history[0][name], (name, history[0][name], history[-1][name])
    after = jax.device_get(train_state.params)
    mask = run.optimizer.trainable_mask
    frozen, trained = 0, 0
    for (path, old), new, trains in zip(jax.tree_util.tree_flatten_with_path(before)[0],
                                        jax.tree.leaves(after), jax.tree.leaves(mask)):
        name = sharding.path_str(path)
        if trains:
            trained += int(not np.array_equal(old, new))
        else:
            frozen += 1
            np.testing.assert_array_equal(old, new, err_msg=f"frozen {name} changed")
            assert not name.endswith(("lora_a", "lora_b")), f"LoRA leaf {name} must train"
    assert frozen > 0 and trained > 0
    # no Adam moments for frozen leaves
    moments = [leaf for leaf in jax.tree.leaves(train_state.opt_state,
                                                is_leaf=lambda x: isinstance(x, optax.MaskedNode))
               if isinstance(leaf, optax.MaskedNode)]
    assert len(moments) >= 2 * frozen


@pytest.mark.slow  # 52-98 s (call; + the module's fixtures) on the loaded 2-core machine: one eval-step compile
def test_evaluation_streams_its_batches_with_the_all_at_once_numbers(data_path, single_device):
    """``launch.pretrain.make_evaluate`` reads, places and frees one held-out batch at a time, and
    gives exactly (bit-equal: the same sums in the same order) the mean of the former way, all
    ``eval_batches`` sharded up front; a second evaluation sees the same batches."""
    num_batches = 3
    config, mesh = tiny_config(data_path, eval_batches=num_batches), single_device["mesh"]
    eval_config = launch.data_configs(config)[1]
    eval_data = make_pretrain_iterator(eval_config)
    rng = jax.random.PRNGKey(launch.EVAL_RNG_SEED)
    batches_on_device = []  # at each eval step: batches on the devices (2 image arrays each)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(config.sharding.rules)):
        stage1 = launch.build(config, mesh, launch.model_batch(next(eval_data)))
        eval_data.set_state({"batches_consumed": 0})
        compiled = stage1.run.eval_step(pretrain.make_loss_fn(stage1.model, stage1.run.rules))

        def counting_step(params, batch, key):
            shape = batch["context_images"].shape  # = future_images'
            batches_on_device.append(sum(array.shape == shape for array in jax.live_arrays()) / 2)
            return compiled(params, batch, key)

        evaluate = launch.make_evaluate(counting_step, eval_data, num_batches, stage1.run.batch_sharding, rng)
        params = single_device["state"].params
        streamed, again = jax.device_get(evaluate(params)), jax.device_get(evaluate(params))
        fresh = make_pretrain_iterator(eval_config)
        up_front = [step.shard_batch(launch.model_batch(next(fresh)), stage1.run.batch_sharding)
                    for _ in range(num_batches)]
        at_once = jax.device_get(step.mean_eval_metrics(counting_step, params, up_front, rng, "eval_"))
    assert batches_on_device == [1] * (2 * num_batches) + [num_batches] * num_batches
    assert set(streamed) == set(at_once) >= {"eval_loss", "eval_loss_future", "eval_loss_inv", "eval_loss_mask"}
    for name, value in at_once.items():  # tolerance 0
        assert float(streamed[name]) == float(value) == float(again[name]), (name, streamed[name], value)


def test_config_variants_and_arguments():
    tiny = pretrain_configs.get_config("tiny,total_steps=20,lr=0.01")
    assert tiny.total_steps == 20 and tiny.optim.lr == 0.01 and tiny.variant == "tiny"
    big = pretrain_configs.get_config("qwen3vl_4b,hf_dir=/ckpt")
    assert big.init.hf_dir == "/ckpt" and big.qwen.vision_config.depth == 24
    assert big.mesh.fsdp == -1 and big.dtype == "bfloat16"
    with pytest.raises(ValueError, match="unknown variant"):
        pretrain_configs.get_config("huge")
    with pytest.raises(ValueError, match="unknown config argument"):
        pretrain_configs.get_config("tiny,steps=3")
    with pytest.raises(ValueError, match="config.data.dataset_dir is empty"):
        launch.data_configs(pretrain_configs.get_config("tiny"))
    linked = pretrain_configs.get_config("tiny")
    linked.batch_size, linked.model.tau_max = 4, 3  # the data section follows the run's batch and horizon
    assert (linked.data.batch_size, linked.data.tau_max) == (4, 3)
    linked.data.contxt_delta = 1
    with pytest.raises(ValueError, match=r"unknown fields 'contxt_delta' \(closest: \['context_delta'"):
        launch.data_configs(linked)
