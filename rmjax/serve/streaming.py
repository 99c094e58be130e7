"""Streaming monitors over a bundle: one frame per camera in, the monitor's answer out.

``StreamingMonitor`` is the deployment path: each new frame goes through ``encode_frame``
once (both vision towers), C_phi runs once for the new timestep's pair (j - delta, j), and the
per-step cost is the LLM pass over the cached tokens of the last H timesteps
(``readout_step``)::

  monitor = StreamingMonitor.load(BUNDLE)         # verifies, loads, compiles (warm-up call)
  monitor.reset("pick up the red block")
  out = monitor.step({"front": frame_uint8_hw3, "wrist": ...})
  out == {"timestep": 0, "phase": "reach", "phase_probs": [K floats, bundle.phases order],
          "p_fail": 0.03, "p_comp": 0.01, "latency_ms": 4.2}

The answer at timestep t is the final readout of the window ending at t, the offline
evaluator's prediction at t: before the episode has H frames the window is left-padded with
copies of frame 0 (masked out of the VLM), as ``rmjax.data.pipeline`` pads it.

``WindowMonitor`` has the same interface but recomputes the whole window every step
(``window_step``, the monitor's one-shot forward): the reference for the equality test and
the baseline of ``benchmarks/serving_latency.py``.

Invalid frames (camera set, shape, dtype) raise ``FrameError`` before any state changes;
several monitors may share one ``Bundle`` (its lock serialises the model calls).
"""

from __future__ import annotations

import abc
import collections
import threading
import time
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np

from rmjax.serve.bundle import Bundle, load_bundle


class FrameError(ValueError):
    """Frames a monitor cannot take (wrong camera set, shape or dtype); no state was changed."""


class SessionError(RuntimeError):
    """A step before ``reset(instruction)``."""


def check_frames(frames: Any, cameras: tuple[str, ...], image_hw: tuple[int, int]) -> np.ndarray:
    """``{camera: uint8 [h, w, 3]}`` with exactly ``cameras`` -> ``uint8 [C, h, w, 3]`` in camera order."""
    if not isinstance(frames, Mapping):
        raise FrameError(f"frames must be a dict camera -> uint8 [h, w, 3] array, got {type(frames).__name__}")
    missing, unknown = sorted(set(cameras) - set(frames)), sorted(set(frames) - set(cameras))
    if missing or unknown:
        raise FrameError(f"frames have cameras {sorted(frames)}; the bundle needs exactly {list(cameras)}"
                         + (f" (missing {missing})" if missing else "") + (f" (unknown {unknown})" if unknown else ""))
    expected = (*image_hw, 3)
    stacked = []
    for camera in cameras:
        frame = frames[camera]
        if not isinstance(frame, np.ndarray):
            raise FrameError(f"camera {camera!r}: expected a NumPy uint8 array, got {type(frame).__name__}")
        if frame.dtype != np.uint8:
            raise FrameError(f"camera {camera!r}: dtype {frame.dtype}, expected uint8 RGB in [0, 255]")
        if frame.shape != expected:
            raise FrameError(f"camera {camera!r}: shape {tuple(frame.shape)}, expected {expected} (h, w, RGB)")
        stacked.append(frame)
    return np.stack(stacked)


class _Session(abc.ABC):
    """Instruction, step count, prompt inputs per number of valid steps, frame checks; the
    subclasses say how the window's outputs are computed and what they cache."""

    def __init__(self, bundle: Bundle):
        self.bundle = bundle
        self.instruction: str | None = None
        self.num_steps = 0
        self.last_prediction: dict | None = None
        self.last_window: dict[str, np.ndarray] | None = None
        self._prompts: dict[int, tuple] = {}
        self._lock = threading.Lock()

    @classmethod
    def load(cls, path: str, **kwargs):
        """Loads (and verifies) the bundle at ``path`` and returns a monitor over it."""
        return cls(load_bundle(path), **kwargs)

    def reset(self, instruction: str) -> None:
        """Starts a new episode with ``instruction`` (drops every frame seen so far)."""
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError(f"instruction must be a non-empty string, got {instruction!r}")
        window = self.bundle.window
        prompts = {}
        for valid in range(1, window + 1):  # pad_mask of a window with `valid` real steps at its end
            pad_mask = (np.arange(window) >= window - valid)[None]
            encoded = self.bundle.encoder.encode([instruction], pad_mask)
            prompts[valid] = tuple(jnp.asarray(encoded[key]) for key in ("input_ids", "attention_mask",
                                                                             "position_ids"))
        with self._lock:
            self.instruction, self._prompts = instruction, prompts
            self.num_steps, self.last_prediction, self.last_window = 0, None, None
            self._reset_cache()

    def step(self, frames: Mapping[str, np.ndarray]) -> dict:
        """One frame per camera at the next timestep -> the monitor's prediction (module docstring)."""
        start = time.perf_counter()
        stacked = check_frames(frames, self.bundle.cameras, self.bundle.image_hw)
        with self._lock:
            if self.instruction is None:
                raise SessionError("call reset(instruction) before step(frames)")
            timestep = self.num_steps
            prompt = self._prompts[min(timestep + 1, self.bundle.window)]
            outputs, commit = self._predict(stacked, timestep, prompt)
            window = {key: np.asarray(value)[0] for key, value in outputs.items()}   # [H, ...]
            commit()
            self.num_steps = timestep + 1
            probs = window["phase_probs"][-1]
            self.last_window = window
            self.last_prediction = {
                "timestep": timestep,
                "phase": self.bundle.phases[int(np.argmax(probs))],
                "phase_probs": [float(p) for p in probs],
                "p_fail": float(window["p_fail"][-1]),
                "p_comp": float(window["p_comp"][-1]),
                "latency_ms": 1000.0 * (time.perf_counter() - start),
            }
            return dict(self.last_prediction)

    def state(self) -> dict:
        """JSON-able session state: instruction, steps seen, last prediction."""
        with self._lock:
            return {"instruction": self.instruction, "num_steps": self.num_steps,
                    "last_prediction": None if self.last_prediction is None else dict(self.last_prediction)}

    def _window_timesteps(self, timestep: int) -> list[int]:
        """Timesteps of the window ending at ``timestep``, clamped at 0 (left padding = frame 0)."""
        window = self.bundle.window
        return [max(timestep - window + 1 + i, 0) for i in range(window)]

    @abc.abstractmethod
    def _reset_cache(self) -> None:
        """Drops every cached frame / encoding."""

    @abc.abstractmethod
    def _predict(self, frames: np.ndarray, timestep: int, prompt: tuple):
        """``frames uint8 [C, h, w, 3]`` at ``timestep`` -> (outputs of the window ending there,
        a callback that commits the cache update; not called if anything fails)."""


