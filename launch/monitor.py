r"""Stage-2 Temporal SFT of the causal monitor: config -> model, data, set-up -> ``rmjax.train.loop``.

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.monitor \
        --config=configs/monitor.py:tiny --workdir=/tmp/monitor_tiny \
        --config.data.dataset_dir=DATA/monitor/1.0.0 \
        [--config.init.pretrained_branch=PRETRAIN_WORKDIR/export] [--config.data.label_budget=2]

``data.dataset_dir`` is a labelled RLDS dataset (``data_pipelines.rlds_writer`` layout, or
another with ``--config.data.spec=SPEC.json``; several with ``--config.data.mixture``, see
``launch/pretrain.py``) with the ``data.split`` training split and the ``eval_split`` validation
split. With
``init.pretrained_branch`` the run is RoboMonitor (the VLM's vision tower starts from stage-1
E_theta; a frozen E_theta + C_phi copy feeds the fusion modules); ``init.vision_tower`` starts
only the VLM's tower from a stage-1 export; without either a Qwen3-VL baseline
(``loss.pointwise`` selects Pointwise SFT). Mesh, steps, checkpoints (resume, SIGTERM, corrupt
fallback), best-by-validation and metrics are ``rmjax.train``'s, as in ``launch/pretrain.py``.

Writes to ``--workdir`` (``rmjax.runs``): ``config.json``, ``phases.json`` (and
``stage1_branch.json`` / ``stage1_tower.json``: with them ``rmjax.runs.load_monitor(WORKDIR)``
rebuilds the model), ``metrics.jsonl`` / ``tensorboard/`` (loss terms, grad norm, lr, and every
``eval_every`` steps ``val_loss``, ``val_phase_accuracy`` ...), ``checkpoints/`` (resume) and
``best/``: the params with the highest validation phase accuracy of the final readout
(``best_metric``).

With ``precompute_branch`` (``configs/monitor.py`` tiny / small) a RoboMonitor run computes its
frozen branch's H_j, z_j once per timestep of the training and validation episodes before step 0
(``rmjax.models.branch_context``) and its steps gather them instead of running the branch.
"""

from __future__ import annotations

import dataclasses
import logging
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import jax  # noqa: E402
import ml_collections  # noqa: E402
from absl import flags  # noqa: E402

from configs import common  # noqa: E402
from rmjax import logs, paths, runs, sharding  # noqa: E402
from rmjax.data.config import DataConfig  # noqa: E402
from rmjax.data.distinct import with_distinct_frames  # noqa: E402
from rmjax.data.pipeline import make_eval_iterator, make_sft_iterator  # noqa: E402
from rmjax.losses.monitor import MonitorLossWeights  # noqa: E402
from rmjax.models import branch_context, monitor  # noqa: E402
from rmjax.train import distributed, loop, optim, setup, state, step  # noqa: E402
from rmjax.tree import unboxed  # noqa: E402


def data_configs(config: ml_collections.ConfigDict) -> tuple[DataConfig, DataConfig]:
    """Temporal SFT windows of ``config.data`` (budget, pairs, shuffle) and the whole
    ``config.eval_split`` in order (validation)."""
    train = DataConfig.from_dict(config.data)
    if not train.members:
        raise ValueError("config.data.dataset_dir is empty: pass --config.data.dataset_dir=DIR with a labelled "
                         "RLDS dataset (e.g. the tiny Meta-World set's monitor/1.0.0; another RLDS layout with "
                         "--config.data.spec=SPEC.json), or --config.data.mixture")
    return train, train.held_out(config.eval_split)


