"""The one explicit table between Hugging Face Qwen3-VL keys and rmjax parameter paths.

Each row is ``(hf_regex, rmjax_path_template, layout)``. ``\\1`` in the template is the
first regex group (a block / layer / merger index). ``layout`` says how the HF tensor maps
onto the rmjax array:

  ``linear``  torch ``nn.Linear.weight`` ``[out, in]``  -> Flax kernel ``[in, out]`` (transpose)
  ``conv3d``  torch ``Conv3d.weight`` ``[out, C, T, P, P]`` -> kernel ``[C*T*P*P, out]``
              (flatten in HF's (C, T, ph, pw) patch layout, then transpose)
  ``copy``    same array (biases, norm scales, embeddings)

Rotary ``inv_freq`` buffers are not persistent in HF checkpoints and have no rmjax param.
``lm_head.weight`` exists only for untied configs (``tie_word_embeddings=False``).
"""

from __future__ import annotations

import re

import numpy as np

KEY_TABLE: tuple[tuple[str, str, str], ...] = (
    # --- vision tower -------------------------------------------------------------------
    (r"model\.visual\.patch_embed\.proj\.weight", "visual/patch_embed/kernel", "conv3d"),
    (r"model\.visual\.patch_embed\.proj\.bias", "visual/patch_embed/bias", "copy"),
    (r"model\.visual\.pos_embed\.weight", "visual/pos_embed/embedding", "copy"),
    (r"model\.visual\.blocks\.(\d+)\.norm1\.weight", r"visual/blocks_\1/norm1/scale", "copy"),
    (r"model\.visual\.blocks\.(\d+)\.norm1\.bias", r"visual/blocks_\1/norm1/bias", "copy"),
    (r"model\.visual\.blocks\.(\d+)\.norm2\.weight", r"visual/blocks_\1/norm2/scale", "copy"),
    (r"model\.visual\.blocks\.(\d+)\.norm2\.bias", r"visual/blocks_\1/norm2/bias", "copy"),
    (r"model\.visual\.blocks\.(\d+)\.attn\.qkv\.weight", r"visual/blocks_\1/attn/qkv/kernel", "linear"),
    (r"model\.visual\.blocks\.(\d+)\.attn\.qkv\.bias", r"visual/blocks_\1/attn/qkv/bias", "copy"),
    (r"model\.visual\.blocks\.(\d+)\.attn\.proj\.weight", r"visual/blocks_\1/attn/proj/kernel", "linear"),
    (r"model\.visual\.blocks\.(\d+)\.attn\.proj\.bias", r"visual/blocks_\1/attn/proj/bias", "copy"),
    (r"model\.visual\.blocks\.(\d+)\.mlp\.linear_fc1\.weight", r"visual/blocks_\1/mlp/linear_fc1/kernel", "linear"),
    (r"model\.visual\.blocks\.(\d+)\.mlp\.linear_fc1\.bias", r"visual/blocks_\1/mlp/linear_fc1/bias", "copy"),
    (r"model\.visual\.blocks\.(\d+)\.mlp\.linear_fc2\.weight", r"visual/blocks_\1/mlp/linear_fc2/kernel", "linear"),
    (r"model\.visual\.blocks\.(\d+)\.mlp\.linear_fc2\.bias", r"visual/blocks_\1/mlp/linear_fc2/bias", "copy"),
    (r"model\.visual\.merger\.norm\.weight", "visual/merger/norm/scale", "copy"),
    (r"model\.visual\.merger\.norm\.bias", "visual/merger/norm/bias", "copy"),
    (r"model\.visual\.merger\.linear_fc1\.weight", "visual/merger/linear_fc1/kernel", "linear"),
    (r"model\.visual\.merger\.linear_fc1\.bias", "visual/merger/linear_fc1/bias", "copy"),
    (r"model\.visual\.merger\.linear_fc2\.weight", "visual/merger/linear_fc2/kernel", "linear"),
    (r"model\.visual\.merger\.linear_fc2\.bias", "visual/merger/linear_fc2/bias", "copy"),
    (r"model\.visual\.deepstack_merger_list\.(\d+)\.norm\.weight", r"visual/deepstack_merger_\1/norm/scale", "copy"),
    (r"model\.visual\.deepstack_merger_list\.(\d+)\.norm\.bias", r"visual/deepstack_merger_\1/norm/bias", "copy"),
    (r"model\.visual\.deepstack_merger_list\.(\d+)\.linear_fc1\.weight", r"visual/deepstack_merger_\1/linear_fc1/kernel", "linear"),
    (r"model\.visual\.deepstack_merger_list\.(\d+)\.linear_fc1\.bias", r"visual/deepstack_merger_\1/linear_fc1/bias", "copy"),
    (r"model\.visual\.deepstack_merger_list\.(\d+)\.linear_fc2\.weight", r"visual/deepstack_merger_\1/linear_fc2/kernel", "linear"),
    (r"model\.visual\.deepstack_merger_list\.(\d+)\.linear_fc2\.bias", r"visual/deepstack_merger_\1/linear_fc2/bias", "copy"),
    # --- text decoder -------------------------------------------------------------------
    (r"model\.language_model\.embed_tokens\.weight", "language_model/embed_tokens/embedding", "copy"),
    (r"model\.language_model\.layers\.(\d+)\.input_layernorm\.weight", r"language_model/layers_\1/input_layernorm/scale", "copy"),
    (r"model\.language_model\.layers\.(\d+)\.post_attention_layernorm\.weight", r"language_model/layers_\1/post_attention_layernorm/scale", "copy"),
    (r"model\.language_model\.layers\.(\d+)\.self_attn\.q_proj\.weight", r"language_model/layers_\1/self_attn/q_proj/kernel", "linear"),
    (r"model\.language_model\.layers\.(\d+)\.self_attn\.k_proj\.weight", r"language_model/layers_\1/self_attn/k_proj/kernel", "linear"),
    (r"model\.language_model\.layers\.(\d+)\.self_attn\.v_proj\.weight", r"language_model/layers_\1/self_attn/v_proj/kernel", "linear"),
    (r"model\.language_model\.layers\.(\d+)\.self_attn\.o_proj\.weight", r"language_model/layers_\1/self_attn/o_proj/kernel", "linear"),
    (r"model\.language_model\.layers\.(\d+)\.self_attn\.q_norm\.weight", r"language_model/layers_\1/self_attn/q_norm/scale", "copy"),
    (r"model\.language_model\.layers\.(\d+)\.self_attn\.k_norm\.weight", r"language_model/layers_\1/self_attn/k_norm/scale", "copy"),
    (r"model\.language_model\.layers\.(\d+)\.mlp\.gate_proj\.weight", r"language_model/layers_\1/mlp/gate_proj/kernel", "linear"),
    (r"model\.language_model\.layers\.(\d+)\.mlp\.up_proj\.weight", r"language_model/layers_\1/mlp/up_proj/kernel", "linear"),
    (r"model\.language_model\.layers\.(\d+)\.mlp\.down_proj\.weight", r"language_model/layers_\1/mlp/down_proj/kernel", "linear"),
    (r"model\.language_model\.norm\.weight", "language_model/norm/scale", "copy"),
    (r"lm_head\.weight", "lm_head/kernel", "linear"),
)

