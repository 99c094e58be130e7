"""Qwen3-VL configuration: frozen dataclasses built from (and written back to) HF config dicts.

``Qwen3VLConfig.from_hf_dict(d)`` reads a Hugging Face ``config.json`` dict (both the old
``rope_scaling`` + ``rope_theta`` form and the new ``rope_parameters`` form), rejects every
field it does not understand with a ``ValueError`` naming the fields, and ignores only the
HF bookkeeping keys listed in ``HF_BOOKKEEPING_KEYS``. ``to_hf_dict()`` writes a dict that
``transformers.Qwen3VLConfig(**d)`` turns into the same model.

Non-HF fields (``dtype`` = compute dtype, ``param_dtype``, ``remat``, ``lora``,
``attention_impl``) are rmjax run-time choices and never come from or go to ``config.json``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from rmjax.lora import LoRAConfig

# Keys HF writes that do not change the computation. Anything else unknown is an error.
HF_BOOKKEEPING_KEYS = frozenset({
    "transformers_version", "architectures", "dtype", "torch_dtype", "use_cache",
    "initializer_range", "model_type", "_name_or_path", "output_attentions",
    "output_hidden_states", "return_dict", "id2label", "label2id", "bos_token_id",
    "eos_token_id", "pad_token_id", "sep_token_id", "decoder_start_token_id",
    "tokenizer_class", "problem_type", "chunk_size_feed_forward", "is_encoder_decoder",
    "task_specific_params", "pruned_heads", "tf_legacy_loss", "use_bfloat16",
    "_attn_implementation_autoset", "attn_implementation", "base_config_key",
})

_SUPPORTED_ACTS = ("gelu_pytorch_tanh", "gelu", "silu")
ATTENTION_IMPLEMENTATIONS = ("xla", "cudnn")  # jax.nn.dot_product_attention(implementation=...)


def _check_fields(d: Mapping[str, Any], known: set[str], where: str) -> None:
    unknown = sorted(set(d) - known - HF_BOOKKEEPING_KEYS)
    if unknown:
        raise ValueError(f"unknown fields in {where}: {unknown} (known: {sorted(known)})")


def _rope_fields(d: Mapping[str, Any]) -> tuple[dict[str, Any], str | None]:
    """Merges the old (``rope_scaling`` + ``rope_theta``) and new (``rope_parameters``) forms."""
    rope = dict(d.get("rope_parameters") or {})
    rope.update(d.get("rope_scaling") or {})
    if "rope_theta" in d:
        rope.setdefault("rope_theta", d["rope_theta"])
    rope_type = rope.pop("rope_type", rope.pop("type", None))
    return rope, rope_type


@dataclasses.dataclass(frozen=True)
class Qwen3VLVisionConfig:
    """The vision tower (ViT with 2-D rotary, merger and deepstack mergers)."""

    depth: int = 24
    hidden_size: int = 1024
    intermediate_size: int = 4096
    num_heads: int = 16
    hidden_act: str = "gelu_pytorch_tanh"
    in_channels: int = 3
    patch_size: int = 16
    temporal_patch_size: int = 2
    spatial_merge_size: int = 2
    out_hidden_size: int = 2560
    num_position_embeddings: int = 2304
    deepstack_visual_indexes: tuple[int, ...] = (5, 11, 17)
    rope_theta: float = 10000.0
    layer_norm_eps: float = 1e-6

    def __post_init__(self):
        if self.hidden_size % self.num_heads:
            raise ValueError(f"vision hidden_size {self.hidden_size} not divisible by num_heads {self.num_heads}")
        if self.head_dim % 4:
            raise ValueError(f"vision head_dim {self.head_dim} must be a multiple of 4 (2-D rotary)")
        side = int(round(self.num_position_embeddings**0.5))
        if side * side != self.num_position_embeddings:
            raise ValueError(f"vision num_position_embeddings {self.num_position_embeddings} is not a square")
        bad = [i for i in self.deepstack_visual_indexes if not 0 <= i < self.depth]
        if bad:
            raise ValueError(f"deepstack_visual_indexes {bad} out of range for depth {self.depth}")
        if self.hidden_act not in _SUPPORTED_ACTS:
            raise ValueError(f"vision hidden_act {self.hidden_act!r} not supported ({_SUPPORTED_ACTS})")

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def patch_dim(self) -> int:
        """Length of one flattened pixel patch, C*T*P*P (1536 for the real model)."""
        return self.in_channels * self.temporal_patch_size * self.patch_size**2

    @property
    def num_grid_per_side(self) -> int:
        return int(round(self.num_position_embeddings**0.5))

    @classmethod
    def from_hf_dict(cls, d: Mapping[str, Any]) -> Qwen3VLVisionConfig:
        fields = {f.name for f in dataclasses.fields(cls)} - {"rope_theta", "layer_norm_eps"}
        _check_fields(d, fields | {"rope_parameters", "rope_scaling", "rope_theta", "out_hidden_size"},
                      "vision_config")
        rope, rope_type = _rope_fields(d)
        if rope_type not in (None, "axial", "default"):
            raise ValueError(f"vision_config rope_type {rope_type!r} not supported (only 'axial')")
        kwargs = {k: d[k] for k in fields if k in d}
        if "deepstack_visual_indexes" in kwargs:
            kwargs["deepstack_visual_indexes"] = tuple(int(i) for i in kwargs["deepstack_visual_indexes"])
        for name in ("patch_size", "temporal_patch_size"):
            if isinstance(kwargs.get(name), (list, tuple)):
                values = set(kwargs[name])
                if len(values) != 1:
                    raise ValueError(f"vision_config {name}={kwargs[name]} must be one size")
                kwargs[name] = values.pop()
        if "rope_theta" in rope:
            kwargs["rope_theta"] = float(rope["rope_theta"])
        return cls(**kwargs)

    def to_hf_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("layer_norm_eps")
        d["deepstack_visual_indexes"] = list(self.deepstack_visual_indexes)
        d["rope_parameters"] = {"rope_type": "axial", "rope_theta": d.pop("rope_theta")}
        d["model_type"] = "qwen3_vl_vision"
        return d


@dataclasses.dataclass(frozen=True)
class Qwen3VLTextConfig:
    """The text decoder (GQA, q/k RMSNorm, SwiGLU, interleaved MRoPE, deepstack injection)."""

    vocab_size: int = 151936
    hidden_size: int = 2560
    intermediate_size: int = 9728
    num_hidden_layers: int = 36
    num_attention_heads: int = 32
    num_key_value_heads: int = 8
    head_dim: int = 128
    hidden_act: str = "silu"
    rms_norm_eps: float = 1e-6
    rope_theta: float = 5_000_000.0
    mrope_section: tuple[int, int, int] = (24, 20, 20)
    max_position_embeddings: int = 262144

    def __post_init__(self):
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(f"num_attention_heads {self.num_attention_heads} not a multiple of "
                             f"num_key_value_heads {self.num_key_value_heads}")
        if len(self.mrope_section) != 3 or 2 * sum(self.mrope_section) != self.head_dim:
            raise ValueError(f"mrope_section {self.mrope_section} must be 3 ints summing to head_dim/2 "
                             f"= {self.head_dim // 2}")
        if self.hidden_act != "silu":
            raise ValueError(f"text hidden_act {self.hidden_act!r} not supported (only 'silu')")

    @classmethod
    def from_hf_dict(cls, d: Mapping[str, Any]) -> Qwen3VLTextConfig:
        fields = {f.name for f in dataclasses.fields(cls)} - {"rope_theta", "mrope_section"}
        extra = {"rope_parameters", "rope_scaling", "rope_theta", "attention_bias", "attention_dropout",
                 "tie_word_embeddings"}
        _check_fields(d, fields | extra, "text_config")
        if d.get("attention_bias", False):
            raise ValueError("text_config attention_bias=True is not supported (Qwen3-VL has no qkv bias)")
        if d.get("attention_dropout", 0.0):
            raise ValueError(f"text_config attention_dropout={d['attention_dropout']} is not supported")
        rope, rope_type = _rope_fields(d)
        if rope_type not in (None, "default"):
            raise ValueError(f"text_config rope_type {rope_type!r} not supported (only 'default')")
        unknown_rope = sorted(set(rope) - {"rope_theta", "mrope_section", "mrope_interleaved"})
        if unknown_rope:
            raise ValueError(f"unknown fields in text_config rope parameters: {unknown_rope}")
        if not rope.get("mrope_interleaved", True):
            raise ValueError("text_config mrope_interleaved=False is not supported (Qwen3-VL interleaves)")
        kwargs = {k: d[k] for k in fields if k in d}
        if kwargs.get("num_key_value_heads") is None:
            kwargs["num_key_value_heads"] = kwargs.get("num_attention_heads", cls.num_attention_heads)
        if "rope_theta" in rope:
            kwargs["rope_theta"] = float(rope["rope_theta"])
        if "mrope_section" in rope:
            kwargs["mrope_section"] = tuple(int(s) for s in rope["mrope_section"])
        return cls(**kwargs)

    def to_hf_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["rope_parameters"] = {
            "rope_type": "default",
            "rope_theta": d.pop("rope_theta"),
            "mrope_section": list(d.pop("mrope_section")),
            "mrope_interleaved": True,
        }
        d.update(model_type="qwen3_vl_text", attention_bias=False, attention_dropout=0.0)
        return d


@dataclasses.dataclass(frozen=True)
class Qwen3VLConfig:
    """The whole model plus rmjax run-time choices.

    Attributes:
      vision, text: the two towers.
      image_token_id, video_token_id, vision_start_token_id, vision_end_token_id: special ids.
      tie_word_embeddings: LM head shares ``embed_tokens`` (no ``lm_head`` param).
      dtype: compute dtype name (``'float32'`` / ``'bfloat16'``); norms and softmax stay fp32.
      param_dtype: dtype of freshly initialised params.
      remat: rematerialise each vision block and decoder layer in the backward pass.
      lora: LoRA rank/alpha/targets, or None.
      attention_impl: ``jax.nn.dot_product_attention`` implementation of both towers: ``"xla"``
        (any device) or ``"cudnn"`` (NVIDIA GPUs: cuDNN's fused flash attention, bfloat16/float16
        compute dtype; see ``text.attention_arguments``).
    """

    vision: Qwen3VLVisionConfig = dataclasses.field(default_factory=Qwen3VLVisionConfig)
    text: Qwen3VLTextConfig = dataclasses.field(default_factory=Qwen3VLTextConfig)
    image_token_id: int = 151655
    video_token_id: int = 151656
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653
    tie_word_embeddings: bool = True
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: bool = False
    lora: LoRAConfig | None = None
    attention_impl: str = "xla"

    def __post_init__(self):
        if self.attention_impl not in ATTENTION_IMPLEMENTATIONS:
            raise ValueError(f"attention_impl {self.attention_impl!r} is not one of {ATTENTION_IMPLEMENTATIONS}")
        if self.vision.out_hidden_size != self.text.hidden_size:
            raise ValueError(f"vision out_hidden_size {self.vision.out_hidden_size} != text hidden_size "
                             f"{self.text.hidden_size}")
        if len(self.vision.deepstack_visual_indexes) > self.text.num_hidden_layers:
            raise ValueError("more deepstack features than decoder layers")

    @classmethod
    def from_hf_dict(cls, d: Mapping[str, Any], **runtime) -> Qwen3VLConfig:
        """Builds the config from a HF ``config.json`` dict.

        Args:
          d: the dict (top level with ``vision_config`` and ``text_config``).
          **runtime: non-HF fields (``dtype``, ``param_dtype``, ``remat``, ``lora``, ``attention_impl``).
        """
        top = {"vision_config", "text_config", "image_token_id", "video_token_id",
               "vision_start_token_id", "vision_end_token_id", "tie_word_embeddings"}
        _check_fields(d, top, "config")
        for key in ("vision_config", "text_config"):
            if not isinstance(d.get(key), Mapping):
                raise ValueError(f"config field {key!r} must be a dict, got {type(d.get(key)).__name__}")
        bad_runtime = sorted(set(runtime) - {"dtype", "param_dtype", "remat", "lora", "attention_impl"})
        if bad_runtime:
            raise ValueError(f"unknown run-time config fields {bad_runtime}")
        ids = {k: int(d[k]) for k in top - {"vision_config", "text_config", "tie_word_embeddings"} if k in d}
        tie = d.get("tie_word_embeddings", d["text_config"].get("tie_word_embeddings", False))
        return cls(
            vision=Qwen3VLVisionConfig.from_hf_dict(d["vision_config"]),
            text=Qwen3VLTextConfig.from_hf_dict(d["text_config"]),
            tie_word_embeddings=bool(tie),
            **ids,
            **runtime,
        )

    def to_hf_dict(self) -> dict[str, Any]:
        """A ``config.json`` dict for ``transformers.Qwen3VLForConditionalGeneration``."""
        text = self.text.to_hf_dict()
        text["tie_word_embeddings"] = self.tie_word_embeddings
        return {
            "model_type": "qwen3_vl",
            "architectures": ["Qwen3VLForConditionalGeneration"],
            "vision_config": self.vision.to_hf_dict(),
            "text_config": text,
            "image_token_id": self.image_token_id,
            "video_token_id": self.video_token_id,
            "vision_start_token_id": self.vision_start_token_id,
            "vision_end_token_id": self.vision_end_token_id,
            "tie_word_embeddings": self.tie_word_embeddings,
        }

    def replace(self, **changes) -> Qwen3VLConfig:
        return dataclasses.replace(self, **changes)
