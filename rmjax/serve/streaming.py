"""Streaming monitors over a bundle: one frame per camera in, the monitor's answer out.

``StreamingMonitor`` is the deployment path: a session's cached encodings of its window live
on the device (``rmjax.serve.steps.stream_step``'s state); each step encodes the new frame
once (both towers), runs C_phi once for its pair (j - delta, j) and the decoder over the
cached tokens for the final readout, in one device call::

  monitor = StreamingMonitor.load(BUNDLE)         # verifies, loads, compiles (warm-up call)
  monitor.reset("pick up the red block")
  out = monitor.step({"front": frame_uint8_hw3, "wrist": ...})   # any frame size: resized
  out == {"timestep": 0, "phase": "reach", "phase_probs": [K floats, bundle.phases order],
          "p_fail": 0.03, "p_comp": 0.01, "frame_change": None, "latency_ms": 4.2}
  # frame_change: mean |frame t - frame t-1| of the (resized) input frames in intensity levels,
  #   None at timestep 0 (rmjax.evaluation.motion)
  # + "alarm": bool when the bundle carries an operating point: the run's calibrated k-of-n rule
  #   over this episode's p_fail so far, OR'ed with its phase-progress alarm (the predicted phase
  #   back below the one reached, for the instruction's phase order) and its stillness alarm
  #   (the frames unchanged for a number of steps) where the point has them
  #   (rmjax.evaluation.calibration.AlarmState); step(frames, arm_command=|the arm's command
  #   behind these frames|) applies the stillness alarm's motion gate (a frame the arm was not
  #   asked to move in is never still), without it every frame counts
  # + "done": bool when that operating point has a completion rule: p_comp >= its threshold at
  #   each of the last `steps` steps (calibration.calibrate_completion)

The answer at timestep t is the final readout of the window ending at t, the offline
evaluator's prediction at t: before the episode has H frames the window is left-padded with
copies of frame 0 (masked out of the VLM), as ``rmjax.data.pipeline`` pads it. Frames of
another size than the bundle's are resized with the training pipeline's resize
(``rmjax.serve.frames.resize_frame``).

Many sessions share one bundle through an engine: ``DirectEngine`` runs each step as its own
device call (optionally under one global lock: the pre-batching service, kept as the
benchmark's baseline); ``BatchingEngine`` gathers the steps of different sessions arriving
within ``max_wait_s`` into one ``Bundle.step_batch`` call (up to ``bundle.max_batch``).

``WindowMonitor`` has the same interface but recomputes the whole window every step
(``window_step``, the monitor's one-shot forward): the reference for the equality test and
the baseline of ``benchmarks/serving_latency.py``.

Invalid frames (camera set, shape, dtype) raise ``FrameError`` and an instruction longer than
the prompt's ``max_instruction_tokens`` raises ``InstructionError``, before any state changes.
"""

from __future__ import annotations

import abc
import collections
import concurrent.futures
import queue
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from rmjax.evaluation import motion
from rmjax.evaluation.calibration import AlarmState, completion_rule
from rmjax.models.prompt import user_turn
from rmjax.serve.bundle import Bundle, load_bundle
from rmjax.serve.frames import resize_frame

MAX_INSTRUCTION_CHARS = 4096   # refused before tokenising (a tokenizer's cost grows with the text)


class FrameError(ValueError):
    """Frames a monitor cannot take (wrong camera set, shape or dtype); no state was changed."""


class SessionError(RuntimeError):
    """A step before ``reset(instruction)``."""


class InstructionError(ValueError):
    """An instruction that is empty or longer than the bundle's prompt allows (never truncated)."""


