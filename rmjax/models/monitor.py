"""Stage 2: the causal execution monitor (paper "Causal Monitor Fine-Tuning": the causal
readouts, eq. ``monitor_fusion`` and eq. ``monitor_predictions``).

A Qwen3-VL decoder reads the instruction and the H-step window of multi-camera frames laid
out by ``rmjax.models.prompt`` (a ``<|state_reward|>`` readout token after the images of every
timestep, causal attention, MRoPE positions from ``get_rope_index``) and returns readouts
``r_j [B, H, D]``. With a stage-1 export, a frozen copy of E_theta + C_phi encodes the pair
(j - delta, j) into ``H_j [B, H, 2CN, d]`` and ``z_j [B, H, d]``, and for h in {prog, fail}

    r~_j^h = r_j + A_h(z_j) + R_h(r_j, H_j)

(``ContextFusion``; both residual output projections are zero-initialised, so r~ == r at
init). Heads: ``F_phase`` (K phase logits, softmax over ``schema.PHASES``) and ``F_comp`` on
r~^prog, ``F_fail`` on r~^fail (sigmoid). Without an export (the "Qwen3-VL + Temporal /
Pointwise SFT" baselines, ``MonitorConfig.use_branch=False``) branch and fusion are absent
and the heads read r_j.

Batch (``rmjax.data.pipeline`` SFT/eval layout after ``PromptEncoder.device_batch``)::

  frames          uint8 [B, H + D, C, h, w, 3]  each frame once (window = frames[:, D:])
  input_ids       int32 [B, L]; attention_mask int32 [B, L]; position_ids int32 [B, 3, L]

With the entries of ``rmjax.data.distinct.distinct_inputs`` (``window_source`` / ``window_index``,
and ``frame_source`` / ``frame_index`` for the branch) each tower encodes the batch's distinct
frames only: ~B + H of B * H window frames in an ordered pass, about three quarters of them in a
batch of overlapping training pairs. With the entries of ``rmjax.models.branch_context``
(``branch_context_tokens [B, H, 2CN, d]``, ``branch_summary [B, H, d]``: the branch's output,
computed once per timestep of a split) the frozen branch does not run at all.

Each frame is encoded once per branch: the VLM's tower sees the H window frames (one image
per camera and step, in sequence order), the frozen tower sees all H + D frames and C_phi
takes the pairs (frames[:, i], frames[:, D + i]) from those tokens. Padded timesteps (before
the episode start) are masked out of the VLM's attention by the prompt encoder; the branch
needs no mask (a padded frame is a copy of frame 0 and its readout is never supervised).

Params: ``vlm/{visual, language_model}`` (Qwen3-VL, + LoRA leaves), ``readout_embedding``,
``branch_visual`` and ``context_encoder`` (frozen stage-1 copy), ``fusion_prog`` /
``fusion_fail``, ``phase_head`` / ``comp_head`` / ``fail_head``.

Public API::

  MonitorConfig, MonitorModel(config, qwen_config, layout, branch_vision, branch_pretrain)
      methods (model.apply(..., method=name); __call__ is their composition, serving calls
      them one at a time): vlm_image_tokens, branch_image_tokens, encode_frame, encode_pair,
      context_from_tokens, readouts_from_tokens, heads
  init_monitor_params(model, rng, batch) -> boxed params (+ stage-2 LoRA, B = 0)
  load_pretrained_into(params, branch) / load_vlm_into(params, vlm_params)
  branch_params(branch) -> {branch_visual, context_encoder} of a stage-1 export (frozen)
  frozen_branch_leaves(params) -> those entries of a monitor's params
  FrozenBranch.of(model): that branch alone (branch_image_tokens, encode_pair) on those params
  monitor_loss(params, batch, model, weights) -> (loss, metrics)
  make_loss_fn(model, weights, rules, train=True) -> (params, batch, rng) -> (loss, metrics)
  probabilities(outputs) -> {phase_probs, p_fail, p_comp} (softmax / sigmoid of the logits)
  predict(params, batch, model) -> {phase_probs [B,H,K], p_fail [B,H], p_comp [B,H]}
  make_predict_fn(model, encoder, rules) -> predict(params, host_batch)
  monitor_from_config(config, branch_document=None) -> (MonitorModel, PromptEncoder)
  tokenizer_source(config) -> ("byte", None) | ("hf", tokenizer directory)
  method_name(config, stage1_document) -> "robomonitor" | "qwen_temporal" | "random_temporal" ...

Loading a trained run (config, best-by-validation params, predict_fn): ``rmjax.runs.load_monitor``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rmjax import sharding
from rmjax.config_dataclass import DictConfig
from rmjax.data import schema
from rmjax.data.distinct import BRANCH_FRAME_KEYS, DISTINCT_FRAME_KEYS, WINDOW_FRAME_KEYS, distinct_inputs
from rmjax.data.validation import image_hw
from rmjax.lora import Dense, init_lora
from rmjax.losses.monitor import MonitorLossWeights, monitor_objective
from rmjax.models.pretrain import MASKED, OBJECTIVES, ContextEncoder, PretrainConfig, qwen_config_from
from rmjax.models.prompt import PromptEncoder, PromptLayout, layout_for, make_tokenizer
from rmjax.models.tokenizer import TOKENIZER_FILES, tokenizer_files
from rmjax.models.qwen3_vl.config import Qwen3VLConfig, Qwen3VLVisionConfig
from rmjax.models.qwen3_vl.model import Qwen3VL
from rmjax.models.qwen3_vl.preprocess import images_to_patches
from rmjax.models.qwen3_vl.vision import Qwen3VisionModel
from rmjax.tree import merge_params

# Keys of the device batch the model reads (see the module docstring).
MODEL_INPUT_KEYS = ("frames", "input_ids", "attention_mask", "position_ids")
# Batch entries of a precomputed branch context (rmjax.models.branch_context) -> branch_context names.
BRANCH_CONTEXT_KEYS = {"branch_context_tokens": "context_tokens", "branch_summary": "summary"}
FUSION_TARGETS = ("prog", "fail")
FROZEN_BRANCH_PARAMS = ("branch_visual", "context_encoder")   # E_theta, C_phi (FrozenBranch's params)

_zeros = nn.initializers.zeros_init()


@dataclasses.dataclass(frozen=True)
class MonitorConfig(DictConfig):
    """Sizes of the monitor's own modules (the VLM's live in ``Qwen3VLConfig``).

    Attributes:
      num_cameras: C.  window: H.  context_delta: delta of the branch's pair (j - delta, j).
      num_phases: K (``len(schema.PHASES)``).
      use_branch: frozen stage-1 branch + fusion (RoboMonitor) or not (Qwen3-VL baselines).
      fusion_heads: heads of R_h's attention (must divide the VLM hidden size).
      adapter_hidden: hidden width of A_h's MLP (0: the VLM hidden size).
      detach_fail: the failure head's path (fusion_fail, F_fail) reads the readout r under
        ``stop_gradient``: the failure terms of the loss train that path only, not the VLM's
        LoRA and readout embedding (which phase and completion train). Forward unchanged.
      fusion_dropout: in training (``train=True``), dropout at this rate on each fusion's
        residual A(z) + R(r, H) (elementwise, rescaled by 1 / (1 - rate)), so the heads cannot
        lean on the branch's per-frame features alone; 0: none. Inference never drops.
      fuse_fail: the failure path fuses the branch too (``fusion_fail``: r~^fail = r + A_fail(z) +
        R_fail(r, H), the paper's separate adapters); False: F_fail reads the readout r itself
        (no ``fusion_fail`` params) while phase and completion read the fused r~^prog.
    """

    num_cameras: int
    window: int
    context_delta: int
    num_phases: int = schema.NUM_PHASES
    use_branch: bool = True
    fusion_heads: int = 4
    adapter_hidden: int = 0
    detach_fail: bool = False
    fusion_dropout: float = 0.0
    fuse_fail: bool = True

    def __post_init__(self):
        for name in ("num_cameras", "window", "context_delta", "num_phases", "fusion_heads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MonitorConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= float(self.fusion_dropout) < 1.0:
            raise ValueError(f"MonitorConfig.fusion_dropout must be in [0, 1), got {self.fusion_dropout}")



def _dense(features: int, axes: tuple[str | None, str | None], name: str, *, zero: bool = False) -> Dense:
    """A float32 Dense with logical ``axes`` on its kernel; ``zero`` initialises it to 0."""
    init = _zeros if zero else nn.initializers.xavier_uniform()
    return Dense(features, axes, use_bias=True, kernel_init=init, name=name)


def _readout_constraint(x):
    """``x: [B, H, D]`` per-readout features."""
    return nn.with_logical_constraint(x, ("act_batch", "act_length", "act_embed"))


class ContextFusion(nn.Module):
    """r~ = r + A(z) + R(r, H) for one target h; both output projections start at 0.

    ``readout [B, H, D]``, ``summary [B, H, d]`` (z_j), ``context_tokens [B, H, M, d]`` (H_j)
    -> ``[B, H, D]`` float32.
    A: MLP d -> hidden -> D.  R: multi-head attention with one query from r_j over the M
    context tokens of its own timestep j. With ``train`` and ``dropout_rate`` > 0 the residual
    A(z) + R(r, H) goes through dropout (rng stream ``"dropout"``).
    """

    num_heads: int
    adapter_hidden: int = 0
    dropout_rate: float = 0.0

    @nn.compact
    def __call__(self, readout, summary, context_tokens, train: bool = False):
        batch, steps, width = readout.shape
        if width % self.num_heads:
            raise ValueError(f"ContextFusion: readout width {width} not divisible by {self.num_heads} heads")
        head_dim = width // self.num_heads
        readout = readout.astype(jnp.float32)
        hidden = nn.gelu(_dense(self.adapter_hidden or width, ("embed", "mlp"), "adapter_in")(summary))
        hidden = nn.with_logical_constraint(hidden, ("act_batch", "act_length", "act_mlp"))
        adapted = _dense(width, ("mlp", "embed"), "adapter_out", zero=True)(hidden)

        def heads(name, x):
            y = _dense(width, ("embed", "heads"), name)(x)
            return y.reshape(*y.shape[:-1], self.num_heads, head_dim)

        query = heads("query", readout).reshape(batch * steps, 1, self.num_heads, head_dim)
        tokens = context_tokens.reshape(batch * steps, context_tokens.shape[2], context_tokens.shape[3])
        key, value = heads("key", tokens), heads("value", tokens)
        key = nn.with_logical_constraint(key, ("act_batch", "act_length", "act_heads", None))
        value = nn.with_logical_constraint(value, ("act_batch", "act_length", "act_heads", None))
        attended = jax.nn.dot_product_attention(query, key, value).reshape(batch, steps, width)
        attended = _dense(width, ("heads", "embed"), "attention_out", zero=True)(attended)
        residual = nn.Dropout(self.dropout_rate, deterministic=not train)(adapted + attended)
        return _readout_constraint(readout + residual)


def _tower_tokens(tower, vision_config: Qwen3VLVisionConfig, frames):
    """One vision tower on every image of ``frames [..., h, w, 3]`` uint8, each image on its own.

    Returns ``(merged [..., N, D], deepstack tuple of [..., N, D])`` (leading dims kept).
    """
    patches, grid_hw = images_to_patches(frames, vision_config)              # [..., S, P]
    lead = patches.shape[:-2]
    merged, deepstack = tower(patches.reshape(-1, *patches.shape[-2:]), tuple(int(n) for n in grid_hw))
    unflatten = lambda x: x.reshape(*lead, *x.shape[-2:])  # noqa: E731
    return unflatten(merged), tuple(unflatten(level) for level in deepstack)


class MonitorModel(nn.Module):
    """The monitor (see the module docstring).

    ``__call__`` is the composition of the per-frame, per-pair and per-window pieces below,
    which a streaming monitor (``rmjax.serve.steps``) calls one at a time on cached
    encodings (``model.apply(..., method=name)``)::

      vlm_image_tokens(frames [..., C, h, w, 3])  -> (tokens [..., C, N, D], deepstack k x [..., C, N, D])
      branch_image_tokens(frames [..., C, h, w, 3]) -> [..., C, N, Do]          frozen E_theta
      encode_frame(frames [..., C, h, w, 3])      -> both, as a dict
      encode_pair(earlier [..., C, N, Do], tokens [..., C, N, Do]) -> H_j, z_j  frozen C_phi
      readouts_from_tokens(vlm tokens [B, H, C, N, D], deepstack, input_ids, attention_mask,
                           position_ids)          -> r [B, H, D]                LLM pass
      heads(r [B, H, D], summary [B, H, d], context_tokens [B, H, M, d]) -> logits  fusion + heads

    Attributes:
      config: ``MonitorConfig``.
      qwen_config: the VLM (its ``lora`` is stage 2's visual + language LoRA).
      layout: the token layout (``rmjax.models.prompt.PromptLayout``).
      branch_vision: vision config of the frozen stage-1 E_theta (with ``use_branch``).
      branch_pretrain: the stage-1 ``PretrainConfig`` (C_phi sizes), with ``use_branch``.
    """

    config: MonitorConfig
    qwen_config: Qwen3VLConfig
    layout: PromptLayout
    branch_vision: Qwen3VLVisionConfig | None = None
    branch_pretrain: PretrainConfig | None = None

    def setup(self):
        config, qwen = self.config, self.qwen_config
        if config.window != self.layout.num_steps or config.num_cameras != self.layout.num_cameras:
            raise ValueError(f"MonitorModel: layout has H={self.layout.num_steps}, C={self.layout.num_cameras} but "
                             f"the config H={config.window}, C={config.num_cameras}")
        self.vlm = Qwen3VL(qwen)
        self.readout_embedding = self.param(
            "readout_embedding", nn.with_logical_partitioning(nn.initializers.normal(0.02), ("embed",)),
            (qwen.text.hidden_size,), jnp.dtype(qwen.param_dtype))
        if config.use_branch:
            if self.branch_vision is None or self.branch_pretrain is None:
                raise ValueError("MonitorConfig.use_branch needs branch_vision and branch_pretrain (a stage-1 export)")
            if self.branch_pretrain.num_cameras != config.num_cameras:
                raise ValueError(f"stage-1 branch has {self.branch_pretrain.num_cameras} cameras, monitor "
                                 f"{config.num_cameras}")
            self.branch_visual, self.context_encoder = _frozen_branch_modules(self.branch_vision, self.branch_pretrain,
                                                                              qwen)
            targets = FUSION_TARGETS if config.fuse_fail else ("prog",)
            self.fusion = {target: ContextFusion(config.fusion_heads, config.adapter_hidden, config.fusion_dropout)
                           for target in targets}  # params fusion_prog / fusion_fail
        self.phase_head = _dense(config.num_phases, ("embed", None), "phase_head")
        self.comp_head = _dense(1, ("embed", None), "comp_head")
        self.fail_head = _dense(1, ("embed", None), "fail_head")

    # -- per frame ------------------------------------------------------------------------------

    def vlm_image_tokens(self, frames):
        """The VLM's (trainable) tower: ``frames [..., C, h, w, 3]`` uint8 -> ``(tokens [..., C, N, D],
        deepstack tuple of [..., C, N, D])``, every image encoded on its own."""
        return _tower_tokens(self.vlm.visual, self.qwen_config.vision, frames)

    def branch_image_tokens(self, frames):
        """The frozen stage-1 E_theta: ``frames [..., C, h, w, 3]`` uint8 -> ``[..., C, N, Do]`` merged tokens."""
        return _tower_tokens(self.branch_visual, self.branch_vision, frames)[0]

    def encode_frame(self, frames):
        """Both towers on ``frames [..., C, h, w, 3]`` uint8 (one timestep's cameras, or more).

        Returns ``{"vlm_tokens" [..., C, N, D], "vlm_deepstack" (k x [..., C, N, D]),
        "branch_tokens" [..., C, N, Do]}`` (``branch_tokens`` with ``use_branch`` only).
        """
        vlm_tokens, vlm_deepstack = self.vlm_image_tokens(frames)
        encoded = {"vlm_tokens": vlm_tokens, "vlm_deepstack": vlm_deepstack}
        if self.config.use_branch:
            encoded["branch_tokens"] = self.branch_image_tokens(frames)
        return encoded

    # -- per pair (j - delta, j) ----------------------------------------------------------------

    def encode_pair(self, earlier_tokens, tokens):
        """Frozen C_phi on E_theta tokens of the frames j - delta (``earlier_tokens``) and j (``tokens``),
        both ``[..., C, N, Do]`` -> ``{"context_tokens" [..., 2CN, d] (H_j), "summary" [..., d] (z_j)}``;
        no gradient flows into the branch."""
        return _pair_context(self.context_encoder, earlier_tokens, tokens)

    def context_from_tokens(self, tokens):
        """Frozen C_phi over a window from the frozen tower's tokens of its frames ``[B, H + D, C, N, Do]``:
        ``encode_pair`` of the pairs (j - delta, j), ``{"context_tokens" [B, H, 2CN, d], "summary" [B, H, d]}``."""
        return self.encode_pair(tokens[:, :self.config.window], tokens[:, self.config.context_delta:])

    # -- per window -----------------------------------------------------------------------------

    def instruction_cache(self, input_ids, attention_mask, position_ids):
        """Per decoder layer ``(key, value) [B, P, K, hd]`` of the instruction block (the first P =
        ``max_instruction_tokens`` positions, no image among them): causal attention makes them a
        function of the instruction alone, so a session computes them once
        (``readouts_from_tokens(..., instruction_cache=...)``). Prompt arrays as there."""
        return self.vlm.language_model.prefix_cache(input_ids, jnp.swapaxes(position_ids, 0, 1), attention_mask,
                                                    self.layout.max_instruction_tokens)

    def readouts_from_tokens(self, vlm_tokens, vlm_deepstack, input_ids, attention_mask, position_ids,
                             final_only: bool = False, instruction_cache=None):
        """The LLM pass over cached image tokens -> readouts ``r [B, H, D]`` float32.

        Args:
          vlm_tokens: ``[B, H, C, N, D]`` (``vlm_image_tokens`` of the window's frames).
          vlm_deepstack: tuple of ``[B, H, C, N, D]``, one per deepstack level.
          input_ids, attention_mask: ``[B, L]``; position_ids: ``[B, 3, L]`` (``PromptEncoder``).
          final_only: only the final readout ``r_{H-1}`` (``[B, 1, D]``; the decoder's last layer
            then computes that one row: what a deployed monitor reads).
          instruction_cache: ``instruction_cache`` of the same prompt, or None: the decoder then
            runs over the positions after the instruction block only (the same readouts).
        """
        config, layout, qwen = self.config, self.layout, self.qwen_config
        batch, width = input_ids.shape[0], vlm_tokens.shape[-1]
        expected = (batch, config.window, config.num_cameras, layout.tokens_per_image)
        if tuple(vlm_tokens.shape[:-1]) != expected:
            raise ValueError(f"vlm_tokens must be [B, H, C, N, D] = [{', '.join(map(str, expected))}, D], got "
                             f"{tuple(vlm_tokens.shape)}")
        visual_mask = input_ids == qwen.image_token_id
        hidden = self.vlm.language_model(
            input_ids, jnp.swapaxes(position_ids, 0, 1), attention_mask,
            visual_mask=visual_mask,
            visual_embeds=vlm_tokens.reshape(-1, width),             # sequence order: row, step, camera, token
            deepstack_embeds=tuple(level.reshape(-1, width) for level in vlm_deepstack),
            token_embedding_overrides={layout.readout_token_id: self.readout_embedding},
            output_positions=layout.readout_positions[-1:] if final_only else layout.readout_positions,
            prefix=instruction_cache,
        )
        readout = hidden.astype(jnp.float32)
        # Ids with another image-token count than the layout's would misplace the image tokens
        # silently: concrete ids raise, traced ids poison the readouts (as Qwen3VL.__call__ does).
        images_per_row = config.window * config.num_cameras * layout.tokens_per_image
        if not isinstance(visual_mask, jax.core.Tracer):
            found = np.sum(np.asarray(visual_mask), axis=-1)
            if np.any(found != images_per_row):
                raise ValueError(f"input_ids hold {found.tolist()} image tokens per row, the layout "
                                 f"{images_per_row} (encode prompts with PromptEncoder)")
        readout = jnp.where(jnp.all(jnp.sum(visual_mask, axis=-1) == images_per_row), readout, jnp.nan)
        return _readout_constraint(readout)

    def heads(self, readout, summary=None, context_tokens=None, train: bool = False):
        """Fusion (with ``use_branch``) and the heads F_phase, F_comp (on r~^prog), F_fail (on r~^fail).

        Args:
          readout: ``[B, H, D]`` r_j.
          summary: ``[B, H, d]`` z_j; context_tokens: ``[B, H, M, d]`` H_j (``encode_pair``);
            read with ``use_branch`` only.
          train: the training forward (``MonitorConfig.fusion_dropout`` applies).
        Returns:
          dict: ``phase_logits [B, H, K]``, ``fail_logits [B, H]``, ``comp_logits [B, H]``,
          ``readout [B, H, D]`` (r), ``fused_prog`` / ``fused_fail [B, H, D]`` (r~).
        """
        inputs = {"prog": readout, "fail": jax.lax.stop_gradient(readout) if self.config.detach_fail else readout}
        fused = inputs
        if self.config.use_branch:
            if summary is None or context_tokens is None:
                raise ValueError("MonitorModel.heads: a monitor with the stage-1 branch needs summary and "
                                 "context_tokens (encode_pair)")
            fused = {**inputs, **{target: self.fusion[target](inputs[target], summary, context_tokens, train)
                                  for target in self.fusion}}
        return {
            "phase_logits": self.phase_head(fused["prog"]),
            "comp_logits": self.comp_head(fused["prog"])[..., 0],
            "fail_logits": self.fail_head(fused["fail"])[..., 0],
            "readout": readout,
            "fused_prog": fused["prog"],
            "fused_fail": fused["fail"],
        }

    def __call__(self, frames, input_ids, attention_mask, position_ids, distinct=None, branch_context=None,
                 train: bool = False):
        """Runs the monitor: ``heads(readouts_from_tokens(vlm_image_tokens(window)), **context_from_tokens(
        branch_image_tokens(frames)))``.

        Args:
          frames: ``[B, H + D, C, h, w, 3]`` uint8 (``rmjax.data`` SFT layout).
          input_ids: ``[B, L]`` int32; attention_mask: ``[B, L]``; position_ids: ``[B, 3, L]``
            (``PromptEncoder``).
          distinct: optional ``rmjax.data.distinct.distinct_inputs`` of the batch: with
            ``window_source [Uw]`` / ``window_index [B, H]`` the VLM tower encodes those Uw
            window frames only, with ``frame_source [U]`` / ``frame_index [B, H + D]`` the
            frozen tower those U frames (each pair both or neither; a missing pair: every frame).
          branch_context: optional ``{"context_tokens" [B, H, 2CN, d], "summary" [B, H, d]}``, the
            branch's output for these windows (``rmjax.models.branch_context``): the branch then
            does not run (no ``frame_source`` / ``frame_index`` with it).
          train: the training forward (``heads``).
        Returns:
          the dict of ``heads``.
        """
        config = self.config
        expected = config.window + config.context_delta
        if frames.ndim != 6 or frames.shape[1] != expected or frames.shape[2] != config.num_cameras:
            raise ValueError(f"frames must be [B, H + delta = {expected}, C = {config.num_cameras}, h, w, 3], "
                             f"got {tuple(frames.shape)}")
        if input_ids.shape != (frames.shape[0], self.layout.length):
            raise ValueError(f"input_ids must be [B, L = {self.layout.length}] (PromptEncoder), got "
                             f"{tuple(input_ids.shape)}")
        distinct = dict(distinct or {})
        unknown = sorted(set(distinct) - set(DISTINCT_FRAME_KEYS))
        if unknown:
            raise ValueError(f"MonitorModel: unknown distinct-frame entries {unknown}; known: "
                             f"{list(DISTINCT_FRAME_KEYS)} (rmjax.data.distinct)")
        window_frames = frames[:, config.context_delta:]
        vlm_tokens, vlm_deepstack = _distinct_tokens(self.vlm_image_tokens, window_frames, distinct,
                                                     WINDOW_FRAME_KEYS)
        readout = self.readouts_from_tokens(vlm_tokens, vlm_deepstack, input_ids, attention_mask, position_ids)
        if not config.use_branch:
            if branch_context is not None:
                raise ValueError("MonitorModel: branch_context given to a monitor without the frozen branch")
            return self.heads(readout)
        if branch_context is None:
            branch_tokens = _distinct_tokens(self.branch_image_tokens, frames, distinct, BRANCH_FRAME_KEYS)
            return self.heads(readout, **self.context_from_tokens(branch_tokens), train=train)
        return self.heads(readout, **self._checked_branch_context(branch_context, frames.shape[0], distinct),
                          train=train)

    def _checked_branch_context(self, branch_context, batch: int, distinct) -> dict:
        """``branch_context`` with its two entries checked against ``[B, H, ...]``."""
        names = set(BRANCH_CONTEXT_KEYS.values())
        if set(branch_context) != names:
            raise ValueError(f"MonitorModel: branch_context must hold {sorted(names)}, got {sorted(branch_context)}")
        if any(key in distinct for key in BRANCH_FRAME_KEYS):
            raise ValueError(f"MonitorModel: {list(BRANCH_FRAME_KEYS)} select the branch's frames, but branch_context "
                             "replaces the branch: pass one or the other")
        for name, value in branch_context.items():
            if tuple(value.shape[:2]) != (batch, self.config.window):
                raise ValueError(f"MonitorModel: branch_context[{name!r}] must be [B, H, ...] = [{batch}, "
                                 f"{self.config.window}, ...], got {tuple(value.shape)}")
        return dict(branch_context)


class FrozenBranch(nn.Module):
    """The monitor's frozen branch on its own: E_theta and C_phi under the monitor's param names
    (``branch_visual``, ``context_encoder``: ``branch_params`` of an export, or those leaves of a
    monitor's params), for computing its context apart from the monitor
    (``rmjax.models.branch_context``). Methods as ``MonitorModel``'s::

      branch_image_tokens(frames [..., C, h, w, 3]) -> [..., C, N, Do]
      encode_pair(earlier [..., C, N, Do], tokens [..., C, N, Do]) -> {context_tokens, summary}
    """

    branch_vision: Qwen3VLVisionConfig
    branch_pretrain: PretrainConfig
    qwen_config: Qwen3VLConfig   # dtypes and attention kernel

    @classmethod
    def of(cls, model: "MonitorModel") -> "FrozenBranch":
        if not model.config.use_branch:
            raise ValueError("FrozenBranch.of: the monitor has no frozen branch (MonitorConfig.use_branch)")
        return cls(model.branch_vision, model.branch_pretrain, model.qwen_config)

    def setup(self):
        self.branch_visual, self.context_encoder = _frozen_branch_modules(self.branch_vision, self.branch_pretrain,
                                                                          self.qwen_config)

    def branch_image_tokens(self, frames):
        return _tower_tokens(self.branch_visual, self.branch_vision, frames)[0]

    def encode_pair(self, earlier_tokens, tokens):
        return _pair_context(self.context_encoder, earlier_tokens, tokens)


def _frozen_branch_modules(vision: Qwen3VLVisionConfig, pretrain: PretrainConfig, qwen: Qwen3VLConfig):
    """``(E_theta, C_phi)`` modules of the frozen branch (assign them in a ``setup``)."""
    tower = Qwen3VisionModel(vision, dtype=qwen.dtype, param_dtype=qwen.param_dtype, attention_impl=qwen.attention_impl)
    return tower, ContextEncoder(pretrain)


def _pair_context(context_encoder, earlier_tokens, tokens):
    """``MonitorModel.encode_pair`` with a bound C_phi."""
    if earlier_tokens.shape != tokens.shape:
        raise ValueError(f"encode_pair: earlier_tokens {tuple(earlier_tokens.shape)} and tokens "
                         f"{tuple(tokens.shape)} must have one shape [..., C, N, Do]")
    lead = tokens.shape[:-3]
    pairs = jnp.stack([earlier_tokens, tokens], axis=-4).reshape(-1, 2, *tokens.shape[-3:])
    context_tokens, summary = context_encoder(pairs)
    return {"context_tokens": jax.lax.stop_gradient(context_tokens.reshape(*lead, *context_tokens.shape[1:])),
            "summary": jax.lax.stop_gradient(summary.reshape(*lead, summary.shape[-1]))}


def _distinct_tokens(encode, frames, distinct: Mapping[str, Any], keys: tuple[str, str]):
    """``encode(frames [B, F, C, h, w, 3])`` -> a tree of ``[B, F, C, N, D]``, run on the distinct
    frames named by ``distinct[keys]`` (``source [U]``, ``index [B, F]``) when it holds them."""
    present = [key in distinct for key in keys]
    if not any(present):
        return encode(frames)
    if not all(present):
        raise ValueError(f"MonitorModel: pass {keys[0]} and {keys[1]} together (rmjax.data.distinct)")
    source, index = (distinct[key] for key in keys)
    if source.ndim != 1 or tuple(index.shape) != tuple(frames.shape[:2]):
        raise ValueError(f"{keys[0]} must be [U] and {keys[1]} [B, F] = {tuple(frames.shape[:2])}, got "
                         f"{tuple(source.shape)} and {tuple(index.shape)}")
    tokens = encode(frames.reshape(-1, *frames.shape[2:])[source])           # [U, C, N, D] leaves
    return jax.tree.map(lambda leaf: leaf[index], tokens)                    # [B, F, C, N, D]


def model_inputs(batch: Mapping[str, Any]) -> tuple:
    """The positional arguments of ``MonitorModel.__call__`` from a device batch (with its
    distinct-frame entries, ``DISTINCT_FRAME_KEYS``, and its precomputed branch context,
    ``BRANCH_CONTEXT_KEYS``, when it holds them)."""
    missing = [key for key in MODEL_INPUT_KEYS if key not in batch]
    if missing:
        raise KeyError(f"monitor batch is missing {missing} (run PromptEncoder.device_batch); has {sorted(batch)}")
    distinct = {key: batch[key] for key in DISTINCT_FRAME_KEYS if key in batch}
    context = {name: batch[key] for key, name in BRANCH_CONTEXT_KEYS.items() if key in batch}
    optional = (distinct, context) if context else (distinct,) if distinct else ()
    return tuple(batch[key] for key in MODEL_INPUT_KEYS) + optional


def init_monitor_params(model: MonitorModel, rng: jax.Array, batch: Mapping[str, Any]):
    """Random params for ``batch``'s shapes, boxed with logical axes; stage-2 LoRA added to
    ``vlm`` (B = 0: the adapted VLM starts equal to its base). Works under ``jax.eval_shape``."""
    init_rng, lora_rng = jax.random.split(rng)
    params = dict(model.init(init_rng, *model_inputs(batch))["params"])
    if model.qwen_config.lora is not None:
        params["vlm"] = init_lora(params["vlm"], model.qwen_config.lora, lora_rng)
    return params


def load_vlm_into(params, vlm_params):
    """Puts converted Qwen3-VL params (``rmjax.convert``; ``lm_head`` dropped) under ``vlm``,
    keeping the stage-2 LoRA leaves. Call before adding LoRA or after: LoRA leaves stay."""
    params = dict(params)
    vlm = {key: value for key, value in vlm_params.items() if key != "lm_head"}
    params["vlm"] = merge_params(params["vlm"], vlm, where="converted Qwen3-VL -> vlm")
    return params


def load_vision_tower_into(params, visual):
    """The VLM's vision tower (``vlm/visual``) from plain Qwen3-VL ``visual`` params (e.g.
    ``rmjax.models.pretrain.load_vision_tower``: the generic pre-training), stage-2 LoRA kept;
    no frozen branch."""
    params = dict(params)
    params["vlm"] = dict(params["vlm"])
    params["vlm"]["visual"] = merge_params(params["vlm"]["visual"], visual, where="stage-1 E_theta -> vlm/visual")
    return params


def load_pretrained_into(params, branch):
    """RoboMonitor init from a stage-1 export (``rmjax.models.pretrain.PretrainedBranch``).

    The stage-1 E_theta (base + stage-1 LoRA merged) initialises the VLM's vision tower
    (``vlm/visual``, its stage-2 LoRA leaves kept) and the frozen copy ``branch_visual``;
    the exported C_phi becomes ``context_encoder``.
    """
    frozen = branch_params(branch)
    params = load_vision_tower_into(params, frozen["branch_visual"])
    for name, where in (("branch_visual", "stage-1 E_theta -> branch_visual"),
                        ("context_encoder", "stage-1 C_phi -> context_encoder")):
        params[name] = merge_params(params[name], frozen[name], where=where)
    return params


def branch_params(branch) -> dict:
    """The frozen branch's params of a stage-1 export (``rmjax.models.pretrain.PretrainedBranch``):
    ``{"branch_visual": E_theta (LoRA merged), "context_encoder": C_phi}``, what
    ``load_pretrained_into`` puts in a monitor and ``branch_context.build_branch_context`` runs."""
    return {"branch_visual": branch.vision_tower(), "context_encoder": branch.params["context_encoder"]}


def frozen_branch_leaves(params) -> dict:
    """Those entries (``FROZEN_BRANCH_PARAMS``) of a RoboMonitor's params."""
    return {name: params[name] for name in FROZEN_BRANCH_PARAMS}


def phase_accuracy_counts(phase_logits, phase, label_mask):
    """Final-readout phase accuracy as sums ``(correct, count)`` over the rows labelled there.

    phase_logits [B, H, K], phase [B, H] int, label_mask [B, H] bool -> two float32 scalars.
    """
    labelled = label_mask[:, -1]
    correct = (jnp.argmax(phase_logits[:, -1], axis=-1) == phase[:, -1]) & labelled
    return jnp.sum(correct.astype(jnp.float32)), jnp.sum(labelled.astype(jnp.float32))


def monitor_loss(params, batch, model: MonitorModel, weights: MonitorLossWeights, dropout_rng=None):
    """L_mon of one batch (``rmjax.losses.monitor.monitor_objective``) plus the final-readout
    ``phase_correct`` / ``phase_count`` sums (validation accuracy = their ratio). ``dropout_rng``:
    the training forward with that key for ``MonitorConfig.fusion_dropout``; None: inference's."""
    train = dropout_rng is not None
    outputs = model.apply({"params": params}, *model_inputs(batch), train=train,
                          rngs={"dropout": dropout_rng} if train else None)
    loss, metrics = monitor_objective(outputs, batch, weights)
    metrics = dict(metrics)
    metrics["phase_correct"], metrics["phase_count"] = phase_accuracy_counts(
        outputs["phase_logits"], batch["phase"], batch["label_mask"])
    return loss, metrics


def make_loss_fn(model: MonitorModel, weights: MonitorLossWeights, rules=None, *, train: bool = True):
    """``(params, batch, rng) -> (loss, metrics)`` under the logical-axis ``rules``, as
    ``rmjax.train.step`` expects. ``rng`` keys the fusion dropout of a ``train`` loss with
    ``MonitorConfig.fusion_dropout`` > 0 and is unused otherwise (the monitor is then deterministic)."""
    rules = sharding.rules_from_config(rules)
    drops = train and model.config.use_branch and model.config.fusion_dropout > 0

    def loss_fn(params, batch, rng):
        with nn.logical_axis_rules(rules):
            return monitor_loss(params, batch, model, weights, dropout_rng=rng if drops else None)

    return loss_fn


def probabilities(outputs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Logits of ``MonitorModel.heads`` -> ``phase_probs [..., K]`` (softmax over ``schema.PHASES``),
    ``p_fail`` and ``p_comp [...]`` (sigmoid), float32."""
    return {
        "phase_probs": jax.nn.softmax(outputs["phase_logits"].astype(jnp.float32), axis=-1),
        "p_fail": jax.nn.sigmoid(outputs["fail_logits"].astype(jnp.float32)),
        "p_comp": jax.nn.sigmoid(outputs["comp_logits"].astype(jnp.float32)),
    }


def predict(params, batch, model: MonitorModel) -> dict[str, jax.Array]:
    """Probabilities at every readout: ``phase_probs [B, H, K]``, ``p_fail [B, H]``, ``p_comp [B, H]``.

    Deployment uses the final readout (index H-1) of the window ending at the current step.
    """
    return probabilities(model.apply({"params": params}, *model_inputs(batch)))


def make_predict_fn(model: MonitorModel, encoder, rules=None):
    """``predict(params, host_batch) -> dict of NumPy arrays`` for the evaluator.

    ``host_batch`` is a ``rmjax.data.pipeline`` batch (with ``instruction`` bytes); it is
    encoded on the host by ``encoder`` (``PromptEncoder``) and run through one jitted
    forward (compiled once per batch shape), whose towers encode each distinct frame of the
    batch once when it is an ordered pass's (``rmjax.data.distinct``).
    """
    rules = sharding.rules_from_config(rules)

    @jax.jit
    def forward(params, inputs):
        with nn.logical_axis_rules(rules):
            return predict(params, inputs, model)

    def predict_fn(params, host_batch):
        device = encoder.device_batch(host_batch)
        inputs = {key: device[key] for key in MODEL_INPUT_KEYS}
        distinct = distinct_inputs(inputs["frames"], model.config.context_delta, model.config.use_branch,
                                   ordered=True)
        outputs = forward(params, {**inputs, **distinct})
        return jax.tree.map(np.asarray, outputs)

    return predict_fn


# --------------------------------------------------------------------------------------------
# Building from a configs/monitor.py config (a trained run: rmjax.runs.load_monitor)
# --------------------------------------------------------------------------------------------

# Stage-1 objectives named by a method's ablation suffix (rmjax.models.pretrain.OBJECTIVES).
_ABLATION_SUFFIX = {"future": "_nofuture", "inv": "_noinv", "mask": "_nomask"}


def method_name(config, stage1_document: Mapping[str, Any] | None = None) -> str:
    """The study method a stage-2 config trains, from what it starts from and its loss:

      ``robomonitor``            ``init.pretrained_branch`` (stage-1 tower + frozen branch + fusion)
      ``robomonitor_noinv`` ...  the same from a stage-1 export without that objective
      ``robomonitor_nofusion``   ``init.vision_tower`` from a predictive stage-1 export (no branch)
      ``qwen_temporal``          the VLM from a Qwen3-VL checkpoint (``init.hf_dir`` /
                                 ``orbax_path``) or ``init.vision_tower`` from the generic
                                 pre-training (stage-1 ``objectives=("mask",)``: its stand-in)
      ``random_temporal``        nothing loaded (random init)

    and a ``_pointwise`` suffix (``qwen_pointwise`` ...) with ``loss.pointwise``.
    ``stage1_document``: the config.json of the export of ``init.pretrained_branch`` /
    ``init.vision_tower`` (the run keeps a copy), required when one is set.
    """
    sft = "pointwise" if config.loss.pointwise else "temporal"
    export = config.init.get("pretrained_branch") or config.init.get("vision_tower")
    if not export:
        pretrained = config.init.get("hf_dir") or config.init.get("orbax_path")
        return f"{'qwen' if pretrained else 'random'}_{sft}"
    if stage1_document is None:
        raise ValueError(f"method_name: the run starts from the stage-1 export {export}; pass its config.json "
                         "document (the run's copy) as stage1_document")
    objectives = tuple(stage1_document["pretrain"].get("objectives", OBJECTIVES))
    if objectives == (MASKED,):
        if config.init.get("pretrained_branch"):
            raise ValueError(f"init.pretrained_branch={export} is a generic pre-training export (no C_phi); "
                             "use init.vision_tower")
        return f"qwen_{sft}"
    name = "robomonitor" + "".join(_ABLATION_SUFFIX[o] for o in OBJECTIVES if o not in objectives)
    if not config.init.get("pretrained_branch"):
        name += "_nofusion"
    return name + ("_pointwise" if config.loss.pointwise else "")


def tokenizer_source(config) -> tuple[str, str | None]:
    """``(kind, directory)`` of the tokenizer a ``configs/monitor.py`` config names.

    ``config.prompt.tokenizer`` says the kind: ``"byte"`` (the tiny/small random configs; no
    files) or ``"hf"`` (a real Qwen3-VL), whose files come from, in order,
    ``init.tokenizer_dir``, ``init.hf_dir``, or ``init.orbax_path`` when it holds them
    (``launch.convert_hf`` copies them beside its orbax output). An ``"hf"`` config with none of
    them is a ValueError naming the flags to set. A config saved before the field existed
    keeps the tokenizer it was trained with (HF when ``tokenizer_dir`` / ``hf_dir`` was set).
    """
    init = config.init
    kind = config.prompt.get("tokenizer")
    if kind is None:  # a run written before config.prompt.tokenizer: the rule it was trained with
        legacy = init.get("tokenizer_dir") or init.get("hf_dir")
        return ("hf", legacy) if legacy else ("byte", None)
    if kind == "byte":
        if init.get("tokenizer_dir"):
            raise ValueError(f"config.init.tokenizer_dir={init.tokenizer_dir!r} is set but config.prompt.tokenizer is "
                             "'byte' (the byte-level tokenizer reads no files): set --config.prompt.tokenizer=hf "
                             "to use it, or clear tokenizer_dir")
        return kind, None
    if kind != "hf":
        raise ValueError(f"config.prompt.tokenizer={kind!r}: expected 'byte' or 'hf'")
    for field in ("tokenizer_dir", "hf_dir"):
        if init.get(field):
            return kind, str(init[field])
    orbax = init.get("orbax_path")
    if orbax and tokenizer_files(orbax):
        return kind, str(orbax)
    where = (f" config.init.orbax_path={orbax!r} holds no tokenizer files ({', '.join(TOKENIZER_FILES)}): it "
             "was not written by launch.convert_hf, or they were not copied." if orbax else "")
    raise ValueError(f"config.prompt.tokenizer='hf' (a real Qwen3-VL) needs its Hugging Face tokenizer and none is "
                     f"configured.{where} Set --config.init.tokenizer_dir=DIR (the tokenizer files) or "
                     "--config.init.hf_dir=DIR (the Hugging Face checkpoint, weights and tokenizer)")


def monitor_from_config(config, branch_document: Mapping[str, Any] | None = None):
    """``(MonitorModel, PromptEncoder)`` of a ``configs/monitor.py`` config.

    ``branch_document``: the stage-1 export's ``config.json`` (``rmjax.models.pretrain``
    ``export_pretrained_branch``) for RoboMonitor, or None for the Qwen3-VL baselines.
    """
    qwen_config = qwen_config_from(config)
    tokenizer = make_tokenizer(qwen_config, *tokenizer_source(config))
    cameras = list(config.data.cameras)
    layout = layout_for(qwen_config, tokenizer, num_steps=int(config.data.window), num_cameras=len(cameras),
                        image_size=image_hw(config.data.image_size),
                        max_instruction_tokens=int(config.prompt.max_instruction_tokens))
    # config.model holds MonitorConfig's own fields; its sizes follow the data, use_branch the init.
    monitor_config = MonitorConfig.from_dict({
        **config.model.to_dict(), "num_cameras": len(cameras), "window": int(config.data.window),
        "context_delta": int(config.data.context_delta), "use_branch": branch_document is not None})
    branch_vision = branch_pretrain = None
    if branch_document is not None:
        branch_vision = Qwen3VLConfig.from_hf_dict(branch_document["qwen3_vl"]).vision
        branch_pretrain = PretrainConfig.from_dict(branch_document["pretrain"])
        if branch_vision != qwen_config.vision:
            raise ValueError("the stage-1 branch's vision tower differs from config.qwen.vision_config: "
                             f"{branch_vision} vs {qwen_config.vision}")
    model = MonitorModel(monitor_config, qwen_config, layout, branch_vision, branch_pretrain)
    return model, PromptEncoder(layout, tokenizer, qwen_config)


def example_batch(model: MonitorModel, frame_hw: tuple[int, int], batch_size: int = 1) -> dict[str, np.ndarray]:
    """Zero model inputs of the right shapes (for ``jax.eval_shape`` of the params)."""
    config, layout = model.config, model.layout
    return {
        "frames": np.zeros((batch_size, config.window + config.context_delta, config.num_cameras, *frame_hw, 3),
                           np.uint8),
        "input_ids": np.tile(layout.template_ids(), (batch_size, 1)),
        "attention_mask": np.ones((batch_size, layout.length), np.int32),
        "position_ids": np.zeros((batch_size, 3, layout.length), np.int32),
    }
