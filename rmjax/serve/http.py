"""The monitor as an HTTP/JSON service (stdlib ``http.server``; no new packages).

Endpoints (answers JSON; the schema is served at ``GET /openapi.json``, ``rmjax.serve.openapi``)::

  GET    /health                    {"status", "cameras", "image_hw", "window", "phases", "sessions",
                                     "max_sessions", "session_idle_s", "batching", "limits", ...}
  GET    /openapi.json              the OpenAPI 3.0 document of every request and answer
  POST   /sessions                  {"instruction": "..."}  -> 201 {"session_id": "..."}
  POST   /sessions/<id>/frames      one frame per camera -> the prediction (``?arm_command=X``:
                                    |the arm's command| behind the frames, the alarm's motion gate)
                                    {"session_id", "timestep", "phase", "phase_probs" {name: p},
                                     "p_fail", "p_comp", "frame_change", "latency_ms"}
  GET    /sessions/<id>             {"session_id", "instruction", "num_steps", "last_prediction"}
  DELETE /sessions/<id>             {"deleted": "<id>"}

Frames come as JSON ``{"frames": {camera: FRAME}}`` with FRAME ``{"image": base64 PNG/JPEG}``
or ``{"data": base64 raw bytes, "shape": [h, w, 3], "dtype": "uint8"}``, or as binary
``multipart/form-data``: one part per camera, named by it, ``Content-Type: image/png``,
``image/jpeg`` or ``application/octet-stream; shape="h,w,3"``. Any size and aspect: the
bundle resizes with the training pipeline's resize. The camera list, the frame sizes (from
the image headers or the raw shape) and the limits (``ServiceLimits``) are checked before any
pixel is decoded, and every frame is decoded before a session is touched, so a bad request
leaves every session as it was.

Every malformed request is a 4xx naming the field: 400 malformed (JSON, field, image, shape,
camera set, instruction longer than the prompt: never truncated), 404 unknown session or path,
405 method, 408 body not sent in time, 411 no Content-Length, 413 over a limit (body, frame
pixels, frame bytes), 503 session cap reached / worker pool full / shutting down. A 500 means a
bug in the service (logged) and the server keeps running.

Serving: a fixed pool of ``workers`` threads takes accepted connections from a bounded queue
(full: an immediate 503), sockets have a read timeout and TCP_NODELAY, each answer is written
in one piece (headers and body together: no Nagle / delayed-ACK stall on keep-alive), sessions
expire after ``session_idle_s`` and are capped at ``max_sessions``; steps of different
sessions are batched into one device call (``rmjax.serve.streaming.BatchingEngine``), or, with
``batching=False``, run one at a time under a global lock. ``graceful_shutdown()`` (SIGTERM in
``launch/serve.py``) stops accepting, finishes the requests in flight, then stops.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import logging
import math
import queue
import re
import socket
import threading
import time
import urllib.parse
import uuid
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

import numpy as np

from rmjax.serve import frames as frame_io
from rmjax.serve import openapi
from rmjax.serve.bundle import Bundle
from rmjax.serve.frames import FrameInputError, FrameLimits
from rmjax.serve.streaming import (BatchingEngine, DirectEngine, FrameError, InstructionError, Prompts,
                                   StreamingMonitor)

MAX_SESSION_ID = 64


@dataclasses.dataclass(frozen=True)
class ServiceLimits:
    """Everything the service bounds (reported in ``/health``).

    Attributes:
      max_body_bytes: a request body.  frame: per-frame ``FrameLimits`` (pixels, bytes).
      max_sessions: live sessions (a create beyond it is a 503).
      session_idle_s: a session unused this long is dropped.
      socket_timeout_s: a connection silent this long (request line, headers, body) is closed.
      workers: threads serving connections.  max_pending: accepted connections waiting for one.
      backlog: the listen backlog.
    """

    max_body_bytes: int = 32 << 20
    frame: FrameLimits = FrameLimits()
    max_sessions: int = 256
    session_idle_s: float = 600.0
    socket_timeout_s: float = 10.0
    workers: int = 32
    max_pending: int = 64
    backlog: int = 128

    def describe(self) -> str:
        return (f"body <= {self.max_body_bytes} bytes, frame <= {self.frame.max_pixels} pixels and "
                f"{self.frame.max_encoded_bytes} bytes, <= {self.max_sessions} sessions, idle sessions expire "
                f"after {self.session_idle_s} s, socket timeout {self.socket_timeout_s} s")

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "frame": dataclasses.asdict(self.frame)}


class RequestError(Exception):
    """A request the service answers with ``status`` and ``{"error": message}``."""

    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


def _bad(message: str) -> RequestError:
    return RequestError(HTTPStatus.BAD_REQUEST, message)


def _base64(camera: str, field: str, value: Any, limits: FrameLimits) -> bytes:
    if not isinstance(value, str):
        raise _bad(f"camera {camera!r}: field {field!r} must be base64 text, got {type(value).__name__}")
    if len(value) > (limits.max_encoded_bytes * 4) // 3 + 4:
        raise RequestError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                           f"camera {camera!r}: field {field!r} of {len(value)} base64 characters exceeds the "
                           f"frame limit of {limits.max_encoded_bytes} bytes")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError) as error:
        raise _bad(f"camera {camera!r}: field {field!r} is invalid base64 ({error})") from None


def parse_json_frame(camera: str, payload: Any, limits: FrameLimits):
    """One camera's JSON FRAME -> a decoder thunk, after checking its fields and (for images) the
    header; the pixels are decoded by calling the thunk."""
    if not isinstance(payload, dict) or ("image" in payload) == ("data" in payload):
        raise _bad(f'camera {camera!r}: expected {{"image": base64 PNG/JPEG}} or {{"data": base64, "shape": '
                   f'[h, w, 3], "dtype": "uint8"}}, got {type(payload).__name__}'
                   + (f" with keys {sorted(map(str, payload))[:6]}" if isinstance(payload, dict) else ""))
    unknown = sorted(set(payload) - {"image", "data", "shape", "dtype"})
    if unknown:
        raise _bad(f"camera {camera!r}: unknown fields {unknown[:6]}")
    if "image" in payload:
        data = _base64(camera, "image", payload["image"], limits)
        frame_io.probe_image(camera, data, limits)
        return lambda: frame_io.decode_image(camera, data, limits)
    dtype = payload.get("dtype", "uint8")
    if dtype != "uint8":
        raise _bad(f'camera {camera!r}: field \'dtype\' must be "uint8", got {str(dtype)[:40]!r}')
    frame_io.check_shape(camera, payload.get("shape"), limits)
    data = _base64(camera, "data", payload["data"], limits)
    return lambda: frame_io.decode_raw(camera, data, payload["shape"], limits)


_SHAPE_PARAMETER = re.compile(r'shape="?\s*(\d{1,6})\s*,\s*(\d{1,6})\s*,\s*(\d{1,6})\s*"?')
_NAME_PARAMETER = re.compile(r'name="([^"]*)"')


def parse_multipart(content_type: str, body: bytes, max_parts: int) -> dict[str, tuple[str, bytes]]:
    """``multipart/form-data`` -> ``{part name: (its Content-Type, bytes)}``; at most ``max_parts``."""
    match = re.search(r'boundary="?([^";]{1,200})"?', content_type)
    if not match:
        raise _bad("multipart/form-data body without a boundary parameter in Content-Type")
    delimiter = b"--" + match.group(1).encode("latin-1")
    pieces = body.split(delimiter, max_parts + 2)
    if len(pieces) < 3 or not pieces[-1].startswith(b"--"):
        raise _bad(f"multipart body: expected 1..{max_parts} parts closed by the final boundary "
                   "(more parts than cameras, or a truncated body)")
    parts = {}
    for piece in pieces[1:-1]:
        head, separator, content = piece.partition(b"\r\n\r\n")
        if not separator or not content.endswith(b"\r\n"):
            raise _bad("multipart body: a part without the blank line after its headers or its CRLF")
        headers = {}
        for line in head.decode("latin-1").split("\r\n"):
            key, _, value = line.partition(":")
            if key.strip():
                headers[key.strip().lower()] = value.strip()
        name = _NAME_PARAMETER.search(headers.get("content-disposition", ""))
        if not name:
            raise _bad('multipart body: every part needs Content-Disposition: form-data; name="<camera>"')
        if name.group(1) in parts:
            raise _bad(f"multipart body: camera {name.group(1)!r} appears twice")
        parts[name.group(1)] = (headers.get("content-type", "application/octet-stream"), content[:-2])
    return parts


def multipart_frame(camera: str, content_type: str, data: bytes, limits: FrameLimits):
    """One multipart part -> a decoder thunk (as ``parse_json_frame``)."""
    kind = content_type.split(";")[0].strip().lower()
    if kind in ("image/png", "image/jpeg"):
        frame_io.probe_image(camera, data, limits)
        return lambda: frame_io.decode_image(camera, data, limits)
    if kind == "application/octet-stream":
        shape = _SHAPE_PARAMETER.search(content_type)
        if not shape:
            raise _bad(f'camera {camera!r}: a raw part needs Content-Type: application/octet-stream; shape="h,w,3"')
        dims = [int(n) for n in shape.groups()]
        frame_io.check_shape(camera, dims, limits)
        return lambda: frame_io.decode_raw(camera, data, dims, limits)
    raise _bad(f"camera {camera!r}: part Content-Type {kind!r}, expected one of {list(openapi.FRAME_CONTENT_TYPES)}")


def decode_frames(cameras: tuple[str, ...], entries: dict, parse, limits: FrameLimits) -> dict[str, np.ndarray]:
    """Checks the camera set, then every frame's header/shape, then decodes them all."""
    missing = sorted(set(cameras) - set(entries))
    unknown = sorted(map(str, set(entries) - set(cameras)))
    if missing or unknown:
        raise _bad(f"field 'frames': cameras {sorted(map(str, entries))[:8]}"
                   f"{' ...' if len(entries) > 8 else ''} ({len(entries)}); the bundle needs exactly "
                   f"{list(cameras)}" + (f" (missing {missing})" if missing else "")
                   + (f" (unknown {unknown[:8]})" if unknown else ""))
    thunks = {camera: parse(camera, entries[camera]) for camera in cameras}
    return {camera: thunk() for camera, thunk in thunks.items()}


