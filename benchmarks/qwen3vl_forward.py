"""Qwen3-VL forward: HF torch eager (1 thread) vs rmjax (jit, warmed up), one process.

The ``bench`` config of ``data_pipelines/synthetic_hf.py`` (vision depth 4 / hidden 256, text 4 layers /
hidden 512), batch 2, 8 images of 128x128 (4 per sample, 16 merged tokens each), fp32.
Prints the median of ``--runs`` (>= 5) forwards for each, their ratio, and the max abs
difference of the logits (a sanity check that both compute the same thing).

  OMP_NUM_THREADS=1 python benchmarks/qwen3vl_forward.py [--runs 7] [--single_thread_jax]

``--single_thread_jax`` also pins XLA's CPU backend to one thread (same budget as torch).
Costs ~1 minute on 2 CPU cores. The forward is GEMM-bound (~9.5 GFLOP, printed from XLA's
cost analysis), so at an equal thread count the gain is XLA's fusion of the element-wise work
(norms, rotary, GELU/SiLU, residuals, masks) and no per-op dispatch; by default XLA also
uses every core.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=7, help="timed forwards per framework (>= 5)")
    parser.add_argument("--single_thread_jax", action="store_true", help="pin XLA CPU to one thread")
    args = parser.parse_args()
    if args.runs < 5:
        parser.error("--runs must be >= 5")
    return args


def interleaved_medians(fns, runs: int) -> list[float]:
    """Median wall time of each fn, alternating them run by run (fair under shared-CPU load)."""
    times = [[] for _ in fns]
    for _ in range(runs):
        for fn, bucket in zip(fns, times):
            start = time.perf_counter()
            fn()
            bucket.append(time.perf_counter() - start)
    return [statistics.median(bucket) for bucket in times]


def main() -> None:
    args = parse_args()
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    if args.single_thread_jax:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    sys.path.insert(0, str(ROOT))

    # Imported after XLA_FLAGS is set from --single_thread_jax (JAX reads it once, at import).
    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from data_pipelines import synthetic_hf
    from rmjax import convert
    from rmjax.models.qwen3_vl import Qwen3VL, get_rope_index

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        hf_dir, torch_model = synthetic_hf.make_tiny_hf_model(tmp, "bench", attn_implementation="sdpa")
        config, params = convert.load_hf_qwen3_vl(hf_dir)

    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 4, 128, 128, 3), dtype=np.uint8)
    image = [config.vision_start_token_id] + [config.image_token_id] * 16 + [config.vision_end_token_id]
    ids = np.array([rng.integers(0, 240, 6).tolist() + image * 4 + rng.integers(0, 240, 10).tolist()
                    for _ in range(2)])
    grid = np.array([[1, 8, 8]] * 8)
    position_ids, _ = get_rope_index(ids, grid, None, config)

    # HF inputs through HF's own processor path (same pixels as the JAX preprocessing).
    processor = Qwen2VLImageProcessorPil(patch_size=16, temporal_patch_size=2, merge_size=2,
                                         image_mean=[0.5] * 3, image_std=[0.5] * 3,
                                         min_pixels=32 * 32, max_pixels=512 * 512)
    processed = processor(images=list(images.reshape(-1, 128, 128, 3)), return_tensors="pt")
    hf_inputs = dict(input_ids=torch.tensor(ids), pixel_values=processed["pixel_values"],
                     image_grid_thw=processed["image_grid_thw"],
                     mm_token_type_ids=torch.tensor((ids == config.image_token_id).astype(np.int64)))

    def torch_forward():
        with torch.no_grad():
            return torch_model(**hf_inputs).logits

    model = Qwen3VL(config)
    forward = jax.jit(lambda p, i, x, pos: model.apply({"params": p}, i, images=x, position_ids=pos).logits)
    jax_args = (params, jnp.asarray(ids), jnp.asarray(images), jnp.asarray(position_ids))

    def jax_forward():
        return forward(*jax_args).block_until_ready()

    compiled = forward.lower(*jax_args).compile()
    cost = compiled.cost_analysis()
    flops = float((cost[0] if isinstance(cost, list) else cost).get("flops", float("nan")))
    jax_logits = jax_forward()  # compile
    torch_logits = torch_forward()  # warm up
    max_diff = float(np.abs(np.asarray(jax_logits) - torch_logits.numpy()).max())
    torch_s, jax_s = interleaved_medians([torch_forward, jax_forward], args.runs)
    print(f"config: vision depth {config.vision.depth} / hidden {config.vision.hidden_size}, text "
          f"{config.text.num_hidden_layers} layers / hidden {config.text.hidden_size}; batch 2, 8 images 128x128, "
          f"sequence length {ids.shape[1]}")
    print(f"jax devices: {jax.devices()}  single_thread_jax={args.single_thread_jax}")
    print(f"HF torch eager (1 thread): median {torch_s * 1e3:.1f} ms over {args.runs} runs")
    print(f"rmjax jit:                 median {jax_s * 1e3:.1f} ms over {args.runs} runs")
    print(f"speed-up rmjax vs torch: {torch_s / jax_s:.2f}x   (logits max abs diff {max_diff:.2e})")
    print(f"XLA cost analysis: {flops / 1e9:.2f} GFLOP per forward -> torch {flops / torch_s / 1e9:.1f} GFLOP/s, "
          f"rmjax {flops / jax_s / 1e9:.1f} GFLOP/s")


if __name__ == "__main__":
    main()
