r"""Stage-1 predictive pre-training: the whole training loop (big_vision style, one file).

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.pretrain \
        --config=configs/pretrain.py:tiny --workdir=/tmp/pretrain_tiny \
        --config.data.path=/path/to/rlds/synthetic/1.0.0 [--config.total_steps=20]

``data.path`` is an RLDS dataset written by ``data_pipelines.rlds_writer`` (the Meta-World
generator's tiny set, or ``tests/data_utils.write_synthetic_dataset``) with a ``train`` and
a ``val`` split (``data.eval_split``, the held-out evaluation loss). The ``tiny`` config
runs ~0.25 s/step (batch 8) after ~40 s of compilation on this 2-core CPU; ``qwen3vl_4b``
is the paper's 8-GPU run (see configs/pretrain.py, and docs/launching.md for TPU pod slices
and SLURM: every host runs this same command; ``jax.distributed.initialize`` is called for
multi-process runs).

Writes to ``--workdir``: ``metrics.jsonl`` (every ``log_every`` steps: step, loss,
loss_future, loss_inv, loss_mask, masked_fraction, grad_norm, learning_rate, examples_per_s;
eval_* every ``eval_every`` steps and at the end, 0 disables), ``tensorboard/``,
``checkpoints/`` (orbax, async every ``checkpoint_every`` steps, keep ``keep_checkpoints``;
resumed automatically, SIGTERM saves and exits) and, at the end, ``export/``: E_theta
(Qwen3-VL vision tower + LoRA) and C_phi with their config, read by
``rmjax.models.pretrain.load_pretrained_branch`` in stage 2.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import ml_collections  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from rmjax import logs, sharding  # noqa: E402
from rmjax.data.config import DataConfig  # noqa: E402
from rmjax.data.pipeline import make_pretrain_iterator  # noqa: E402
from rmjax.models import pretrain  # noqa: E402
from rmjax.train import checkpoint, distributed, metrics_writer, optim, state, step  # noqa: E402

EXPORT_DIR = "export"
EVAL_RNG_SEED = 12345  # fixed masking key of the held-out loss, the same at every evaluation


def data_config(config: ml_collections.ConfigDict, split: str, *, shuffle: bool) -> DataConfig:
    """The ``rmjax.data`` pipeline config of ``split`` (global ``config.batch_size``)."""
    if not config.data.path:
        raise ValueError(
            "config.data.path is empty: pass --config.data.path=DIR with an RLDS dataset "
            "(data_pipelines.rlds_writer output, e.g. the tiny Meta-World set)"
        )
    return DataConfig(
        dataset_dir=config.data.path,
        split=split,
        cameras=tuple(config.data.cameras),
        image_size=config.data.image_size,
        context_delta=config.data.delta,
        tau_min=config.data.tau_min,
        tau_max=config.model.tau_max,
        batch_size=config.batch_size,
        seed=config.seed,
        shuffle=shuffle,
    )


def model_batch(batch: dict) -> dict:
    """Drops the pipeline's bookkeeping keys (episode_id, time): only ``pretrain.BATCH_KEYS``."""
    return {key: batch[key] for key in pretrain.BATCH_KEYS}


@dataclasses.dataclass
class Run:
    """Everything built before the loop (the tests reuse it)."""

    mesh: jax.sharding.Mesh
    rules: tuple
    model: pretrain.PretrainModel
    qwen_config: object
    init_params: Callable
    rng: jax.Array
    optimizer: optim.Optimizer
    abstract_params: object
    shardings: state.TrainState
    batch_sharding: jax.sharding.NamedSharding


def make_mesh(config: ml_collections.ConfigDict) -> jax.sharding.Mesh:
    """The (data, fsdp, tensor) mesh over the first ``config.num_devices`` devices (0: all)."""
    devices = jax.devices()[: config.num_devices] if config.num_devices else jax.devices()
    return sharding.make_mesh(dict(config.mesh), devices=devices)


def setup(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh, example_batch: dict) -> Run:
    """Model, optimizer and shardings; call under ``jax.set_mesh(mesh)`` and the logical rules.

    ``example_batch``: one (host) batch, or ``ShapeDtypeStruct``s of one, for the shapes.
    """
    rules = sharding.rules_from_config(config.sharding.rules)
    model, qwen_config = pretrain.model_from_config(config)
    # Params do not depend on the batch size: initialise on one zero example.
    example_shapes = {key: ((1,) + tuple(x.shape[1:]), x.dtype) for key, x in model_batch(example_batch).items()}

    def init_params(rng):
        example = {key: jnp.zeros(shape, dtype) for key, (shape, dtype) in example_shapes.items()}
        example["tau"] = jnp.ones_like(example["tau"])
        return pretrain.init_params(model, rng, example)

    rng = jax.random.PRNGKey(config.seed)
    abstract_params = jax.eval_shape(init_params, rng)
    optimizer = optim.make_optimizer(config.optim, abstract_params, config.total_steps)
    return Run(
        mesh=mesh,
        rules=rules,
        model=model,
        qwen_config=qwen_config,
        init_params=init_params,
        rng=rng,
        optimizer=optimizer,
        abstract_params=abstract_params,
        shardings=state.state_shardings(abstract_params, optimizer.tx, mesh, rules),
        batch_sharding=step.batch_sharding(mesh, rules),
    )