class MonitorService:
    """Sessions over one bundle; the HTTP handler's logic, callable without a socket.

    ``batching``: steps of different sessions share device calls (``BatchingEngine``, at most
    ``max_wait_ms`` of waiting); False: one call at a time under a global lock.
    """

    def __init__(self, bundle: Bundle, *, limits: ServiceLimits = ServiceLimits(), batching: bool = True,
                 max_wait_ms: float = 2.0, warm_up: bool = True):
        self.bundle, self.limits, self.batching, self.max_wait_ms = bundle, limits, batching, float(max_wait_ms)
        self.engine = BatchingEngine(bundle, max_wait_s=max_wait_ms / 1000.0) if batching else \
            DirectEngine(bundle, threading.Lock())
        self.prompts = Prompts(bundle)
        self.sessions: dict[str, list] = {}       # id -> [StreamingMonitor, last used (monotonic)]
        self.draining = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._openapi = json.dumps(openapi.document(bundle, limits)).encode()
        if warm_up:
            bundle.warm_up(sizes=None if batching else (1,))   # compile before the first request
        self._janitor = threading.Thread(target=self._expire_loop, name="rmjax-session-expiry", daemon=True)
        self._janitor.start()

    def _expire_loop(self) -> None:
        while not self._stop.wait(min(5.0, max(0.05, self.limits.session_idle_s / 4))):
            self.expire()

    def expire(self) -> int:
        """Drops sessions idle for longer than ``session_idle_s``; returns how many."""
        cutoff = time.monotonic() - self.limits.session_idle_s
        with self._lock:
            stale = [key for key, (_, used) in self.sessions.items() if used < cutoff]
            for key in stale:
                del self.sessions[key]
        return len(stale)

    def session(self, session_id: str) -> StreamingMonitor:
        with self._lock:
            entry = self.sessions.get(session_id)
            if entry is not None:
                entry[1] = time.monotonic()
        if entry is None:
            raise RequestError(HTTPStatus.NOT_FOUND, f"unknown session {session_id[:MAX_SESSION_ID]!r} "
                                                     "(never created, deleted, or expired after "
                                                     f"{self.limits.session_idle_s} s idle)")
        return entry[0]

    def health(self) -> dict:
        bundle = self.bundle
        with self._lock:
            count = len(self.sessions)
        return {"status": "draining" if self.draining else "ok", "bundle": bundle.path,
                "cameras": list(bundle.cameras), "image_hw": list(bundle.image_hw), "window": bundle.window,
                "phases": list(bundle.phases), "sessions": count, "max_sessions": self.limits.max_sessions,
                "session_idle_s": self.limits.session_idle_s, "max_instruction_tokens": self.prompts.max_tokens,
                "batching": self.batching, "max_batch": bundle.max_batch if self.batching else 1,
                "max_wait_ms": self.max_wait_ms if self.batching else 0.0,
                "device_calls": getattr(self.engine, "calls", 0), "steps": getattr(self.engine, "steps", 0),
                "limits": self.limits.as_dict()}

    def openapi_bytes(self) -> bytes:
        return self._openapi

    def create(self, body: Any) -> dict:
        if self.draining:
            raise RequestError(HTTPStatus.SERVICE_UNAVAILABLE, "the service is shutting down")
        if not isinstance(body, dict) or set(body) != {"instruction"}:
            raise _bad('POST /sessions needs exactly {"instruction": non-empty string}'
                       + (f", got keys {sorted(map(str, body))[:6]}" if isinstance(body, dict) else ""))
        try:
            instruction = self.prompts.check(body["instruction"])
        except InstructionError as error:
            raise _bad(f"field 'instruction': {error}") from None
        self.expire()
        with self._lock:
            if len(self.sessions) >= self.limits.max_sessions:
                raise RequestError(HTTPStatus.SERVICE_UNAVAILABLE,
                                   f"the session cap of {self.limits.max_sessions} (max_sessions) is reached: "
                                   "DELETE finished sessions")
        monitor = StreamingMonitor(self.bundle, engine=self.engine, prompts=self.prompts, warm_up=False)
        monitor.reset(instruction)
        session_id = uuid.uuid4().hex
        with self._lock:
            self.sessions[session_id] = [monitor, time.monotonic()]
        return {"session_id": session_id}

    def frames(self, session_id: str, frames: dict[str, np.ndarray], arm_command: float | None = None) -> dict:
        """A step of ``session_id`` on decoded frames (``decode_frames``; ``arm_command``: the
        command behind them, ``StreamingMonitor.step``)."""
        if self.draining:
            raise RequestError(HTTPStatus.SERVICE_UNAVAILABLE, "the service is shutting down")
        monitor = self.session(session_id)
        try:
            prediction = monitor.step(frames, arm_command)
        except FrameError as error:
            raise _bad(str(error)) from None
        return {"session_id": session_id, **self._named(prediction)}

    def get(self, session_id: str) -> dict:
        state = self.session(session_id).state()
        if state["last_prediction"] is not None:
            state["last_prediction"] = self._named(state["last_prediction"])
        return {"session_id": session_id, **state}

    def delete(self, session_id: str) -> dict:
        with self._lock:
            if self.sessions.pop(session_id, None) is None:
                raise RequestError(HTTPStatus.NOT_FOUND, f"unknown session {session_id[:MAX_SESSION_ID]!r}")
        return {"deleted": session_id}

    def close(self) -> None:
        """Finishes every step already submitted, then stops the engine and the expiry thread."""
        self.draining = True
        self._stop.set()
        self.engine.close()

    def _named(self, prediction: dict) -> dict:
        return {**prediction, "phase_probs": dict(zip(self.bundle.phases, prediction["phase_probs"]))}


