"""The monitor split into what a streaming monitor computes once per frame and once per step.

``MonitorModel.__call__`` encodes the whole ``[H + D]`` window every call. At deployment one
new frame arrives per step, and both vision towers see every image on its own (attention is
bidirectional within an image only), so a frame's tokens never change once computed; nor do
C_phi's outputs for the pair (j - delta, j). These functions apply the monitor's own bound
submodules (``model.apply(..., method=fn)``) in that split; ``export_functions`` turns them
into ``jax.export`` functions of ``(params, *inputs)`` for a bundle::

  encode_frame(params, frame uint8 [C, h, w, 3])
      -> {"vlm_tokens" [C, N, D], "vlm_deepstack" (k x [C, N, D]), "branch_tokens" [C, N, Do]}
  encode_pair(params, earlier_tokens [C, N, Do], tokens [C, N, Do])      (use_branch only)
      -> {"context_tokens" [2CN, d], "summary" [d]}                      H_j, z_j of one pair
  readout_step(params, vlm_tokens [H, C, N, D], vlm_deepstack (k x [H, C, N, D]),
               context_tokens [H, 2CN, d], summary [H, d],
               input_ids [1, L], attention_mask [1, L], position_ids [1, 3, L])
      -> {"phase_probs" [1, H, K], "p_fail" [1, H], "p_comp" [1, H]}     LLM pass + fusion + heads
  window_step(params, frames uint8 [1, H + D, C, h, w, 3], input_ids, attention_mask,
              position_ids) -> the same dict                             monitor.predict, all at once

``readout_step`` over the cached encodings of a window computes what ``window_step`` computes
over its frames (``tests/test_streaming.py`` checks it). Params are those of a monitor whose
LoRA is merged (``merged_monitor``).

The monitor owner could expose ``encode_frame`` / ``encode_pair`` / ``heads_from_tokens`` as
``MonitorModel`` methods; then ``MonitorModel.__call__`` would be their composition and the
readout/heads tail here (a twin of ``MonitorModel.__call__``'s) would go.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.lora import merge_lora
from rmjax.models.monitor import FUSION_TARGETS, MonitorModel, predict
from rmjax.models.qwen3_vl.preprocess import images_to_patches

FUNCTION_NAMES = ("encode_frame", "encode_pair", "readout_step", "window_step")


def merged_monitor(model: MonitorModel, params) -> tuple[MonitorModel, Any]:
    """``(model without LoRA, params with every LoRA update folded into its kernel)``."""
    lora = model.qwen_config.lora
    if lora is None:
        return model, params
    return model.clone(qwen_config=model.qwen_config.replace(lora=None)), merge_lora(params, lora)


def _encode_frame(module: MonitorModel, frame):
    patches, grid_hw = images_to_patches(frame, module.qwen_config.vision)          # [C, S, P]
    vlm_tokens, deepstack = module.vlm.visual(patches, grid_hw)
    out = {"vlm_tokens": vlm_tokens, "vlm_deepstack": tuple(deepstack)}
    if module.config.use_branch:
        branch_patches, branch_grid = images_to_patches(frame, module.branch_vision)
        out["branch_tokens"] = module.branch_visual(branch_patches, branch_grid)[0]
    return out


def _encode_pair(module: MonitorModel, earlier_tokens, tokens):
    context_tokens, summary = module.context_encoder(jnp.stack([earlier_tokens, tokens])[None])
    return {"context_tokens": context_tokens[0], "summary": summary[0]}


def _readout_step(module: MonitorModel, vlm_tokens, vlm_deepstack, context_tokens, summary, input_ids,
                  attention_mask, position_ids):
    qwen, layout = module.qwen_config, module.layout
    width = vlm_tokens.shape[-1]
    hidden = module.vlm.language_model(
        input_ids, jnp.swapaxes(position_ids, 0, 1), attention_mask,
        visual_mask=input_ids == qwen.image_token_id,
        visual_embeds=vlm_tokens.reshape(-1, width),             # sequence order: step, camera, token
        deepstack_embeds=tuple(level.reshape(-1, width) for level in vlm_deepstack),
        token_embedding_overrides={layout.readout_token_id: module.readout_embedding},
    )
    readout = hidden[:, np.asarray(layout.readout_positions)].astype(jnp.float32)   # [1, H, D]
    fused = {target: readout for target in FUSION_TARGETS}
    if module.config.use_branch:
        fused = {target: module.fusion[target](readout, summary[None], context_tokens[None])
                 for target in FUSION_TARGETS}
    return {
        "phase_probs": jax.nn.softmax(module.phase_head(fused["prog"]).astype(jnp.float32), axis=-1),
        "p_fail": jax.nn.sigmoid(module.fail_head(fused["fail"])[..., 0].astype(jnp.float32)),
        "p_comp": jax.nn.sigmoid(module.comp_head(fused["prog"])[..., 0].astype(jnp.float32)),
    }


def step_functions(model: MonitorModel) -> dict[str, Any]:
    """``{name: fn(params, *inputs)}`` of the module docstring (``encode_pair`` only with the branch)."""

    def bound(method):
        return lambda params, *inputs: model.apply({"params": params}, *inputs, method=method)

    def window_step(params, frames, input_ids, attention_mask, position_ids):
        batch = {"frames": frames, "input_ids": input_ids, "attention_mask": attention_mask,
                 "position_ids": position_ids}
        return predict(params, batch, model)

    functions = {"encode_frame": bound(_encode_frame), "readout_step": bound(_readout_step),
                 "window_step": window_step}
    if model.config.use_branch:
        functions["encode_pair"] = bound(_encode_pair)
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