def check_frames(frames: Any, cameras: tuple[str, ...], image_hw: tuple[int, int]) -> np.ndarray:
    """``{camera: uint8 [h, w, 3]}`` with exactly ``cameras`` (any h, w) -> ``uint8 [C, *image_hw, 3]``
    in camera order, each resized with the training pipeline's resize."""
    if not isinstance(frames, Mapping):
        raise FrameError(f"frames must be a dict camera -> uint8 [h, w, 3] array, got {type(frames).__name__}")
    missing, unknown = sorted(set(cameras) - set(frames)), sorted(set(frames) - set(cameras))
    if missing or unknown:
        raise FrameError(f"frames have cameras {sorted(map(str, frames))[:8]}; the bundle needs exactly "
                         f"{list(cameras)}" + (f" (missing {missing})" if missing else "")
                         + (f" (unknown {unknown[:8]})" if unknown else ""))
    for camera in cameras:
        frame = frames[camera]
        if not isinstance(frame, np.ndarray):
            raise FrameError(f"camera {camera!r}: expected a NumPy uint8 array, got {type(frame).__name__}")
        if frame.dtype != np.uint8:
            raise FrameError(f"camera {camera!r}: dtype {frame.dtype}, expected uint8 RGB in [0, 255]")
        if frame.ndim != 3 or frame.shape[-1] != 3 or min(frame.shape[:2]) < 1:
            raise FrameError(f"camera {camera!r}: shape {tuple(frame.shape)}, expected (h, w, 3) RGB")
    return np.stack([resize_frame(frames[camera], image_hw) for camera in cameras])


class Prompts:
    """Per instruction, the prompt inputs of a window with 1..H valid steps (host NumPy), in a
    bounded LRU shared by the sessions of one bundle; checks the instruction's length."""

    def __init__(self, bundle: Bundle, capacity: int = 256):
        self.bundle, self.capacity = bundle, capacity
        self._cache: collections.OrderedDict[str, dict[int, tuple]] = collections.OrderedDict()
        self._lock = threading.Lock()

    @property
    def max_tokens(self) -> int:
        return self.bundle.encoder.layout.max_instruction_tokens

    def check(self, instruction: Any) -> str:
        """The instruction if the prompt holds it; ``InstructionError`` naming the limit otherwise."""
        if not isinstance(instruction, str) or not instruction.strip():
            raise InstructionError(f"instruction must be a non-empty string, got {str(instruction)[:40]!r}")
        if len(instruction) > MAX_INSTRUCTION_CHARS:
            raise InstructionError(f"instruction of {len(instruction)} characters exceeds {MAX_INSTRUCTION_CHARS}; "
                                   f"the prompt holds at most {self.max_tokens} tokens (max_instruction_tokens)")
        count = len(self.bundle.encoder.tokenizer.encode(user_turn(instruction)))
        if count > self.max_tokens:
            raise InstructionError(f"instruction is {count} tokens; the bundle's prompt holds at most "
                                   f"{self.max_tokens} (max_instruction_tokens): shorten it (it is never truncated)")
        return instruction

    def get(self, instruction: str) -> dict[int, tuple]:
        """``{valid: (input_ids [L], attention_mask [L], position_ids [3, L])}`` for valid = 1..H."""
        with self._lock:
            if instruction in self._cache:
                self._cache.move_to_end(instruction)
                return self._cache[instruction]
        self.check(instruction)
        window = self.bundle.window
        prompts = {}
        for valid in range(1, window + 1):  # pad_mask of a window with `valid` real steps at its end
            encoded = self.bundle.encoder.encode([instruction], (np.arange(window) >= window - valid)[None])
            prompts[valid] = tuple(encoded[key][0] for key in ("input_ids", "attention_mask", "position_ids"))
        with self._lock:
            self._cache[instruction] = prompts
            while len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
        return prompts


class DirectEngine:
    """One device call per step; with ``lock``, one call at a time across every session (the
    service before batching)."""

    def __init__(self, bundle: Bundle, lock: threading.Lock | None = None):
        self.bundle, self.lock = bundle, lock

    def run(self, state, frames: np.ndarray, first: bool, prompt: tuple, session: int = 0):
        """One session's step -> ``(outputs {phase_probs [K], p_fail, p_comp}, new state)``."""
        def call():
            return self.bundle.step_batch([state], frames[None], np.asarray([first]), tuple(x[None] for x in prompt))

        if self.lock is None:
            outputs, new = call()
        else:
            with self.lock:
                outputs, new = call()
        return {key: value[0] for key, value in outputs.items()}, new[0]

    def close(self) -> None:
        pass


