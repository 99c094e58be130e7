"""The Hugging Face tokenizer saved beside a checkpoint: which files make it and how to load it.

Read from a local directory only (never the network, never remote code). ``rmjax.models.prompt``
wraps it as ``HFTokenizer``; ``rmjax.convert`` and the serving bundle copy its files.
"""

from __future__ import annotations

import pathlib

# Files of the tokenizer that travel with a checkpoint (the converter and the serving bundle copy them).
TOKENIZER_FILES = (
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "added_tokens.json",
    "vocab.json",
    "merges.txt",
    "tokenizer.model",
)


def tokenizer_files(directory) -> list[pathlib.Path]:
    """The tokenizer files present in ``directory`` (see ``TOKENIZER_FILES``)."""
    directory = pathlib.Path(directory)
    return [directory / n for n in TOKENIZER_FILES if (directory / n).is_file()]


def load_tokenizer(directory):
    """The tokenizer saved in a local directory, through ``transformers``.

    Raises ``FileNotFoundError`` naming the directory when it is absent or holds no tokenizer file.
    """
    # Lazy: transformers takes seconds to import and only a real (non byte-level) tokenizer needs it.
    from transformers import AutoTokenizer

    directory = pathlib.Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"tokenizer directory {directory} does not exist")
    if not tokenizer_files(directory):
        raise FileNotFoundError(
            f"{directory} has no tokenizer files (looked for {', '.join(TOKENIZER_FILES)}); copy the "
            "tokenizer of the original Hugging Face checkpoint into it"
        )
    return AutoTokenizer.from_pretrained(str(directory), local_files_only=True, trust_remote_code=False)
