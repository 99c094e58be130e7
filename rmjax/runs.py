"""The run directory: the one module that writes and reads what a training run leaves behind.

Kept apart from the pure model modules (as Octo's ``OctoModel.save_pretrained`` /
``load_pretrained`` are from ``octo_module.py``)::

  stage-1 run (``launch/pretrain.py``)
    WORKDIR/checkpoints/<step>/   TrainState + data position (``rmjax.train.checkpoint.Checkpointer``,
                                  the only code that spells this layout)
    WORKDIR/export/               E_theta + C_phi for stage 2 (``write_branch_export``)
    WORKDIR/pretrain_config.json  the run's ConfigDict (``write_run_config``; a resumed run must match it)
  stage-2 run (``launch/monitor.py``)
    WORKDIR/config.json           the run's ConfigDict (``write_monitor_run``; a resumed run must match
                                  it but for ``RESUME_FREE_KEYS``: ``check_resume_config``)
    WORKDIR/stage1_branch.json    the stage-1 export's config.json (RoboMonitor only)
    WORKDIR/stage1_tower.json     the config.json of the export ``init.vision_tower`` names
    WORKDIR/phases.json           the phase vocabulary, index order of ``phase_probs``
    WORKDIR/checkpoints/<step>/   TrainStates (Checkpointer)
    WORKDIR/best/<step>/          params of the best validation score (Checkpointer)
    WORKDIR/operating_point.json  the calibrated alarm rule (``write_operating_point``)
    WORKDIR/calibration_predictions.csv  the validation predictions it was chosen on (``calibrate_run``)
    WORKDIR/held_out_predictions.csv     the held-out nominal runs that set its thresholds, where given
                                         (``recalibrate_run`` chooses again from these two files)

``resolve(path)`` turns "a run folder or one of its step directories" into a ``RunRef``;
``load_monitor(path)`` loads a stage-2 run (best-by-validation or a step) for evaluation,
export and calibration; ``load_init(config.init, ...)`` reads the weights a run starts from (a
Hugging Face directory, an orbax checkpoint of ``rmjax.convert`` or a stage-1 vision tower).
Every path goes through ``rmjax.paths`` (``etils.epath``): a workdir may be a ``gs://`` URI.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Mapping
from typing import Any

import jax
import ml_collections
from flax import traverse_util
import numpy as np

from rmjax import convert, paths, sharding
from rmjax.data import schema
from rmjax.data.validation import image_hw
from rmjax.evaluation import calibration, offline
from rmjax.models import monitor, pretrain
from rmjax.models.prompt import PromptEncoder
from rmjax.train import checkpoint
from rmjax.tree import check_finite, unboxed

EXPORT_DIR = "export"
CONFIG_FILE = "config.json"
BRANCH_DOCUMENT_FILE = "stage1_branch.json"
TOWER_DOCUMENT_FILE = "stage1_tower.json"
PHASES_FILE = "phases.json"
OPERATING_POINT_FILE = "operating_point.json"


def _write_json(path, value) -> str:
    """Writes ``value`` to ``path`` atomically (a reader never sees half a file)."""
    return str(paths.write_text_atomic(path, json.dumps(value, indent=1, allow_nan=False) + "\n"))


def _read_json(path):
    with paths.as_path(path).open() as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path} is not valid JSON: {error}") from None


# --------------------------------------------------------------------------------------------
# Resuming a run: the same config
# --------------------------------------------------------------------------------------------

PRETRAIN_CONFIG_FILE = "pretrain_config.json"   # a stage-1 workdir's config (config.json marks stage 2)
# Top-level config keys a resumed run may change: how it reports and saves, not what it trains.
RESUME_FREE_KEYS = ("progress", "tensorboard", "log_every", "checkpoint_every", "keep_checkpoints",
                    "on_non_finite", "num_devices")


# Config keys added after runs had recorded their configs, each with what a config recorded
# before it trained with (the code then): such a config is read as holding that value, so a key
# added with the old behaviour as its value changes nothing, and one added with another (small's
# fusion_dropout 0.5) is a change.
KEYS_ADDED_LATER = {"model.detach_fail": False, "model.fusion_dropout": 0.0, "model.fuse_fail": True}


def config_changes(recorded: Mapping[str, Any], current: Mapping[str, Any],
                   free: tuple[str, ...] = RESUME_FREE_KEYS) -> list[str]:
    """``"key: recorded -> current"`` for every dotted key whose value differs (or exists in one
    of the two only), but for those under a top-level key in ``free``; sorted by key. Both go
    through JSON first, so tuples and lists compare alike; a key of ``KEYS_ADDED_LATER`` absent
    from ``recorded`` holds its value there."""
    old, new = (traverse_util.flatten_dict(json.loads(json.dumps(tree)), sep=".") for tree in (recorded, current))
    old = {**{key: value for key, value in KEYS_ADDED_LATER.items() if key in new}, **old}
    missing = object()
    return [f"{key}: {old.get(key, '(absent)')!r} -> {new.get(key, '(absent)')!r}"
            for key in sorted(set(old) | set(new))
            if key.split(".")[0] not in free and old.get(key, missing) != new.get(key, missing)]


def recorded_config_changes(workdir: str | os.PathLike, config: ml_collections.ConfigDict,
                            file_name: str) -> list[str] | None:
    """``config_changes`` from ``WORKDIR/file_name`` (the config a run's start recorded) to
    ``config``; None when the workdir records none (a run of an older rmjax, or none yet)."""
    recorded_path = paths.as_path(workdir, "workdir") / file_name
    if not recorded_path.is_file():
        return None
    return config_changes(_read_json(recorded_path), json.loads(config.to_json()))


def check_resume_config(workdir: str | os.PathLike, config: ml_collections.ConfigDict, file_name: str, *,
                        allow_change: bool = False) -> None:
    """Before a run (re)starts in ``workdir``: when it holds a checkpoint and ``file_name`` (the
    config its earlier start recorded), ``config`` must equal that one but for
    ``RESUME_FREE_KEYS``, since resuming under other settings (a changed default, a forgotten
    flag) would silently train the rest of the run otherwise. A ValueError lists the changes;
    ``allow_change`` logs them as a warning instead."""
    workdir = paths.as_path(workdir, "workdir")
    if not checkpoint.stored_steps(workdir, checkpoint.CHECKPOINTS_DIR):
        return
    changes = recorded_config_changes(workdir, config, file_name)
    if not changes:
        return
    listed = "\n  ".join(changes)
    recorded_path = workdir / file_name
    if allow_change:
        logging.warning("resuming %s with a config that differs from %s:\n  %s", workdir, recorded_path, listed)
        return
    raise ValueError(f"{workdir} holds checkpoints of a run with another config ({recorded_path}):\n  {listed}\n"
                     "resume with the same flags, start a fresh --workdir, or pass --allow_config_change")


def write_run_config(workdir: str | os.PathLike, config: ml_collections.ConfigDict, file_name: str) -> str:
    """``WORKDIR/file_name``: the run's ConfigDict as JSON (process 0), what ``check_resume_config``
    compares a resumed run against; returns the path."""
    path = paths.as_path(workdir, "workdir") / file_name
    if jax.process_index() == 0:
        path.parent.mkdir(parents=True, exist_ok=True)
        paths.write_text_atomic(path, config.to_json(indent=1) + "\n")
    return str(path)


# --------------------------------------------------------------------------------------------
# Stage 1: the branch export
# --------------------------------------------------------------------------------------------


def export_dir(workdir: str | os.PathLike) -> str:
    """``WORKDIR/export``: where a stage-1 run writes its branch."""
    return str(paths.as_path(workdir, "workdir") / EXPORT_DIR)


def write_branch_export(workdir: str, params, model: pretrain.PretrainModel, qwen_config,
                        metadata: Mapping[str, Any]) -> str:
    """Writes E_theta + C_phi of a finished stage-1 run to ``WORKDIR/export``; returns the path.
    Call on every process (the orbax save is collective)."""
    return pretrain.export_pretrained_branch(export_dir(workdir), params, model, qwen_config, metadata=metadata)


def read_export_document(directory: str) -> dict:
    """The ``config.json`` of a stage-1 export (its model, LoRA, heads and metadata)."""
    return _read_json(paths.as_path(directory) / pretrain.BRANCH_CONFIG_FILE)


def read_branch_export(directory: str) -> tuple[pretrain.PretrainedBranch, dict]:
    """``(PretrainedBranch, its config.json document)`` of a stage-1 export directory."""
    branch = pretrain.load_pretrained_branch(directory)
    check_finite(branch.params, what=f"the stage-1 export {directory}")
    return branch, read_export_document(directory)


# --------------------------------------------------------------------------------------------
# Stage 2: config, branch document, vocabulary, operating point
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MonitorRun:
    """What a stage-2 run directory says about its model: the config and the copies of the
    stage-1 export documents it started from (``branch_document``: RoboMonitor's frozen branch;
    ``tower_document``: ``init.vision_tower``)."""

    config: ml_collections.ConfigDict
    branch_document: dict | None = None
    tower_document: dict | None = None

    @property
    def method(self) -> str:
        return monitor.method_name(self.config, self.branch_document or self.tower_document)


def write_monitor_run(workdir: str, run: MonitorRun) -> None:
    """``config.json``, ``phases.json`` (+ ``stage1_branch.json`` / ``stage1_tower.json``): what
    ``load_monitor`` rebuilds the model from. Process 0 writes; the others return."""
    if jax.process_index() != 0:
        return
    workdir = paths.as_path(workdir, "workdir")
    write_run_config(workdir, run.config, CONFIG_FILE)
    _write_json(workdir / PHASES_FILE, {"phases": list(schema.PHASES)})
    for name, document in ((BRANCH_DOCUMENT_FILE, run.branch_document), (TOWER_DOCUMENT_FILE, run.tower_document)):
        if document is not None:
            _write_json(workdir / name, dict(document))


def read_monitor_run(workdir: str | os.PathLike) -> MonitorRun:
    """The ``MonitorRun`` of a stage-2 workdir; checks its phase vocabulary against the schema's."""
    workdir = paths.as_path(workdir, "workdir")
    config_path = workdir / CONFIG_FILE
    if not config_path.exists():
        raise FileNotFoundError(f"{config_path} not found: {workdir} is not a launch.monitor workdir")
    phases_path = workdir / PHASES_FILE
    if phases_path.exists():
        phases = tuple(_read_json(phases_path)["phases"])
        if phases != schema.PHASES:
            raise ValueError(f"{phases_path}: the run was trained on the phases {phases}, this code has "
                             f"{schema.PHASES}")

    def document(name):
        path = workdir / name
        return _read_json(path) if path.exists() else None

    return MonitorRun(ml_collections.ConfigDict(_read_json(config_path)), document(BRANCH_DOCUMENT_FILE),
                      document(TOWER_DOCUMENT_FILE))


def write_operating_point(workdir: str | os.PathLike, point: Mapping[str, Any]) -> str:
    """Writes ``WORKDIR/operating_point.json`` (the calibrated alarm rule, a JSON dict; its
    alarm and completion rules checked by ``calibration.check_operating_point``); returns the path."""
    path = paths.as_path(workdir, "workdir") / OPERATING_POINT_FILE
    calibration.check_operating_point(point, where=str(path))
    return _write_json(path, dict(point))


def read_operating_point(workdir: str | os.PathLike) -> dict[str, Any] | None:
    """``WORKDIR/operating_point.json`` as a dict (its rule checked), or None when the run has none."""
    path = paths.as_path(workdir, "workdir") / OPERATING_POINT_FILE
    if not path.exists():
        return None
    point = _read_json(path)
    calibration.check_operating_point(point, where=str(path))
    return point


# --------------------------------------------------------------------------------------------
# "A run folder or one of its checkpoints"
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunRef:
    """A stage-2 run and which params of it: ``kind`` None (the workdir or ``best/``: the best by
    validation), ``"best"`` or ``"checkpoints"`` with a ``step``."""

    workdir: str
    kind: str | None = None
    step: int | None = None


def resolve(path: str | os.PathLike) -> RunRef:
    """``WORKDIR``, ``WORKDIR/best``, ``WORKDIR/best/<step>`` or ``WORKDIR/checkpoints/<step>`` ->
    ``RunRef``; anything else is a FileNotFoundError saying what is accepted."""
    path = paths.as_path(path)
    if (path / CONFIG_FILE).is_file():
        return RunRef(str(path))
    if path.name == checkpoint.BEST_DIR and (path.parent / CONFIG_FILE).is_file():
        return RunRef(str(path.parent))
    step_dir = checkpoint.parse_step_dir(path)
    if step_dir is not None and (paths.as_path(step_dir[0]) / CONFIG_FILE).is_file():
        return RunRef(*step_dir)
    raise FileNotFoundError(
        f"{path} is neither a launch.monitor workdir (with {CONFIG_FILE}) nor its {checkpoint.BEST_DIR}/, "
        f"{checkpoint.BEST_DIR}/<step> or {checkpoint.CHECKPOINTS_DIR}/<step>")


# --------------------------------------------------------------------------------------------
# Loading a trained monitor
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class LoadedMonitor:
    """A trained monitor (``load_monitor``); ``predict_fn(host_batch)`` uses its params.

    Attributes: model, encoder (``PromptEncoder``), params, step (of the restored checkpoint),
    config (the run's ConfigDict), method (``robomonitor`` / ``qwen_temporal`` / ``qwen_pointwise``),
    branch_document (the stage-1 export's config.json, RoboMonitor only), workdir.
    """

    model: monitor.MonitorModel
    encoder: PromptEncoder
    params: Any
    step: int
    config: Any
    method: str
    branch_document: dict | None = None
    workdir: str = ""

    def __post_init__(self):
        self._predict = monitor.make_predict_fn(self.model, self.encoder, self.config.sharding.rules)

    def predict_fn(self, host_batch) -> dict[str, np.ndarray]:
        """``rmjax.data`` eval batch -> ``phase_probs [B, H, K]``, ``p_fail``, ``p_comp [B, H]``."""
        return self._predict(self.params, host_batch)


def load_monitor(path: str, step: int | None = None) -> LoadedMonitor:
    """Loads a stage-2 run onto the first device: its config, the model and the params of
    ``path`` (``resolve``: the workdir or ``best/``: best by validation, ``best/<step>``, or
    ``checkpoints/<step>``: that TrainState's params). ``step`` picks ``checkpoints/<step>`` of
    a workdir."""
    ref = resolve(path)
    if step is not None:
        if ref.kind is not None:
            raise ValueError(f"load_monitor({path!r}, step={step}): pass a workdir with step, or a step directory")
        ref = RunRef(ref.workdir, checkpoint.CHECKPOINTS_DIR, int(step))
    run = read_monitor_run(ref.workdir)
    config = run.config
    model, encoder = monitor.monitor_from_config(config, run.branch_document)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    example = monitor.example_batch(model, image_hw(config.data.image_size))
    abstract = jax.eval_shape(lambda rng: unboxed(monitor.init_monitor_params(model, rng, example)),
                              jax.random.PRNGKey(0))
    target = jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=device), abstract)
    ckpt = checkpoint.Checkpointer(ref.workdir, save_every=1, best_metric=config.best_metric, handle_sigterm=False)
    try:
        if ref.kind == checkpoint.CHECKPOINTS_DIR:
            loaded_step, params = ref.step, ckpt.restore_params(ref.step, target)
        else:
            restored = ckpt.restore_best(target)
            if restored is None:
                raise FileNotFoundError(f"{ref.workdir}/{checkpoint.BEST_DIR} holds no checkpoint (did the run "
                                        "reach an evaluation?)")
            loaded_step, params = restored
            if ref.step is not None and ref.step != loaded_step:
                raise FileNotFoundError(f"{path}: {ref.workdir}/{checkpoint.BEST_DIR} keeps only step {loaded_step}")
    finally:
        ckpt.close()
    logging.info("loaded %s (step %d)", path, loaded_step)
    return LoadedMonitor(model, encoder, params, int(loaded_step), config, run.method, run.branch_document,
                         ref.workdir)