def _json_object(raw: bytes) -> dict:
    try:
        body = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as error:
        raise _bad(f"malformed JSON body: {str(error)[:200]}") from None
    if not isinstance(body, dict):
        raise _bad(f"the body must be a JSON object, got {type(body).__name__}")
    return body


class _Handler(BaseHTTPRequestHandler):
    server: "MonitorHTTPServer"
    protocol_version = "HTTP/1.1"
    wbufsize = -1            # buffered: headers and body leave in one write (flushed per request)

    def setup(self):
        self.timeout = self.server.limits.socket_timeout_s
        super().setup()
        self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.server.connection_state(self, busy=False)

    def finish(self):
        self.server.connection_state(self, busy=None)
        super().finish()

    def log_message(self, format, *args):  # noqa: A002 (the stdlib's signature)
        logging.debug("%s - %s", self.address_string(), format % args)

    def parse_request(self):                       # the request line has arrived: busy until answered
        self.server.connection_state(self, busy=True)
        return super().parse_request()

    def handle_one_request(self):
        try:
            super().handle_one_request()
        finally:
            if self.server.draining:
                self.close_connection = True
            self.server.connection_state(self, busy=False)

    def __getattr__(self, name: str):
        if name.startswith("do_"):                 # any other method: 405, not the stdlib's 501
            return lambda: self._route(name[3:])
        raise AttributeError(name)

    def _reply(self, status: HTTPStatus, payload: dict | bytes) -> None:
        body = payload if isinstance(payload, bytes) else json.dumps(payload).encode("utf-8")
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(body)

    def _body(self) -> bytes:
        limits = self.server.limits
        length = self.headers.get("Content-Length")
        if length is None:
            raise RequestError(HTTPStatus.LENGTH_REQUIRED, "a body with a Content-Length header is required")
        if not length.strip().isdigit() or len(length.strip()) > 12:
            raise _bad(f"header Content-Length must be a non-negative integer, got {length[:40]!r}")
        if int(length) > limits.max_body_bytes:
            raise RequestError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                               f"body of {int(length)} bytes exceeds the limit of {limits.max_body_bytes} "
                               "(max_body_bytes)")
        raw = self.rfile.read(int(length))
        if len(raw) != int(length):
            raise RequestError(HTTPStatus.REQUEST_TIMEOUT, f"the body ended after {len(raw)} of {length} bytes")
        return raw

    def _frames(self) -> dict[str, np.ndarray]:
        bundle, limits = self.server.service.bundle, self.server.limits.frame
        content_type = self.headers.get("Content-Type", "application/json")
        raw = self._body()
        if content_type.lower().startswith("multipart/form-data"):
            parts = parse_multipart(content_type, raw, len(bundle.cameras))
            return decode_frames(bundle.cameras, parts, lambda camera, part: multipart_frame(camera, *part, limits),
                                 limits)
        body = _json_object(raw)
        entries = body.get("frames")
        if not isinstance(entries, dict) or not entries or set(body) != {"frames"}:
            raise _bad('body needs exactly {"frames": {camera: FRAME, ...}} (field \'frames\')'
                       + (f", got keys {sorted(map(str, body))[:6]}" if set(body) != {"frames"} else ""))
        return decode_frames(bundle.cameras, entries, lambda camera, payload: parse_json_frame(camera, payload, limits),
                             limits)

    def _arm_command(self) -> float | None:
        """The frames request's ``?arm_command=X`` (None without it); a 400 naming it otherwise."""
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(self.path).query)
        if "arm_command" not in query:
            return None
        try:
            value = float(query["arm_command"][-1])
        except ValueError:
            value = math.nan
        if not value >= 0:   # NaN fails too
            raise _bad(f"query parameter 'arm_command' must be a number >= 0, got {query['arm_command'][-1]!r}")
        return value

    def _route(self, method: str) -> None:
        service = self.server.service
        path = self.path.split("?")[0]
        parts = [part for part in path.split("/") if part]
        session_path = len(parts) in (2, 3) and parts[0] == "sessions" and len(parts[1]) <= MAX_SESSION_ID
        try:
            if parts == ["health"] and method == "GET":
                result, status = service.health(), HTTPStatus.OK
            elif parts == ["openapi.json"] and method == "GET":
                result, status = service.openapi_bytes(), HTTPStatus.OK
            elif parts == ["sessions"] and method == "POST":
                result, status = service.create(_json_object(self._body())), HTTPStatus.CREATED
            elif session_path and len(parts) == 3 and parts[2] == "frames" and method == "POST":
                service.session(parts[1])                   # 404 before reading a large body
                arm_command = self._arm_command()
                result, status = service.frames(parts[1], self._frames(), arm_command), HTTPStatus.OK
            elif session_path and len(parts) == 2 and method in ("GET", "DELETE"):
                result = service.get(parts[1]) if method == "GET" else service.delete(parts[1])
                status = HTTPStatus.OK
            elif parts in (["health"], ["openapi.json"], ["sessions"]) or (session_path and parts[2:] in ([], ["frames"])):
                raise RequestError(HTTPStatus.METHOD_NOT_ALLOWED, f"method {method[:20]} not allowed on {path[:100]}")
            else:
                raise RequestError(HTTPStatus.NOT_FOUND, f"no endpoint {method[:20]} {path[:100]}")
        except (RequestError, FrameInputError) as error:
            self.close_connection = True  # the body may be unread: never reuse this connection
            self._reply(error.status, {"error": str(error)})
            return
        except (TimeoutError, ConnectionError):
            self.close_connection = True  # the client stopped sending: nothing to answer
            return
        except Exception as error:  # a bug, not the client's fault: 500, and the server keeps running
            logging.exception("%s %s failed", method, path[:100])
            self.close_connection = True
            self._reply(HTTPStatus.INTERNAL_SERVER_ERROR, {"error": f"{type(error).__name__}: {error}"})
            return
        self._reply(status, result)


