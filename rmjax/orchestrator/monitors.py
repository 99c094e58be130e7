"""Monitor clients for the orchestrator: the bundle in process, or the HTTP service.

Both expose ``spec`` (what the monitor expects: cameras, frame size, phase vocabulary),
``reset(instruction)``, ``step(frames) -> graph.Prediction`` (``latency_ms`` is the wall time the
caller waited, transport included) and ``close()``. ``check_compatible`` refuses a monitor
whose cameras, frame size or vocabulary do not match what the simulator renders and what the
task graphs need, before any trial runs.

The HTTP client sends frames raw (``{"data": base64, "shape", "dtype"}``), so the service sees
the same uint8 arrays as the in-process monitor and answers with the same numbers.
"""

from __future__ import annotations

import base64
import dataclasses
import http.client
import json
import time
import urllib.parse
from collections.abc import Iterable, Mapping

import numpy as np

from rmjax.orchestrator.graph import Prediction
from rmjax.serve.streaming import StreamingMonitor


class IncompatibleMonitor(ValueError):
    """The monitor cannot watch this simulator / these tasks (the message names the mismatch)."""


class MonitorError(RuntimeError):
    """The monitor service answered a request with an error."""


@dataclasses.dataclass(frozen=True)
class MonitorSpec:
    """What a monitor takes and answers: camera names, ``(h, w)`` of its frames, phase names."""

    cameras: tuple[str, ...]
    image_hw: tuple[int, int]
    phases: tuple[str, ...]


def check_compatible(spec: MonitorSpec, cameras: Iterable[str], image_hw: tuple[int, int],
                     task_phases: Mapping[str, Iterable[str]], source: str = "the monitor") -> None:
    """Raises ``IncompatibleMonitor`` unless ``spec`` fits the simulator and the tasks.

    Args:
      spec: the monitor's spec.
      cameras: the simulator's camera names; image_hw: the size it renders.
      task_phases: task -> the phases its graph advances on (all must be in the vocabulary).
      source: how to name the monitor in the message (e.g. the bundle path).
    """
    problems = []
    cameras = tuple(cameras)
    if set(spec.cameras) != set(cameras):
        problems.append(f"cameras {list(spec.cameras)} vs the simulator's {list(cameras)}")
    if tuple(spec.image_hw) != tuple(image_hw):
        problems.append(f"image size {list(spec.image_hw)} vs the simulator's {list(image_hw)}")
    for task, phases in task_phases.items():
        missing = [p for p in phases if p not in spec.phases]
        if missing:
            problems.append(f"task {task!r} needs phases {missing} absent from the vocabulary {list(spec.phases)}")
    if problems:
        raise IncompatibleMonitor(f"{source} does not match the simulator: " + "; ".join(problems))


class InProcessMonitor:
    """A ``StreamingMonitor`` over a loaded bundle, in this process."""

    def __init__(self, monitor: StreamingMonitor):
        self._monitor = monitor
        bundle = monitor.bundle
        self.spec = MonitorSpec(tuple(bundle.cameras), tuple(bundle.image_hw), tuple(bundle.phases))
        self.source = bundle.path

    def reset(self, instruction: str) -> None:
        self._monitor.reset(instruction)

    def step(self, frames: Mapping[str, np.ndarray]) -> Prediction:
        start = time.perf_counter()
        out = self._monitor.step(frames)
        return Prediction(out["phase"], out["p_fail"], out["p_comp"], 1000.0 * (time.perf_counter() - start),
                          out["frame_change"])

    def close(self) -> None:
        pass


class HTTPMonitor:
    """A client of ``rmjax.serve.http`` at ``url`` (one session per ``reset``, kept-alive connection)."""

    def __init__(self, url: str, timeout_s: float = 60.0):
        parsed = urllib.parse.urlparse(url)
        if parsed.scheme != "http" or not parsed.hostname:
            raise ValueError(f"monitor URL must be http://host:port, got {url!r}")
        self.source = url
        self._connection = http.client.HTTPConnection(parsed.hostname, parsed.port or 80, timeout=timeout_s)
        self._session: str | None = None
        health = self._request("GET", "/health")
        self.spec = MonitorSpec(tuple(health["cameras"]), tuple(health["image_hw"]), tuple(health["phases"]))

    def _request(self, method: str, path: str, body: dict | None = None) -> dict:
        payload = None if body is None else json.dumps(body).encode("utf-8")
        headers = {"Content-Type": "application/json"} if payload is not None else {}
        try:
            self._connection.request(method, path, body=payload, headers=headers)
            response = self._connection.getresponse()
            answer = json.loads(response.read())
        except (OSError, http.client.HTTPException, json.JSONDecodeError):
            self._connection.close()   # the next request reconnects
            raise
        if response.status >= 400:
            raise MonitorError(f"{method} {self.source}{path}: {response.status} {answer.get('error', answer)}")
        return answer

    def reset(self, instruction: str) -> None:
        self._drop_session()
        self._session = self._request("POST", "/sessions", {"instruction": instruction})["session_id"]

    def step(self, frames: Mapping[str, np.ndarray]) -> Prediction:
        if self._session is None:
            raise MonitorError("call reset(instruction) before step(frames)")
        start = time.perf_counter()
        body = {"frames": {camera: {"data": base64.b64encode(np.ascontiguousarray(frame).tobytes()).decode("ascii"),
                                    "shape": list(frame.shape), "dtype": str(frame.dtype)}
                           for camera, frame in frames.items()}}
        out = self._request("POST", f"/sessions/{self._session}/frames", body)
        return Prediction(out["phase"], out["p_fail"], out["p_comp"], 1000.0 * (time.perf_counter() - start),
                          out.get("frame_change"))

    def _drop_session(self) -> None:
        if self._session is not None:
            self._request("DELETE", f"/sessions/{self._session}")
            self._session = None

    def close(self) -> None:
        try:
            self._drop_session()
        finally:
            self._connection.close()
