"""Open X-Embodiment data from the command line: a ``DatasetSpec`` JSON (``--config.data.spec``),
several state keys concatenated, and weighted mixtures of datasets (``--config.data.mixture``).

The data is written here, with tfds, in Open-X's own layout: nested ``steps`` with
``observation/image``, ``observation/wrist_image``, the state split into
``observation/joint_state`` (7) + ``observation/gripper_state`` (1), ``language_instruction``
per step, ``episode_metadata/file_path``; no rmjax keys but the labels the monitor trains on.
Tiny: 16 px frames, 3 + 2 episodes of 9-11 steps. Tolerances: exact (the pipeline copies
state values; statistics 1e-5).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import tensorflow_datasets as tfds
from absl import flags

from configs import common
from data_pipelines.ingest import dataset_specs
from data_pipelines.rlds_writer import write_tfds
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from launch import monitor as launch_monitor
from launch import pretrain as launch_pretrain
from rmjax.data.config import DataConfig
from rmjax.data.index import write_index
from rmjax.data.pipeline import check_state_dim, make_eval_iterator, make_pretrain_iterator, make_sft_iterator
from rmjax.data.sampling import mixture_counts
from rmjax.evaluation.offline import eval_data_config
from rmjax.serve.replay import read_rlds_episode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIZE = 16
JOINT, GRIPPER = "steps/observation/joint_state", "steps/observation/gripper_state"


def _open_x_episode(rng, num_steps: int, instruction: str) -> dict:
    phase = np.minimum(np.arange(num_steps) * 4 // num_steps, 3).astype(np.int32)
    return {"steps": {
        "observation": {"image": rng.integers(0, 256, (num_steps, SIZE, SIZE, 3), dtype=np.uint8),
                        "wrist_image": rng.integers(0, 256, (num_steps, SIZE, SIZE, 3), dtype=np.uint8),
                        "joint_state": rng.normal(size=(num_steps, 7)).astype(np.float32),
                        "gripper_state": rng.uniform(size=(num_steps, 1)).astype(np.float32)},
        "action": rng.normal(size=(num_steps, 4)).astype(np.float32),
        "language_instruction": [instruction] * num_steps,
        "is_first": np.arange(num_steps) == 0, "is_last": np.arange(num_steps) == num_steps - 1,
        "reward": (np.arange(num_steps) == num_steps - 1).astype(np.float32),
        "phase": phase, "failure": np.zeros(num_steps, np.int32), "completion": (phase == 3).astype(np.int32),
        "label_mask": np.ones(num_steps, bool)},
        "episode_metadata": {"file_path": f"/raw/{instruction.replace(' ', '_')}_{num_steps}.h5"}}


def write_open_x(root) -> tuple[str, dict]:
    """An Open-X-layout RLDS dataset (splits ``train``: 3 episodes, ``val``: 2); returns (path, episodes)."""
    image = tfds.features.Image(shape=(SIZE, SIZE, 3))
    features = tfds.features.FeaturesDict({
        "steps": tfds.features.Dataset({
            "observation": {"image": image, "wrist_image": image,
                            "joint_state": tfds.features.Tensor(shape=(7,), dtype=np.float32),
                            "gripper_state": tfds.features.Tensor(shape=(1,), dtype=np.float32)},
            "action": tfds.features.Tensor(shape=(4,), dtype=np.float32),
            "language_instruction": tfds.features.Text(),
            "is_first": tfds.features.Scalar(dtype=np.bool_), "is_last": tfds.features.Scalar(dtype=np.bool_),
            "reward": tfds.features.Scalar(dtype=np.float32),
            **{name: tfds.features.Scalar(dtype=np.int32) for name in ("phase", "failure", "completion")},
            "label_mask": tfds.features.Scalar(dtype=np.bool_),
        }),
        "episode_metadata": {"file_path": tfds.features.Text()},
    })
    rng = np.random.default_rng(0)
    episodes = {"train": [_open_x_episode(rng, 9 + i, "put the carrot in the pot") for i in range(3)],
                "val": [_open_x_episode(rng, 10 + i, "wipe the table") for i in range(2)]}
    path = write_tfds(str(root), "open_x_robot", features,
                      {split: ((str(i), e) for i, e in enumerate(items)) for split, items in episodes.items()})
    return path, episodes


@pytest.fixture(scope="module")
def open_x(tmp_path_factory):
    """``(dataset dir, episodes, spec JSON path)``: the spec as the suggester wrote it, the
    cameras renamed to the tiny configs' and the state keys put joint first."""
    root = tmp_path_factory.mktemp("open_x")
    path, episodes = write_open_x(root)
    suggested = str(root / "suggested.json")
    dataset_specs.main(["--dataset", path, "--out", suggested])
    spec = json.loads(pathlib.Path(suggested).read_text())
    assert spec["image_keys"] == {"image": "steps/observation/image", "wrist_image": "steps/observation/wrist_image"}
    assert spec["state_key"] == [GRIPPER, JOINT]  # every *_state vector, sorted
    assert (spec["instruction_key"], spec["episode_id_key"]) == ("steps/language_instruction", None)
    assert sorted(spec["label_keys"]) == ["completion", "failure", "label_mask", "phase"]
    spec.update(image_keys={"front": spec["image_keys"]["image"], "wrist": spec["image_keys"]["wrist_image"]},
                state_key=[JOINT, GRIPPER])  # another order: the spec's is the one used
    spec_path = str(root / "spec.json")
    pathlib.Path(spec_path).write_text(json.dumps(spec))
    return path, episodes, spec_path


