"""Serving bundle: contents, LoRA folded in, checksums that catch tampering, loading without
training code, and ``launch.export`` from a ``launch.monitor`` workdir / step directory."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from flax import traverse_util

from rmjax.data import schema
from rmjax.serve import BundleError, load_bundle
from rmjax.serve import bundle as bundle_lib
from tiny_monitor import export_tiny_bundle, shared_tiny_bundle, tiny_monitor

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def tiny_and_path():
    return shared_tiny_bundle()


def _flat(tree):
    return traverse_util.flatten_dict(jax.tree.map(np.asarray, tree), sep="/")


def test_bundle_contents(tiny_and_path):
    tiny, path = tiny_and_path
    metadata = json.load(open(os.path.join(path, bundle_lib.METADATA_FILE)))
    assert metadata["format"] == bundle_lib.BUNDLE_FORMAT
    assert metadata["versions"]["jax"] == jax.__version__ and metadata["versions"]["rmjax"]
    files = sorted(metadata["files"])
    assert files == bundle_lib._bundle_files(path)  # every file but metadata.json is checksummed
    assert {name + bundle_lib.FUNCTION_SUFFIX for name in metadata["functions"]} == \
        {os.path.basename(f) for f in files if f.startswith(bundle_lib.FUNCTIONS_DIR + "/")}
    assert sorted(metadata["functions"]) == ["stream_step", "window_step"]
    signature = metadata["functions"]["stream_step"]   # a symbolic batch b of sessions
    assert signature["inputs"][1:3] == [f"uint8[b, {len(tiny.config.data.cameras)}, 32, 32, 3]", "bool[b]"]
    assert json.load(open(os.path.join(path, bundle_lib.PHASES_FILE)))["phases"] == list(schema.PHASES)
    preprocess = json.load(open(os.path.join(path, bundle_lib.PREPROCESS_FILE)))
    assert preprocess["cameras"] == list(tiny.config.data.cameras) and preprocess["image_hw"] == [32, 32]
    assert preprocess["window"] == tiny.config.data.window and preprocess["image_mean"] == [0.5] * 3
    prompt = json.load(open(os.path.join(path, bundle_lib.PROMPT_FILE)))
    assert prompt["tokenizer"] == "byte"
    assert prompt["layout"]["readout_token_id"] == tiny.encoder.layout.readout_token_id
    config = json.load(open(os.path.join(path, bundle_lib.CONFIG_FILE)))
    assert config["method"] == "robomonitor" and config["monitor"]["window"] == tiny.config.data.window


def test_bundle_params_have_lora_folded_in(tiny_and_path):
    tiny, path = tiny_and_path
    bundle = load_bundle(path)
    assert bundle.encoder.layout == tiny.encoder.layout
    loaded = _flat(bundle.params)
    original = _flat(tiny.params)
    assert not [key for key in loaded if "lora" in key]
    assert set(loaded) == {key for key in original if "lora" not in key}
    lora = tiny.model.qwen_config.lora
    checked = 0
    for key, value in loaded.items():
        prefix = key[: -len("kernel")]
        if key.endswith("kernel") and prefix + "lora_a" in original:
            expected = original[key] + lora.scale * original[prefix + "lora_a"] @ original[prefix + "lora_b"]
            np.testing.assert_allclose(value, expected, rtol=1e-6, atol=1e-6)
            assert np.abs(expected - original[key]).max() > 1e-4  # the update is not a no-op
            checked += 1
        else:
            np.testing.assert_array_equal(value, original[key])
    assert checked == len([key for key in original if key.endswith("lora_a")]) > 0


@pytest.mark.parametrize("damage", ["flip_function", "flip_params", "remove_file", "add_file", "no_metadata",
                                    "bad_format"])
def test_tampered_bundle_is_refused(tiny_and_path, tmp_path, damage):
    _, path = tiny_and_path
    copy = shutil.copytree(path, tmp_path / "bundle")
    metadata_path = copy / bundle_lib.METADATA_FILE
    metadata = json.loads(metadata_path.read_text())
    params_file = next(name for name in sorted(metadata["files"]) if name.startswith("params/") and "/d/" in name)
    if damage == "flip_function":
        target, message = copy / "functions/stream_step.jaxexport", "functions/stream_step.jaxexport fails"
    elif damage == "flip_params":
        target, message = copy / params_file, f"{params_file} fails its sha256"
    if damage in ("flip_function", "flip_params"):
        data = bytearray(target.read_bytes())
        data[len(data) // 2] ^= 0xFF
        target.write_bytes(bytes(data))
    elif damage == "remove_file":
        os.remove(copy / "prompt.json")
        message = "prompt.json is missing"
    elif damage == "add_file":
        (copy / "functions" / "extra.jaxexport").write_bytes(b"x")
        message = "does not list.*functions/extra.jaxexport"
    elif damage == "no_metadata":
        os.remove(metadata_path)
        message = "not an rmjax serving bundle"
    else:
        metadata_path.write_text(json.dumps({**metadata, "format": "other/9"}))
        message = "format 'other/9'"
    with pytest.raises(BundleError, match=message):
        load_bundle(str(copy))


def test_checksums_are_hashed_once_yet_a_flipped_byte_is_found(tiny_and_path, tmp_path, monkeypatch):
    _, path = tiny_and_path
    copy = shutil.copytree(path, tmp_path / "bundle")
    hashed = []
    sha256 = bundle_lib.sha256
    monkeypatch.setattr(bundle_lib, "sha256", lambda file: hashed.append(file) or sha256(file))
    listed = json.loads((copy / bundle_lib.METADATA_FILE).read_text())["files"]
    bundle_lib.verify_bundle(str(copy))          # a copy: new inodes and ctimes, so every file is hashed
    assert len(hashed) == len(listed) and (copy / bundle_lib.VERIFIED_FILE).exists()
    hashed.clear()
    bundle_lib.verify_bundle(str(copy))          # unchanged since: nothing is hashed again
    assert hashed == []

    params_file = max((name for name in listed if name.startswith("params/")), key=lambda n: listed_size(copy, n))
    target = copy / params_file
    stat = os.stat(target)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01                 # one flipped bit, same size, mtime put back
    target.write_bytes(bytes(data))
    os.utime(target, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert os.stat(target).st_size == stat.st_size and os.stat(target).st_mtime_ns == stat.st_mtime_ns
    with pytest.raises(BundleError, match=f"{params_file} fails its sha256"):
        bundle_lib.verify_bundle(str(copy))
    assert list(map(str, hashed)) == [str(target)]  # only the changed file was read


def listed_size(root, name):
    return os.path.getsize(os.path.join(root, name))


def test_loading_needs_no_training_code(tiny_and_path):
    _, path = tiny_and_path
    script = textwrap.dedent(f"""
        import sys
        import numpy as np
        from rmjax.serve import StreamingMonitor
        monitor = StreamingMonitor.load({path!r}, warm_up=False)
        monitor.reset("lift the block")
        frame = np.zeros((*monitor.bundle.image_hw, 3), np.uint8)
        out = monitor.step({{camera: frame for camera in monitor.bundle.cameras}})
        assert 0.0 <= out["p_fail"] <= 1.0, out
        training = [name for name in sys.modules if name.startswith(
            ("rmjax.models.monitor", "rmjax.models.pretrain", "rmjax.serve.steps", "rmjax.serve.untrained",
             "rmjax.train", "rmjax.losses", "configs", "launch", "optax"))]
        assert not training, training
        print("OK", out["phase"])
    """)
    env = dict(os.environ, PYTHONPATH=REPO, XLA_FLAGS="", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0 and "OK" in done.stdout, done.stderr[-3000:]


def _monitor_workdir(workdir, run, params):
    """A launch.monitor workdir holding ``run`` (``runs.MonitorRun``), a best checkpoint at step 7
    and a training checkpoint at step 9, both of ``params``."""
    import optax

    from rmjax import runs
    from rmjax.train import checkpoint, state

    runs.write_monitor_run(str(workdir), run)
    metric = run.config.best_metric
    ckpt = checkpoint.Checkpointer(str(workdir), save_every=1, best_metric=metric, best_mode="max",
                                   handle_sigterm=False)
    ckpt.save_best(7, params, {metric: 0.5})
    ckpt.save(9, state.TrainState.create(params, optax.adam(1e-3), jax.random.PRNGKey(0)),
              {"batches_consumed": 3}, force=True)
    ckpt.wait_until_finished()
    ckpt.close()


def test_export_cli_from_monitor_workdir(tiny_and_path, tmp_path):
    from launch import export
    from rmjax import runs

    tiny, shared_path = tiny_and_path
    workdir = tmp_path / "monitor"
    _monitor_workdir(workdir, runs.MonitorRun(tiny.config, tiny.branch_document), tiny.params)

    with pytest.raises(FileNotFoundError, match="neither a launch.monitor workdir"):
        export.export_checkpoint(str(tmp_path), str(tmp_path / "nope"))
    reference = _flat(tiny.params)
    best = runs.load_monitor(str(workdir))   # the workdir: best/<step>
    assert best.step == 7 and all(np.array_equal(v, reference[k]) for k, v in _flat(best.params).items())
    out = tmp_path / "bundle"
    export.export_checkpoint(str(workdir / "checkpoints" / "9"), str(out))  # one step directory
    loaded = load_bundle(str(out))
    assert loaded.metadata["source"]["step"] == 9
    shared = _flat(load_bundle(shared_path).params)
    assert all(np.array_equal(value, shared[key]) for key, value in _flat(loaded.params).items())
    with pytest.raises(FileExistsError, match="overwrite"):
        export.export_checkpoint(str(workdir), str(out))


def test_export_of_a_baseline_run_names_its_method_from_the_tower_document(tmp_path):
    """A run whose tower came from ``init.vision_tower`` (the study's baselines and
    ``robomonitor_nofusion``): the method needs the run's copy of that export's document."""
    from launch import export
    from rmjax import runs

    tiny = tiny_monitor(use_branch=False)
    config = tiny.config.copy_and_resolve_references()
    config.init.vision_tower = str(tmp_path / "stage1_generic" / "export")   # only its document is read
    run = runs.MonitorRun(config, tower_document={"pretrain": {"objectives": ["mask"]}})
    _monitor_workdir(tmp_path / "monitor", run, tiny.params)
    out = export.export_checkpoint(str(tmp_path / "monitor"), str(tmp_path / "bundle"))
    assert run.method == load_bundle(out).config["method"] == "qwen_temporal"


def test_bundle_with_hf_tokenizer(tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {word: i for i, word in enumerate(["[UNK]", "[PAD]", "pick", "up", "the", "red", "block"])}
    backend = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer_dir = tmp_path / "tokenizer"
    PreTrainedTokenizerFast(tokenizer_object=backend, unk_token="[UNK]", pad_token="[PAD]").save_pretrained(
        tokenizer_dir)
    tiny = tiny_monitor(tokenizer_dir=str(tokenizer_dir))
    assert type(tiny.encoder.tokenizer).__name__ == "HFTokenizer"
    path = export_tiny_bundle(str(tmp_path / "bundle"), tiny, tokenizer_dir=str(tokenizer_dir))
    assert any(name.startswith("tokenizer/") for name in json.load(open(os.path.join(path, "metadata.json")))["files"])
    loaded = load_bundle(path)
    assert loaded.encoder.layout == tiny.encoder.layout
    for text in ("pick up the red block", "the block"):
        np.testing.assert_array_equal(loaded.encoder.instruction_ids(text)[0], tiny.encoder.instruction_ids(text)[0])
    with pytest.raises(ValueError, match="tokenizer_dir"):
        export_tiny_bundle(str(tmp_path / "no_tokenizer"), tiny)