def initial_state(config: ml_collections.ConfigDict, run: Run) -> state.TrainState:
    """Step-0 state: random, or with the Qwen3-VL vision tower from ``config.init``."""
    if not (config.init.hf_dir or config.init.orbax_path):
        return state.init_train_state(run.init_params, run.optimizer.tx, run.rng, run.shardings)
    from rmjax import convert

    if config.init.hf_dir:
        loaded_config, loaded = convert.load_hf_qwen3_vl(config.init.hf_dir, mesh=run.mesh, rules=run.rules)
        source = config.init.hf_dir
    else:
        loaded_config, loaded = convert.load_params(config.init.orbax_path, mesh=run.mesh, rules=run.rules)
        source = config.init.orbax_path
    if loaded_config.vision != run.qwen_config.vision:
        raise ValueError(
            f"config.init: the vision tower of {source} ({loaded_config.vision}) differs from "
            f"config.qwen.vision_config ({run.qwen_config.vision})"
        )
    params_rng, train_rng = jax.random.split(run.rng)
    random_params = jax.jit(
        lambda rng: state.unboxed(run.init_params(rng)), out_shardings=run.shardings.params
    )(params_rng)
    params = pretrain.with_pretrained_vision(random_params, loaded["visual"])
    logging.info("initialised the vision tower from %s", source)
    return state.train_state_from_params(params, run.optimizer.tx, train_rng, run.shardings)


def evaluate(eval_step, params, eval_batches, rng) -> dict:
    """Mean of the eval metrics over the held-out batches, as ``eval_<name>``."""
    totals: dict = {}
    for batch in eval_batches:
        for name, value in eval_step(params, batch, rng).items():
            totals[name] = totals.get(name, 0.0) + value
    return {f"eval_{name}": value / len(eval_batches) for name, value in totals.items()}


def train(config: ml_collections.ConfigDict, workdir: str) -> state.TrainState:
    """The loop: resumes from ``workdir`` when it holds a checkpoint; returns the final state."""
    distributed.maybe_initialize_distributed()
    mesh = make_mesh(config)
    train_data = make_pretrain_iterator(data_config(config, config.data.train_split, shuffle=True))
    eval_data = make_pretrain_iterator(data_config(config, config.data.eval_split, shuffle=False))
    eval_host_batches = [model_batch(next(eval_data)) for _ in range(max(1, config.eval_batches))]
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(config.sharding.rules)):
        run = setup(config, mesh, eval_host_batches[0])
        ckpt = checkpoint.Checkpointer(
            workdir, save_every=config.checkpoint_every, keep=config.keep_checkpoints
        )
        restored = ckpt.restore_latest(
            state.abstract_train_state(run.abstract_params, run.optimizer.tx, run.shardings)
        )
        if restored is None:
            train_state = initial_state(config, run)
        else:
            train_state, data_state = restored
            train_data.set_state(data_state)
        current_step = int(train_state.step)
        logging.info("starting at step %d of %d on mesh %s", current_step, config.total_steps,
                     dict(mesh.shape))

        loss_fn = pretrain.make_loss_fn(run.model, run.rules)
        train_step = step.make_train_step(loss_fn, run.optimizer, run.shardings, run.batch_sharding)
        eval_step = step.make_eval_step(loss_fn, run.shardings, run.batch_sharding)
        eval_batches = [step.shard_batch(batch, run.batch_sharding) for batch in eval_host_batches]
        eval_rng = jax.random.PRNGKey(EVAL_RNG_SEED)
        writer = metrics_writer.MetricsWriter(
            workdir, total_steps=config.total_steps, batch_size=config.batch_size,
            resume_step=current_step, tensorboard=config.tensorboard, progress=config.progress,
        )
        finished = True
        while current_step < config.total_steps:
            batch = step.shard_batch(model_batch(next(train_data)), run.batch_sharding)
            train_state, metrics = train_step(train_state, batch)
            current_step += 1
            evaluated = bool(config.eval_every) and (
                current_step % config.eval_every == 0 or current_step == config.total_steps
            )
            if evaluated:
                metrics = {**metrics, **evaluate(eval_step, train_state.params, eval_batches, eval_rng)}
            if evaluated or current_step % config.log_every == 0 or current_step == config.total_steps:
                writer.write(current_step, metrics)
            if ckpt.should_stop(current_step):
                ckpt.save(current_step, train_state, train_data.get_state(), force=True)
                logging.warning("stopping at step %d after a preemption request", current_step)
                finished = False
                break
            ckpt.save(current_step, train_state, train_data.get_state(),
                      force=current_step == config.total_steps)
        ckpt.wait_until_finished()
        ckpt.close()
        writer.close()
        if finished:
            path = pretrain.export_pretrained_branch(
                os.path.join(workdir, EXPORT_DIR), train_state.params, run.model, run.qwen_config,
                metadata={"cameras": list(config.data.cameras), "image_size": config.data.image_size,
                          "delta": config.data.delta, "step": current_step,
                          "dataset": config.data.path},
            )
            logging.info("exported E_theta + C_phi to %s", path)
    return train_state


FLAGS = flags.FLAGS


def main(argv):
    del argv
    logs.setup(FLAGS.workdir)
    train(FLAGS.config, FLAGS.workdir)


if __name__ == "__main__":
    config_flags.DEFINE_config_file("config", None, "configs/pretrain.py:VARIANT", lock_config=True)
    flags.DEFINE_string("workdir", None, "run directory (checkpoints, metrics, export)", required=True)
    app.run(main)
