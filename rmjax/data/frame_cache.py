"""Decoded frames kept in host memory between examples: a thread-safe LRU cache bounded in bytes.

Each window of H + D timesteps shows a frame that H + D - 1 other windows show too: an ordered
evaluation pass reads every frame 12 times at H = 8, D = 4, and a Temporal SFT epoch of random
windows about as often. Decoding (PNG/JPEG) is much of the input pipeline's CPU, so the
pipelines decode a frame once and keep it here, keyed by ``(member, episode, camera, step)``;
the least recently used frames go first once ``max_bytes`` is reached (0 keeps nothing).
Cached arrays are read-only: a caller copies (``np.stack``) before changing them.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Hashable, Sequence

import numpy as np


class FrameCache:
    """``key -> uint8 [h, w, 3]`` decoded frames, at most ``max_bytes`` of them (LRU).

    ``hits`` / ``misses`` count the lookups (``get``) since construction."""

    def __init__(self, max_bytes: int):
        if max_bytes < 0:
            raise ValueError(f"FrameCache: max_bytes {max_bytes} < 0")
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self.hits = 0
        self.misses = 0
        self._frames: collections.OrderedDict[Hashable, np.ndarray] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._frames)

    def get(self, keys: Sequence[Hashable]) -> list[np.ndarray | None]:
        """The cached frame of each key, or None (each hit becomes the most recently used)."""
        with self._lock:
            found = [self._frames.get(key) for key in keys]
            for key, frame in zip(keys, found):
                if frame is not None:
                    self._frames.move_to_end(key)
            hit = sum(frame is not None for frame in found)
            self.hits += hit
            self.misses += len(keys) - hit
        return found

    def put(self, key: Hashable, frame: np.ndarray) -> None:
        """Keeps ``frame`` (made read-only) under ``key``, dropping the least recently used
        frames past ``max_bytes``; a frame larger than the whole cache is not kept."""
        if frame.nbytes > self.max_bytes:
            return
        frame.setflags(write=False)
        with self._lock:
            previous = self._frames.pop(key, None)
            if previous is not None:
                self.nbytes -= previous.nbytes
            self._frames[key] = frame
            self.nbytes += frame.nbytes
            while self.nbytes > self.max_bytes:
                _, dropped = self._frames.popitem(last=False)
                self.nbytes -= dropped.nbytes
