r"""Exports a trained monitor as a self-contained serving bundle (``rmjax.serve.bundle``).

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.export \
        --checkpoint=SFT_WORKDIR --out=BUNDLE [--hf] [--platforms=cpu,cuda] [--overwrite]

``--checkpoint`` is a ``launch.monitor`` workdir (its best-by-validation params, ``best/<step>``)
or one step directory inside it (``WORKDIR/best/<step>`` or ``WORKDIR/checkpoints/<step>``;
``rmjax.runs.resolve``).
The bundle holds the merged params (LoRA folded in), the config, phase vocabulary,
preprocessing, tokenizer, the run's ``operating_point.json`` (its alarm rule, when calibrated)
and the ``jax.export``-serialised step functions with ``metadata.json`` (versions, sha256 of
every file). ``--hf`` also writes the merged VLM as
HF safetensors (``BUNDLE/hf``). ``--platforms`` lowers the functions for several backends
(default: this machine's). Serve it with ``python -m launch.serve --bundle=BUNDLE``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

from rmjax import logs, paths, runs  # noqa: E402
from rmjax.models.monitor import tokenizer_source  # noqa: E402
from rmjax.serve.bundle import export_bundle  # noqa: E402

FLAGS = flags.FLAGS


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("checkpoint", None, "launch.monitor workdir, or WORKDIR/best/<step> / WORKDIR/checkpoints/<step>.")
    flags.DEFINE_string("out", None, "Bundle directory to write.")
    flags.DEFINE_bool("hf", False, "Also write the merged VLM as Hugging Face safetensors (BUNDLE/hf).")
    flags.DEFINE_list("platforms", [], "jax.export platforms, e.g. cpu,cuda (default: this machine's backend).")
    flags.DEFINE_bool("overwrite", False, "Replace an existing --out directory.")


def export_checkpoint(checkpoint: str, out: str, *, hf: bool = False, platforms=None, overwrite: bool = False) -> str:
    """Loads ``checkpoint`` (``runs.load_monitor``) and writes its bundle to ``out``; returns the bundle path."""
    loaded = runs.load_monitor(checkpoint)
    config = loaded.config
    _, tokenizer_dir = tokenizer_source(config)  # the files the run's encoder was built from
    return export_bundle(out, model=loaded.model, encoder=loaded.encoder, params=loaded.params, config=config,
                         branch_document=loaded.branch_document, method=loaded.method, step=loaded.step,
                         source=str(paths.as_path(checkpoint, "--checkpoint")), tokenizer_dir=tokenizer_dir, hf=hf,
                         platforms=tuple(platforms or ()) or None, overwrite=overwrite,
                         operating_point=runs.read_operating_point(loaded.workdir))


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.checkpoint or not FLAGS.out:
        raise app.UsageError("--checkpoint and --out are required")
    paths.exit_unless_writable(FLAGS.out, "--out", new=True, overwrite=FLAGS.overwrite)
    logs.setup(None)  # console only: --out must stay the bundle's own files
    path = export_checkpoint(FLAGS.checkpoint, FLAGS.out, hf=FLAGS.hf, platforms=FLAGS.platforms,
                             overwrite=FLAGS.overwrite)
    print(f"bundle: {path}")


if __name__ == "__main__":
    define_flags()
    app.run(main)
