"""Converts a local Hugging Face Qwen3-VL checkpoint to an rmjax orbax checkpoint, and back.

HF -> rmjax (writes ``OUT/params/`` (orbax), ``OUT/config.json`` and the tokenizer files):

  python -m launch.convert_hf --hf_dir /ckpt/Qwen3-VL-4B-Instruct --out /ckpt/rmjax_4b \
      [--dtype bfloat16] [--mesh data=1,fsdp=-1,tensor=1]

rmjax -> HF (safetensors + config.json that ``transformers`` loads, tokenizer files copied):

  python -m launch.convert_hf --to_hf --ckpt_dir /ckpt/rmjax_4b --out /ckpt/hf_export \
      [--dtype bfloat16] [--max_shard_bytes 2147483648]

Tensors stream one at a time (a tqdm bar per direction); with ``--mesh`` each is placed
straight into its sharded ``jax.Array`` under the default logical rules. A tensor holding NaN
or inf (read, or written after ``--dtype``) is an error naming it, unless ``--allow_non_finite``.
``--out`` (and ``--ckpt_dir``) may be URIs (``gs://...``, through ``rmjax.paths``); ``--hf_dir``
is read from local disk.
"""

from __future__ import annotations

from absl import app, flags, logging
from etils import epath

from rmjax import convert, logs, paths, sharding

FLAGS = flags.FLAGS


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("hf_dir", None, "HF checkpoint directory to convert (HF -> rmjax).")
    flags.DEFINE_string("ckpt_dir", None, "rmjax checkpoint directory to export (with --to_hf).")
    flags.DEFINE_string("out", None, "Output directory.", required=True)
    flags.DEFINE_string("dtype", None, "Cast every param to this dtype (default: keep the saved dtype).")
    flags.DEFINE_string("mesh", None, "Mesh to place params on, e.g. 'data=1,fsdp=-1,tensor=1' "
                        "(default: the first device).")
    flags.DEFINE_bool("to_hf", False, "Export an rmjax checkpoint (--ckpt_dir) to HF safetensors.")
    flags.DEFINE_integer("max_shard_bytes", None, "Largest safetensors file written by --to_hf.")
    flags.DEFINE_bool("allow_non_finite", False, "Convert tensors holding NaN/inf (with a warning) "
                      "instead of stopping with an error naming the first one.")


def parse_mesh(spec: str | None):
    """``'data=1,fsdp=-1,tensor=1'`` -> a ``rmjax.sharding.make_mesh`` mesh (None for None/'')."""
    if not spec:
        return None
    shape = {}
    for part in spec.split(","):
        name, sep, size = part.partition("=")
        if not sep or not size.strip().lstrip("-").isdigit():
            raise ValueError(f"--mesh entry {part!r} is not axis=size (in {spec!r})")
        shape[name.strip()] = int(size)
    return sharding.make_mesh(shape)


def copy_side_files(src, dst) -> list[str]:
    """Copies tokenizer / processor / generation files from ``src`` to ``dst``."""
    src, dst = paths.as_path(src, "the source directory"), paths.as_path(dst, "--out")
    copied = []
    for name in convert.SIDE_FILES:
        if (src / name).is_file():
            dst.mkdir(parents=True, exist_ok=True)
            paths.copy_file(src / name, dst / name)
            copied.append(name)
    return copied


def hf_to_rmjax(hf_dir, out, *, dtype=None, mesh_spec=None, allow_non_finite=False) -> epath.Path:
    """HF directory -> ``out/params`` (orbax) + ``out/config.json`` + tokenizer files."""
    logging.info("reading %s", hf_dir)
    config, params = convert.load_hf_qwen3_vl(hf_dir, dtype=dtype, mesh=parse_mesh(mesh_spec),
                                              allow_non_finite=allow_non_finite)
    logging.info("writing orbax checkpoint to %s", out)
    convert.save_params(out, params, config)
    copied = copy_side_files(hf_dir, out)
    logging.info("copied %s", copied or "no tokenizer/processor files")
    return paths.as_path(out)


def rmjax_to_hf(ckpt_dir, out, *, dtype=None, mesh_spec=None, max_shard_bytes=None,
                allow_non_finite=False) -> epath.Path:
    """``ckpt_dir`` (written by :func:`hf_to_rmjax`) -> HF safetensors + config.json."""
    logging.info("restoring %s", ckpt_dir)
    config, params = convert.load_params(ckpt_dir, mesh=parse_mesh(mesh_spec))
    kwargs = {} if max_shard_bytes is None else {"max_shard_bytes": max_shard_bytes}
    convert.save_hf_qwen3_vl(config, params, out, dtype=dtype, allow_non_finite=allow_non_finite, **kwargs)
    copied = copy_side_files(ckpt_dir, out)
    logging.info("copied %s", copied or "no tokenizer/processor files")
    return paths.as_path(out)


def main(argv) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    paths.exit_unless_writable(FLAGS.out, "--out")
    logs.setup(None)  # console only: --out is a checkpoint directory
    if FLAGS.to_hf:
        if not FLAGS.ckpt_dir:
            raise app.UsageError("--to_hf needs --ckpt_dir (the rmjax checkpoint to export)")
        rmjax_to_hf(FLAGS.ckpt_dir, FLAGS.out, dtype=FLAGS.dtype, mesh_spec=FLAGS.mesh,
                    max_shard_bytes=FLAGS.max_shard_bytes, allow_non_finite=FLAGS.allow_non_finite)
    else:
        if not FLAGS.hf_dir:
            raise app.UsageError("--hf_dir is required (or --to_hf with --ckpt_dir)")
        hf_to_rmjax(FLAGS.hf_dir, FLAGS.out, dtype=FLAGS.dtype, mesh_spec=FLAGS.mesh,
                    allow_non_finite=FLAGS.allow_non_finite)
    logging.info("done: %s", FLAGS.out)


if __name__ == "__main__":
    define_flags()
    app.run(main)