class StreamingMonitor(_Session):
    """Per-frame caching monitor (module docstring). ``warm_up`` compiles at construction."""

    def __init__(self, bundle: Bundle, *, warm_up: bool = True):
        super().__init__(bundle)
        self._records: collections.OrderedDict[int, dict] = collections.OrderedDict()
        if warm_up:
            self.warm_up()

    def warm_up(self) -> None:
        """Compiles the per-frame and per-step functions with one call on zeros (no state change)."""
        frame = np.zeros((len(self.bundle.cameras), *self.bundle.image_hw, 3), np.uint8)
        record = self._encode(frame, None)
        prompt = tuple(jnp.zeros(aval.shape, aval.dtype) for aval in self.bundle.input_avals("readout_step")[-3:])
        np.asarray(self._readout([record] * self.bundle.window, prompt)["p_fail"])

    def _reset_cache(self) -> None:
        self._records.clear()

    def _encode(self, frame: np.ndarray, earlier: dict | None) -> dict:
        """Both towers on one frame, and C_phi on the pair (``earlier`` or the frame itself, frame)."""
        record = dict(self.bundle.call("encode_frame", frame))
        if self.bundle.use_branch:
            earlier_tokens = record["branch_tokens"] if earlier is None else earlier["branch_tokens"]
            record.update(self.bundle.call("encode_pair", earlier_tokens, record["branch_tokens"]))
        return record

    def _readout(self, records: list[dict], prompt: tuple) -> dict:
        """``readout_step`` over the cached encodings of the window's timesteps (one dispatch)."""
        exported = self.bundle.exported["readout_step"]
        placeholders = self.bundle.input_avals("readout_step")[2:4]
        use_branch = self.bundle.use_branch

        def readout(params, records, prompt):
            stack = lambda key: jnp.stack([record[key] for record in records])  # noqa: E731
            deepstack = tuple(jnp.stack([record["vlm_deepstack"][level] for record in records])
                              for level in range(len(records[0]["vlm_deepstack"])))
            context = (stack("context_tokens"), stack("summary")) if use_branch else \
                tuple(jnp.zeros(aval.shape, aval.dtype) for aval in placeholders)
            return exported.call(params, stack("vlm_tokens"), deepstack, *context, *prompt)

        return self.bundle.call_with("streaming_readout", readout, tuple(records), tuple(prompt))

    def _predict(self, frames, timestep, prompt):
        delta = self.bundle.context_delta
        earlier = self._records.get(timestep - delta) if timestep >= delta else self._records.get(0)
        record = self._encode(frames, earlier)     # timestep 0: earlier is None -> pair (frame 0, frame 0)
        records = {**self._records, timestep: record}
        outputs = self._readout([records[t] for t in self._window_timesteps(timestep)], prompt)
        keep = {0} | set(range(timestep - max(self.bundle.window, delta + 1) + 1, timestep + 1))

        def commit():
            self._records[timestep] = record
            for old in [t for t in self._records if t not in keep]:
                del self._records[old]

        return outputs, commit


class WindowMonitor(_Session):
    """Recomputes the whole ``[H + D]`` window every step (``window_step``): reference and baseline."""

    def __init__(self, bundle: Bundle, *, warm_up: bool = True):
        super().__init__(bundle)
        self._frames: dict[int, np.ndarray] = {}
        if warm_up:
            inputs = tuple(jnp.zeros(aval.shape, aval.dtype) for aval in self.bundle.input_avals("window_step"))
            np.asarray(self.bundle.call("window_step", *inputs)["p_fail"])

    def _reset_cache(self) -> None:
        self._frames = {}

    def _predict(self, frames, timestep, prompt):
        span = self.bundle.window + self.bundle.context_delta
        history = {**self._frames, timestep: frames}
        times = [max(timestep - span + 1 + i, 0) for i in range(span)]
        window = np.stack([history[t] for t in times])[None]          # [1, H + D, C, h, w, 3]
        outputs = self.bundle.call("window_step", window, *prompt)
        keep = {0} | set(times)

        def commit():
            self._frames = {t: frame for t, frame in history.items() if t in keep}

        return outputs, commit
