"""The monitor split into what a streaming monitor computes once per frame and once per step.

``MonitorModel.__call__`` encodes the whole ``[H + D]`` window every call. At deployment one
new frame arrives per step, and both vision towers see every image on its own (attention is
bidirectional within an image only), so a frame's tokens never change once computed; nor do
C_phi's outputs for the pair (j - delta, j). ``MonitorModel.__call__`` is itself the
composition of per-frame, per-pair and per-window methods; these functions call those same
methods (``model.apply(..., method=name)``), so serving runs the training code.
``export_functions`` turns them into ``jax.export`` functions of ``(params, *inputs)`` for a
bundle::

  encode_frame(params, frame uint8 [C, h, w, 3])                          MonitorModel.encode_frame
      -> {"vlm_tokens" [C, N, D], "vlm_deepstack" (k x [C, N, D]), "branch_tokens" [C, N, Do]}
  encode_pair(params, earlier_tokens [C, N, Do], tokens [C, N, Do])      MonitorModel.encode_pair
      -> {"context_tokens" [2CN, d], "summary" [d]}                      H_j, z_j (use_branch only)
  readout_step(params, vlm_tokens [H, C, N, D], vlm_deepstack (k x [H, C, N, D]),
               context_tokens [H, 2CN, d], summary [H, d],
               input_ids [1, L], attention_mask [1, L], position_ids [1, 3, L])
      -> {"phase_probs" [1, H, K], "p_fail" [1, H], "p_comp" [1, H]}     readouts_from_tokens + heads
  window_step(params, frames uint8 [1, H + D, C, h, w, 3], input_ids, attention_mask,
              position_ids) -> the same dict                             monitor.predict, all at once

``readout_step`` over the cached encodings of a window computes what ``window_step`` computes
over its frames (``tests/test_streaming.py`` checks it). Params are those of a monitor whose
LoRA is merged (``merged_monitor``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.lora import merge_lora
from rmjax.models.monitor import MonitorModel, predict, probabilities


def merged_monitor(model: MonitorModel, params) -> tuple[MonitorModel, Any]:
    """``(model without LoRA, params with every LoRA update folded into its kernel)``."""
    lora = model.qwen_config.lora
    if lora is None:
        return model, params
    return model.clone(qwen_config=model.qwen_config.replace(lora=None)), merge_lora(params, lora)


def step_functions(model: MonitorModel) -> dict[str, Any]:
    """``{name: fn(params, *inputs)}`` of the module docstring (``encode_pair`` only with the branch)."""

    def bound(method: str):
        return lambda params, *inputs: model.apply({"params": params}, *inputs, method=method)

    def readout_step(params, vlm_tokens, vlm_deepstack, context_tokens, summary, input_ids, attention_mask,
                     position_ids):
        deepstack = tuple(level[None] for level in vlm_deepstack)
        readout = bound("readouts_from_tokens")(params, vlm_tokens[None], deepstack, input_ids, attention_mask,
                                                position_ids)                                   # [1, H, D]
        context = (summary[None], context_tokens[None]) if model.config.use_branch else ()
        return probabilities(bound("heads")(params, readout, *context))

    def window_step(params, frames, input_ids, attention_mask, position_ids):
        batch = {"frames": frames, "input_ids": input_ids, "attention_mask": attention_mask,
                 "position_ids": position_ids}
        return predict(params, batch, model)

    functions = {"encode_frame": bound("encode_frame"), "readout_step": readout_step, "window_step": window_step}
    if model.config.use_branch:
        functions["encode_pair"] = bound("encode_pair")
    return functions


def input_signatures(model: MonitorModel, params, image_hw: tuple[int, int]) -> dict[str, tuple]:
    """``{name: (params avals, *input avals)}`` of each step function (for ``jax.export``)."""
    config, layout = model.config, model.layout
    window, cameras = config.window, config.num_cameras
    spec = jax.ShapeDtypeStruct
    params_avals = jax.tree.map(lambda x: spec(np.shape(x), x.dtype), params)
    frame = spec((cameras, *image_hw, 3), jnp.uint8)
    functions = step_functions(model)
    encoded = jax.eval_shape(functions["encode_frame"], params_avals, frame)
    per_window = lambda x: spec((window, *x.shape), x.dtype)  # noqa: E731
    prompt = (spec((1, layout.length), jnp.int32), spec((1, layout.length), jnp.int32),
              spec((1, 3, layout.length), jnp.int32))
    if config.use_branch:
        branch = encoded["branch_tokens"]
        pair = jax.eval_shape(functions["encode_pair"], params_avals, branch, branch)
        context = (per_window(pair["context_tokens"]), per_window(pair["summary"]))
    else:  # no branch: readout_step ignores these placeholders
        context = (spec((window, 1, 1), jnp.float32), spec((window, 1), jnp.float32))
    signatures = {
        "encode_frame": (params_avals, frame),
        "readout_step": (params_avals, per_window(encoded["vlm_tokens"]),
                         tuple(per_window(level) for level in encoded["vlm_deepstack"]), *context, *prompt),
        "window_step": (params_avals, spec((1, window + config.context_delta, cameras, *image_hw, 3), jnp.uint8),
                        *prompt),
    }
    if config.use_branch:
        signatures["encode_pair"] = (params_avals, encoded["branch_tokens"], encoded["branch_tokens"])
    return signatures


def export_functions(model: MonitorModel, params, image_hw: tuple[int, int], platforms=None) -> dict[str, Any]:
    """``{name: jax.export.Exported}`` of the (merged) monitor's step functions.

    ``platforms``: e.g. ``("cpu", "cuda")``; None: the default backend only.
    """
    signatures = input_signatures(model, params, image_hw)
    return {name: jax.export.export(jax.jit(fn), platforms=platforms)(*signatures[name])
            for name, fn in step_functions(model).items()}