_COMPILED = tuple((re.compile(hf), template, layout) for hf, template, layout in KEY_TABLE)


def hf_key_to_path(hf_key: str) -> tuple[str, str] | None:
    """``'model.visual.blocks.3.attn.qkv.weight'`` -> ``('visual/blocks_3/attn/qkv/kernel', 'linear')``.

    Returns None for keys the table does not know (the converter reports them as unexpected).
    """
    for pattern, template, layout in _COMPILED:
        match = pattern.fullmatch(hf_key)
        if match:
            return match.expand(template), layout
    return None


def path_to_hf_key(path: str) -> tuple[str, str] | None:
    """The inverse of :func:`hf_key_to_path` (``'a/b/c'`` rmjax path -> HF key, layout)."""
    for hf, template, layout in KEY_TABLE:
        # Turn the rmjax template into a regex and the HF regex into a template.
        path_regex = re.escape(template).replace(re.escape(r"\1"), r"(\d+)")
        match = re.fullmatch(path_regex, path)
        if match:
            hf_template = hf.replace(r"(\d+)", r"\1").replace("\\.", ".")
            return match.expand(hf_template), layout
    return None


def hf_to_rmjax_array(array: np.ndarray, layout: str) -> np.ndarray:
    """Applies a table layout to one HF tensor (any array type with ``.T``/``reshape``)."""
    if layout == "copy":
        return array
    if layout == "linear":
        return array.T
    if layout == "conv3d":
        return array.reshape(array.shape[0], -1).T
    raise ValueError(f"unknown layout {layout!r}")


def rmjax_to_hf_array(array: np.ndarray, layout: str, hf_shape: tuple[int, ...]) -> np.ndarray:
    """The inverse of :func:`hf_to_rmjax_array`; ``hf_shape`` restores the conv kernel shape."""
    if layout == "copy":
        return array
    if layout == "linear":
        return array.T
    if layout == "conv3d":
        return array.T.reshape(hf_shape)
    raise ValueError(f"unknown layout {layout!r}")
