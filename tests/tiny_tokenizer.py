"""A tiny Hugging Face tokenizer saved locally (no download): a WordLevel vocabulary with
Qwen's ``<|im_start|>`` as a special token, small enough for the tiny configs' 256-entry table."""

from __future__ import annotations

from tokenizers import Tokenizer, models, pre_tokenizers
from transformers import PreTrainedTokenizerFast

from rmjax.models.prompt import IM_START

WORDS = ("[PAD]", "[UNK]", "user", "pick", "up", "the", "red", "block")


def save_tiny_tokenizer(out_dir, words=WORDS) -> PreTrainedTokenizerFast:
    """Saves the tokenizer of ``words`` (ids in order; ``[PAD]`` and ``[UNK]`` among them) to
    ``out_dir`` and returns it; ``<|im_start|>`` gets the next id."""
    backend = Tokenizer(models.WordLevel({word: i for i, word in enumerate(words)}, unk_token="[UNK]"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, unk_token="[UNK]", pad_token="[PAD]")
    tokenizer.add_special_tokens({"additional_special_tokens": [IM_START]})
    tokenizer.save_pretrained(str(out_dir))
    return tokenizer