def calibrate_run(path: str, *, data_config=None, batch_size: int | None = None, progress: bool = False,
                  conformal_data: str | None = None, conformal_split: str = "calibration", **choice) -> dict[str, Any]:
    """Chooses the operating point (alarm and completion rules; ``choice``: the keyword arguments of
    ``offline.choose_operating_point``) of the stage-2 run at ``path`` on its validation split
    (``offline.calibrate_monitor``; ``data_config`` default: the run's ``eval_split``) with its
    best-by-validation params, writes ``WORKDIR/operating_point.json`` and the validation
    predictions it was chosen on (``WORKDIR/calibration_predictions.csv``); returns the point.
    ``conformal_data``: a dataset directory whose split ``conformal_split`` (held-out nominal
    runs, read with the run's window, cameras and image size) sets the candidate alarms'
    thresholds (``WORKDIR/held_out_predictions.csv``; without it an earlier calibration's file is
    removed: the files are those of the point)."""
    loaded = load_monitor(path)
    data_config = data_config or offline.run_validation_data_config(loaded.config, batch_size=batch_size)
    workdir = paths.as_path(loaded.workdir, "workdir")
    conformal_config = None
    if conformal_data:
        conformal_config = offline.eval_data_config(data_config, dataset_dir=conformal_data, split=conformal_split)
    elif (workdir / offline.HELD_OUT_PREDICTIONS_FILE).exists():
        (workdir / offline.HELD_OUT_PREDICTIONS_FILE).unlink()
    point = offline.calibrate_monitor(loaded.predict_fn, data_config, progress=progress,
                                      predictions_path=workdir / offline.CALIBRATION_PREDICTIONS_FILE,
                                      conformal_config=conformal_config,
                                      conformal_predictions_path=workdir / offline.HELD_OUT_PREDICTIONS_FILE, **choice)
    point["provenance"].update(checkpoint=loaded.workdir, step=loaded.step)
    write_operating_point(loaded.workdir, point)
    return point