class BatchingEngine:
    """Steps of different sessions batched into one device call (module docstring).

    A worker thread takes the first waiting step, then waits at most ``max_wait_s`` for more
    (only while other sessions stepped within the last second, so a lone session never
    waits), up to ``max_batch`` (default ``bundle.max_batch``), and runs them together.
    ``close()`` finishes every step already submitted, then stops the thread.
    """

    def __init__(self, bundle: Bundle, *, max_wait_s: float = 0.002, max_batch: int | None = None):
        self.bundle, self.max_wait_s = bundle, float(max_wait_s)
        self.max_batch = min(int(max_batch or bundle.max_batch), bundle.max_batch)
        self._queue: queue.Queue = queue.Queue()
        self._recent: dict[int, float] = {}
        self._recent_lock = threading.Lock()
        self._closed = threading.Event()
        self.calls = self.steps = 0            # device calls and steps served (for /health)
        self._thread = threading.Thread(target=self._loop, name="rmjax-batcher", daemon=True)
        self._thread.start()

    def run(self, state, frames: np.ndarray, first: bool, prompt: tuple, session: int = 0):
        """As ``DirectEngine.run``; ``session`` identifies the caller (sessions in flight decide
        whether waiting for more steps is worth it)."""
        if self._closed.is_set():
            raise RuntimeError("the batching engine is closed (the service is shutting down)")
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self._recent_lock:
            self._recent[session] = time.monotonic()
        self._queue.put((future, state, frames, first, prompt))
        return future.result()

    def _active(self) -> int:
        """Sessions that submitted a step within the last second."""
        now = time.monotonic()
        with self._recent_lock:
            for key in [key for key, when in self._recent.items() if now - when > 1.0]:
                del self._recent[key]
            return len(self._recent)

    def _gather(self, first_item) -> list:
        batch = [first_item]
        deadline = time.monotonic() + self.max_wait_s
        while len(batch) < self.max_batch:
            try:
                batch.append(self._queue.get_nowait())
                continue
            except queue.Empty:
                pass
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._active() <= len(batch):
                break
            try:
                batch.append(self._queue.get(timeout=remaining))
            except queue.Empty:
                break
        return batch

    def _loop(self) -> None:
        while not (self._closed.is_set() and self._queue.empty()):
            try:
                item = self._queue.get(timeout=0.05)
            except queue.Empty:
                continue
            batch = self._gather(item)
            try:
                outputs, new = self.bundle.step_batch(
                    [entry[1] for entry in batch], np.stack([entry[2] for entry in batch]),
                    np.asarray([entry[3] for entry in batch]),
                    tuple(np.stack([entry[4][k] for entry in batch]) for k in range(3)))
            except Exception as error:  # every waiting step gets the error
                for entry in batch:
                    entry[0].set_exception(error)
                continue
            self.calls, self.steps = self.calls + 1, self.steps + len(batch)
            for row, entry in enumerate(batch):
                entry[0].set_result(({key: value[row] for key, value in outputs.items()}, new[row]))

    def close(self, timeout: float = 30.0) -> None:
        self._closed.set()
        self._thread.join(timeout)