def _flag_config(config_file: str, *overrides: str):
    """The config a launcher gets from ``--config=config_file --config.X=...`` (its flag parser)."""
    argv = ["launcher", f"--config={config_file}", *overrides]
    values = flags.FlagValues()
    holder = common.define_config_flag("config", flag_values=values, sys_argv=argv)
    values(argv)
    return holder.value


def _concat_state(episode) -> np.ndarray:
    observation = episode["steps"]["observation"]
    return np.concatenate([observation["joint_state"], observation["gripper_state"]], axis=1)


@pytest.mark.parametrize("indexed", [False, True])
def test_pretraining_reads_open_x_through_the_spec_flag(open_x, tmp_path, indexed):
    """``--config.data.spec``: frames of both cameras, and the state = joint_state ++ gripper_state
    in the spec's order, normalised with the concatenation's statistics (scanned, or from the index)."""
    path, episodes, spec_path = open_x
    if indexed:  # the episode index of an existing dataset (data_pipelines.build_index), in a copy
        copy = tmp_path / "indexed"
        subprocess.run(["cp", "-r", path, str(copy)], check=True)
        write_index(str(copy))
        path = str(copy)
    config = _flag_config("configs/pretrain.py:tiny", f"--config.data.dataset_dir={path}",
                          f"--config.data.spec={spec_path}", "--config.data.image_size=16", "--config.eval_split=val",
                          "--config.data.context_delta=2", "--config.model.tau_max=3", "--config.data.shuffle=False")
    train_config, eval_config = launch_pretrain.data_configs(config)
    assert train_config.spec.state_keys == (JOINT, GRIPPER) and eval_config.split == "val"
    data = make_pretrain_iterator(train_config)
    assert data.indexed == indexed and data.state_parts == [(JOINT, 7), (GRIPPER, 1)]
    check_state_dim(data, config.model.state_dim, "config.model.state_dim")  # 7 + 1 = the tiny model's 8
    batch = next(data)
    assert batch["context_images"].shape == (8, 2, 2, SIZE, SIZE, 3)
    states = np.concatenate([_concat_state(e) for e in episodes["train"]]).astype(np.float64)
    mean, std = states.mean(0), states.std(0)
    np.testing.assert_allclose(data.statistics["state"]["mean"], mean, rtol=1e-5, atol=1e-5)
    rows = [int(e.decode().rsplit("_", 1)[1]) for e in batch["episode_id"]]  # "train_<index>" without episode ids
    expected = np.stack([_concat_state(episodes["train"][e])[t] for e, t in zip(rows, batch["time"])])
    np.testing.assert_allclose(batch["state"], (expected - mean) / std, rtol=1e-4, atol=1e-4)
    frames = episodes["train"][0]["steps"]["observation"]
    np.testing.assert_array_equal(batch["context_images"][0, 1, 0], frames["image"][batch["time"][0]])
    np.testing.assert_array_equal(batch["context_images"][0, 1, 1], frames["wrist_image"][batch["time"][0]])
    assert make_pretrain_iterator(eval_config).table.instructions == ["wipe the table"] * 2


