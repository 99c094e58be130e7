r"""Exports a trained monitor as a self-contained serving bundle (``rmjax.serve.bundle``).

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.export \
        --checkpoint=SFT_WORKDIR --out=BUNDLE [--hf] [--platforms=cpu,cuda] [--overwrite]

``--checkpoint`` is a ``launch.sft`` workdir (its best-by-validation params, ``best/<step>``)
or one step directory inside it (``WORKDIR/best/<step>`` or ``WORKDIR/checkpoints/<step>``).
The bundle holds the merged params (LoRA folded in), the config, phase vocabulary,
preprocessing, tokenizer, and the ``jax.export``-serialised step functions with
``metadata.json`` (versions, sha256 of every file). ``--hf`` also writes the merged VLM as
HF safetensors (``BUNDLE/hf``). ``--platforms`` lowers the functions for several backends
(default: this machine's). Serve it with ``python -m launch.serve --bundle=BUNDLE``.
"""

from __future__ import annotations

import json
import logging
import os

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

FLAGS = flags.FLAGS


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("checkpoint", None, "launch.sft workdir, or WORKDIR/best/<step> / WORKDIR/checkpoints/<step>.")
    flags.DEFINE_string("out", None, "Bundle directory to write.")
    flags.DEFINE_bool("hf", False, "Also write the merged VLM as Hugging Face safetensors (BUNDLE/hf).")
    flags.DEFINE_list("platforms", [], "jax.export platforms, e.g. cpu,cuda (default: this machine's backend).")
    flags.DEFINE_bool("overwrite", False, "Replace an existing --out directory.")


STEP_DIRS = ("best", "checkpoints")   # WORKDIR/<one of these>/<step>


def _resolve(checkpoint: str) -> tuple[str, str | None]:
    """``(workdir, step directory or None for best)`` of a ``--checkpoint`` path."""
    from rmjax.models import monitor

    path = os.path.abspath(checkpoint)
    if os.path.isfile(os.path.join(path, monitor.CONFIG_FILE)):
        return path, None
    parent, step = os.path.split(path)
    workdir, kind = os.path.split(parent)
    if step.isdigit() and kind in STEP_DIRS and os.path.isfile(os.path.join(workdir, monitor.CONFIG_FILE)):
        return workdir, path
    raise FileNotFoundError(f"{checkpoint} is neither a launch.sft workdir (with {monitor.CONFIG_FILE}) nor "
                            "WORKDIR/best/<step> or WORKDIR/checkpoints/<step>")


def load_sft_checkpoint(checkpoint: str):
    """``(config, branch_document, model, encoder, params, step)`` of ``checkpoint`` on the first device.

    The workdir (or its ``best/<step>``, the only best kept) goes through
    ``rmjax.models.monitor.load_monitor``; a ``checkpoints/<step>`` directory's TrainState is
    restored here and its params taken (``load_monitor`` reads only ``best/``).
    """
    import jax
    import orbax.checkpoint as ocp

    from rmjax.models import monitor
    from rmjax.train.checkpoint import STATE_ITEM
    from rmjax.train.state import unboxed

    workdir, step_dir = _resolve(checkpoint)
    branch_document = None
    branch_path = os.path.join(workdir, monitor.BRANCH_DOCUMENT_FILE)
    if os.path.exists(branch_path):
        with open(branch_path) as f:
            branch_document = json.load(f)
    if step_dir is None or os.path.basename(os.path.dirname(step_dir)) == "best":
        loaded = monitor.load_monitor(workdir)
        if step_dir is not None and int(os.path.basename(step_dir)) != loaded.step:
            raise FileNotFoundError(f"{step_dir}: {workdir}/best keeps only step {loaded.step}")
        return loaded.config, branch_document, loaded.model, loaded.encoder, loaded.params, loaded.step
    loaded_config = _read_config(workdir)
    model, encoder = monitor.monitor_from_config(loaded_config, branch_document)
    example = monitor.example_batch(model, tuple(np.broadcast_to(loaded_config.data.image_size, 2).tolist()))
    abstract = jax.eval_shape(lambda key: unboxed(monitor.init_monitor_params(model, key, example)),
                              jax.random.PRNGKey(0))
    item = os.path.join(step_dir, STATE_ITEM)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    with ocp.StandardCheckpointer() as checkpointer:
        saved = checkpointer.metadata(item).item_metadata.tree
        target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=device), saved)
        params = checkpointer.restore(item, target)["params"]
    expected = jax.tree.map(lambda a: (tuple(a.shape), str(a.dtype)), abstract)
    if jax.tree.map(lambda a: (tuple(a.shape), str(a.dtype)), params) != expected:
        raise ValueError(f"{item}: the saved params do not match the model of {workdir}/{monitor.CONFIG_FILE}")
    logging.info("restored the params of %s", item)
    return loaded_config, branch_document, model, encoder, params, int(os.path.basename(step_dir))


def _read_config(workdir: str):
    import ml_collections

    from rmjax.models import monitor

    with open(os.path.join(workdir, monitor.CONFIG_FILE)) as f:
        return ml_collections.ConfigDict(json.load(f))


def export_checkpoint(checkpoint: str, out: str, *, hf: bool = False, platforms=None, overwrite: bool = False) -> str:
    """Loads ``checkpoint`` and writes its bundle to ``out``; returns the bundle path."""
    from rmjax.serve.bundle import export_bundle

    config, branch_document, model, encoder, params, step = load_sft_checkpoint(checkpoint)
    tokenizer_dir = config.init.get("tokenizer_dir") or config.init.get("hf_dir") or None
    return export_bundle(out, model=model, encoder=encoder, params=params, config=config,
                         branch_document=branch_document, step=step, source=os.path.abspath(checkpoint),
                         tokenizer_dir=tokenizer_dir, hf=hf, platforms=tuple(platforms or ()) or None,
                         overwrite=overwrite)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.checkpoint or not FLAGS.out:
        raise app.UsageError("--checkpoint and --out are required")
    logging.getLogger().setLevel(logging.INFO)
    path = export_checkpoint(FLAGS.checkpoint, FLAGS.out, hf=FLAGS.hf, platforms=FLAGS.platforms,
                             overwrite=FLAGS.overwrite)
    print(f"bundle: {path}")


if __name__ == "__main__":
    define_flags()
    app.run(main)