class _Session(abc.ABC):
    """Instruction, step count, prompt inputs per number of valid steps, frame checks; the
    subclasses say how the window's outputs are computed and what they cache."""

    def __init__(self, bundle: Bundle, prompts: Prompts | None = None):
        self.bundle = bundle
        self.prompts = prompts or Prompts(bundle)
        self.instruction: str | None = None
        self.num_steps = 0
        self.last_prediction: dict | None = None
        self._last_frames: np.ndarray | None = None      # uint8 [C, h, w, 3] of the last step
        self._prompts: dict[int, tuple] = {}
        self._lock = threading.Lock()
        self._alarm = AlarmState(bundle.operating_point) if bundle.operating_point else None
        completion = (bundle.operating_point or {}).get("completion")
        self._done = AlarmState(completion_rule(completion)) if completion else None

    @classmethod
    def load(cls, path: str, **kwargs):
        """Loads (and verifies) the bundle at ``path`` and returns a monitor over it."""
        return cls(load_bundle(path), **kwargs)

    def reset(self, instruction: str) -> None:
        """Starts a new episode with ``instruction`` (drops every frame seen so far);
        ``InstructionError`` if it is empty or longer than the prompt holds."""
        prompts = self.prompts.get(self.prompts.check(instruction))
        with self._lock:
            self.instruction, self._prompts = instruction, prompts
            self.num_steps, self.last_prediction, self._last_frames = 0, None, None
            self._reset_cache()
            if self._alarm is not None:
                self._alarm.reset(instruction)
            if self._done is not None:
                self._done.reset()

    def step(self, frames: Mapping[str, np.ndarray], arm_command: float | None = None) -> dict:
        """One frame per camera at the next timestep -> the monitor's prediction (module docstring);
        ``arm_command``: |the arm's command| behind these frames (the alarm's motion gate)."""
        if arm_command is not None and not float(arm_command) >= 0:   # NaN fails too; +inf: no command behind
            raise FrameError(f"arm_command must be a number >= 0, got {arm_command!r}")
        start = time.perf_counter()
        stacked = check_frames(frames, self.bundle.cameras, self.bundle.image_hw)
        with self._lock:
            if self.instruction is None:
                raise SessionError("call reset(instruction) before step(frames)")
            timestep = self.num_steps
            prompt = self._prompts[min(timestep + 1, self.bundle.window)]
            outputs, commit = self._predict(stacked, timestep, prompt)
            commit()
            self.num_steps = timestep + 1
            change = None if self._last_frames is None else motion.frame_change(self._last_frames, stacked)
            self._last_frames = stacked
            probs = np.asarray(outputs["phase_probs"])
            self.last_prediction = {
                "timestep": timestep,
                "phase": self.bundle.phases[int(np.argmax(probs))],
                "phase_probs": [float(p) for p in probs],
                "p_fail": float(outputs["p_fail"]),
                "p_comp": float(outputs["p_comp"]),
                "frame_change": change,
                "latency_ms": 1000.0 * (time.perf_counter() - start),
            }
            if self._alarm is not None:
                self.last_prediction["alarm"] = self._alarm.update(
                    self.last_prediction["p_fail"], self.last_prediction["phase"], change, arm_command)
            if self._done is not None:
                self.last_prediction["done"] = self._done.update(self.last_prediction["p_comp"])
            return dict(self.last_prediction)

    def state(self) -> dict:
        """JSON-able session state: instruction, steps seen, last prediction."""
        with self._lock:
            return {"instruction": self.instruction, "num_steps": self.num_steps,
                    "last_prediction": None if self.last_prediction is None else dict(self.last_prediction)}

    @abc.abstractmethod
    def _reset_cache(self) -> None:
        """Drops every cached frame / encoding."""

    @abc.abstractmethod
    def _predict(self, frames: np.ndarray, timestep: int, prompt: tuple):
        """``frames uint8 [C, h, w, 3]`` at ``timestep`` -> (the final readout's outputs
        ``{phase_probs [K], p_fail, p_comp}``, a callback that commits the cache update; not
        called if anything fails)."""


class StreamingMonitor(_Session):
    """Per-frame caching monitor (module docstring). ``engine``: how its steps reach the device
    (default a ``DirectEngine`` of its own); ``warm_up`` compiles every batch size at construction."""

    def __init__(self, bundle: Bundle, *, engine=None, prompts: Prompts | None = None, warm_up: bool = True):
        super().__init__(bundle, prompts)
        self.engine = engine or DirectEngine(bundle)
        self._state = bundle.initial_state
        if warm_up:
            bundle.warm_up(sizes=(1,))

    def _reset_cache(self) -> None:
        self._state = self.bundle.initial_state

    def _predict(self, frames, timestep, prompt):
        outputs, new_state = self.engine.run(self._state, frames, timestep == 0, prompt, id(self))

        def commit():
            self._state = new_state

        return outputs, commit


class WindowMonitor(_Session):
    """Recomputes the whole ``[H + D]`` window every step (``window_step``): reference and baseline."""

    def __init__(self, bundle: Bundle, *, prompts: Prompts | None = None, warm_up: bool = True):
        super().__init__(bundle, prompts)
        self._frames: dict[int, np.ndarray] = {}
        if warm_up:
            bundle.warm_up(sizes=(), window=True)

    def _reset_cache(self) -> None:
        self._frames = {}

    def _predict(self, frames, timestep, prompt):
        span = self.bundle.window + self.bundle.context_delta
        history = {**self._frames, timestep: frames}
        times = [max(timestep - span + 1 + i, 0) for i in range(span)]
        window = np.stack([history[t] for t in times])[None]          # [1, H + D, C, h, w, 3]
        outputs = self.bundle.window_batch(window, tuple(x[None] for x in prompt))
        keep = {0} | set(times)

        def commit():
            self._frames = {t: frame for t, frame in history.items() if t in keep}

        return {key: value[0, -1] for key, value in outputs.items()}, commit