@pytest.mark.slow  # 58 s on the loaded 2-core machine (a python -m launch.pretrain start: jax + tf imports)
def test_a_state_size_other_than_the_models_is_refused_before_training(open_x, tmp_path):
    """Through ``python -m launch.pretrain``: the error names the keys, their sizes and the flag."""
    path, _, spec_path = open_x
    env = dict(os.environ, OMP_NUM_THREADS="1", TF_CPP_MIN_LOG_LEVEL="2", JAX_PLATFORMS="cpu")
    result = subprocess.run(
        [sys.executable, "-m", "launch.pretrain", "--config=configs/pretrain.py:tiny", f"--workdir={tmp_path / 'run'}",
         f"--config.data.dataset_dir={path}", f"--config.data.spec={spec_path}", "--config.model.state_dim=5",
         "--config.data.image_size=16", "--config.eval_split=val", "--config.tensorboard=False"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0
    assert ("the data's state has 8 dimensions (steps/observation/joint_state (7) + steps/observation/gripper_state "
            "(1), concatenated in the spec's order) but config.model.state_dim=5: set --config.model.state_dim=8"
            ) in result.stderr, result.stderr[-3000:]


def test_sft_evaluation_and_replay_read_open_x_through_the_spec(open_x):
    """``launch.monitor``'s flags, the evaluator's data config with ``--spec`` and the replay's
    episode reader: labelled windows of the Open-X layout."""
    path, episodes, spec_path = open_x
    config = _flag_config("configs/monitor.py:tiny", f"--config.data.dataset_dir={path}",
                          f"--config.data.spec={spec_path}", "--config.data.image_size=16", "--config.eval_split=val",
                          "--config.batch_size=4")
    train_config, val_config = launch_monitor.data_configs(config)
    batch = next(make_sft_iterator(train_config))
    assert batch["frames"].shape == (4, 4 + 2, 2, SIZE, SIZE, 3) and batch["instruction"][0] == b"put the carrot in the pot"
    rmjax_layout = DataConfig.from_dict({**config.data.to_dict(), "spec": ""})  # a run trained on rmjax data
    evaluation = eval_data_config(rmjax_layout, dataset_dir=path, split="val", batch_size=4, spec=spec_path)
    windows = make_eval_iterator(evaluation)
    assert windows.table.num_steps.tolist() == [10, 11] and windows.num_batches == 6
    phases = np.concatenate([next(windows)["phase"][:, -1] for _ in range(3)])[:10]
    np.testing.assert_array_equal(phases, episodes["val"][0]["steps"]["phase"])  # window ending at t: label at t
    recorded = read_rlds_episode(path, "val", 1, ("front", "wrist"), spec_path)
    assert (recorded.episode_id, recorded.instruction) == ("val_1", "wipe the table")
    np.testing.assert_array_equal(recorded.frames["wrist"], episodes["val"][1]["steps"]["observation"]["wrist_image"])
    np.testing.assert_array_equal(recorded.labels["phase"], episodes["val"][1]["steps"]["phase"])
    with pytest.raises(ValueError, match=r"maps the cameras \['front', 'wrist'\], not the bundle's \['top'\]"):
        read_rlds_episode(path, "val", 0, ("front", "top"), spec_path)


@pytest.fixture(scope="module")
def rmjax_data(tmp_path_factory):
    """A second dataset, in the rmjax layout (state 8, action 4, cameras front/wrist, 16 px)."""
    splits = {"train": make_synthetic_episodes(2, T=12, image_size=SIZE, seed=3),
              "val": make_synthetic_episodes(1, T=12, image_size=SIZE, seed=4, id_prefix="val")}
    return write_synthetic_dataset(tmp_path_factory.mktemp("rmjax"), splits=splits, image_size=SIZE)


def _mixture_flag(open_x, rmjax_data, open_x_weight=3.0, rmjax_weight=1.0) -> str:
    _, _, spec_path = open_x
    members = [{"dataset_dir": open_x[0], "spec": spec_path, "weight": open_x_weight},
               {"dataset_dir": rmjax_data, "weight": rmjax_weight}]
    return f"--config.data.mixture={members!r}"


@pytest.mark.slow  # 40 s on the loaded 2-core machine (four pipelines over two datasets)
def test_a_weighted_mixture_is_deterministic_resumable_and_keeps_its_weights(open_x, rmjax_data):
    config = _flag_config("configs/pretrain.py:tiny", _mixture_flag(open_x, rmjax_data),
                          "--config.data.image_size=16", "--config.data.context_delta=2", "--config.model.tau_max=3",
                          "--config.eval_split=val")
    train_config, eval_config = launch_pretrain.data_configs(config)
    assert [m.weight for m in train_config.members] == [3.0, 1.0] and not train_config.dataset_dir
    data = make_pretrain_iterator(train_config)
    assert set(data.statistics) == {open_x[0], rmjax_data}  # each member normalised with its own
    # Examples per epoch (t in [delta, T - 1 - tau_min]): 6 + 7 + 8 Open-X, 2 x 9 rmjax = 39,
    # split 3 : 1 -> 29 + 10 (largest remainder), the over-weighted member cycled through its epochs.
    counts = mixture_counts([21, 18], [3.0, 1.0])
    assert counts.tolist() == [29, 10]
    epoch = [next(data) for _ in range(5)]  # 40 rows: the whole 39-row epoch and one more
    members = [e.split(b"/")[0] for batch in epoch for e in batch["episode_id"]][:39]
    assert (members.count(b"m0"), members.count(b"m1")) == (29, 10)
    again = make_pretrain_iterator(train_config)
    resumed = make_pretrain_iterator(train_config, start_batch=3)
    for expected, got in ((epoch[0], next(again)), (epoch[3], next(resumed))):
        for key in ("episode_id", "time", "tau", "state", "context_images"):
            np.testing.assert_array_equal(expected[key], got[key])
    evaluation = make_pretrain_iterator(eval_config)  # held out: every member's val split
    assert evaluation.table.episode_ids == ["m0/val_000000", "m0/val_000001", "m1/val_4_0000"]
    sft = _flag_config("configs/monitor.py:tiny", _mixture_flag(open_x, rmjax_data), "--config.data.image_size=16",
                       "--config.batch_size=8", "--config.eval_split=val")
    pairs = next(make_sft_iterator(launch_monitor.data_configs(sft)[0]))  # window pairs stay pairs
    np.testing.assert_array_equal(pairs["episode_id"][0::2], pairs["episode_id"][1::2])
    np.testing.assert_array_equal(pairs["overlap_partner"], np.arange(8) ^ 1)


@pytest.mark.parametrize("members, message", [
    ([{"dataset_dir": "a", "weight": 0}], r"mixture\[a\].weight=0: weights must be finite numbers > 0"),
    ([{"dataset_dir": "a", "weight": float("nan")}], r"weight=nan"),
    ([{"dataset_dir": "a", "weight": True}], r"weight=True"),
    ([{"dataset_dir": "a"}, {"dataset_dir": "a"}], "names a dataset twice"),
    ([{"dataset_dir": "a", "wieght": 2}], r"mixture\[0\] has fields \['dataset_dir', 'wieght'\]"),
    ([{"dataset_dir": "a", "spec": "/no/such/spec.json"}], r"/no/such/spec.json does not exist"),
])
def test_bad_mixtures_are_named(members, message):
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        DataConfig.from_dict({"dataset_dir": "", "cameras": ["front"], "mixture": members})
    with pytest.raises(ValueError, match="give dataset_dir \\(\\+ spec\\) or a mixture, not both"):
        DataConfig(dataset_dir="b", mixture=({"dataset_dir": "c"},))


def test_mixture_members_must_agree_on_the_state_size(open_x, rmjax_data, tmp_path):
    _, _, spec_path = open_x
    spec = json.loads(pathlib.Path(spec_path).read_text())
    spec["state_key"] = [JOINT]  # 7, the rmjax member has 8
    short = tmp_path / "joint_only.json"
    short.write_text(json.dumps(spec))
    config = DataConfig(dataset_dir="", cameras=("front", "wrist"), image_size=SIZE, context_delta=2, tau_max=3,
                        mixture=({"dataset_dir": open_x[0], "spec": str(short)}, {"dataset_dir": rmjax_data}))
    with pytest.raises(ValueError, match=r"different \(state, action\) sizes: .*open_x_robot/1.0.0: \(7, 4\), .*: \(8, 4\)"):
        make_pretrain_iterator(config)


def test_each_mixture_member_may_keep_its_own_label_budget(tmp_path):
    """A member's label_budget (a name in its manifest) wins over DataConfig.label_budget; held
    out, no budget applies unless one is asked for (the monitor's pass over its train split)."""
    from rmjax.data.budgets import write_budget_manifest

    dirs = []
    for name, count in (("bench", 3), ("chain", 4)):
        episodes = make_synthetic_episodes(count, T=12, image_size=SIZE, seed=5, id_prefix=name)
        held_out = make_synthetic_episodes(1, T=12, image_size=SIZE, seed=6, id_prefix=f"{name}_val")
        path = write_synthetic_dataset(tmp_path / name, splits={"train": episodes, "val": held_out}, image_size=SIZE)
        ids = [episode.episode_id for episode in episodes]
        write_budget_manifest(path, {"1": ids[:1], "2": ids[:2], "4": ids}, nested=["1", "2"])
        dirs.append((path, ids))
    (bench, bench_ids), (chain, chain_ids) = dirs
    config = DataConfig("", cameras=("front", "wrist"), image_size=SIZE, window=4, batch_size=2, label_budget="1",
                        mixture=({"dataset_dir": bench}, {"dataset_dir": chain, "label_budget": "4"}))
    assert config.members[1].label_budget == "4" and config.data_name == [bench, chain]
    table = make_sft_iterator(config).table
    assert table.episode_ids == [f"m0/{bench_ids[0]}"] + [f"m1/{i}" for i in chain_ids]
    assert all(member.label_budget is None for member in config.held_out("val").members)
    kept = config.held_out("train", label_budget=config.label_budget)
    assert make_eval_iterator(kept).table.episode_ids == table.episode_ids
    with pytest.raises(ValueError, match=r"mixture\[a\].label_budget=''"):
        DataConfig("", cameras=("front",), mixture=({"dataset_dir": "a", "label_budget": ""},))
