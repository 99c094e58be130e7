"""Tests of the HF <-> rmjax converter (``rmjax/convert.py``) and its CLI (``launch/convert_hf.py``).

Tiny random HF Qwen3-VL models come from ``data_pipelines/synthetic_hf.py`` (two variants: ``gqa_tied``
saved sharded, ``mha_untied`` saved in bf16). Round trips are checked bitwise against the
original safetensors; every error path checks that the message names every bad key.
The tokenizer tests use a small WordLevel tokenizer built locally with ``tokenizers``.
"""

from __future__ import annotations

import copy
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
import torch
from flax import traverse_util
from jax.sharding import NamedSharding
from safetensors.numpy import save_file as save_numpy_file
from safetensors.torch import load_file as load_torch_file

from data_pipelines.synthetic_hf import make_tiny_hf_model
from launch import convert_hf
from rmjax import convert, lora, sharding
from rmjax.models.tokenizer import load_tokenizer

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARD_SIZE = "40KB"  # several shards for the tiny gqa_tied model


def _save_tiny_tokenizer(out_dir) -> None:
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {w: i for i, w in enumerate(["[UNK]", "[PAD]", "pick", "up", "the", "red", "block"])}
    backend = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, unk_token="[UNK]", pad_token="[PAD]")
    tokenizer.save_pretrained(out_dir)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """``{name: (hf_dir, torch_model)}``: gqa_tied (fp32, sharded files + tokenizer),
    mha_untied (bf16 single file + tokenizer), and gqa_tied_single / mha_untied_fp32 (fp32
    single files as saved by synthetic_hf)."""
    root = tmp_path_factory.mktemp("tiny_hf")
    out = {}
    base_dir, tied_model = make_tiny_hf_model(root, "gqa_tied")
    sharded_dir = root / "gqa_tied_sharded"
    tied_model.save_pretrained(sharded_dir, max_shard_size=SHARD_SIZE)
    assert (sharded_dir / convert.INDEX_FILE).is_file()
    _save_tiny_tokenizer(sharded_dir)
    out["gqa_tied"] = (sharded_dir, tied_model)
    out["gqa_tied_single"] = (base_dir, tied_model)

    fp32_dir, untied_model = make_tiny_hf_model(root, "mha_untied")
    bf16_model = copy.deepcopy(untied_model).to(torch.bfloat16)
    bf16_dir = root / "mha_untied_bf16"
    bf16_model.save_pretrained(bf16_dir)
    _save_tiny_tokenizer(bf16_dir)
    out["mha_untied"] = (bf16_dir, bf16_model)
    out["mha_untied_fp32"] = (fp32_dir, untied_model)
    return out


def _safetensors_dir(hf_dir) -> dict[str, torch.Tensor]:
    tensors = {}
    for file in sorted(pathlib.Path(hf_dir).glob("*.safetensors")):
        tensors.update(load_torch_file(file))
    return tensors


