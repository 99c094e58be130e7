"""StreamingMonitor over a tiny bundle: equal to the offline evaluator, one encode per frame, atomic errors.

Tolerance: 1e-5 (absolute) on every probability. The reference runs the training-side monitor
(``rmjax.models.monitor.make_predict_fn``, un-merged LoRA params) over the evaluator's windows
(``rmjax.evaluation.runner.collect_episodes``); the bundle runs the merged, exported functions
on one frame at a time, so the comparison covers the LoRA merge, the export and the caching.
"""

from __future__ import annotations

import collections
import dataclasses
import os

import jax
import numpy as np
import pytest

from data_pipelines import synthetic
from rmjax.serve import FrameError, SessionError, StreamingMonitor
from rmjax.serve.streaming import InstructionError
from rmjax.serve.replay import read_rlds_episode
from tiny_monitor import export_tiny_bundle, shared_loaded_tiny_bundle, shared_tiny_bundle, tiny_monitor

ATOL = 1e-5


@pytest.fixture(scope="module")
def tiny_and_bundle():
    return shared_tiny_bundle()[0], shared_loaded_tiny_bundle()


def _random_frames(bundle, count, seed):
    rng = np.random.default_rng(seed)
    return [{camera: rng.integers(0, 256, (*bundle.image_hw, 3), dtype=np.uint8) for camera in bundle.cameras}
            for _ in range(count)]


def test_streaming_equals_offline_evaluator(tiny_and_bundle, tmp_path):

    from rmjax.data.config import DataConfig
    from rmjax.data.pipeline import make_eval_iterator
    from rmjax.evaluation.runner import collect_episodes
    from rmjax.models.monitor import make_predict_fn

    tiny, bundle = tiny_and_bundle
    cameras, size = bundle.cameras, bundle.image_hw[0]
    episodes = synthetic.make_synthetic_episodes(2, T=(7, 9), cameras=cameras, image_size=size, seed=3)
    dataset = synthetic.write_synthetic_dataset(tmp_path, splits={"test": episodes}, cameras=cameras,
                                                 image_size=size)
    data_config = DataConfig(dataset_dir=dataset, split="test", cameras=cameras, image_size=size,
                             window=bundle.window, context_delta=bundle.context_delta, batch_size=4, shuffle=False,
                             pairs=False, normalize=False)
    predict = make_predict_fn(tiny.model, tiny.encoder)
    offline = collect_episodes(make_eval_iterator(data_config), lambda batch: predict(tiny.params, batch),
                               progress=False)
    assert [result.episode_id for result in offline] == [episode.episode_id for episode in episodes]

    monitor = StreamingMonitor(bundle)
    for index, expected in enumerate(offline):
        recorded = read_rlds_episode(dataset, "test", index, cameras)
        assert recorded.episode_id == expected.episode_id and recorded.instruction == expected.instruction
        monitor.reset(recorded.instruction)
        steps = [monitor.step({camera: recorded.frames[camera][t] for camera in cameras})
                 for t in range(recorded.num_steps)]
        assert [step["timestep"] for step in steps] == list(range(expected.num_steps))
        np.testing.assert_allclose([step["phase_probs"] for step in steps], expected.phase_probs, atol=ATOL, rtol=0)
        np.testing.assert_allclose([step["p_fail"] for step in steps], expected.predictions.p_fail, atol=ATOL,
                                   rtol=0)
        np.testing.assert_allclose([step["p_comp"] for step in steps], expected.predictions.p_comp, atol=ATOL,
                                   rtol=0)
        assert [bundle.phases.index(step["phase"]) for step in steps] == expected.predictions.pred_phase.tolist()
        assert all(step["latency_ms"] > 0 for step in steps)
    # The predictions are not constant (the comparison above could not pass by accident).
    assert np.ptp(np.concatenate([result.predictions.p_fail for result in offline])) > 1e-3