_BUSY_503 = json.dumps({"error": "the service is at its connection limit (workers + max_pending): retry"}).encode()


class MonitorHTTPServer(HTTPServer):
    """An ``HTTPServer`` on ``(host, port)`` whose connections are served by a fixed pool of
    ``limits.workers`` threads from a queue of at most ``limits.max_pending`` (module docstring)."""

    def __init__(self, service: MonitorService, host: str = "127.0.0.1", port: int = 8080):
        self.service, self.limits = service, service.limits
        self.request_queue_size = self.limits.backlog
        self.draining = False
        self._pending: queue.Queue = queue.Queue(self.limits.max_pending)
        self._connections: dict[Any, bool] = {}
        self._connections_lock = threading.Lock()
        super().__init__((host, port), _Handler)
        self._workers = [threading.Thread(target=self._work, name=f"rmjax-http-{i}", daemon=True)
                         for i in range(self.limits.workers)]
        for worker in self._workers:
            worker.start()

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}"

    def process_request(self, request, client_address):
        try:
            self._pending.put_nowait((request, client_address))
        except queue.Full:
            try:
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                                b"Connection: close\r\nContent-Length: " + str(len(_BUSY_503)).encode()
                                + b"\r\n\r\n" + _BUSY_503)
            except OSError:
                pass
            self.shutdown_request(request)

    def _work(self) -> None:
        while True:
            item = self._pending.get()
            if item is None:
                return
            request, client_address = item
            try:
                self.finish_request(request, client_address)
            except Exception:
                self.handle_error(request, client_address)
            finally:
                self.shutdown_request(request)

    def connection_state(self, handler, busy: bool | None) -> None:
        """Tracks each open connection: ``busy`` while a request is being served, None: closed."""
        with self._connections_lock:
            if busy is None:
                self._connections.pop(handler, None)
            else:
                self._connections[handler] = busy
        if busy is False and self.draining:
            self._close_idle()

    def _close_idle(self) -> None:
        with self._connections_lock:
            idle = [handler for handler, busy in self._connections.items() if not busy]
        for handler in idle:                 # wakes a worker waiting for the next keep-alive request
            try:
                handler.request.shutdown(socket.SHUT_RD)
            except OSError:
                pass

    def graceful_shutdown(self, timeout: float = 30.0) -> None:
        """Stops accepting, lets every request in flight finish (its step included), closes idle
        keep-alive connections, then stops the workers and the service. Call it from a thread
        other than the one in ``serve_forever``."""
        self.shutdown()                      # serve_forever returns: no new connection is accepted
        self.draining = self.service.draining = True
        self._close_idle()
        deadline = time.monotonic() + timeout
        for _ in self._workers:
            self._pending.put(None)
        for worker in self._workers:
            worker.join(max(0.0, deadline - time.monotonic()))
        self.service.close()
        self.server_close()


def make_server(bundle: Bundle, host: str = "127.0.0.1", port: int = 8080, *, limits: ServiceLimits = ServiceLimits(),
                batching: bool = True, max_wait_ms: float = 2.0) -> MonitorHTTPServer:
    """The service over ``bundle`` on ``host:port`` (port 0: an ephemeral port, see ``.url``)."""
    return MonitorHTTPServer(MonitorService(bundle, limits=limits, batching=batching, max_wait_ms=max_wait_ms),
                             host, port)