def _assert_identical(expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> None:
    assert sorted(expected) == sorted(got)
    for key in expected:
        assert expected[key].dtype == got[key].dtype, key
        assert expected[key].shape == got[key].shape, key
        raw = lambda t: t.contiguous().flatten().view(torch.uint8)  # noqa: E731  bitwise, not ==
        assert torch.equal(raw(expected[key]), raw(got[key])), key


def _run_cli(*args) -> None:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    result = subprocess.run(
        [sys.executable, "-m", "launch.convert_hf", *args],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr[-4000:]


def _rewrite_checkpoint(src_dir, dst_dir, edit) -> pathlib.Path:
    """Copies ``src_dir`` to a single-file fp32 checkpoint after ``edit(dict of np arrays)``."""
    tensors = {k: v.float().numpy() for k, v in _safetensors_dir(src_dir).items()}
    edit(tensors)
    dst_dir = pathlib.Path(dst_dir)
    dst_dir.mkdir(parents=True)
    shutil.copyfile(pathlib.Path(src_dir) / "config.json", dst_dir / "config.json")
    save_numpy_file(tensors, dst_dir / convert.SINGLE_FILE, metadata={"format": "pt"})
    return dst_dir


@pytest.mark.parametrize("name, via_subprocess", [("gqa_tied", True), ("mha_untied", False)])
def test_cli_round_trip_is_bitwise_and_transformers_loads_it(tiny, tmp_path, name, via_subprocess):
    from transformers import Qwen3VLForConditionalGeneration

    src_dir, torch_model = tiny[name]
    rmjax_dir, back_dir = tmp_path / "rmjax", tmp_path / "hf_back"
    shard_bytes = 30_000  # forces several output files
    if via_subprocess:
        _run_cli("--hf_dir", str(src_dir), "--out", str(rmjax_dir))
        _run_cli("--to_hf", "--ckpt_dir", str(rmjax_dir), "--out", str(back_dir),
                 f"--max_shard_bytes={shard_bytes}")
    else:
        convert_hf.hf_to_rmjax(src_dir, rmjax_dir)
        convert_hf.rmjax_to_hf(rmjax_dir, back_dir, max_shard_bytes=shard_bytes)

    assert (rmjax_dir / convert.PARAMS_SUBDIR).is_dir()
    config, params = convert.load_params(rmjax_dir)
    assert config.tie_word_embeddings == (name == "gqa_tied")
    assert ("lm_head" in params) == (name != "gqa_tied")
    expected_dtype = jnp.float32 if name == "gqa_tied" else jnp.bfloat16
    assert {leaf.dtype for leaf in jax.tree.leaves(params)} == {jnp.dtype(expected_dtype)}

    original = _safetensors_dir(src_dir)
    assert len(list(back_dir.glob("model-*-of-*.safetensors"))) > 1
    assert (back_dir / convert.INDEX_FILE).is_file()
    _assert_identical(original, _safetensors_dir(back_dir))

    reloaded, info = Qwen3VLForConditionalGeneration.from_pretrained(back_dir, output_loading_info=True)
    assert not any(info.values()), info
    assert reloaded.dtype == torch_model.dtype
    reference = torch_model.state_dict()
    for key, value in reloaded.state_dict().items():
        assert torch.equal(value, reference[key]), key

    for out_dir in (rmjax_dir, back_dir):
        tokenizer = load_tokenizer(out_dir)
        assert tokenizer("pick up the blue block")["input_ids"] == [2, 3, 4, 0, 6]


def test_every_missing_unexpected_and_misshaped_key_is_named(tiny, tmp_path):
    src_dir, _ = tiny["mha_untied_fp32"]

    def break_it(tensors):
        del tensors["model.language_model.norm.weight"]
        tensors["model.visual.blocks.0.attn.extra.weight"] = np.zeros((2, 2), np.float32)
        tensors["model.visual.blocks.7.norm1.weight"] = np.zeros((64,), np.float32)
        tensors["model.language_model.layers.1.mlp.up_proj.weight"] = np.zeros((81, 64), np.float32)
        tensors["model.visual.patch_embed.proj.weight"] = np.zeros((64, 3, 1, 16, 16), np.float32)

    broken = _rewrite_checkpoint(src_dir, tmp_path / "broken", break_it)
    with pytest.raises(convert.CheckpointMismatchError) as error:
        convert.load_hf_qwen3_vl(broken)
    message = str(error.value)
    assert "1 missing, 2 unexpected, 2 mis-shaped" in message
    assert ("missing     model.language_model.norm.weight (rmjax language_model/norm/scale) "
            "expected shape (64,)") in message
    assert "unexpected  model.visual.blocks.0.attn.extra.weight" in message
    assert "unexpected  model.visual.blocks.7.norm1.weight (rmjax visual/blocks_7/norm1/scale)" in message
    assert ("mis-shaped  model.language_model.layers.1.mlp.up_proj.weight (rmjax "
            "language_model/layers_1/mlp/up_proj/kernel): expected (64, 80), got (64, 81)") in message
    assert ("mis-shaped  model.visual.patch_embed.proj.weight (rmjax visual/patch_embed/kernel): "
            "expected (1536, 64), got (768, 64)") in message


def test_config_json_that_does_not_match_the_checkpoint(tiny, tmp_path):
    src_dir, _ = tiny["gqa_tied_single"]
    edited = tmp_path / "edited"
    shutil.copytree(src_dir, edited)
    hf_config = json.loads((edited / "config.json").read_text())
    hf_config["text_config"]["num_hidden_layers"] = 4
    hf_config["text_config"]["intermediate_size"] = 100
    (edited / "config.json").write_text(json.dumps(hf_config))
    with pytest.raises(convert.CheckpointMismatchError) as error:
        convert.load_hf_qwen3_vl(edited)
    message = str(error.value)
    assert f"checkpoint {edited} does not match its config.json" in message
    assert "missing     model.language_model.layers.3.mlp.up_proj.weight" in message
    assert ("mis-shaped  model.language_model.layers.0.mlp.up_proj.weight (rmjax "
            "language_model/layers_0/mlp/up_proj/kernel): expected (48, 100), got (48, 96)") in message

    # The same mismatch between an orbax checkpoint and the config.json beside it.
    config, params = convert.load_hf_qwen3_vl(src_dir)
    convert.save_params(tmp_path / "ckpt", params, config)
    shutil.copyfile(edited / "config.json", tmp_path / "ckpt" / "config.json")
    with pytest.raises(convert.CheckpointMismatchError, match=r"(?s)orbax checkpoint .* does not match .*"
                       r"missing     model\.language_model\.layers\.3\.input_layernorm\.weight"):
        convert.load_params(tmp_path / "ckpt")

    hf_config["text_config"]["not_a_field"] = 1
    (edited / "config.json").write_text(json.dumps(hf_config))
    with pytest.raises(ValueError, match="not_a_field"):
        convert.load_hf_qwen3_vl(edited)


def test_tied_checkpoint_with_lm_head(tiny, tmp_path):
    src_dir, _ = tiny["gqa_tied_single"]
    embed = convert.EMBED_KEY
    equal = _rewrite_checkpoint(src_dir, tmp_path / "equal",
                                lambda t: t.__setitem__(convert.LM_HEAD_KEY, t[embed].copy()))
    config, params = convert.load_hf_qwen3_vl(equal)
    assert config.tie_word_embeddings and "lm_head" not in params

    def perturb(tensors):
        tensors[convert.LM_HEAD_KEY] = tensors[embed] + 1.0

    different = _rewrite_checkpoint(src_dir, tmp_path / "different", perturb)
    with pytest.raises(convert.CheckpointMismatchError, match="lm_head.weight .* differs from"):
        convert.load_hf_qwen3_vl(different)


def test_sharded_placement_on_a_mesh(tiny, tmp_path):
    src_dir, torch_model = tiny["gqa_tied"]
    mesh = convert_hf.parse_mesh("data=2,fsdp=-1,tensor=1")
    assert dict(mesh.shape) == {"data": 2, "fsdp": 4, "tensor": 1}
    config, single = convert.load_hf_qwen3_vl(src_dir)
    _, placed = convert.load_hf_qwen3_vl(src_dir, mesh=mesh, dtype="bfloat16")
    expected = traverse_util.flatten_dict(
        sharding.param_shardings(convert.abstract_params(config), mesh), sep="/")
    flat_single = traverse_util.flatten_dict(single, sep="/")
    flat_placed = traverse_util.flatten_dict(placed, sep="/")
    assert sorted(flat_placed) == sorted(expected)
    split = 0
    for path, array in flat_placed.items():
        assert isinstance(array.sharding, NamedSharding), path
        assert array.sharding.mesh == mesh and array.sharding.spec == expected[path].spec, path
        split += any(axis is not None for axis in array.sharding.spec)
        assert array.dtype == jnp.bfloat16, path
        np.testing.assert_array_equal(
            np.asarray(array), np.asarray(flat_single[path]).astype(jnp.bfloat16), err_msg=path)
    assert split >= len(flat_placed) // 2  # fsdp really splits the kernels, not replicates

    # A mesh that cannot split the params evenly is refused before any tensor is read.
    uneven = sharding.make_mesh({"fsdp": 3}, devices=jax.devices()[:3])  # vision width 32
    with pytest.raises(ValueError, match=r"(?s)fsdp': 3.*cannot split \d+ params evenly.*"
                                         r"visual/blocks_0/attn/qkv/kernel \(32, 96\)"):
        convert.load_hf_qwen3_vl(src_dir, mesh=uneven)

    # Mesh-sharded params through orbax, restored straight onto the mesh and onto one device.
    convert.save_params(tmp_path / "ckpt", placed, config)
    _, restored = convert.load_params(tmp_path / "ckpt", mesh=mesh)
    _, restored_single = convert.load_params(tmp_path / "ckpt")
    flat_restored_single = traverse_util.flatten_dict(restored_single, sep="/")
    for path, array in traverse_util.flatten_dict(restored, sep="/").items():
        assert array.sharding.spec == expected[path].spec, path
        assert flat_restored_single[path].sharding.device_set == {jax.devices()[0]}, path
        np.testing.assert_array_equal(np.asarray(array), np.asarray(flat_placed[path]), err_msg=path)
        np.testing.assert_array_equal(np.asarray(flat_restored_single[path]), np.asarray(array), err_msg=path)


def test_converted_params_smoke_forward_matches_torch(tiny):
    """Text-only logits of the converted untied model vs HF torch (fp32, max abs err 1e-4).
    Full parity (images, deepstack, padding) is tested in the model's own tests."""
    from rmjax.models.qwen3_vl import Qwen3VL

    src_dir, torch_model = tiny["mha_untied_fp32"]
    config, params = convert.load_hf_qwen3_vl(src_dir)
    input_ids = np.random.default_rng(0).integers(0, 250, size=(2, 7)).astype(np.int32)
    forward = jax.jit(lambda p, ids: Qwen3VL(config).apply({"params": p}, ids).logits)
    logits = forward(params, input_ids)
    with torch.no_grad():
        expected = torch_model(input_ids=torch.from_numpy(input_ids).long()).logits.numpy()
    np.testing.assert_allclose(np.asarray(logits), expected, atol=1e-4, rtol=0)


def test_export_rejects_unmerged_lora_and_accepts_merged(tiny, tmp_path):
    src_dir, _ = tiny["mha_untied_fp32"]
    config, params = convert.load_hf_qwen3_vl(src_dir)
    lora_config = lora.LoRAConfig(rank=2, alpha=4.0, targets=(r".*/q_proj",))
    adapted = lora.init_lora(params, lora_config, jax.random.key(0))
    with pytest.raises(ValueError, match=r"unmerged LoRA leaves .*merge_lora"):
        convert.save_hf_qwen3_vl(config, adapted, tmp_path / "lora")
    convert.save_hf_qwen3_vl(config, lora.merge_lora(adapted, lora_config), tmp_path / "merged")
    _assert_identical(_safetensors_dir(src_dir), _safetensors_dir(tmp_path / "merged"))



@pytest.mark.parametrize("dtype", [np.float16, ml_dtypes.bfloat16, np.float32, np.float64])
def test_non_finite_summary_matches_numpy(dtype, monkeypatch):
    monkeypatch.setattr(convert, "_FINITE_CHUNK", 1024)  # several chunks of a small array
    values = np.random.default_rng(0).normal(size=(3, 40, 50)).astype(dtype)
    assert convert.non_finite_summary(values) is None
    values[2, 39, 49] = np.inf  # in the last chunk
    values[2, 5, 7] = np.nan
    values[2, 6, 0] = -np.inf
    assert convert.non_finite_summary(values) == (
        f"{np.isnan(values).sum()} NaN and {np.isinf(values).sum()} inf among {values.size} values "
        f"(the first at index {tuple(int(i) for i in np.argwhere(~np.isfinite(values))[0])})")
    assert convert.non_finite_summary(values[:, :, 1::2]).startswith("1 NaN and 1 inf")  # a strided view
    assert convert.non_finite_summary(np.array([-1, 2**31 - 1], np.int32)) is None


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_non_finite_tensors_are_named_in_both_directions(tiny, tmp_path):
    src_dir, _ = tiny["mha_untied_fp32"]
    key, path = "model.language_model.layers.0.mlp.up_proj.weight", "language_model/layers_0/mlp/up_proj/kernel"

    def poison(tensors):
        tensors[key][3, 5] = np.nan

    bad_dir = _rewrite_checkpoint(src_dir, tmp_path / "nan_hf", poison)
    with pytest.raises(convert.NonFiniteTensorError,
                       match=rf"model.safetensors: tensor {re.escape(key)} has 1 NaN and 0 inf among \d+ values "
                             r"\(the first at index \(3, 5\)\); pass .*--allow_non_finite"):
        convert_hf.hf_to_rmjax(bad_dir, tmp_path / "nan_rmjax")
    assert not (tmp_path / "nan_rmjax").exists()
    config, params = convert.load_hf_qwen3_vl(bad_dir, allow_non_finite=True)
    assert np.isnan(np.asarray(traverse_util.flatten_dict(params, sep="/")[path])).sum() == 1

    with pytest.raises(convert.NonFiniteTensorError, match=rf"param {path} \(HF {re.escape(key)}\) has 1 NaN"):
        convert.save_hf_qwen3_vl(config, params, tmp_path / "nan_export", max_shard_bytes=20_000)
    assert not list((tmp_path / "nan_export").glob("*.safetensors"))  # earlier shards removed
    convert.save_hf_qwen3_vl(config, params, tmp_path / "nan_export_allowed", allow_non_finite=True)
    assert np.isnan(_safetensors_dir(tmp_path / "nan_export_allowed")[key].numpy()).sum() == 1

    # A finite value that the export's dtype cannot hold is caught after the cast.
    config, params = convert.load_hf_qwen3_vl(src_dir)
    flat = traverse_util.flatten_dict(params, sep="/")
    flat[path] = flat[path].at[0, 0].set(1e6)
    with pytest.raises(convert.NonFiniteTensorError, match=rf"param {path} .* 0 NaN and 1 inf"):
        convert.save_hf_qwen3_vl(config, traverse_util.unflatten_dict(flat, sep="/"), tmp_path / "f16",
                                 dtype="float16")

def test_bad_directories_get_clear_errors(tiny, tmp_path):
    src_dir, _ = tiny["mha_untied_fp32"]
    with pytest.raises(FileNotFoundError, match="has no config.json"):
        convert.load_hf_qwen3_vl(tmp_path)
    no_weights = tmp_path / "no_weights"
    no_weights.mkdir()
    shutil.copyfile(src_dir / "config.json", no_weights / "config.json")
    with pytest.raises(FileNotFoundError, match="neither model.safetensors nor"):
        convert.load_hf_qwen3_vl(no_weights)
    truncated = tmp_path / "truncated"
    shutil.copytree(src_dir, truncated)
    data = (truncated / convert.SINGLE_FILE).read_bytes()
    (truncated / convert.SINGLE_FILE).write_bytes(data[: len(data) - 100])
    with pytest.raises(convert.CheckpointMismatchError,
                       match=r"model\.safetensors: tensor .* spans bytes .*truncated or corrupt"):
        convert.load_hf_qwen3_vl(truncated)
    with pytest.raises(FileNotFoundError, match="has no tokenizer files"):
        load_tokenizer(src_dir)
    with pytest.raises(FileNotFoundError, match="is not an rmjax checkpoint"):
        convert.load_params(src_dir)
