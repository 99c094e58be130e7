"""``launch.monitor`` end to end on synthetic RLDS episodes: config variants, training with a
preemption + resume, best-by-validation checkpoint, and held-out phase accuracy above the
majority-class baseline (through ``rmjax.runs.load_monitor`` and its ``predict_fn``)."""

import json
import os

import numpy as np
import pytest

from configs import monitor as monitor_configs
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from launch import monitor as launch
from rmjax import runs
from rmjax.data.pipeline import make_eval_iterator
from rmjax.losses.monitor import MonitorLossWeights
from rmjax.models import monitor
from rmjax.train import optim

TOTAL_STEPS, STOP_AT = 100, 60


def test_config_variants_select_the_method():
    config = monitor_configs.get_config("tiny")
    assert monitor.method_name(config) == "random_temporal"
    assert monitor.method_name(monitor_configs.get_config("tiny,pointwise")) == "random_pointwise"
    assert monitor.method_name(monitor_configs.get_config("tiny,pretrained_branch=/x/export"),
                               {"pretrain": {}}) == "robomonitor"
    big = monitor_configs.get_config("qwen3vl_4b,budget=13,seed=1")
    assert big.data.label_budget == "13" and big.seed == 1 and big.data.window == 8
    assert MonitorLossWeights.from_dict(config.loss).to_dict() == config.loss.to_dict()
    trainable = optim.with_branch_trainable(config.optim, use_branch=False).trainable
    assert not any("fusion" in regex for regex in trainable)
    assert any("fusion" in regex for regex in optim.with_branch_trainable(config.optim, use_branch=True).trainable)
    with pytest.raises(ValueError, match="config.data.dataset_dir is empty"):
        launch.data_configs(config)
    config.loss.lambda_phse = 1.0
    with pytest.raises(ValueError, match=r"unknown fields 'lambda_phse' \(closest: \['lambda_phase'"):
        MonitorLossWeights.from_dict(config.loss)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    train = make_synthetic_episodes(10, T=(14, 18), image_size=32, seed=0)
    validation = make_synthetic_episodes(3, T=(14, 18), image_size=32, seed=1, id_prefix="val")
    return write_synthetic_dataset(tmp_path_factory.mktemp("monitor_data"),
                                   splits={"train": train, "validation": validation}, image_size=32)


def _config(data_path):
    config = monitor_configs.get_config(f"tiny,data_path={data_path},total_steps={TOTAL_STEPS}")
    config.data.image_size = 32
    config.qwen.text_config.num_hidden_layers = 1
    config.num_devices = 1
    config.eval_every = 50
    config.checkpoint_every = 1000
    config.tensorboard = False
    config.progress = False
    return config


@pytest.mark.slow  # 89 s on 2 idle cores (2026-12-16)
def test_train_resume_and_beat_the_majority_baseline(dataset, tmp_path):
    config = _config(dataset)
    workdir = str(tmp_path / "run")
    stopped = launch.train(config, workdir, stop_at_step=STOP_AT)   # "preempted" at step 60
    assert stopped.step == int(stopped.state.step) == STOP_AT and not stopped.finished
    final = launch.train(config, workdir)                             # resumes from the checkpoint
    assert final.step == int(final.state.step) == TOTAL_STEPS and final.finished
    changed = _config(dataset)
    changed.optim.lr = config.optim.lr / 2
    with pytest.raises(ValueError, match=r"another config .*\n  optim.lr: "):   # not under other settings
        launch.train(changed, workdir)

    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    steps = [record["step"] for record in records]
    assert steps == sorted(set(steps)) and steps[-1] == TOTAL_STEPS and 50 in steps and STOP_AT in steps
    assert all(np.isfinite(record["loss"]) for record in records)
    assert {"loss_phase", "loss_within", "loss_overlap", "grad_norm"} <= set(records[0])
    validations = {record["step"]: record["val_phase_accuracy"] for record in records if "val_phase_accuracy" in record}
    assert set(validations) == {50, TOTAL_STEPS}

    loaded = runs.load_monitor(workdir)
    assert loaded.step == max(validations, key=validations.get) and loaded.method == "random_temporal"
    assert runs.load_monitor(os.path.join(workdir, "best", str(loaded.step))).step == loaded.step
    last = runs.load_monitor(os.path.join(workdir, "checkpoints", str(TOTAL_STEPS)))
    assert last.step == TOTAL_STEPS
    np.testing.assert_array_equal(np.asarray(last.params["phase_head"]["kernel"]),
                                  np.asarray(final.state.params["phase_head"]["kernel"]))
    eval_config = launch.data_configs(config)[1]
    predicted, truth = [], []
    for batch in make_eval_iterator(eval_config):
        outputs = loaded.predict_fn(batch)
        final_step = batch["valid"] & batch["label_mask"][:, -1]
        predicted.append(outputs["phase_probs"][final_step, -1].argmax(-1))
        truth.append(batch["phase"][final_step, -1])
        assert outputs["p_fail"].shape == batch["phase"].shape
    predicted, truth = np.concatenate(predicted), np.concatenate(truth)
    accuracy = float(np.mean(predicted == truth))
    majority = float(np.max(np.bincount(truth)) / len(truth))
    assert len(truth) > 30
    np.testing.assert_allclose(accuracy, validations[loaded.step], atol=1e-6)  # the same windows
    assert accuracy > majority + 0.1, (accuracy, majority)


