"""The monitor as the two device functions of a serving bundle: one streaming step, one window recompute.

``MonitorModel.__call__`` encodes the whole ``[H + D]`` window every call. At deployment one
new frame arrives per step, and both vision towers see every image on its own (attention is
bidirectional within an image only), so a frame's tokens never change once computed; nor do
C_phi's outputs for the pair (j - delta, j). ``stream_step`` therefore keeps, per session, a
``state`` of the cached encodings of the window's timesteps on the device and per step runs
the two towers on the new frame, C_phi on its pair, shifts the caches by one timestep and
runs the decoder over the cached tokens for the final readout only (the decoder's last layer
computes that one row). The instruction block precedes every image, so under causal attention
its keys and values in each decoder layer depend on the instruction alone: the state keeps them
too (``instruction_cache``), recomputed only on a session's first step or when its
instruction's ids or mask change, and the decoder runs over the positions after the
P = ``max_instruction_tokens`` of the instruction only. It calls the training code's own
methods (``model.apply(..., method=name)``: ``encode_frame``, ``encode_pair``,
``instruction_cache``, ``readouts_from_tokens``, ``heads``).

Both functions take a leading batch of B sessions (symbolic in the export: any B, compiled
per size at serving time)::

  stream_step(params, state, frames uint8 [B, C, h, w, 3], first bool [B],
              input_ids [B, L], attention_mask [B, L], position_ids [B, 3, L])
      -> ({"phase_probs" [B, K], "p_fail" [B], "p_comp" [B]}, new state)
  state = {"vlm_tokens" [B, H, C, N, D], "vlm_deepstack" (k x [B, H, C, N, D]),
           "instruction_ids" [B, P], "instruction_mask" [B, P]   the prompt's first P ids and mask
           "instruction_kv" (layers x (key, value) [B, P, K, hd])  their decoder keys and values
           # with the branch only:
           "branch_history" [B, delta, C, N, Do]   E_theta tokens of timesteps t - delta .. t - 1
           "context_tokens" [B, H, 2CN, d], "summary" [B, H, d]}   H_j, z_j of the window
      (window position i holds timestep t - H + 1 + i; before the episode start the copies of
      frame 0: ``first`` (timestep 0) fills every position with the new frame's encodings)
  window_step(params, frames uint8 [B, H + D, C, h, w, 3], input_ids, attention_mask,
              position_ids) -> {"phase_probs" [B, H, K], "p_fail" [B, H], "p_comp" [B, H]}
      (``monitor.predict``: the one-shot forward, reference and baseline)

``stream_step`` over the frames of an episode equals the final readout of ``window_step`` on
each window (``tests/test_streaming.py``). Params are those of a monitor whose LoRA is merged
(``merged_monitor``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.lora import merge_lora
from rmjax.models.monitor import MonitorModel, predict, probabilities

BATCH = "b"   # the symbolic batch dimension of the exported functions


def merged_monitor(model: MonitorModel, params) -> tuple[MonitorModel, Any]:
    """``(model without LoRA, params with every LoRA update folded into its kernel)``."""
    lora = model.qwen_config.lora
    if lora is None:
        return model, params
    return model.clone(qwen_config=model.qwen_config.replace(lora=None)), merge_lora(params, lora)


def _shift(cache, new, first):
    """``cache [B, T, ...]`` dropped at its oldest entry and ``new [B, ...]`` appended; rows where
    ``first [B]`` is set hold ``new`` at every position (the window before the episode start)."""
    shifted = jnp.concatenate([cache[:, 1:], new[:, None].astype(cache.dtype)], axis=1)
    filled = jnp.broadcast_to(new[:, None].astype(cache.dtype), cache.shape)
    return jnp.where(first.reshape(-1, *([1] * (cache.ndim - 1))), filled, shifted)


def _rows_where(select, new, old):
    """Per row b of ``select [B]``: the leaves of ``new`` where it is set, else those of ``old``."""
    return jax.tree.map(lambda n, o: jnp.where(select.reshape(-1, *([1] * (n.ndim - 1))), n, o), new, old)


def step_functions(model: MonitorModel) -> dict[str, Any]:
    """``{"stream_step": fn, "window_step": fn}`` of the module docstring."""
    instruction_length = model.layout.max_instruction_tokens

    def bound(method: str):
        return lambda params, *inputs, **kwargs: model.apply({"params": params}, *inputs, method=method, **kwargs)

    def instruction(params, state, first, input_ids, attention_mask, position_ids):
        """The state's instruction entries for this step: kept, or (for a row whose session starts or
        whose instruction ids / mask changed) recomputed; the decoder runs only when a row needs it."""
        ids, mask = input_ids[:, :instruction_length], attention_mask[:, :instruction_length]
        fresh = first | jnp.any(ids != state["instruction_ids"], -1) | jnp.any(mask != state["instruction_mask"], -1)
        computed = jax.lax.cond(jnp.any(fresh),
                                lambda: bound("instruction_cache")(params, input_ids, attention_mask, position_ids),
                                lambda: state["instruction_kv"])
        return {"instruction_ids": ids, "instruction_mask": mask,
                "instruction_kv": _rows_where(fresh, computed, state["instruction_kv"])}

    def stream_step(params, state, frames, first, input_ids, attention_mask, position_ids):
        encoded = bound("encode_frame")(params, frames)                               # [B, C, N, .]
        new_state = {"vlm_tokens": _shift(state["vlm_tokens"], encoded["vlm_tokens"], first),
                     "vlm_deepstack": tuple(_shift(cache, level, first) for cache, level in
                                            zip(state["vlm_deepstack"], encoded["vlm_deepstack"])),
                     **instruction(params, state, first, input_ids, attention_mask, position_ids)}
        readout = bound("readouts_from_tokens")(params, new_state["vlm_tokens"], new_state["vlm_deepstack"],
                                                input_ids, attention_mask, position_ids, final_only=True,
                                                instruction_cache=new_state["instruction_kv"])
        context = ()
        if model.config.use_branch:
            tokens = encoded["branch_tokens"]
            earlier = jnp.where(first[:, None, None, None], tokens, state["branch_history"][:, 0])
            pair = bound("encode_pair")(params, earlier, tokens)                      # timestep (t - delta, t)
            new_state["branch_history"] = _shift(state["branch_history"], tokens, first)
            new_state["context_tokens"] = _shift(state["context_tokens"], pair["context_tokens"], first)
            new_state["summary"] = _shift(state["summary"], pair["summary"], first)
            context = (new_state["summary"][:, -1:], new_state["context_tokens"][:, -1:])
        outputs = probabilities(bound("heads")(params, readout, *context))
        return {key: value[:, 0] for key, value in outputs.items()}, new_state

    def window_step(params, frames, input_ids, attention_mask, position_ids):
        batch = {"frames": frames, "input_ids": input_ids, "attention_mask": attention_mask,
                 "position_ids": position_ids}
        return predict(params, batch, model)

    return {"stream_step": stream_step, "window_step": window_step}


def input_signatures(model: MonitorModel, params, image_hw: tuple[int, int],
                     batch: int | str = BATCH) -> dict[str, tuple]:
    """``{name: (params avals, *input avals)}`` of each step function, with a leading batch
    ``batch`` (an int, or a name: a symbolic dimension for ``jax.export``)."""
    config, layout = model.config, model.layout
    window, cameras = config.window, config.num_cameras
    spec = jax.ShapeDtypeStruct
    params_avals = jax.tree.map(lambda x: spec(np.shape(x), x.dtype), params)
    frame = spec((1, cameras, *image_hw, 3), jnp.uint8)
    encoded = jax.eval_shape(lambda p, f: model.apply({"params": p}, f, method="encode_frame"), params_avals, frame)
    (b,) = jax.export.symbolic_shape(batch) if isinstance(batch, str) else (batch,)
    per_session = lambda x, steps: spec((b, steps, *x.shape[1:]), x.dtype)  # noqa: E731
    prompt_1 = (spec((1, layout.length), jnp.int32),) * 2 + (spec((1, 3, layout.length), jnp.int32),)
    cache = jax.eval_shape(lambda p, *prompt: model.apply({"params": p}, *prompt, method="instruction_cache"),
                           params_avals, *prompt_1)
    state = {"vlm_tokens": per_session(encoded["vlm_tokens"], window),
             "vlm_deepstack": tuple(per_session(level, window) for level in encoded["vlm_deepstack"]),
             "instruction_ids": spec((b, layout.max_instruction_tokens), jnp.int32),
             "instruction_mask": spec((b, layout.max_instruction_tokens), jnp.int32),
             "instruction_kv": jax.tree.map(lambda x: spec((b, *x.shape[1:]), x.dtype), cache)}
    if config.use_branch:
        tokens = encoded["branch_tokens"]
        pair = jax.eval_shape(lambda p, x: model.apply({"params": p}, x, x, method="encode_pair"), params_avals,
                              tokens)
        state.update(branch_history=per_session(tokens, config.context_delta),
                     context_tokens=per_session(pair["context_tokens"], window),
                     summary=spec((b, window, pair["summary"].shape[-1]), pair["summary"].dtype))
    prompt = (spec((b, layout.length), jnp.int32), spec((b, layout.length), jnp.int32),
              spec((b, 3, layout.length), jnp.int32))
    return {
        "stream_step": (params_avals, state, spec((b, cameras, *image_hw, 3), jnp.uint8), spec((b,), jnp.bool_),
                        *prompt),
        "window_step": (params_avals, spec((b, window + config.context_delta, cameras, *image_hw, 3), jnp.uint8),
                        *prompt),
    }


def export_functions(model: MonitorModel, params, image_hw: tuple[int, int], platforms=None) -> dict[str, Any]:
    """``{name: jax.export.Exported}`` of the (merged) monitor's step functions, batch symbolic.

    ``platforms``: e.g. ``("cpu", "cuda")``; None: the default backend only.
    """
    signatures = input_signatures(model, params, image_hw)
    return {name: jax.export.export(jax.jit(fn), platforms=platforms)(*signatures[name])
            for name, fn in step_functions(model).items()}