def test_one_device_call_per_step(tiny_and_bundle, monkeypatch):
    _, bundle = tiny_and_bundle
    monitor = StreamingMonitor(bundle)  # warm-up first: it compiles and is not counted
    counts = collections.Counter()
    for name in ("_stream", "_window"):
        function = getattr(bundle, name)
        monkeypatch.setattr(bundle, name, lambda *args, f=function, n=name: counts.update([n]) or f(*args))
    frames = _random_frames(bundle, 11, seed=1)
    monitor.reset("stack the cups")
    shapes = jax.tree.map(np.shape, bundle.initial_state)
    compiles = []
    listener = lambda event, duration, **_: compiles.append(event)  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        for t, frame in enumerate(frames, start=1):
            monitor.step(frame)
            # Both towers on the new frame, C_phi on its pair and the decoder: one device call per step,
            # and the session's device state keeps its size.
            assert counts == {"_stream": t}
            assert jax.tree.map(np.shape, monitor._state) == shapes
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    # ... and nothing compiles after the warm-up (neither the first step nor a running session's).
    assert "/jax/core/compile/backend_compile_duration" not in compiles, compiles


def test_any_frame_size_is_resized_as_the_training_pipeline(tiny_and_bundle, tmp_path):
    """480x640 camera frames: the served monitor resizes each exactly as the training pipeline
    does (1e-6 on the pixels), and predicts what it predicts on the pipeline's frames."""
    from rmjax.data.config import DataConfig
    from rmjax.data.pipeline import make_eval_iterator
    from rmjax.serve.streaming import check_frames

    _, bundle = tiny_and_bundle
    cameras, steps = bundle.cameras, 5
    rng = np.random.default_rng(8)
    big = {camera: rng.integers(0, 256, (steps, 480, 640, 3), dtype=np.uint8) for camera in cameras}
    big["front"][:, 100:300, 200:400] = 255   # structure, so the antialiasing filter matters
    episode = dataclasses.replace(synthetic.make_synthetic_episodes(1, T=steps, cameras=cameras, seed=8)[0],
                                  images=big)
    dataset = synthetic.write_synthetic_dataset(tmp_path, splits={"test": [episode]}, cameras=cameras,
                                                image_size=(480, 640))
    config = DataConfig(dataset_dir=dataset, split="test", cameras=cameras, image_size=bundle.image_hw[0],
                        window=bundle.window, context_delta=bundle.context_delta, batch_size=steps, shuffle=False,
                        pairs=False, normalize=False)
    (batch,) = list(make_eval_iterator(config))
    assert batch["timestep"][:, -1].tolist() == list(range(steps))
    pipeline_frames = batch["frames"][:, -1]                              # [T, C, h, w, 3], timestep t
    served = np.stack([check_frames({camera: big[camera][t] for camera in cameras}, cameras, bundle.image_hw)
                       for t in range(steps)])
    assert served.shape == pipeline_frames.shape
    np.testing.assert_allclose(served.astype(np.float32), pipeline_frames.astype(np.float32), atol=1e-6, rtol=0)
    monitors = [StreamingMonitor(bundle, warm_up=False) for _ in range(2)]
    for monitor in monitors:
        monitor.reset(episode.instruction)
    for t in range(steps):
        got = monitors[0].step({camera: big[camera][t] for camera in cameras})
        expected = monitors[1].step(dict(zip(cameras, pipeline_frames[t])))
        np.testing.assert_allclose(got["phase_probs"], expected["phase_probs"], atol=1e-6, rtol=0)
        assert got["p_fail"] == pytest.approx(expected["p_fail"], abs=1e-6)