def test_qwen3vl_4b_robomonitor_builds(tmp_path):
    """The paper-scale config builds (abstractly): 4B VLM + frozen 0.4B branch; ~94M trainable."""
    import jax

    from configs import pretrain as pretrain_configs
    from tiny_tokenizer import save_tiny_tokenizer

    config = monitor_configs.get_config("qwen3vl_4b")
    save_tiny_tokenizer(tmp_path)  # the real one is not here; any HF tokenizer gives the same shapes
    config.init.tokenizer_dir = str(tmp_path)
    stage1 = pretrain_configs.get_config("qwen3vl_4b")
    model, encoder = monitor.monitor_from_config(
        config, {"qwen3_vl": stage1.qwen.to_dict(), "pretrain": stage1.model.to_dict()})
    assert encoder.tokenizer.readout_token_id < model.qwen_config.text.vocab_size
    example = monitor.example_batch(model, (224, 224))
    abstract = jax.eval_shape(lambda rng: monitor.init_monitor_params(model, rng, example), jax.random.PRNGKey(0))
    mask = optim.trainable_mask(abstract, optim.with_branch_trainable(config.optim, use_branch=True).trainable)
    sizes = [int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(jax.tree.map(lambda x: x.value, abstract,
             is_leaf=lambda x: hasattr(x, "value")))]
    total = sum(sizes)
    trained = sum(size for size, trains in zip(sizes, jax.tree.leaves(mask)) if trains)
    assert 4.9e9 < total < 5.1e9 and 5e7 < trained < 2e8, (total, trained)


def test_stage1_export_must_match_the_data_config(tmp_path):
    """A branch trained on other cameras / image size / delta is refused with both values named."""
    import jax

    from configs import pretrain as pretrain_configs
    from rmjax.models import pretrain
    from rmjax.tree import unboxed

    model, qwen_config = pretrain.model_from_config(pretrain_configs.get_config("tiny"))
    images = np.zeros((1, 2, 2, 64, 64, 3), np.uint8)
    example = {"context_images": images, "future_images": images, "state": np.zeros((1, 8), np.float32),
               "actions": np.zeros((1, 4, 4), np.float32), "action_mask": np.ones((1, 4), bool),
               "tau": np.ones((1,), np.int32)}
    abstract = jax.eval_shape(lambda rng: unboxed(pretrain.init_params(model, rng, example)), jax.random.PRNGKey(0))
    zeros = jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), abstract)
    export = pretrain.export_pretrained_branch(str(tmp_path / "export"), zeros, model, qwen_config,
                                               metadata={"cameras": ["front", "wrist"], "image_size": 64, "delta": 2})
    config = monitor_configs.get_config(f"tiny,pretrained_branch={export}")
    _, run = launch.load_stage1(config)
    assert pretrain.PretrainConfig.from_dict(run.branch_document["pretrain"]) == model.config
    config.data.image_size = 32
    with pytest.raises(ValueError, match="image_size=64"):
        launch.load_stage1(config)
