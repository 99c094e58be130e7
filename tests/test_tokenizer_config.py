"""Which tokenizer a stage-2 config gets (``rmjax.models.monitor.tokenizer_source``): the kind is
a config field, a real VLM without tokenizer files is an error naming the flags, and the copy
``launch.convert_hf`` writes beside its orbax output is found from ``init.orbax_path`` alone."""

import ml_collections
import pytest

from configs import monitor as monitor_configs
from launch.convert_hf import copy_side_files
from rmjax.models import monitor
from rmjax.models.prompt import ByteTokenizer, HFTokenizer
from tiny_tokenizer import save_tiny_tokenizer


def test_tiny_and_small_choose_the_byte_tokenizer_explicitly():
    for variant in ("tiny", "small"):
        config = monitor_configs.get_config(variant)
        assert config.prompt.tokenizer == "byte"
        assert monitor.tokenizer_source(config) == ("byte", None)
    assert isinstance(monitor.monitor_from_config(monitor_configs.get_config("tiny"))[1].tokenizer, ByteTokenizer)


def test_a_real_vlm_without_a_tokenizer_names_the_flags(tmp_path):
    config = monitor_configs.get_config("qwen3vl_4b")
    assert config.prompt.tokenizer == "hf"
    with pytest.raises(ValueError, match=r"--config\.init\.tokenizer_dir=DIR .*--config\.init\.hf_dir=DIR"):
        monitor.monitor_from_config(config)
    config.init.orbax_path = str(tmp_path)  # an orbax directory without the tokenizer copy
    with pytest.raises(ValueError, match=rf"orbax_path='{tmp_path}' holds no tokenizer files.*--config.init.tokenizer_dir"):
        monitor.tokenizer_source(config)


def test_the_converters_tokenizer_copy_is_found_beside_the_orbax_checkpoint(tmp_path):
    hf_dir, orbax = tmp_path / "hf", tmp_path / "rmjax"
    save_tiny_tokenizer(hf_dir)
    assert "tokenizer.json" in copy_side_files(hf_dir, orbax)  # what launch.convert_hf's HF -> rmjax copies
    config = monitor_configs.get_config("tiny")
    config.prompt.tokenizer = "hf"
    config.init.orbax_path = str(orbax)
    assert monitor.tokenizer_source(config) == ("hf", str(orbax))
    tokenizer = monitor.monitor_from_config(config)[1].tokenizer
    assert isinstance(tokenizer, HFTokenizer) and tokenizer.encode("pick up") == [3, 4]
    config.init.tokenizer_dir = str(hf_dir)  # an explicit directory wins, then hf_dir
    assert monitor.tokenizer_source(config) == ("hf", str(hf_dir))
    config.prompt.tokenizer = "byte"  # a directory given to the byte-level tokenizer is refused
    with pytest.raises(ValueError, match="--config.prompt.tokenizer=hf"):
        monitor.tokenizer_source(config)
    config.prompt.tokenizer = "sentencepiece"
    with pytest.raises(ValueError, match="expected 'byte' or 'hf'"):
        monitor.tokenizer_source(config)


def test_a_run_saved_before_the_field_keeps_its_tokenizer():
    """A config.json written before ``prompt.tokenizer``: HF iff tokenizer_dir / hf_dir was set."""
    old = ml_collections.ConfigDict({"prompt": {"max_instruction_tokens": 48},
                                     "init": {"hf_dir": "", "orbax_path": "/ckpt", "tokenizer_dir": ""}})
    assert monitor.tokenizer_source(old) == ("byte", None)
    old.init.hf_dir = "/hf"
    assert monitor.tokenizer_source(old) == ("hf", "/hf")