def test_bad_frames_raise_and_leave_state_untouched(tiny_and_bundle):
    _, bundle = tiny_and_bundle
    frames = _random_frames(bundle, 6, seed=2)
    reference, monitor = StreamingMonitor(bundle, warm_up=False), StreamingMonitor(bundle, warm_up=False)
    with pytest.raises(SessionError, match="reset"):
        monitor.step(frames[0])
    reference.reset("open the drawer")
    monitor.reset("open the drawer")
    for frame in frames[:3]:
        reference.step(frame)
        monitor.step(frame)
    before = monitor.state()
    camera, other = bundle.cameras
    bad = {
        "missing": ({camera: frames[3][camera]}, f"missing \\['{other}'\\]"),
        "unknown": ({**frames[3], "top": frames[3][camera]}, "unknown \\['top'\\]"),
        "channels": ({**frames[3], camera: frames[3][camera][..., :1]}, f"camera '{camera}': shape"),
        "rank": ({**frames[3], camera: frames[3][camera][0]}, "shape"),
        "empty": ({**frames[3], camera: frames[3][camera][:0]}, "shape"),
        "dtype": ({**frames[3], camera: frames[3][camera].astype(np.float32)}, "dtype float32"),
        "not an array": ({**frames[3], camera: frames[3][camera].tolist()}, "NumPy uint8 array"),
        "not a dict": ([frames[3][camera]], "must be a dict"),
    }
    for name, (payload, message) in bad.items():
        with pytest.raises(FrameError, match=message):
            monitor.step(payload)
        assert monitor.state() == before, name
    for frame in frames[3:]:
        expected, got = reference.step(frame), monitor.step(frame)
        assert got["timestep"] == expected["timestep"]
        np.testing.assert_allclose(got["phase_probs"], expected["phase_probs"], atol=1e-6, rtol=0)
        np.testing.assert_allclose([got["p_fail"], got["p_comp"]], [expected["p_fail"], expected["p_comp"]],
                                   atol=1e-6, rtol=0)
    with pytest.raises(InstructionError, match="non-empty"):
        monitor.reset("  ")
    limit = bundle.encoder.layout.max_instruction_tokens
    with pytest.raises(InstructionError, match=f"at most {limit} \\(max_instruction_tokens\\)"):
        monitor.reset("x" * (limit + 1))      # never silently truncated
    with pytest.raises(InstructionError, match="characters"):
        monitor.reset("x" * 100_000)
    assert monitor.state()["num_steps"] == len(frames)


def test_replay_cli_rlds_and_videos(tiny_and_bundle, tmp_path):
    import csv

    import cv2

    from launch.replay import replay
    from rmjax.evaluation import report

    _, bundle = tiny_and_bundle
    cameras, size = bundle.cameras, bundle.image_hw[0]
    episodes = synthetic.make_synthetic_episodes(1, T=6, cameras=cameras, image_size=size, seed=5)
    dataset = synthetic.write_synthetic_dataset(tmp_path / "data", splits={"test": episodes}, cameras=cameras,
                                                 image_size=size)
    outputs = replay(bundle, str(tmp_path / "rlds"), episode=f"{dataset}:test[0]")
    with open(outputs["predictions"]) as f:
        rows = list(csv.DictReader(f))
    monitor = StreamingMonitor(bundle, warm_up=False)
    monitor.reset(episodes[0].instruction)
    expected = [monitor.step({camera: episodes[0].images[camera][t] for camera in cameras}) for t in range(6)]
    assert [int(row["t"]) for row in rows] == list(range(6))
    np.testing.assert_allclose([float(row["p_fail"]) for row in rows], [e["p_fail"] for e in expected], atol=2e-6)
    assert [row["pred_phase"] for row in rows] == [e["phase"] for e in expected]
    assert [row["true_phase"] for row in rows] == [bundle.phases[p] for p in episodes[0].phase]
    assert os.path.getsize(outputs["timeline"]) > 1000 and outputs["p95_ms"] >= outputs["p50_ms"] > 0
    assert os.path.basename(outputs["predictions"]) == report.PREDICTIONS_FILE

    videos = []
    for camera in cameras:
        path = str(tmp_path / f"{camera}.avi")
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (size, size))
        for frame in episodes[0].images[camera]:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        videos.append(f"{camera}={path}")
    outputs = replay(bundle, str(tmp_path / "videos"), videos=videos, instruction="pick up the square")
    with open(outputs["predictions"]) as f:
        assert len(list(csv.DictReader(f))) == 6
    with pytest.raises(Exception, match="exactly one"):
        replay(bundle, str(tmp_path / "both"), episode=f"{dataset}:test[0]", videos=videos)


