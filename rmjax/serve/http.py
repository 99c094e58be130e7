"""The monitor as an HTTP/JSON service (stdlib ``http.server.ThreadingHTTPServer``; no new packages).

Endpoints (all bodies and answers JSON)::

  GET    /health                    {"status": "ok", "cameras", "image_hw", "window", "phases", "sessions"}
  POST   /sessions                  {"instruction": "..."}  -> 201 {"session_id": "..."}
  POST   /sessions/<id>/frames      {"frames": {camera: FRAME, ...}} -> the prediction
                                    {"session_id", "timestep", "phase", "phase_probs" {name: p},
                                     "p_fail", "p_comp", "latency_ms"}
  GET    /sessions/<id>             {"session_id", "instruction", "num_steps", "last_prediction"}
  DELETE /sessions/<id>             {"deleted": "<id>"}

A FRAME is ``{"image": base64 PNG/JPEG bytes}`` (decoded to RGB with Pillow) or
``{"data": base64 raw bytes, "shape": [h, w, 3], "dtype": "uint8"}`` (a C-order array).
Bad requests get a 4xx and ``{"error": message}``: 400 for malformed JSON, a missing field,
bytes that are not an image, a wrong camera set, shape or dtype; 404 for an unknown session
or path; 413 for a body over ``max_body_bytes``. Frames are decoded and checked before a
session is touched, so a bad request leaves every session's state as it was. Each session is
one ``StreamingMonitor`` over the shared ``Bundle``; the bundle's lock serialises model calls.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import logging
import threading
import uuid
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from rmjax.serve.bundle import Bundle
from rmjax.serve.streaming import FrameError, StreamingMonitor

MAX_BODY_BYTES = 64 << 20


class RequestError(Exception):
    """A request the service answers with ``status`` and ``{"error": message}``."""

    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


def decode_frame(camera: str, payload: Any) -> np.ndarray:
    """One camera's JSON FRAME (module docstring) -> uint8 ``[h, w, 3]``; ``RequestError`` on bad input."""
    bad = lambda message: RequestError(HTTPStatus.BAD_REQUEST, f"camera {camera!r}: {message}")  # noqa: E731
    if not isinstance(payload, dict) or ("image" in payload) == ("data" in payload):
        raise bad('expected {"image": base64 PNG/JPEG} or {"data": base64, "shape": [h, w, 3], "dtype": "uint8"}')
    encoded = payload["image"] if "image" in payload else payload["data"]
    if not isinstance(encoded, str):
        raise bad(f"base64 text expected, got {type(encoded).__name__}")
    try:
        raw = base64.b64decode(encoded, validate=True)
    except (binascii.Error, ValueError) as error:
        raise bad(f"invalid base64 ({error})") from None
    if "image" in payload:
        try:
            with Image.open(io.BytesIO(raw)) as image:
                if image.format not in ("PNG", "JPEG"):
                    raise bad(f"image format {image.format}, expected PNG or JPEG")
                return np.asarray(image.convert("RGB"), np.uint8)
        except (UnidentifiedImageError, OSError, SyntaxError) as error:
            raise bad(f"the bytes are not a PNG/JPEG image ({error})") from None
    shape, dtype = payload.get("shape"), payload.get("dtype", "uint8")
    if dtype != "uint8":
        raise bad(f'raw frames must have dtype "uint8", got {dtype!r}')
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise bad(f"raw frames need shape [h, w, 3] as a list of ints, got {shape!r}")
    if int(np.prod(shape)) != len(raw):
        raise bad(f"{len(raw)} bytes do not fill shape {shape} of uint8")
    return np.frombuffer(raw, np.uint8).reshape(shape)