def load_stage1(config: ml_collections.ConfigDict) -> tuple[object, runs.MonitorRun]:
    """``(PretrainedBranch or None, MonitorRun)``: the stage-1 export of ``init.pretrained_branch``
    (checked against ``config.data``) or the document of ``init.vision_tower``."""
    branch = branch_document = tower_document = None
    if config.init.get("vision_tower") and (config.init.pretrained_branch or config.init.hf_dir
                                            or config.init.orbax_path):
        raise ValueError("config.init.vision_tower starts the VLM's tower from a stage-1 export; leave "
                         "init.pretrained_branch / hf_dir / orbax_path empty with it")
    if config.init.pretrained_branch:
        branch, branch_document = runs.read_branch_export(config.init.pretrained_branch)
        for key, name, ours in (("cameras", "cameras", list(config.data.cameras)),
                                ("image_size", "image_size", config.data.image_size),
                                ("delta", "context_delta", config.data.context_delta)):
            if key in branch.metadata and branch.metadata[key] != ours:
                raise ValueError(f"stage-1 export {config.init.pretrained_branch} was trained with {key}="
                                 f"{branch.metadata[key]!r}, but config.data.{name}={ours!r}; they must match")
    elif config.init.get("vision_tower"):
        tower_document = runs.read_export_document(config.init.vision_tower)
    return branch, runs.MonitorRun(config, branch_document, tower_document)


def initial_params(config, model: monitor.MonitorModel, rng, example, branch, run: setup.Setup):
    """Step-0 params (unboxed, on the mesh): random, the VLM or its tower from ``config.init``
    (``runs.load_init``), and for RoboMonitor the stage-1 E_theta and C_phi; the stage-2 LoRA
    starts at zero B. Call under ``jax.set_mesh(mesh)``."""
    params = jax.jit(lambda key: unboxed(monitor.init_monitor_params(model, key, example)),
                     out_shardings=run.shardings.params)(rng)
    loaded = runs.load_init(config.init, mesh=run.mesh, rules=run.rules, qwen_config=model.qwen_config)
    if loaded is not None and loaded.tower_only:
        params = monitor.load_vision_tower_into(params, loaded.params["visual"])
        logging.info("initialised the vision tower from %s", loaded.source)
    elif loaded is not None:
        params = monitor.load_vlm_into(params, loaded.params)
        logging.info("initialised the VLM from %s", loaded.source)
    if branch is not None:
        on_mesh = jax.device_put(branch.params, sharding.replicated(run.mesh))
        params = monitor.load_pretrained_into(params, dataclasses.replace(branch, params=on_mesh))
        logging.info("initialised the vision tower and the frozen branch from %s", config.init.pretrained_branch)
    return jax.device_put(params, run.shardings.params)  # loaded leaves -> the params' own shardings


def branch_context_tables(config, model: monitor.MonitorModel, branch, train_config: DataConfig,
                          val_config: DataConfig, val_data) -> dict[str, branch_context.BranchContextTable]:
    """``{"train": table, "validation": table}`` of the frozen branch's context (``config.precompute_branch``
    on a RoboMonitor run), else ``{}``. The training table covers the label budget's episodes of
    the training split, built by one ordered pass of its own over windows of one frame (the table
    reads each row's newest frame only: H + D frames per row would be decoded and resized for
    nothing); the validation one reads ``val_data``
    (``val_config``'s iterator: its frames then stay decoded for the validation passes) on one
    process, a pass of its own over every validation episode on several."""
    if branch is None or not config.get("precompute_branch", False):
        return {}
    branch_context.check_usable(train_config.augment, "config.precompute_branch")
    params = jax.device_put(monitor.branch_params(branch), jax.local_devices()[0])
    whole = {"process_index": 0, "process_count": 1}  # every episode: a batch of this process may read any
    train_pass = make_eval_iterator(train_config.held_out(train_config.split, label_budget=train_config.label_budget,
                                                          **branch_context.TABLE_PASS_WINDOW), **whole)
    own_val = jax.process_count() > 1
    val_pass = make_eval_iterator(val_config, **whole) if own_val else val_data
    val_pass.set_state({"batches_consumed": 0})  # from its first batch (validate() rewinds it again)
    try:
        return {split: branch_context.build_branch_context(model, params, batches, name=f"split {split!r}",
                                                           progress=config.progress)
                for split, batches in (("train", train_pass), ("validation", val_pass))}
    finally:
        train_pass.close()
        if own_val:
            val_pass.close()