def test_baseline_bundle_without_branch(tmp_path):
    """A Qwen3-VL baseline (no stage-1 branch): no encode_pair, streaming == whole-window recompute."""
    from rmjax.serve import WindowMonitor, load_bundle

    tiny = tiny_monitor(seed=1, use_branch=False)
    bundle = load_bundle(export_tiny_bundle(str(tmp_path / "bundle"), tiny))
    assert not bundle.use_branch and "branch_history" not in bundle.initial_state
    assert bundle.config["method"].endswith("_temporal")   # no stage-1 branch
    streaming, window = StreamingMonitor(bundle), WindowMonitor(bundle)
    for monitor in (streaming, window):
        monitor.reset("turn the faucet")
    for frame in _random_frames(bundle, bundle.window + 2, seed=4):
        expected, got = window.step(frame), streaming.step(frame)
        np.testing.assert_allclose(got["phase_probs"], expected["phase_probs"], atol=ATOL, rtol=0)
        np.testing.assert_allclose([got["p_fail"], got["p_comp"]], [expected["p_fail"], expected["p_comp"]],
                                   atol=ATOL, rtol=0)
        assert got["phase"] == expected["phase"]


def test_instruction_cache_follows_the_prompt_and_each_session_of_a_batch(tiny_and_bundle):
    """``stream_step`` keeps the instruction's decoder keys and values in the state: a session
    whose instruction changes without a new start gets the new instruction's outputs (those of a
    session that had it from the start: the frames' caches do not depend on it), and in one batch
    a starting session and a running one each get what they get alone. Tolerance 1e-6."""
    from rmjax.serve.streaming import Prompts

    _, bundle = tiny_and_bundle
    prompts = Prompts(bundle)
    first_words, other_words = prompts.get("open the drawer"), prompts.get("press the red button")
    frames = [np.stack([frame[camera] for camera in bundle.cameras]) for frame in _random_frames(bundle, 6, seed=5)]

    def run(instruction_of_step):
        state, outputs = bundle.initial_state, []
        for t in range(len(frames)):
            prompt = instruction_of_step(t)[min(t + 1, bundle.window)]
            out, (state,) = bundle.step_batch([state], frames[t][None], np.asarray([t == 0]),
                                              tuple(x[None] for x in prompt))
            outputs.append(out)
        return outputs

    switched = run(lambda t: first_words if t < 4 else other_words)
    other, same = run(lambda t: other_words), run(lambda t: first_words)
    for t in (4, 5):
        for key in ("phase_probs", "p_fail", "p_comp"):
            np.testing.assert_allclose(switched[t][key], other[t][key], atol=1e-6, rtol=0)
    assert np.abs(same[5]["phase_probs"] - other[5]["phase_probs"]).max() > 1e-4   # the instruction matters

    state = bundle.initial_state
    for t in range(3):                                # session A: three steps of its own
        prompt = first_words[min(t + 1, bundle.window)]
        _, (state,) = bundle.step_batch([state], frames[t][None], np.asarray([t == 0]), tuple(x[None] for x in prompt))
    prompt_a, prompt_b = first_words[4], other_words[1]
    both, _ = bundle.step_batch([state, bundle.initial_state], np.stack([frames[3], frames[0]]),
                                np.asarray([False, True]), tuple(np.stack(pair) for pair in zip(prompt_a, prompt_b)))
    alone_a, _ = bundle.step_batch([state], frames[3][None], np.asarray([False]), tuple(x[None] for x in prompt_a))
    alone_b, _ = bundle.step_batch([bundle.initial_state], frames[0][None], np.asarray([True]),
                                   tuple(x[None] for x in prompt_b))
    for key in ("phase_probs", "p_fail", "p_comp"):
        np.testing.assert_allclose(both[key][0], alone_a[key][0], atol=1e-6, rtol=0)
        np.testing.assert_allclose(both[key][1], alone_b[key][0], atol=1e-6, rtol=0)
