r"""Stage-1 predictive pre-training: config -> model, data, set-up -> ``rmjax.train.loop``.

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.pretrain \
        --config=configs/pretrain.py:tiny --workdir=/tmp/pretrain_tiny \
        --config.data.dataset_dir=/path/to/rlds/synthetic/1.0.0 [--config.total_steps=20]

``data.dataset_dir`` is an RLDS dataset written by ``data_pipelines.rlds_writer`` (the
Meta-World generator's tiny set, or ``data_pipelines.synthetic.write_synthetic_dataset``) with
the ``data.split`` training split and the ``eval_split`` held-out split (the evaluation loss).
Any other RLDS layout (Open X-Embodiment ...) is read through ``--config.data.spec=SPEC.json``
(``python -m data_pipelines.ingest.dataset_specs`` suggests one; several state keys are
concatenated, and their total size must be ``config.model.state_dim``); several datasets with
``--config.data.mixture="[{'dataset_dir': A, 'spec': A.json, 'weight': 3}, {'dataset_dir': B}]"``
(``rmjax.data.config.DataConfig.mixture``).
The ``tiny`` config runs ~0.25 s/step (batch 8) after ~40 s of compilation on this 2-core CPU;
``qwen3vl_4b`` is the paper's 8-GPU run (see configs/pretrain.py, and docs/launching.md for TPU
pod slices and SLURM: every host runs this same command; ``jax.distributed.initialize`` is
called for multi-process runs).

Writes to ``--workdir`` (``rmjax.runs``): ``metrics.jsonl`` (every ``log_every`` steps: step,
loss, loss_future, loss_inv, loss_mask, masked_fraction, grad_norm, learning_rate,
examples_per_s; eval_* every ``eval_every`` steps and at the end, 0 disables),
``tensorboard/``, ``checkpoints/`` (orbax, async every ``checkpoint_every`` steps, keep
``keep_checkpoints``; resumed automatically, SIGTERM saves and exits) and, at the end,
``export/``: E_theta (Qwen3-VL vision tower + LoRA) and C_phi with their config, read by
``rmjax.runs.read_branch_export`` in stage 2.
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
from absl import flags  # noqa: E402

from configs import common  # noqa: E402
from rmjax import logs, paths, runs, sharding  # noqa: E402
from rmjax.data.config import DataConfig  # noqa: E402
from rmjax.data.pipeline import check_state_dim, make_pretrain_iterator  # noqa: E402
from rmjax.models import pretrain  # noqa: E402
from rmjax.train import distributed, loop, setup, state, step  # noqa: E402
from rmjax.tree import merge_params, unboxed  # noqa: E402

EVAL_RNG_SEED = 12345  # fixed masking key of the held-out loss, the same at every evaluation


def data_configs(config: ml_collections.ConfigDict) -> tuple[DataConfig, DataConfig]:
    """The training pipeline (``config.data``) and the held-out one (``config.eval_split``)."""
    train = DataConfig.from_dict(config.data)
    if not train.members:
        raise ValueError("config.data.dataset_dir is empty: pass --config.data.dataset_dir=DIR with an RLDS "
                         "dataset (data_pipelines.rlds_writer output, e.g. the tiny Meta-World set; another "
                         "RLDS layout with --config.data.spec=SPEC.json), or --config.data.mixture")
    return train, train.held_out(config.eval_split)


def model_batch(batch: dict) -> dict:
    """Drops the pipeline's bookkeeping keys (episode_id, time): only ``pretrain.BATCH_KEYS``."""
    return {key: batch[key] for key in pretrain.BATCH_KEYS}


def make_evaluate(eval_step, eval_data, num_batches: int, batch_sharding, rng) -> Callable[[object], dict]:
    """``evaluate(params) -> {eval_*: mean}`` over the first ``num_batches`` batches of ``eval_data``
    (a ``make_pretrain_iterator`` of the held-out split), streamed: each batch is read, placed,
    evaluated and freed in turn (``step.mean_eval_metrics`` with ``place``), so one batch is on
    the devices at a time. ``eval_data`` restarts at batch 0 after every evaluation (dropping
    what its pipeline prefetched), so every evaluation sees the same batches."""

    def evaluate(params) -> dict:
        batches = (model_batch(batch) for _, batch in zip(range(num_batches), eval_data))
        try:
            return step.mean_eval_metrics(eval_step, params, batches, rng, "eval_",
                                          place=lambda batch: step.shard_batch(batch, batch_sharding))
        finally:
            eval_data.set_state({"batches_consumed": 0})

    return evaluate


@dataclasses.dataclass
class Stage1:
    """The model and everything built before the loop (tests and benchmarks reuse it)."""

    model: pretrain.PretrainModel
    qwen_config: object
    init_params: Callable
    rng: jax.Array
    run: setup.Setup


