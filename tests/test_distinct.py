"""rmjax.data.distinct against a plain loop: slots, capacities, the two towers' entries."""

import numpy as np
import pytest

from rmjax.data.distinct import WINDOW_FRAME_KEYS, distinct_frames, distinct_inputs, \
    ordered_pass_capacity, training_capacities


def _reference_slots(frames):
    """Per (row, position): the rank of the first equal frame among the distinct ones (a loop)."""
    flat = frames.reshape(frames.shape[0] * frames.shape[1], -1)
    firsts, slots = [], []
    for frame in flat:
        match = [slot for slot, first in enumerate(firsts) if np.array_equal(flat[first], frame)]
        if not match:
            firsts.append(len(slots))
            match = [len(firsts) - 1]
        slots.append(match[0])
    return firsts, np.array(slots).reshape(frames.shape[:2])


def _windows(episode, ends, per_row):
    """Rows of an ordered pass: the windows ending at ``ends``, frame 0 before the start."""
    times = np.asarray(ends)[:, None] - per_row + 1 + np.arange(per_row)
    return episode[np.clip(times, 0, None)]


def test_matches_a_loop_and_rebuilds_every_frame():
    rng = np.random.default_rng(0)
    episode = rng.integers(0, 256, (9, 2, 4, 4, 3), dtype=np.uint8)
    episode[5] = episode[3]            # a still robot renders equal frames: found by content
    frames = _windows(episode, [0, 1, 7, 8], per_row=5)
    source, index = distinct_frames(frames, capacity=10)
    firsts, slots = _reference_slots(frames)
    assert source.dtype == index.dtype == np.int32 and source.shape == (10,) and index.shape == (4, 5)
    np.testing.assert_array_equal(source[:len(firsts)], firsts)
    np.testing.assert_array_equal(source[len(firsts):], firsts[0])  # unused slots repeat the first
    np.testing.assert_array_equal(index, slots)
    flat = frames.reshape(20, *frames.shape[2:])
    np.testing.assert_array_equal(flat[source][index], frames)
    # frames 0 (x5, padding), 1, 3 (= 5), 4, 6, 7, 8: 7 distinct of 20
    assert len(firsts) == 7


def test_over_capacity_is_none_and_no_inputs():
    frames = np.arange(2 * 3 * 2, dtype=np.uint8).reshape(2, 3, 2, 1)  # 6 distinct frames
    assert distinct_frames(frames, capacity=5) is None
    assert distinct_inputs(frames, 0, True, ordered=True) == {}  # capacity 2 + 3 - 1 = 4
    assert distinct_frames(frames, capacity=6) is not None


def test_process_index_gives_global_indices():
    rng = np.random.default_rng(1)
    frames = _windows(rng.integers(0, 256, (6, 1, 2, 2, 3), dtype=np.uint8), [3, 4], per_row=3)
    local_source, local_index = distinct_frames(frames, capacity=4)
    source, index = distinct_frames(frames, capacity=4, process_index=2)
    np.testing.assert_array_equal(source, local_source + 2 * 2 * 3)   # rows of process 2 start at 2 * B
    np.testing.assert_array_equal(index, local_index + 2 * 4)          # its slots at 2 * capacity
    three = _windows(rng.integers(0, 256, (6, 1, 2, 2, 3), dtype=np.uint8), [3, 4, 5], per_row=3)
    inputs = distinct_inputs(three, 0, False, ordered=True, multiple=3)
    assert inputs["window_source"].shape == (6,) and inputs["window_index"].shape == (3, 3)  # 5 -> 6
    with pytest.raises(ValueError, match="one process only"):
        distinct_inputs(frames, 0, False, ordered=False, process_index=1)


def test_each_tower_gets_its_frames():
    """The VLM tower's entries index the window frames[:, D:], the branch's all H + D frames;
    a batch of consecutive windows rebuilds both exactly at the ordered-pass capacities."""
    rng = np.random.default_rng(2)
    episode = rng.integers(0, 256, (12, 2, 3, 3, 3), dtype=np.uint8)
    frames = _windows(episode, [5, 6, 7, 8], per_row=6)              # H = 4, D = 2
    inputs = distinct_inputs(frames, 2, True, ordered=True)
    window = frames[:, 2:]
    assert inputs["window_source"].shape == (4 + 4 - 1,) and inputs["frame_source"].shape == (4 + 6 - 1,)
    np.testing.assert_array_equal(window.reshape(16, *window.shape[2:])[inputs["window_source"]][inputs["window_index"]],
                                  window)
    np.testing.assert_array_equal(frames.reshape(24, *frames.shape[2:])[inputs["frame_source"]][inputs["frame_index"]],
                                  frames)
    assert set(distinct_inputs(frames, 2, False, ordered=True)) == set(WINDOW_FRAME_KEYS)


def test_training_capacity_is_the_smallest_rung_that_holds_the_count():
    """Shuffled pairs (shift 1..H-1): the capacity is the smallest of ``training_capacities``
    (3/4 and 7/8 of every frame, rounded up to the shards) holding the batch's count; {} above
    them (every frame)."""
    assert training_capacities(64) == (48, 56) and training_capacities(96) == (72, 84)
    assert training_capacities(64, multiple=5) == (50, 60) and training_capacities(4) == (3,)
    assert training_capacities(1) == ()
    rng = np.random.default_rng(3)
    episode = rng.integers(0, 256, (80, 1, 2, 2, 3), dtype=np.uint8)
    ends = [10, 13, 25, 26, 40, 47, 55, 56]                           # 4 pairs, shifts 3, 1, 7, 1
    frames = _windows(episode, ends, per_row=8)
    count = len(_reference_slots(frames)[0])
    assert count == 8 * 4 + 3 + 1 + 7 + 1                             # 44 of 64
    inputs = distinct_inputs(frames, 0, False, ordered=False)
    assert inputs["window_source"].shape == (48,)
    np.testing.assert_array_equal(frames.reshape(64, *frames.shape[2:])[inputs["window_source"]][inputs["window_index"]],
                                  frames)
    assert distinct_inputs(frames, 0, False, ordered=False, multiple=5)["window_source"].shape == (50,)
    wider = _windows(episode, [10, 17, 25, 32, 40, 47, 60, 67], per_row=8)   # shifts 7, 7, 7, 7: 60 of 64
    assert len(_reference_slots(wider)[0]) == 60 and distinct_inputs(wider, 0, False, ordered=False) == {}
    middle = _windows(episode, [10, 17, 25, 32, 40, 47, 60, 62], per_row=8)  # shifts 7, 7, 7, 2: 55
    assert distinct_inputs(middle, 0, False, ordered=False)["window_source"].shape == (56,)
    unshared = _windows(episode, [7, 15, 23, 31, 39], per_row=8)     # 40 distinct of 40: no saving
    assert distinct_inputs(unshared, 0, False, ordered=False) == {}


def test_capacity_and_errors():
    assert ordered_pass_capacity(8, 12) == 19
    assert ordered_pass_capacity(8, 12, multiple=4) == 20
    with pytest.raises(ValueError, match="multiple=0"):
        ordered_pass_capacity(8, 12, multiple=0)
    with pytest.raises(ValueError, match=r"\[B, F, \.\.\.\]"):
        distinct_frames(np.zeros((4, 3), np.uint8), capacity=4)
    with pytest.raises(ValueError, match="capacity"):
        distinct_frames(np.zeros((1, 2, 3), np.uint8), capacity=0)
    with pytest.raises(ValueError, match="D = 3"):
        distinct_inputs(np.zeros((1, 3, 2, 2), np.uint8), 3, True, ordered=True)