def recalibrate_run(path: str, **choice) -> dict[str, Any]:
    """``calibrate_run``'s choice again (``choice``: e.g. another ``target_false_alarms_per_episode``)
    from the predictions the run's last calibration wrote (``offline.calibrate_from_predictions``:
    ``calibration_predictions.csv``, and ``held_out_predictions.csv`` where that point's thresholds
    were set on held-out runs), without loading the monitor; rewrites ``operating_point.json``,
    keeping the last point's provenance (data, checkpoint, step). Refused when the run's best
    params are no longer those of the step the predictions came from. Returns the point."""
    workdir = paths.as_path(resolve(path).workdir, "workdir")
    previous = read_operating_point(workdir)
    predictions = workdir / offline.CALIBRATION_PREDICTIONS_FILE
    if previous is None or not predictions.exists():
        raise FileNotFoundError(f"{workdir} holds no {OPERATING_POINT_FILE} with its {offline.CALIBRATION_PREDICTIONS_FILE}: "
                                "calibrate it first (python -m launch.calibrate --checkpoint=RUN)")
    best_steps = checkpoint.stored_steps(workdir)   # none in a collected run folder
    chosen_at = previous.get("provenance", {}).get("step")
    if best_steps and chosen_at is not None and best_steps[-1] != chosen_at:
        raise ValueError(f"{workdir}: its predictions are of step {chosen_at}, its best params now of step "
                         f"{best_steps[-1]}: calibrate it with the monitor (launch.calibrate without --from_predictions)")
    held_out = None
    if "threshold_on" in previous.get("provenance", {}):
        held_out = workdir / offline.HELD_OUT_PREDICTIONS_FILE
        if not held_out.exists():
            raise FileNotFoundError(f"{workdir}/{OPERATING_POINT_FILE} had its thresholds set on "
                                    f"{previous['provenance']['threshold_on']}, but {held_out} is missing")
    point = offline.calibrate_from_predictions(predictions, held_out_predictions_path=held_out,
                                               threshold_on=previous.get("threshold_on"), **choice)
    point["provenance"] = {**previous.get("provenance", {}), **point["provenance"]}
    write_operating_point(workdir, point)
    return point


