"""Stage-1 predictive robot pre-training: E_theta, C_phi, P_psi, I_omega and the masked decoder.

Paper section "Predictive Robot Pre-training" (equations 2-6). One training example holds the
frames of every camera at (t - delta, t) and (t + tau - delta, t + tau), the state s_t, the
commands a_{t:t+tau} padded to ``tau_max`` and tau itself (``rmjax.data`` batch layout)::

  context_images  uint8 [B, 2, C, H, W, 3]   frames t - delta, t
  future_images   uint8 [B, 2, C, H, W, 3]   frames t + tau - delta, t + tau
  state           f32   [B, S]
  actions         f32   [B, tau_max, A]
  action_mask     bool  [B, tau_max]         True for the tau valid commands
  tau             int32 [B]

Modules (all Flax linen, logical axis names on every parameter and activation):

  E_theta   the Qwen3-VL vision tower (with LoRA), child ``visual`` of ``PretrainModel``;
            visual tokens are its merged tokens ``[frames, N, Do]``, N = (h/2)(w/2).
  E_0       the same ``visual`` params with LoRA stripped (``rmjax.lora.strip_lora``, no copy
            of the weights) under ``stop_gradient``: ``target_features``.
  C_phi     ``ContextEncoder``: transformer over the E_theta tokens of both context frames of
            every camera + camera / spatial / relative-time embeddings and one learned summary
            token -> tokens H_t ``[B, 2*C*N, d]`` and summary z_t ``[B, d]``.
  P_psi     ``FuturePredictor``: H_t + W z_t, z_t, s_t, action tokens (masked past tau) and
            tau, read out by one query per (target camera, spatial position) -> predicted E_0
            tokens of o_{t+tau} ``[B, C, N, Do]``. State and actions enter only here.
  I_omega   ``InverseDynamics``: MLP(z_{t+tau} - z_t, tau) -> a_{t:t+tau} ``[B, tau_max, A]``.
  masked    ``MaskedPresentDecoder``: in a separate E_theta pass, contiguous blocks of frame
            t's patch embeddings (aligned to 2x2 merge units) are replaced by a learned mask
            embedding before the tower's attention; the decoder predicts E_0(o_t) there.

``pretrain_loss(params, batch, rng, model)`` is the pure stage-1 objective
L_pre = L_future + lambda_inv L_inv + lambda_mask L_mask (losses from ``rmjax.losses``).
``export_pretrained_branch`` / ``load_pretrained_branch`` write and read the stage-2 artefact
(E_theta with LoRA + C_phi + their config as JSON).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from rmjax import paths, sharding
from rmjax.config_dataclass import DictConfig
from rmjax.lora import LoRAConfig, init_lora, merge_lora, strip_lora
from rmjax.losses import pretrain as pretrain_losses
from rmjax.models.blocks import Transformer, dense, tokens_constraint
from rmjax.models.qwen3_vl.config import Qwen3VLConfig
from rmjax.models.qwen3_vl.preprocess import images_to_patches
from rmjax.models.qwen3_vl.vision import Qwen3VisionModel

# Batch keys of one pre-training example (see the module docstring).
BATCH_KEYS = ("context_images", "future_images", "state", "actions", "action_mask", "tau")
# The terms of L_pre (``PretrainConfig.objectives``), as ``rmjax.losses.pretrain`` names them.
FUTURE, INVERSE, MASKED = pretrain_losses.FUTURE, pretrain_losses.INVERSE, pretrain_losses.MASKED
OBJECTIVES = (FUTURE, INVERSE, MASKED)

_embed_init = nn.initializers.normal(stddev=0.02)


@dataclasses.dataclass(frozen=True)
class PretrainConfig(DictConfig):
    """Sizes and weights of the stage-1 heads (E_theta's sizes live in the vision config).

    Attributes:
      num_cameras: C, cameras per observation (fixed order of ``rmjax.data``).
      state_dim / action_dim: S and A.
      tau_max: longest prediction horizon; actions are padded to it.
      width / num_heads / mlp_dim: C_phi transformer sizes (d = width).
      context_layers: depth of C_phi.
      predictor_width / predictor_layers / predictor_heads: P_psi sizes.
      decoder_layers: depth of the masked-present decoder (width = predictor_width).
      inverse_hidden: hidden width of I_omega's MLP.
      mask_num_blocks: rectangles per masked frame (their union is masked).
      mask_max_block: largest rectangle side, in merged tokens (<= half the merged grid).
      lambda_inv / lambda_mask: weights of L_inv and L_mask in L_pre.
      huber_delta: Huber threshold of L_inv.
      dtype: compute dtype of the heads ("float32" / "bfloat16"); params stay float32.
      objectives: the terms of L_pre, a non-empty subset of ``OBJECTIVES`` ("future", "inv",
        "mask"). Only their modules exist: ``("mask",)`` is the generic visual pre-training
        (E_theta + masked decoder; it never reads state, commands or future frames and has no
        C_phi, so its export initialises a vision tower but is no stage-2 branch);
        ``("future", "mask")`` / ``("future", "inv")`` are the no-inverse-dynamics /
        no-masked-present ablations.
    """

    num_cameras: int
    state_dim: int
    action_dim: int
    tau_max: int
    width: int = 256
    num_heads: int = 4
    mlp_dim: int = 1024
    context_layers: int = 2
    predictor_width: int = 256
    predictor_heads: int = 4
    predictor_layers: int = 2
    decoder_layers: int = 1
    inverse_hidden: int = 512
    mask_num_blocks: int = 2
    mask_max_block: int = 2
    lambda_inv: float = 1.0
    lambda_mask: float = 1.0
    huber_delta: float = 1.0
    dtype: str = "float32"
    objectives: tuple[str, ...] = OBJECTIVES

    def __post_init__(self):
        objectives = tuple(self.objectives)
        object.__setattr__(self, "objectives", objectives)  # lists (JSON, ConfigDict) -> tuple
        unknown = [name for name in objectives if name not in OBJECTIVES]
        if not objectives or unknown or len(set(objectives)) != len(objectives):
            raise ValueError(f"PretrainConfig.objectives must be distinct names among {OBJECTIVES}, "
                             f"got {objectives}")
        for name in ("num_cameras", "state_dim", "action_dim", "tau_max", "width", "num_heads",
                     "mlp_dim", "context_layers", "predictor_width", "predictor_heads",
                     "predictor_layers", "decoder_layers", "inverse_hidden", "mask_num_blocks",
                     "mask_max_block"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PretrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.num_heads or self.predictor_width % self.predictor_heads:
            raise ValueError(
                f"PretrainConfig: width {self.width} / predictor_width {self.predictor_width} "
                f"must be divisible by num_heads {self.num_heads} / predictor_heads "
                f"{self.predictor_heads}"
            )
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"PretrainConfig.dtype must be float32 or bfloat16, got {self.dtype!r}")

    @property
    def compute_dtype(self):
        return jnp.dtype(self.dtype)

    @property
    def uses_context(self) -> bool:
        """Whether C_phi exists (and the batch needs future frames, state and commands)."""
        return FUTURE in self.objectives or INVERSE in self.objectives



def _table(module: nn.Module, name: str, rows: int, width: int):
    """A learned ``[rows, width]`` embedding table (camera / position / time / step)."""
    return module.param(
        name, nn.with_logical_partitioning(_embed_init, ("pos", "embed")), (rows, width)
    )


def _grid_embeddings(module: nn.Module, prefix: str, num_cameras: int, num_tokens: int, width: int):
    """Camera + spatial embedding per (camera, position): ``[C, N, width]``."""
    camera = _table(module, f"{prefix}camera_embedding", num_cameras, width)
    spatial = _table(module, f"{prefix}spatial_embedding", num_tokens, width)
    return camera[:, None, :] + spatial[None, :, :]


# --------------------------------------------------------------------------------------------
# C_phi, P_psi, I_omega, masked-present decoder
# --------------------------------------------------------------------------------------------


class ContextEncoder(nn.Module):
    """C_phi: ``visual_tokens [B, 2, C, N, Do]`` (E_theta of t - delta, t) -> (H, z).

    Returns ``context_tokens [B, 2*C*N, d]`` (order: time, camera, position) and
    ``summary [B, d]`` (the output of a learned summary token that attends to all tokens).
    """

    config: PretrainConfig

    @nn.compact
    def __call__(self, visual_tokens):
        config = self.config
        batch, times, cameras, num_tokens, _ = visual_tokens.shape
        if times != 2 or cameras != config.num_cameras:
            raise ValueError(
                f"ContextEncoder: visual_tokens must be [B, 2, {config.num_cameras}, N, D], "
                f"got {visual_tokens.shape}"
            )
        width, dtype = config.width, config.compute_dtype
        tokens = dense(width, ("embed", None), "input_projection", dtype)(visual_tokens)
        time = _table(self, "time_embedding", times, width)
        tokens = tokens + _grid_embeddings(self, "", cameras, num_tokens, width)[None, None]
        tokens = tokens + time[None, :, None, None, :]
        tokens = tokens.reshape(batch, times * cameras * num_tokens, width)
        summary_token = self.param(
            "summary_token", nn.with_logical_partitioning(_embed_init, ("embed",)), (width,)
        )
        summary_token = jnp.broadcast_to(summary_token.astype(tokens.dtype), (batch, 1, width))
        tokens = tokens_constraint(jnp.concatenate([summary_token, tokens], axis=1))
        encoded = Transformer(
            config.context_layers, config.num_heads, config.mlp_dim, dtype, name="transformer"
        )(tokens)
        return encoded[:, 1:], encoded[:, 0]


class FuturePredictor(nn.Module):
    """P_psi(H_t, z_t, s_t, a_{t:t+tau}, tau) -> predicted E_0 tokens of o_{t+tau}.

    Args:
      context_tokens: [B, L, d] H_t.  summary: [B, d] z_t.  state: [B, S].
      actions: [B, tau_max, A]; entries past ``action_mask`` are zeroed and never attended.
      action_mask: [B, tau_max] bool.  tau: [B] int32 in [1, tau_max].
      num_tokens: N merged tokens per target frame; out_dim: Do (E_0's token width).
    Returns:
      ``[B, C, N, Do]`` predictions, one query per (target camera, spatial position).
    """

    config: PretrainConfig

    @nn.compact
    def __call__(self, context_tokens, summary, state, actions, action_mask, tau, *,
                 num_tokens: int, out_dim: int):
        config = self.config
        width, dtype = config.predictor_width, config.compute_dtype
        batch = context_tokens.shape[0]
        # "a learned projection of z_t is added to H_t before prediction"
        context = context_tokens + dense(
            context_tokens.shape[-1], ("embed", None), "summary_to_tokens", dtype
        )(summary)[:, None, :]
        context = dense(width, ("embed", None), "context_projection", dtype)(context)
        summary_token = dense(width, ("embed", None), "summary_projection", dtype)(summary)[:, None]
        state_token = dense(width, (None, "embed"), "state_projection", dtype)(state)[:, None]
        tau_token = _table(self, "tau_embedding", config.tau_max + 1, width)[tau][:, None]
        actions = jnp.where(action_mask[..., None], actions, 0.0)
        action_tokens = dense(width, (None, "embed"), "action_projection", dtype)(actions)
        action_tokens = action_tokens + _table(self, "action_step_embedding", config.tau_max, width)
        queries = _table(self, "query_token", 1, width) + _grid_embeddings(
            self, "query_", config.num_cameras, num_tokens, width
        ).reshape(1, config.num_cameras * num_tokens, width)
        queries = jnp.broadcast_to(queries, (batch,) + queries.shape[1:])
        tokens = jnp.concatenate(
            [queries.astype(context.dtype), context, summary_token, state_token,
             tau_token.astype(context.dtype), action_tokens], axis=1
        )
        tokens = tokens_constraint(tokens)
        num_queries = queries.shape[1]
        key_valid = jnp.concatenate(
            [jnp.ones((batch, tokens.shape[1] - config.tau_max), bool), action_mask], axis=1
        )
        mask = jnp.broadcast_to(key_valid[:, None, None, :], (batch, 1) + (tokens.shape[1],) * 2)
        encoded = Transformer(
            config.predictor_layers, config.predictor_heads, 4 * width, dtype, name="transformer"
        )(tokens, mask)
        predicted = dense(out_dim, (None, "embed"), "output_projection", jnp.float32)(
            encoded[:, :num_queries]
        )
        return predicted.reshape(batch, config.num_cameras, num_tokens, out_dim)


class InverseDynamics(nn.Module):
    """I_omega(z_{t+tau} - z_t, tau): ``summary_delta [B, d]``, ``tau [B]`` -> ``[B, tau_max, A]``."""

    config: PretrainConfig

    @nn.compact
    def __call__(self, summary_delta, tau):
        config = self.config
        dtype = config.compute_dtype
        tau_features = _table(self, "tau_embedding", config.tau_max + 1, summary_delta.shape[-1])[tau]
        hidden = dense(config.inverse_hidden, ("embed", "mlp"), "hidden", dtype)(
            summary_delta + tau_features
        )
        hidden = dense(config.inverse_hidden, ("mlp", "embed"), "hidden_2", dtype)(nn.gelu(hidden))
        actions = dense(config.tau_max * config.action_dim, ("embed", None), "actions", jnp.float32)(
            nn.gelu(hidden)
        )
        return actions.reshape(-1, config.tau_max, config.action_dim)


class MaskedPresentDecoder(nn.Module):
    """Predicts E_0(o_t) from the masked E_theta pass: ``[B, C, N, Do]`` -> ``[B, C, N, Do]``.

    ``token_mask [B, C, N] bool`` (True = masked) adds a learned marker at masked positions.
    Gets no state or commands.
    """

    config: PretrainConfig

    @nn.compact
    def __call__(self, visual_tokens, token_mask):
        config = self.config
        width, dtype = config.predictor_width, config.compute_dtype
        batch, cameras, num_tokens, out_dim = visual_tokens.shape
        tokens = dense(width, ("embed", None), "input_projection", dtype)(visual_tokens)
        marker = self.param(
            "mask_marker", nn.with_logical_partitioning(_embed_init, ("embed",)), (width,)
        )
        tokens = jnp.where(token_mask[..., None], tokens + marker.astype(tokens.dtype), tokens)
        tokens = tokens + _grid_embeddings(self, "", cameras, num_tokens, width)[None]
        tokens = tokens_constraint(tokens.reshape(batch, cameras * num_tokens, width))
        encoded = Transformer(
            config.decoder_layers, config.predictor_heads, 4 * width, dtype, name="transformer"
        )(tokens)
        predicted = dense(out_dim, (None, "embed"), "output_projection", jnp.float32)(encoded)
        return predicted.reshape(batch, cameras, num_tokens, out_dim)


# --------------------------------------------------------------------------------------------
# The stage-1 model
# --------------------------------------------------------------------------------------------


def sample_block_masks(rng, batch_shape: tuple[int, ...], merged_hw: tuple[int, int], *,
                       num_blocks: int, max_block: int) -> jnp.ndarray:
    """Union of ``num_blocks`` random rectangles on the merged grid, per batch entry.

    Returns ``[*batch_shape, mh * mw] bool`` row-major over the merged grid (merged-token
    order). Each rectangle has sides in [1, max_block] merged tokens and lies inside the grid.
    """
    mh, mw = merged_hw
    if num_blocks * max_block**2 >= mh * mw:
        raise ValueError(
            f"{num_blocks} mask blocks of side <= {max_block} could mask the whole {mh}x{mw} "
            f"merged grid; need mask_num_blocks * mask_max_block**2 < {mh * mw}"
        )
    shape = tuple(batch_shape) + (num_blocks,)
    k_h, k_w, k_top, k_left = jax.random.split(rng, 4)
    heights = jax.random.randint(k_h, shape, 1, min(max_block, mh) + 1)
    widths = jax.random.randint(k_w, shape, 1, min(max_block, mw) + 1)
    tops = jnp.floor(jax.random.uniform(k_top, shape) * (mh - heights + 1)).astype(jnp.int32)
    lefts = jnp.floor(jax.random.uniform(k_left, shape) * (mw - widths + 1)).astype(jnp.int32)
    rows = jnp.arange(mh)[:, None]
    cols = jnp.arange(mw)[None, :]
    expand = lambda a: a[..., None, None]  # noqa: E731
    inside = (
        (rows >= expand(tops)) & (rows < expand(tops + heights))
        & (cols >= expand(lefts)) & (cols < expand(lefts + widths))
    )
    return jnp.any(inside, axis=-3).reshape(tuple(batch_shape) + (mh * mw,))


class PretrainModel(nn.Module):
    """E_theta (child ``visual``) + C_phi + P_psi + I_omega + masked decoder (one param tree).

    ``visual`` is the Qwen3-VL vision tower (``build_pretrain_model``; its ``lora`` gives
    E_theta's LoRA); its params live under ``params["visual"]`` in the Qwen3-VL layout, so
    converted checkpoints load and ``strip_lora`` gives E_0. The learned patch mask embedding
    ``[Dv]`` is ``params["patch_mask_embedding"]``.
    """

    config: PretrainConfig
    visual: Qwen3VisionModel

    @nn.compact
    def __call__(self, context_patches, future_patches, state, actions, action_mask, tau,
                 merged_mask, *, grid_hw: tuple[int, int]):
        """Runs the paths of ``config.objectives`` on one batch.

        Args:
          context_patches: [B, 2, C, S, P] patches (merge-block order) of t - delta, t.
          future_patches: [B, 2, C, S, P] of t + tau - delta, t + tau (None without C_phi).
          state [B, S_dim], actions [B, tau_max, A], action_mask [B, tau_max], tau [B]
            (None without C_phi; state is read by P_psi only).
          merged_mask: [B, C, N] bool, the masked-present blocks of frame t on the merged grid.
          grid_hw: (h, w) patches per frame.
        Returns:
          dict with, per objective, ``future [B, C, N, Do]`` (P_psi), ``actions
          [B, tau_max, A]`` (I_omega), ``masked_present [B, C, N, Do]`` (decoder), and
          ``summary [B, d]`` (z_t) whenever C_phi exists.
        """
        config = self.config
        batch, _, cameras, num_patches, patch_dim = context_patches.shape
        num_tokens = merged_mask.shape[-1]
        # One E_theta call over the 2 context and 2 future frames (C_phi's inputs) and the
        # masked copy of frame t (masked present), whichever the objectives need.
        groups = [context_patches, future_patches] if config.uses_context else []
        masked = MASKED in config.objectives
        if masked:
            groups.append(context_patches[:, 1:])
        frames = jnp.concatenate(groups, axis=1)  # [B, 5 | 4 | 1, C, S, P]
        vision_config = self.visual.config
        token_mask, mask_embedding = None, None
        if masked:
            patch_mask = jnp.repeat(merged_mask, vision_config.spatial_merge_size**2, axis=-1)  # [B, C, S]
            token_mask = jnp.zeros(frames.shape[:-1], bool).at[:, -1].set(patch_mask)
            token_mask = token_mask.reshape(-1, num_patches)
            mask_embedding = self.param(
                "patch_mask_embedding", nn.with_logical_partitioning(_embed_init, ("embed",)),
                (vision_config.hidden_size,),
            )
        tokens, _ = self.visual(
            frames.reshape(-1, num_patches, patch_dim), grid_hw=grid_hw,
            token_mask=token_mask, mask_embedding=mask_embedding,
        )
        tokens = tokens.reshape(batch, frames.shape[1], cameras, num_tokens, tokens.shape[-1])
        out_dim = tokens.shape[-1]
        outputs = {}
        if config.uses_context:
            # C_phi on (t - delta, t) and on (t + tau - delta, t + tau): the same encoders.
            pair_tokens = jnp.concatenate([tokens[:, 0:2], tokens[:, 2:4]], axis=0)
            context_tokens, summaries = ContextEncoder(config, name="context_encoder")(pair_tokens)
            context_tokens, summary = context_tokens[:batch], summaries[:batch]
            outputs["summary"] = summary
            if FUTURE in config.objectives:
                outputs["future"] = FuturePredictor(config, name="predictor")(
                    context_tokens, summary, state, actions, action_mask, tau,
                    num_tokens=num_tokens, out_dim=out_dim,
                )
            if INVERSE in config.objectives:
                outputs["actions"] = InverseDynamics(config, name="inverse_dynamics")(
                    summaries[batch:] - summary, tau)
        if masked:
            outputs["masked_present"] = MaskedPresentDecoder(config, name="masked_decoder")(
                tokens[:, -1], merged_mask
            )
        return outputs


def check_batch(batch: Mapping[str, Any], config: PretrainConfig) -> None:
    """Raises ValueError naming the key when a pre-training batch has the wrong layout.

    Without C_phi (``objectives=("mask",)``) only ``context_images`` is needed (and checked).
    """
    keys = BATCH_KEYS if config.uses_context else ("context_images",)
    missing = [key for key in keys if key not in batch]
    if missing:
        raise ValueError(f"pre-training batch is missing keys {missing}; has {sorted(batch)}")
    context = batch["context_images"]
    if context.ndim != 6 or context.shape[1] != 2 or context.shape[2] != config.num_cameras \
            or context.shape[-1] != 3:
        raise ValueError(
            f"batch['context_images'] must be [B, 2, {config.num_cameras}, H, W, 3], "
            f"got {context.shape}"
        )
    if not config.uses_context:
        return
    b = context.shape[0]
    expected = {
        "future_images": tuple(context.shape),
        "state": (b, config.state_dim),
        "actions": (b, config.tau_max, config.action_dim),
        "action_mask": (b, config.tau_max),
        "tau": (b,),
    }
    for key, shape in expected.items():
        if tuple(batch[key].shape) != shape:
            raise ValueError(f"batch[{key!r}] must have shape {shape}, got {tuple(batch[key].shape)}")
    if batch["action_mask"].dtype != jnp.bool_:
        raise ValueError(f"batch['action_mask'] must be bool, got {batch['action_mask'].dtype}")
    if not jnp.issubdtype(batch["tau"].dtype, jnp.integer):
        raise ValueError(f"batch['tau'] must be integer, got {batch['tau'].dtype}")


def build_pretrain_model(config: PretrainConfig, qwen_config: Qwen3VLConfig) -> PretrainModel:
    """The stage-1 model around the vision tower of ``qwen_config`` (its dtype, remat, LoRA)."""
    visual = Qwen3VisionModel(
        qwen_config.vision, dtype=qwen_config.dtype, param_dtype=qwen_config.param_dtype,
        remat=qwen_config.remat, lora=qwen_config.lora, attention_impl=qwen_config.attention_impl,
    )
    return PretrainModel(config, visual)


def qwen_config_from(config) -> Qwen3VLConfig:
    """The Qwen3-VL config of a ``configs/pretrain.py`` config (``qwen``, ``lora``, ``dtype``,
    ``remat``, ``attention_impl``); ``lora`` None or rank 0 disables LoRA."""
    lora = config.get("lora")
    lora_config = None
    if lora is not None and int(lora.get("rank", 0)) > 0:
        lora_config = LoRAConfig(int(lora.rank), float(lora.alpha), tuple(lora.targets))
    return Qwen3VLConfig.from_hf_dict(
        _plain(config.qwen), dtype=config.dtype, remat=bool(config.remat), lora=lora_config,
        attention_impl=config.get("attention_impl", "xla"),
    )


def model_from_config(config) -> tuple[PretrainModel, Qwen3VLConfig]:
    """``(PretrainModel, Qwen3VLConfig)`` of a ``configs/pretrain.py`` config."""
    qwen_config = qwen_config_from(config)
    return build_pretrain_model(PretrainConfig.from_dict(_plain(config.model)), qwen_config), qwen_config


def _plain(value):
    """ConfigDict / FrozenConfigDict -> plain dicts and lists (for dataclasses and JSON)."""
    if hasattr(value, "to_dict"):
        value = value.to_dict()
    if isinstance(value, Mapping):
        return {key: _plain(child) for key, child in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(child) for child in value]
    return value


def _patchify_batch(model: PretrainModel, batch):
    """Checks the batch; returns context / future patches ``[B, 2, C, S, P]`` (future: None
    without C_phi) and (h, w)."""
    check_batch(batch, model.config)
    context_patches, grid_hw = images_to_patches(batch["context_images"], model.visual.config)
    future_patches = None
    if model.config.uses_context:
        future_patches, _ = images_to_patches(batch["future_images"], model.visual.config)
    return context_patches, future_patches, tuple(int(n) for n in grid_hw)


def _merged_hw(model: PretrainModel, grid_hw) -> tuple[int, int]:
    merge = model.visual.config.spatial_merge_size
    return grid_hw[0] // merge, grid_hw[1] // merge


def target_features(model: PretrainModel, params, context_patches, future_patches, grid_hw):
    """E_0 targets: the LoRA-free tower on o_t and o_{t+tau}, ``[B, 2, C, N, Do]`` (``[B, 1,
    C, N, Do]``, o_t only, when ``future_patches`` is None), no gradient.

    E_0 applies the SAME base arrays as E_theta (``strip_lora`` drops the LoRA leaves, it does
    not copy); ``stop_gradient`` on params and outputs keeps the target path out of autodiff.
    """
    base = jax.lax.stop_gradient(strip_lora(params["visual"]))
    present = [context_patches[:, 1]]
    frames = jnp.stack(present if future_patches is None else present + [future_patches[:, 1]], axis=1)
    batch, times, cameras, num_patches, patch_dim = frames.shape
    merged, _ = model.visual.apply(
        {"params": base}, frames.reshape(-1, num_patches, patch_dim), grid_hw=grid_hw
    )
    return jax.lax.stop_gradient(merged.reshape(batch, times, cameras, -1, merged.shape[-1]))


def model_inputs(model: PretrainModel, batch, rng):
    """Positional inputs of ``PretrainModel.__call__`` (+ ``grid_hw``) for one batch."""
    context_patches, future_patches, grid_hw = _patchify_batch(model, batch)
    config = model.config
    merged_mask = sample_block_masks(
        rng, context_patches.shape[:1] + context_patches.shape[2:3], _merged_hw(model, grid_hw),
        num_blocks=config.mask_num_blocks, max_block=config.mask_max_block,
    )
    # Without C_phi the model never sees state, commands or tau (generic visual pre-training).
    dynamics = ((batch["state"], batch["actions"], batch["action_mask"], batch["tau"])
                if config.uses_context else (None,) * 4)
    args = (context_patches, future_patches, *dynamics, merged_mask)
    return args, grid_hw


def init_params(model: PretrainModel, rng, batch):
    """Random params for ``batch``'s shapes, boxed with logical axes (``nn.Partitioned``).

    E_theta's LoRA leaves (``model.visual.lora``; B = 0, so E_theta starts equal to E_0) are added to
    ``params["visual"]``. Works under ``jax.eval_shape`` (abstract batch) for sharding.
    """
    init_rng, lora_rng, mask_rng = jax.random.split(rng, 3)
    args, grid_hw = model_inputs(model, batch, mask_rng)
    params = model.init(init_rng, *args, grid_hw=grid_hw)["params"]
    if model.visual.lora is not None:
        params = init_lora(params, model.visual.lora, lora_rng)
    return params


def make_loss_fn(model: PretrainModel, rules=None):
    """``(params, batch, rng) -> (loss, metrics)`` tracing under the logical-axis ``rules``
    (default ``rmjax.sharding.DEFAULT_RULES``), as ``rmjax.train.step`` expects."""
    rules = sharding.rules_from_config(rules)

    def loss_fn(params, batch, rng):
        with nn.logical_axis_rules(rules):
            return pretrain_loss(params, batch, rng, model)

    return loss_fn


def pretrain_loss(params, batch, rng, model: PretrainModel):
    """L_pre = L_future + lambda_inv L_inv + lambda_mask L_mask for one batch (pure); only
    the terms of ``model.config.objectives``.

    Args:
      params: unboxed params of ``model`` (``visual``, ``context_encoder``, ``predictor``,
        ``inverse_dynamics``, ``masked_decoder``, ``patch_mask_embedding``).
      batch: the pre-training batch of the module docstring.
      rng: PRNG key for the masked-present blocks.
    Returns:
      (loss, metrics) with ``loss``, every term of the objectives (``loss_future``,
      ``loss_inv``, ``loss_mask``) and, with masking, ``masked_fraction`` (share of merged
      tokens masked).
    """
    args, grid_hw = model_inputs(model, batch, rng)
    context_patches, future_patches = args[0], args[1]
    merged_mask = args[-1]
    targets = target_features(model, params, context_patches, future_patches, grid_hw)
    outputs = model.apply({"params": params}, *args, grid_hw=grid_hw)
    objectives = model.config.objectives
    terms = {}
    if FUTURE in objectives:
        terms[FUTURE] = pretrain_losses.feature_prediction_loss(
            outputs["future"], targets[:, 1], jnp.ones(outputs["future"].shape[:-1], bool))
    if INVERSE in objectives:
        terms[INVERSE] = pretrain_losses.inverse_dynamics_loss(
            outputs["actions"], batch["actions"], batch["action_mask"], delta=model.config.huber_delta)
    if MASKED in objectives:
        terms[MASKED] = pretrain_losses.masked_prediction_loss(
            outputs["masked_present"], targets[:, 0], merged_mask)
    loss, metrics = pretrain_losses.pretrain_objective(
        terms, model.config.lambda_inv, model.config.lambda_mask
    )
    metrics = dict(metrics)
    if MASKED in objectives:
        metrics["masked_fraction"] = jnp.mean(merged_mask.astype(jnp.float32))
    return loss, metrics


# --------------------------------------------------------------------------------------------
# The stage-2 artefact: E_theta (base + LoRA) and C_phi
# --------------------------------------------------------------------------------------------

BRANCH_FORMAT = "rmjax.pretrained_branch.v1"
BRANCH_CONFIG_FILE = "config.json"
BRANCH_PARAMS_DIR = "params"


def encode_context(model: PretrainModel, params, images):
    """E_theta + C_phi on an observation pair: ``images [B, 2, C, H, W, 3]`` (t - delta, t)
    -> (``context_tokens [B, 2*C*N, d]``, ``summary [B, d]``).

    ``params`` needs only ``visual`` and ``context_encoder`` (the exported branch).
    """
    patches, grid_hw = images_to_patches(images, model.visual.config)
    batch, times, cameras, num_patches, patch_dim = patches.shape
    merged, _ = model.visual.apply(
        {"params": params["visual"]}, patches.reshape(-1, num_patches, patch_dim), grid_hw=grid_hw
    )
    tokens = merged.reshape(batch, times, cameras, -1, merged.shape[-1])
    return ContextEncoder(model.config).apply({"params": params["context_encoder"]}, tokens)


@dataclasses.dataclass(frozen=True)
class PretrainedBranch:
    """What stage 2 loads: the model definition, the branch params and run metadata.

    ``encode(images [B, 2, C, H, W, 3]) -> (H [B, 2CN, d], z [B, d])`` (jit it yourself;
    stage 2 keeps these params frozen). ``metadata`` holds e.g. cameras, image_size, delta.
    An export of the generic pre-training (``objectives=("mask",)``) has no C_phi:
    ``has_context`` is False and only ``vision_tower()`` applies.
    """

    model: PretrainModel
    qwen_config: Qwen3VLConfig
    params: Any
    metadata: dict

    @property
    def has_context(self) -> bool:
        return "context_encoder" in self.params

    def encode(self, images):
        return encode_context(self.model, self.params, images)

    def vision_tower(self):
        """E_theta with its LoRA merged into the base kernels: plain Qwen3-VL ``visual`` params."""
        lora = self.qwen_config.lora
        return merge_lora(self.params["visual"], lora) if lora is not None else self.params["visual"]


def export_pretrained_branch(directory: str, params, model: PretrainModel,
                             qwen_config: Qwen3VLConfig, metadata: Mapping[str, Any] | None = None
                             ) -> str:
    """Writes ``directory/{config.json, params/}``: E_theta (base + LoRA) and C_phi (absent
    when the objectives have none, i.e. the generic pre-training).

    ``config.json`` holds the Qwen3-VL config (HF layout), the LoRA config, the stage-1 head
    config and ``metadata`` (JSON-serialisable: cameras, image size, delta, step). Params go
    through orbax (no pickle). Call it on every process (the orbax save is collective for
    arrays sharded over hosts); process 0 writes the JSON. Returns the directory (absolute when
    local; a URI stays one: the files go through ``rmjax.paths``).
    """
    directory = paths.as_path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    lora = qwen_config.lora
    document = {
        "format": BRANCH_FORMAT,
        "qwen3_vl": qwen_config.to_hf_dict(),
        "dtype": qwen_config.dtype,
        "lora": None if lora is None else {"rank": lora.rank, "alpha": lora.alpha,
                                           "targets": list(lora.targets)},
        "pretrain": model.config.to_dict(),
        "metadata": dict(metadata or {}),
    }
    branch = {key: params[key] for key in ("visual", "context_encoder") if key in params}
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(directory / BRANCH_PARAMS_DIR, branch, force=True)
    checkpointer.wait_until_finished()
    if jax.process_index() == 0:
        (directory / BRANCH_CONFIG_FILE).write_text(json.dumps(document, indent=1))
    return str(directory)


def load_pretrained_branch(directory: str) -> PretrainedBranch:
    """Reads what ``export_pretrained_branch`` wrote (e.g. ``WORKDIR/export``)."""
    directory = paths.as_path(directory)
    config_path = directory / BRANCH_CONFIG_FILE
    if not config_path.exists():
        raise FileNotFoundError(f"{config_path} not found: not a pre-trained branch export")
    document = json.loads(config_path.read_text())
    if document.get("format") != BRANCH_FORMAT:
        raise ValueError(f"{config_path}: format {document.get('format')!r}, expected {BRANCH_FORMAT!r}")
    lora = document["lora"]
    qwen_config = Qwen3VLConfig.from_hf_dict(
        document["qwen3_vl"], dtype=document["dtype"],
        lora=None if lora is None else LoRAConfig(int(lora["rank"]), float(lora["alpha"]),
                                                  tuple(lora["targets"])),
    )
    model = build_pretrain_model(PretrainConfig.from_dict(document["pretrain"]), qwen_config)
    params = ocp.StandardCheckpointer().restore(directory / BRANCH_PARAMS_DIR)
    return PretrainedBranch(model, qwen_config, params, document["metadata"])


def load_vision_tower(directory: str, vision_config=None):
    """The E_theta of the export ``directory`` (LoRA merged): plain ``visual`` params.

    ``vision_config``: the tower it must fit (a ``Qwen3VLVisionConfig``); a different export is
    a ValueError naming both. Used to start a tower (stage 1 or the stage-2 VLM) from the
    generic visual pre-training, without C_phi or a frozen branch.
    """
    branch = load_pretrained_branch(directory)
    if vision_config is not None and branch.qwen_config.vision != vision_config:
        raise ValueError(f"vision tower export {directory}: its vision config {branch.qwen_config.vision} "
                         f"differs from the model's {vision_config}")
    return branch.vision_tower()
