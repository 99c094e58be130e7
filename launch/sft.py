r"""Stage-2 Temporal SFT of the causal monitor: the whole training loop (big_vision style, one file).

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.sft \
        --config=configs/sft.py:tiny --workdir=/tmp/sft_tiny \
        --config.data.path=DATA/monitor/1.0.0 \
        [--config.init.pretrained_branch=PRETRAIN_WORKDIR/export] [--config.data.label_budget=2]

``data.path`` is a labelled RLDS dataset (``data_pipelines.rlds_writer`` layout) with the
``data.train_split`` and ``data.val_split`` splits. With ``init.pretrained_branch`` the run is
RoboMonitor (the VLM's vision tower starts from stage-1 E_theta; a frozen E_theta + C_phi
copy feeds the fusion modules); without it a Qwen3-VL baseline (``loss.pointwise`` selects
Pointwise SFT). The mesh, train/eval steps, checkpoints (resume, SIGTERM, corrupt fallback)
and metrics are the shared ``rmjax.train`` machinery, driven as ``launch/pretrain.py`` does.

Writes to ``--workdir``: ``config.json`` (this run's config; ``stage1_branch.json`` too for
RoboMonitor: with it ``rmjax.models.monitor.load_monitor(WORKDIR)`` rebuilds the model),
``metrics.jsonl`` / ``tensorboard/`` (loss terms, grad norm, lr, and every ``eval_every``
steps ``val_loss``, ``val_phase_accuracy`` ...), ``checkpoints/`` (resume) and ``best/``: the
params with the highest validation phase accuracy of the final readout (``best_metric``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import jax  # noqa: E402
import ml_collections  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from configs.sft import method_name  # noqa: E402
from launch.pretrain import evaluate, make_mesh  # noqa: E402
from rmjax import logs, sharding  # noqa: E402
from rmjax.data.config import DataConfig  # noqa: E402
from rmjax.data.pipeline import make_eval_iterator, make_sft_iterator  # noqa: E402
from rmjax.losses.monitor import MonitorLossWeights  # noqa: E402
from rmjax.models import monitor  # noqa: E402
from rmjax.models import pretrain  # noqa: E402
from rmjax.train import checkpoint, distributed, metrics_writer, optim, state, step  # noqa: E402


def data_config(config: ml_collections.ConfigDict, *, training: bool) -> DataConfig:
    """Temporal SFT windows of ``data.train_split`` (budget, pairs, shuffle) or the whole
    ``data.val_split`` in order (validation)."""
    if not config.data.path:
        raise ValueError("config.data.path is empty: pass --config.data.path=DIR with a labelled RLDS dataset "
                         "(e.g. the tiny Meta-World set's monitor/1.0.0)")
    return DataConfig(
        dataset_dir=config.data.path,
        split=config.data.train_split if training else config.data.val_split,
        cameras=tuple(config.data.cameras),
        image_size=config.data.image_size,
        window=config.data.window,
        context_delta=config.data.delta,
        batch_size=config.batch_size,
        seed=config.seed,
        shuffle=training,
        pairs=bool(config.data.pairs) and training,
        label_budget=(config.data.label_budget or None) if training else None,
        augment=bool(config.data.augment) and training,
        normalize=False,  # the monitor reads no state or action
        num_parallel_calls=config.data.num_parallel_calls,
    )


def loss_weights(config: ml_collections.ConfigDict) -> MonitorLossWeights:
    return MonitorLossWeights(**config.loss.to_dict())


def load_branch(config: ml_collections.ConfigDict):
    """``(PretrainedBranch, its config.json document)`` of ``init.pretrained_branch``, or (None, None)."""
    directory = config.init.pretrained_branch
    if not directory:
        return None, None
    branch = pretrain.load_pretrained_branch(directory)
    with open(os.path.join(directory, pretrain.BRANCH_CONFIG_FILE)) as f:
        document = json.load(f)
    metadata = branch.metadata
    for key, ours in (("cameras", list(config.data.cameras)), ("image_size", config.data.image_size),
                      ("delta", config.data.delta)):
        if key in metadata and metadata[key] != ours:
            raise ValueError(f"stage-1 export {directory} was trained with {key}={metadata[key]!r}, but "
                             f"config.data.{key}={ours!r}; they must match")
    return branch, document


def optimizer_config(config: ml_collections.ConfigDict, use_branch: bool) -> ml_collections.ConfigDict:
    """``config.optim`` with the fusion modules among the trainable regexes iff the branch exists."""
    optim_config = ml_collections.ConfigDict(config.optim.to_dict())
    optim_config.trainable = list(config.optim.trainable) + (
        list(config.optim.trainable_with_branch) if use_branch else [])
    del optim_config.trainable_with_branch
    return optim_config


def initial_params(config: ml_collections.ConfigDict, model: monitor.MonitorModel, rng, example, branch,
                   mesh, rules, params_shardings):
    """Step-0 params (unboxed, on ``mesh``): random, the VLM from ``init.hf_dir`` /
    ``init.orbax_path``, and for RoboMonitor the stage-1 E_theta and C_phi; the stage-2 LoRA
    starts at zero B. Call under ``jax.set_mesh(mesh)``."""
    params = jax.jit(lambda key: state.unboxed(monitor.init_monitor_params(model, key, example)),
                     out_shardings=params_shardings)(rng)
    if config.init.hf_dir or config.init.orbax_path:
        from rmjax import convert

        if config.init.hf_dir:
            loaded_config, vlm = convert.load_hf_qwen3_vl(config.init.hf_dir, mesh=mesh, rules=rules)
        else:
            loaded_config, vlm = convert.load_params(config.init.orbax_path, mesh=mesh, rules=rules)
        if loaded_config.text != model.qwen_config.text or loaded_config.vision != model.qwen_config.vision:
            raise ValueError("config.init: the checkpoint's Qwen3-VL config differs from config.qwen")
        params = monitor.load_vlm_into(params, vlm)
        logging.info("initialised the VLM from %s", config.init.hf_dir or config.init.orbax_path)
    if branch is not None:
        on_mesh = jax.device_put(branch.params, sharding.replicated(mesh))
        params = monitor.load_pretrained_into(params, dataclasses.replace(branch, params=on_mesh))
        logging.info("initialised the vision tower and the frozen branch from %s", config.init.pretrained_branch)
    return jax.device_put(params, params_shardings)  # loaded leaves -> the params' own shardings


def validate(eval_step, params, val_data, encoder, batch_sharding, num_batches: int) -> dict:
    """``val_*`` means over the validation windows, and ``val_phase_accuracy`` of the final readout."""
    val_data.set_state({"batches_consumed": 0})
    limit = num_batches or val_data.num_batches
    batches = [step.shard_batch(encoder.device_batch(batch), batch_sharding)
               for _, batch in zip(range(limit), val_data)]
    metrics = evaluate(eval_step, params, batches, jax.random.PRNGKey(0))  # the monitor ignores the rng
    metrics = {name.replace("eval_", "val_", 1): value for name, value in metrics.items()}
    metrics["val_phase_accuracy"] = metrics["val_phase_correct"] / max(float(metrics["val_phase_count"]), 1.0)
    return metrics


def write_run_files(workdir: str, config: ml_collections.ConfigDict, branch_document) -> None:
    """``config.json`` (+ ``stage1_branch.json``): what ``monitor.load_monitor`` rebuilds from."""
    if jax.process_index() != 0:
        return
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, monitor.CONFIG_FILE), "w") as f:
        f.write(config.to_json(indent=1))
    if branch_document is not None:
        with open(os.path.join(workdir, monitor.BRANCH_DOCUMENT_FILE), "w") as f:
            json.dump(branch_document, f, indent=1)


def train(config: ml_collections.ConfigDict, workdir: str, *, stop_at_step: int | None = None) -> state.TrainState:
    """The loop: resumes from ``workdir`` when it holds a checkpoint; returns the final state.

    ``stop_at_step`` ends this call after that step as a preemption would (checkpoint saved),
    so a later call resumes; used by the resume test.
    """
    distributed.maybe_initialize_distributed()
    mesh = make_mesh(config)
    rules = sharding.rules_from_config(config.sharding.rules)
    branch, branch_document = load_branch(config)
    model, encoder = monitor.monitor_from_config(config, branch_document)
    logging.info("method %s: window H=%d, %d tokens per window", method_name(config), config.data.window,
                 model.layout.length)
    write_run_files(workdir, config, branch_document)
    train_data = make_sft_iterator(data_config(config, training=True))
    val_data = make_eval_iterator(data_config(config, training=False))
    example = {key: value[:1] for key, value in encoder.device_batch(next(val_data)).items()
               if key in monitor.MODEL_INPUT_KEYS}

    with jax.set_mesh(mesh):
        rng = jax.random.PRNGKey(config.seed)
        params_rng, train_rng = jax.random.split(rng)
        abstract_params = jax.eval_shape(lambda key: monitor.init_monitor_params(model, key, example), params_rng)
        optimizer = optim.make_optimizer(optimizer_config(config, branch is not None), abstract_params,
                                         config.total_steps)
        shardings = state.state_shardings(abstract_params, optimizer.tx, mesh, rules)
        batch_sharding = step.batch_sharding(mesh, rules)
        ckpt = checkpoint.Checkpointer(workdir, save_every=config.checkpoint_every, keep=config.keep_checkpoints,
                                       best_metric=config.best_metric, best_mode="max")
        restored = ckpt.restore_latest(state.abstract_train_state(abstract_params, optimizer.tx, shardings))
        if restored is None:
            params = initial_params(config, model, params_rng, example, branch, mesh, rules, shardings.params)
            train_state = state.train_state_from_params(params, optimizer.tx, train_rng, shardings)
        else:
            train_state, data_state = restored
            train_data.set_state(data_state)
        current_step = int(train_state.step)
        logging.info("starting at step %d of %d on mesh %s", current_step, config.total_steps, dict(mesh.shape))

        loss_fn = monitor.make_loss_fn(model, loss_weights(config), rules)
        train_step = step.make_train_step(loss_fn, optimizer, shardings, batch_sharding)
        eval_step = step.make_eval_step(loss_fn, shardings, batch_sharding)
        writer = metrics_writer.MetricsWriter(
            workdir, total_steps=config.total_steps, batch_size=config.batch_size, resume_step=current_step,
            tensorboard=config.tensorboard, progress=config.progress)
        while current_step < config.total_steps:
            batch = step.shard_batch(encoder.device_batch(next(train_data)), batch_sharding)
            train_state, metrics = train_step(train_state, batch)
            current_step += 1
            last = current_step == config.total_steps
            evaluated = current_step % config.eval_every == 0 or last
            if evaluated:
                val_metrics = validate(eval_step, train_state.params, val_data, encoder, batch_sharding,
                                       config.eval_batches)
                ckpt.save_best(current_step, train_state.params, val_metrics)
                metrics = {**metrics, **val_metrics}
            if current_step % config.log_every == 0 or evaluated:
                writer.write(current_step, metrics)
            if ckpt.should_stop(current_step) or current_step == stop_at_step:
                ckpt.save(current_step, train_state, train_data.get_state(), force=True)
                logging.warning("stopping at step %d (preemption request)", current_step)
                break
            ckpt.save(current_step, train_state, train_data.get_state(), force=last)
        ckpt.wait_until_finished()
        ckpt.close()
        writer.close()
    return train_state


FLAGS = flags.FLAGS


def main(argv):
    del argv
    logs.setup(FLAGS.workdir)
    train(FLAGS.config, FLAGS.workdir)


if __name__ == "__main__":
    config_flags.DEFINE_config_file("config", None, "configs/sft.py:VARIANT", lock_config=True)
    flags.DEFINE_string("workdir", None, "run directory (config, checkpoints, best, metrics)", required=True)
    app.run(main)