class MonitorService:
    """Sessions over one bundle; the HTTP handler's logic, callable without a socket."""

    def __init__(self, bundle: Bundle):
        self.bundle = bundle
        self.sessions: dict[str, StreamingMonitor] = {}
        self._lock = threading.Lock()
        StreamingMonitor(bundle)  # compiles the functions once, before the first request

    def session(self, session_id: str) -> StreamingMonitor:
        with self._lock:
            monitor = self.sessions.get(session_id)
        if monitor is None:
            raise RequestError(HTTPStatus.NOT_FOUND, f"unknown session {session_id!r}")
        return monitor

    def health(self) -> dict:
        bundle = self.bundle
        with self._lock:
            count = len(self.sessions)
        return {"status": "ok", "bundle": bundle.path, "cameras": list(bundle.cameras),
                "image_hw": list(bundle.image_hw), "window": bundle.window, "phases": list(bundle.phases),
                "sessions": count}

    def create(self, body: dict) -> dict:
        instruction = body.get("instruction")
        if not isinstance(instruction, str) or not instruction.strip():
            raise RequestError(HTTPStatus.BAD_REQUEST, 'POST /sessions needs {"instruction": non-empty string}')
        monitor = StreamingMonitor(self.bundle, warm_up=False)
        monitor.reset(instruction)
        session_id = uuid.uuid4().hex
        with self._lock:
            self.sessions[session_id] = monitor
        return {"session_id": session_id}

    def frames(self, session_id: str, body: dict) -> dict:
        monitor = self.session(session_id)
        frames = body.get("frames")
        if not isinstance(frames, dict) or not frames:
            raise RequestError(HTTPStatus.BAD_REQUEST, 'body needs {"frames": {camera: FRAME, ...}}')
        decoded = {camera: decode_frame(camera, payload) for camera, payload in frames.items()}
        try:
            prediction = monitor.step(decoded)   # checks the camera set, shapes and dtype first
        except FrameError as error:
            raise RequestError(HTTPStatus.BAD_REQUEST, str(error)) from None
        return {"session_id": session_id, **self._named(prediction)}

    def get(self, session_id: str) -> dict:
        state = self.session(session_id).state()
        if state["last_prediction"] is not None:
            state["last_prediction"] = self._named(state["last_prediction"])
        return {"session_id": session_id, **state}

    def delete(self, session_id: str) -> dict:
        with self._lock:
            if self.sessions.pop(session_id, None) is None:
                raise RequestError(HTTPStatus.NOT_FOUND, f"unknown session {session_id!r}")
        return {"deleted": session_id}

    def _named(self, prediction: dict) -> dict:
        return {**prediction, "phase_probs": dict(zip(self.bundle.phases, prediction["phase_probs"]))}


class _Handler(BaseHTTPRequestHandler):
    server: "MonitorHTTPServer"
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # noqa: A002 (the stdlib's signature)
        logging.debug("%s - %s", self.address_string(), format % args)

    def _reply(self, status: HTTPStatus, payload: dict) -> None:
        body = json.dumps(payload).encode("utf-8")
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _body(self) -> dict:
        length = self.headers.get("Content-Length")
        if length is None or not length.isdigit():
            raise RequestError(HTTPStatus.LENGTH_REQUIRED, "a JSON body with a Content-Length header is required")
        if int(length) > self.server.max_body_bytes:
            self.close_connection = True
            raise RequestError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                               f"body of {length} bytes exceeds the limit of {self.server.max_body_bytes}")
        raw = self.rfile.read(int(length))
        try:
            body = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise RequestError(HTTPStatus.BAD_REQUEST, f"malformed JSON body: {error}") from None
        if not isinstance(body, dict):
            raise RequestError(HTTPStatus.BAD_REQUEST, f"the body must be a JSON object, got {type(body).__name__}")
        return body

    def _route(self, method: str) -> None:
        service = self.server.service
        parts = [part for part in self.path.split("?")[0].split("/") if part]
        try:
            if method == "GET" and parts == ["health"]:
                result, status = service.health(), HTTPStatus.OK
            elif method == "POST" and parts == ["sessions"]:
                result, status = service.create(self._body()), HTTPStatus.CREATED
            elif method == "POST" and len(parts) == 3 and parts[0] == "sessions" and parts[2] == "frames":
                result, status = service.frames(parts[1], self._body()), HTTPStatus.OK
            elif method == "GET" and len(parts) == 2 and parts[0] == "sessions":
                result, status = service.get(parts[1]), HTTPStatus.OK
            elif method == "DELETE" and len(parts) == 2 and parts[0] == "sessions":
                result, status = service.delete(parts[1]), HTTPStatus.OK
            else:
                raise RequestError(HTTPStatus.NOT_FOUND, f"no endpoint {method} {self.path}")
        except RequestError as error:
            self.close_connection = True  # the body may be unread: never reuse this connection
            self._reply(error.status, {"error": str(error)})
            return
        except Exception as error:  # a bug, not the client's fault: 500, and the server keeps running
            logging.exception("%s %s failed", method, self.path)
            self._reply(HTTPStatus.INTERNAL_SERVER_ERROR, {"error": f"{type(error).__name__}: {error}"})
            return
        self._reply(status, result)

    def do_GET(self):  # noqa: N802
        self._route("GET")

    def do_POST(self):  # noqa: N802
        self._route("POST")

    def do_DELETE(self):  # noqa: N802
        self._route("DELETE")


class MonitorHTTPServer(ThreadingHTTPServer):
    """``ThreadingHTTPServer`` bound to ``(host, port)`` serving a ``MonitorService``."""

    daemon_threads = True

    def __init__(self, service: MonitorService, host: str = "127.0.0.1", port: int = 8080, *,
                 max_body_bytes: int = MAX_BODY_BYTES):
        self.service = service
        self.max_body_bytes = max_body_bytes
        super().__init__((host, port), _Handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}"


def make_server(bundle: Bundle, host: str = "127.0.0.1", port: int = 8080, **kwargs) -> MonitorHTTPServer:
    """The service over ``bundle`` on ``host:port`` (port 0: an ephemeral port, see ``.url``)."""
    return MonitorHTTPServer(MonitorService(bundle), host, port, **kwargs)