# --------------------------------------------------------------------------------------------
# The weights a run starts from
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class InitWeights:
    """Weights a run starts from: Qwen3-VL ``params`` (``{"visual", "language_model"}``), or with
    ``tower_only`` a stage-1 export's E_theta (``{"visual"}``, LoRA merged); ``source`` is its path."""

    params: dict
    source: str
    tower_only: bool


def load_init(init: Mapping[str, Any], *, mesh, rules, qwen_config, check_text: bool = True) -> InitWeights | None:
    """The weights ``config.init`` names, placed on ``mesh``, or None (random init).

    Sources, at most one: ``hf_dir`` (a local Hugging Face Qwen3-VL directory), ``orbax_path``
    (``rmjax.convert.save_params`` output), or ``vision_tower`` (a stage-1 export's tower, e.g.
    the generic pre-training). The source's vision tower (and with ``check_text`` its decoder)
    must be ``qwen_config``'s, else a ValueError names both.
    """
    sources = [key for key in ("hf_dir", "orbax_path", "vision_tower") if init.get(key)]
    if len(sources) > 1:
        raise ValueError(f"config.init: set one of hf_dir, orbax_path, vision_tower, not {sources}")
    if not sources:
        return None
    kind, source = sources[0], init[sources[0]]
    if kind == "vision_tower":
        tower = pretrain.load_vision_tower(source, qwen_config.vision)
        check_finite(tower, what=f"config.init.vision_tower {source}")
        return InitWeights({"visual": jax.device_put(tower, sharding.replicated(mesh))}, source, True)
    if kind == "hf_dir":
        loaded_config, params = convert.load_hf_qwen3_vl(source, mesh=mesh, rules=rules)
    else:
        loaded_config, params = convert.load_params(source, mesh=mesh, rules=rules)
    check_finite(params, what=f"config.init.{kind} {source}")
    if loaded_config.vision != qwen_config.vision:
        raise ValueError(f"config.init: the vision tower of {source} ({loaded_config.vision}) differs from "
                         f"config.qwen.vision_config ({qwen_config.vision})")
    if check_text and loaded_config.text != qwen_config.text:
        raise ValueError(f"config.init: the decoder of {source} ({loaded_config.text}) differs from "
                         f"config.qwen.text_config ({qwen_config.text})")
    return InitWeights(params, source, False)
