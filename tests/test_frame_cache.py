"""rmjax.data.frame_cache.FrameCache: least recently used out first, within its bytes."""

import threading

import numpy as np
import pytest

from rmjax.data.frame_cache import FrameCache


def _frame(value: int, size: int = 100) -> np.ndarray:
    return np.full(size, value, np.uint8)


def test_keeps_the_most_recently_used_frames_within_its_bytes():
    cache = FrameCache(max_bytes=300)
    for key in range(3):
        cache.put(key, _frame(key))
    assert [frame[0] for frame in cache.get([2, 0])] == [2, 0]  # 1 is now the least recently used
    cache.put(3, _frame(3))
    assert [frame is None for frame in cache.get([0, 1, 2, 3])] == [False, True, False, False]
    assert (len(cache), cache.nbytes, cache.hits, cache.misses) == (3, 300, 5, 1)
    cache.put(0, _frame(7, size=50))  # replacing a key recounts its bytes
    assert cache.nbytes == 250 and cache.get([0])[0][0] == 7


def test_frames_are_read_only_and_oversized_ones_are_not_kept():
    cache = FrameCache(max_bytes=300)
    cache.put("a", _frame(1))
    with pytest.raises(ValueError, match="read-only"):
        cache.get(["a"])[0][0] = 9
    cache.put("big", _frame(2, size=301))
    assert cache.get(["big"]) == [None] and len(cache) == 1
    empty = FrameCache(0)
    empty.put("a", _frame(1))
    assert empty.get(["a"]) == [None] and empty.nbytes == 0
    with pytest.raises(ValueError, match="max_bytes -1 < 0"):
        FrameCache(-1)


def test_concurrent_readers_keep_the_byte_count_exact():
    """The pipeline's readers share one cache: puts and gets from several threads."""
    cache = FrameCache(max_bytes=64 * 100)

    def work(offset):
        for step in range(500):
            key = (offset + step) % 200
            if cache.get([key])[0] is None:
                cache.put(key, _frame(key % 256))

    threads = [threading.Thread(target=work, args=(offset,)) for offset in range(0, 200, 50)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert cache.nbytes == 100 * len(cache) <= cache.max_bytes
    assert cache.hits + cache.misses == 4 * 500