def build(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh, example_batch: dict) -> Stage1:
    """Model, optimizer and shardings; call under ``jax.set_mesh(mesh)`` and the logical rules.

    ``example_batch``: one (host) batch, or ``ShapeDtypeStruct``s of one, for the shapes.
    """
    model, qwen_config = pretrain.model_from_config(config)
    # Params do not depend on the batch size: initialise on one zero example.
    example_shapes = {key: ((1,) + tuple(x.shape[1:]), x.dtype) for key, x in model_batch(example_batch).items()}

    def init_params(rng):
        example = {key: jnp.zeros(shape, dtype) for key, (shape, dtype) in example_shapes.items()}
        example["tau"] = jnp.ones_like(example["tau"])
        return pretrain.init_params(model, rng, example)

    rng = jax.random.PRNGKey(config.seed)
    run = setup.make_setup(init_params, rng, config.optim, config.total_steps, mesh,
                           sharding.rules_from_config(config.sharding.rules))
    return Stage1(model, qwen_config, init_params, rng, run)


def initial_state(config: ml_collections.ConfigDict, stage1: Stage1) -> state.TrainState:
    """Step-0 state: random, or with the vision tower from ``config.init`` (``runs.load_init``:
    a Qwen3-VL checkpoint, or a stage-1 export's tower, e.g. the generic pre-training)."""
    run = stage1.run
    loaded = runs.load_init(config.init, mesh=run.mesh, rules=run.rules, qwen_config=stage1.qwen_config,
                            check_text=False)
    if loaded is None:
        return state.init_train_state(stage1.init_params, run.optimizer.tx, stage1.rng, run.shardings)
    params_rng, train_rng = jax.random.split(stage1.rng)
    params = jax.jit(lambda rng: unboxed(stage1.init_params(rng)), out_shardings=run.shardings.params)(params_rng)
    params = {**params, "visual": merge_params(params["visual"], loaded.params["visual"],
                                               where=f"config.init {loaded.source}")}
    logging.info("initialised the vision tower from %s", loaded.source)
    return state.train_state_from_params(params, run.optimizer.tx, train_rng, run.shardings)


def train(config: ml_collections.ConfigDict, workdir: str, *, stop_at_step: int | None = None,
          allow_config_change: bool = False) -> loop.LoopResult:
    """Runs (or resumes, from ``workdir``: under the config its start recorded, ``runs.check_resume_config``,
    unless ``allow_config_change``) the loop; at the end writes ``export/``."""
    runs.check_resume_config(workdir, config, runs.PRETRAIN_CONFIG_FILE, allow_change=allow_config_change)
    distributed.maybe_initialize_distributed()
    runs.write_run_config(workdir, config, runs.PRETRAIN_CONFIG_FILE)
    mesh = setup.make_mesh(config.mesh, config.num_devices)
    train_config, eval_config = data_configs(config)
    train_data = make_pretrain_iterator(train_config)
    check_state_dim(train_data, config.model.state_dim, "config.model.state_dim")
    eval_data = make_pretrain_iterator(eval_config)
    example = model_batch(next(eval_data))  # the shapes; evaluations stream from batch 0
    eval_data.set_state({"batches_consumed": 0})
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(config.sharding.rules)):
        stage1 = build(config, mesh, example)
        del example
        loss_fn = pretrain.make_loss_fn(stage1.model, stage1.run.rules)
        evaluate = make_evaluate(stage1.run.eval_step(loss_fn), eval_data, max(1, config.eval_batches),
                                 stage1.run.batch_sharding, jax.random.PRNGKey(EVAL_RNG_SEED))

        def export(last_step, train_state):
            path = runs.write_branch_export(
                workdir, train_state.params, stage1.model, stage1.qwen_config,
                metadata={"cameras": list(train_config.camera_names), "image_size": train_config.image_size,
                          "delta": train_config.context_delta, "step": last_step,
                          "dataset": train_config.data_name})
            logging.info("exported E_theta + C_phi to %s", path)

        return loop.train(
            workdir, stage1.run, loop.LoopConfig.from_config(config), loss_fn=loss_fn, data=train_data,
            init_state=lambda: initial_state(config, stage1), prepare=model_batch,
            evaluate=evaluate,
            on_finish=export, stop_at_step=stop_at_step)


FLAGS = flags.FLAGS


def main(argv):
    del argv
    paths.exit_unless_writable(FLAGS.workdir, "--workdir")
    paths.exit_unless_supported(FLAGS.config.data.dataset_dir, "--config.data.dataset_dir")
    logs.setup(FLAGS.workdir)
    train(FLAGS.config, FLAGS.workdir, allow_config_change=FLAGS.allow_config_change)


if __name__ == "__main__":
    common.define_config_flag("config", "configs/pretrain.py:VARIANT")
    flags.DEFINE_string("workdir", None, "run directory (checkpoints, metrics, export)", required=True)
    flags.DEFINE_bool("allow_config_change", False, "Resume a workdir whose checkpoints were trained under "
                      "another config (the differences are logged); default: an error listing them.")
    common.run(main)