def validate(eval_step, params, val_data, prepare, batch_sharding, num_batches: int) -> dict:
    """``val_*`` means over the validation windows, and ``val_phase_accuracy`` of the final readout
    (``prepare``: host batch -> device batch)."""
    val_data.set_state({"batches_consumed": 0})
    limit = num_batches or val_data.num_batches
    batches = [step.shard_batch(prepare(batch), batch_sharding) for _, batch in zip(range(limit), val_data)]
    # The monitor is deterministic: the rng is not read.
    metrics = step.mean_eval_metrics(eval_step, params, batches, jax.random.PRNGKey(0), "val_")
    metrics["val_phase_accuracy"] = metrics["val_phase_correct"] / max(float(metrics["val_phase_count"]), 1.0)
    return metrics


def train(config: ml_collections.ConfigDict, workdir: str, *, stop_at_step: int | None = None,
          allow_config_change: bool = False) -> loop.LoopResult:
    """Runs (or resumes, from ``workdir``: under the config its start recorded, ``runs.check_resume_config``,
    unless ``allow_config_change``) the loop; ``stop_at_step`` ends the call after that step as a
    preemption would (checkpoint saved), so a later call resumes."""
    runs.check_resume_config(workdir, config, runs.CONFIG_FILE, allow_change=allow_config_change)
    distributed.maybe_initialize_distributed()
    mesh = setup.make_mesh(config.mesh, config.num_devices)
    rules = sharding.rules_from_config(config.sharding.rules)
    branch, monitor_run = load_stage1(config)
    model, encoder = monitor.monitor_from_config(config, monitor_run.branch_document)
    logging.info("method %s: window H=%d, %d tokens per window", monitor_run.method, config.data.window,
                 model.layout.length)
    runs.write_monitor_run(workdir, monitor_run)
    train_config, val_config = data_configs(config)
    train_data, val_data = make_sft_iterator(train_config), make_eval_iterator(val_config)
    example = {key: value[:1] for key, value in encoder.device_batch(next(val_data)).items()
               if key in monitor.MODEL_INPUT_KEYS}

    with jax.set_mesh(mesh):
        params_rng, train_rng = jax.random.split(jax.random.PRNGKey(config.seed))
        run = setup.make_setup(lambda key: monitor.init_monitor_params(model, key, example), params_rng,
                               optim.with_branch_trainable(config.optim, branch is not None), config.total_steps, mesh, rules)
        weights = MonitorLossWeights.from_dict(config.loss)
        loss_fn = monitor.make_loss_fn(model, weights, rules)
        eval_step = run.eval_step(monitor.make_loss_fn(model, weights, rules, train=False))

        def init_state():
            params = initial_params(config, model, params_rng, example, branch, run)
            return state.train_state_from_params(params, run.optimizer.tx, train_rng, run.shardings)

        shards = step.local_batch_shards(run.batch_sharding)
        tables = branch_context_tables(config, model, branch, train_config, val_config, val_data)

        def prepare(batch, ordered=False):
            device = encoder.device_batch(batch)
            table = tables.get("validation" if ordered else "train")
            if table is not None:
                device.update(table.batch_entries(batch))
            return with_distinct_frames(device, model.config.context_delta, model.config.use_branch and table is None,
                                        ordered=ordered, multiple=shards)

        return loop.train(
            workdir, run, loop.LoopConfig.from_config(config), loss_fn=loss_fn, data=train_data,
            init_state=init_state, prepare=prepare,
            evaluate=lambda params: validate(eval_step, params, val_data, lambda batch: prepare(batch, True),
                                             run.batch_sharding, config.eval_batches),
            stop_at_step=stop_at_step)


FLAGS = flags.FLAGS


def main(argv):
    del argv
    paths.exit_unless_writable(FLAGS.workdir, "--workdir")
    paths.exit_unless_supported(FLAGS.config.data.dataset_dir, "--config.data.dataset_dir")
    logs.setup(FLAGS.workdir)
    train(FLAGS.config, FLAGS.workdir, allow_config_change=FLAGS.allow_config_change)


if __name__ == "__main__":
    common.define_config_flag("config", "configs/monitor.py:VARIANT")
    flags.DEFINE_string("workdir", None, "run directory (config, checkpoints, best, metrics)", required=True)
    flags.DEFINE_bool("allow_config_change", False, "Resume a workdir whose checkpoints were trained under "
                      "another config (the differences are logged); default: an error listing them.")
    common.run(main)
