"""Non-finite guards of the one training loop (issue 14.2): a NaN never enters the state, the run
stops naming the step and the term after keeping the last good checkpoint (or skips and counts
with ``on_non_finite="skip"``), and NaN initial or restored params are refused naming the leaf.

Driven on the toy model of ``tests/toy_run.py`` through ``rmjax.train.loop.train``.
"""

from __future__ import annotations

import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import toy_run as toy
from rmjax import sharding
from rmjax.train import checkpoint, loop, state, step
from rmjax.tree import flat

BAD_BATCH = 5  # the 6th step's batch holds a NaN


class PoisonedData(toy.ToyData):
    """``toy.ToyData`` whose batch ``BAD_BATCH`` has a NaN input."""

    def __next__(self):
        index = self.next_batch
        batch = super().__next__()
        if index == BAD_BATCH:
            batch["inputs"] = batch["inputs"].copy()
            batch["inputs"][0, 0] = np.nan
        return batch


def _config(**overrides):
    config = toy.get_config()
    config.total_steps = 10
    config.checkpoint_every = 2
    config.eval_every = 0
    for name, value in overrides.items():
        config[name] = value
    return config


def _train(config, workdir, *, data=None, init_state=None, on_finish=None, **loop_overrides):
    mesh = toy.make_mesh(config)
    rules = sharding.rules_from_config(config.sharding_rules)
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        built = toy.build(config, mesh)
        default_init = lambda: state.init_train_state(  # noqa: E731
            built.init_params, built.run.optimizer.tx, built.rng, built.run.shardings)
        loop_config = loop.LoopConfig.from_config(config)
        if loop_overrides:
            loop_config = loop.LoopConfig(**{**loop_config.to_dict(), **loop_overrides})
        return loop.train(str(workdir), built.run, loop_config, loss_fn=toy.make_loss_fn(built.model, train=True),
                          data=data or PoisonedData(config.batch_size, config.seed),
                          init_state=init_state or default_init, on_finish=on_finish)


def _all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(leaf)))) for leaf in jax.tree.leaves(tree))


def test_train_step_applies_no_update_on_a_non_finite_loss():
    config = _config()
    mesh = toy.make_mesh(config)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(config.sharding_rules)):
        built = toy.build(config, mesh)
        train_state = state.init_train_state(built.init_params, built.run.optimizer.tx, built.rng,
                                             built.run.shardings)
        before = jax.device_get(train_state)
        train_step = built.run.train_step(toy.make_loss_fn(built.model, train=True))
        data = PoisonedData(config.batch_size, config.seed)
        data.set_state({"next_batch": BAD_BATCH})
        after, metrics = train_step(train_state, step.shard_batch(next(data), built.run.batch_sharding))
        after = jax.device_get(after)
    assert float(metrics[step.FINITE_METRIC]) == 0.0
    assert not np.isfinite(float(metrics["loss"]))
    assert int(after.step) == int(before.step) + 1
    for (path, old), new in zip(flat(before.params).items(), jax.tree.leaves(after.params)):
        np.testing.assert_array_equal(np.asarray(new), np.asarray(old), err_msg=path)
    for old, new in zip(jax.tree.leaves(before.opt_state), jax.tree.leaves(after.opt_state)):
        np.testing.assert_array_equal(np.asarray(new), np.asarray(old))


def test_stop_names_the_step_and_keeps_the_last_good_checkpoint(tmp_path):
    exported = []
    with pytest.raises(loop.NonFiniteError, match=r"train step 6: non-finite .*loss") as raised:
        _train(_config(), tmp_path, on_finish=lambda *args: exported.append(args))
    assert "on_non_finite=skip" in str(raised.value)
    assert exported == []  # no export of a failed run
    ckpt = checkpoint.Checkpointer(str(tmp_path), save_every=2, handle_sigterm=False)
    try:
        assert ckpt.latest_step() == 4  # steps 2 and 4 were saved; nothing from step 6 on
    finally:
        ckpt.close()
    # Resuming restarts from step 4 and stops again at the same step.
    with pytest.raises(loop.NonFiniteError, match="train step 6"):
        _train(_config(), tmp_path)


def test_skip_counts_the_bad_step_and_finishes_finite(tmp_path):
    result = _train(_config(), tmp_path, on_non_finite="skip")
    assert result.finished and result.step == 10 and result.skipped_steps == 1
    assert _all_finite(jax.device_get(result.state.params))
    assert '"skipped_steps": 1' in open(os.path.join(tmp_path, "metrics.jsonl")).read().splitlines()[-1]


def test_non_finite_initial_params_are_refused_naming_the_leaf(tmp_path):
    config = _config()
    mesh = toy.make_mesh(config)
    with jax.set_mesh(mesh):
        built = toy.build(config, mesh)

    def poisoned_init():
        good = state.init_train_state(built.init_params, built.run.optimizer.tx, built.rng, built.run.shardings)
        params = jax.tree_util.tree_map_with_path(
            lambda path, leaf: leaf.at[0].set(jnp.inf) if sharding.path_str(path) == "head/bias" else leaf,
            good.params)
        return good.replace(params=params)

    with pytest.raises(ValueError, match=r"step-0 params .*first is 'head/bias'"):
        _train(config, tmp_path, data=toy.ToyData(config.batch_size, config.seed), init_state=poisoned_init)


def test_on_non_finite_must_be_stop_or_skip():
    with pytest.raises(ValueError, match="on_non_finite"):
        loop.LoopConfig(total_steps=1, batch_size=1, on_non_finite="ignore")
