"""The HTTP service on 127.0.0.1 (ephemeral ports, servers in threads): sessions, every frame format
and size, the schema at /openapi.json checked against real answers, 4xx (never 5xx) for hostile
input with every session intact, decompression bombs at flat memory, limits, keep-alive cost,
memory after 2000 sessions, batching across sessions, graceful shutdown. Loops are bounded in
count and time."""

from __future__ import annotations

import base64
import dataclasses
import functools
import http.client
import io
import json
import os
import random
import re
import socket
import struct
import threading
import time
import urllib.error
import urllib.request
import zlib

import numpy as np
import psutil
import pytest
from PIL import Image

from rmjax.serve import StreamingMonitor
from rmjax.serve.http import ServiceLimits, make_server
from tiny_monitor import shared_loaded_tiny_bundle

TIMEOUT_S = 60
BATCH_SIZES = (1, 4)   # compiled by every server of this file (the shared bundle's jit cache)


@functools.lru_cache(maxsize=None)
def shared_service_bundle():
    """The shared tiny bundle compiled at ``BATCH_SIZES`` (once per process: test_http_soak.py too)."""
    return dataclasses.replace(shared_loaded_tiny_bundle(), batch_sizes=BATCH_SIZES)


@pytest.fixture(scope="module")
def bundle():
    return shared_service_bundle()


def _start(bundle, **kwargs):
    server = make_server(bundle, "127.0.0.1", 0, **kwargs)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    return server, thread


def _stop(server, thread):
    server.graceful_shutdown(timeout=10)
    thread.join(timeout=10)


@pytest.fixture(scope="module")
def service(bundle):
    server, thread = _start(bundle, limits=ServiceLimits(socket_timeout_s=2.0))
    yield server, bundle
    _stop(server, thread)


def request(server, method, path, body=None, raw: bytes | None = None, headers=None):
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(server.url + path, data=data, method=method,
                                 headers=headers or {"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=TIMEOUT_S) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read())


def png_bytes(frame, format="PNG"):  # noqa: A002
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format=format)
    return buffer.getvalue()


def png(frame):
    return {"image": base64.b64encode(png_bytes(frame)).decode()}


def raw(frame):
    return {"data": base64.b64encode(frame.tobytes()).decode(), "shape": list(frame.shape), "dtype": "uint8"}


def multipart(parts: dict[str, tuple[str, bytes]], boundary="rmjax-test-boundary"):
    chunks = []
    for name, (content_type, data) in parts.items():
        chunks.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n'
                      f"Content-Type: {content_type}\r\n\r\n".encode() + data + b"\r\n")
    body = b"".join(chunks) + f"--{boundary}--\r\n".encode()
    return body, {"Content-Type": f"multipart/form-data; boundary={boundary}"}


def episode(bundle, count, seed, hw=None):
    rng = np.random.default_rng(seed)
    return [{camera: rng.integers(0, 256, (*(hw or bundle.image_hw), 3), dtype=np.uint8)
             for camera in bundle.cameras} for _ in range(count)]


def expected_steps(bundle, instruction, frames):
    monitor = StreamingMonitor(bundle, warm_up=False)
    monitor.reset(instruction)
    return [monitor.step(frame) for frame in frames]


def assert_same(answer, expected, bundle):
    assert answer["timestep"] == expected["timestep"] and answer["phase"] == expected["phase"]
    np.testing.assert_allclose([answer["phase_probs"][name] for name in bundle.phases], expected["phase_probs"],
                               atol=1e-6, rtol=0)
    np.testing.assert_allclose([answer["p_fail"], answer["p_comp"]], [expected["p_fail"], expected["p_comp"]],
                               atol=1e-6, rtol=0)


# -- a minimal validator of the OpenAPI schema subset rmjax.serve.openapi uses ------------------------


def validate(instance, schema, document, where="$"):
    if "$ref" in schema:
        return validate(instance, document["components"]["schemas"][schema["$ref"].split("/")[-1]], document, where)
    if "oneOf" in schema:
        failures = []
        for option in schema["oneOf"]:
            try:
                validate(instance, option, document, where)
                return
            except AssertionError as error:
                failures.append(str(error))
        raise AssertionError(f"{where}: matches no oneOf option: {failures}")
    kind = schema.get("type")
    types = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
    if kind in ("number", "integer"):
        assert isinstance(instance, (int, float)) and not isinstance(instance, bool), (where, instance)
        assert kind == "number" or isinstance(instance, int), (where, instance)
        assert schema.get("minimum", -np.inf) <= instance <= schema.get("maximum", np.inf), (where, instance)
    elif kind:
        assert isinstance(instance, types[kind]), f"{where}: {type(instance).__name__} is not {kind}"
    if "enum" in schema:
        assert instance in schema["enum"], (where, instance)
    if kind == "object":
        properties = schema.get("properties", {})
        assert set(schema.get("required", [])) <= set(instance), (where, sorted(instance))
        if schema.get("additionalProperties") is False:
            assert set(instance) <= set(properties), (where, sorted(set(instance) - set(properties)))
        for key, value in instance.items():
            if key in properties:
                validate(value, properties[key], document, f"{where}.{key}")
    if kind == "array":
        for index, item in enumerate(instance):
            validate(item, schema.get("items", {}), document, f"{where}[{index}]")


def check_answer(document, path_template, method, status, answer):
    responses = document["paths"][path_template][method]["responses"]
    assert str(status) in responses, (path_template, method, status)
    validate(answer, responses[str(status)]["content"]["application/json"]["schema"], document)


# -- tests -----------------------------------------------------------------------------------------


def test_session_lifecycle_formats_and_schema(service):
    server, bundle = service
    status, document = request(server, "GET", "/openapi.json")
    assert status == 200 and document["openapi"].startswith("3.")
    status, health = request(server, "GET", "/health")
    assert status == 200 and health["status"] == "ok" and health["cameras"] == list(bundle.cameras)
    check_answer(document, "/health", "get", status, health)
    assert health["batching"] and health["max_sessions"] == 256 and health["session_idle_s"] == 600.0

    frames = episode(bundle, 6, seed=0)
    expected = expected_steps(bundle, "close the drawer", frames)
    status, created = request(server, "POST", "/sessions", {"instruction": "close the drawer"})
    check_answer(document, "/sessions", "post", status, created)
    sid = created["session_id"]
    for t in range(4):   # JSON PNG, JSON raw, multipart PNG, multipart raw: one answer
        frame = frames[t]
        if t < 2:
            status, answer = request(server, "POST", f"/sessions/{sid}/frames",
                                     {"frames": {camera: (png, raw)[t](value) for camera, value in frame.items()}})
        else:
            parts = {camera: ("image/png", png_bytes(value)) if t == 2 else
                     (f'application/octet-stream; shape="{",".join(map(str, value.shape))}"', value.tobytes())
                     for camera, value in frame.items()}
            body, headers = multipart(parts)
            status, answer = request(server, "POST", f"/sessions/{sid}/frames", raw=body, headers=headers)
        assert status == 200, answer
        check_answer(document, "/sessions/{session_id}/frames", "post", status, answer)
        assert_same(answer, expected[t], bundle)
        assert answer["session_id"] == sid and answer["latency_ms"] > 0
    status, state = request(server, "GET", f"/sessions/{sid}")
    check_answer(document, "/sessions/{session_id}", "get", status, state)
    assert state["num_steps"] == 4 and state["instruction"] == "close the drawer"
    assert_same(state["last_prediction"], expected[3], bundle)

    camera, other = bundle.cameras
    good = {name: png(frame) for name, frame in frames[4].items()}
    bad_requests = [
        ("POST", f"/sessions/{sid}/frames", None, b"{not json", 400, "malformed JSON"),
        ("POST", f"/sessions/{sid}/frames", [1, 2], None, 400, "JSON object"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {camera: good[camera]}}, None, 400, f"missing \\['{other}'\\]"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {**good, "top": good[camera]}}, None, 400, "unknown"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {**good, camera: raw(frames[4][camera][..., :2])}}, None,
         400, "shape"),
        ("POST", f"/sessions/{sid}/frames",
         {"frames": {**good, camera: {"data": base64.b64encode(b"abc").decode(), "shape": [4, 4, 3]}}}, None, 400,
         "do not fill"),
        ("POST", f"/sessions/{sid}/frames",
         {"frames": {**good, camera: {"image": base64.b64encode(b"GIF89a not really").decode()}}}, None, 400,
         "not a PNG/JPEG image"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {**good, camera: {"image": "%%%"}}}, None, 400,
         "invalid base64"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {**good, camera: [1, 2, 3]}}, None, 400, "expected"),
        ("POST", "/sessions/nope/frames", {"frames": good}, None, 404, "unknown session"),
        ("GET", "/sessions/nope", None, None, 404, "unknown session"),
        ("DELETE", "/sessions/nope", None, None, 404, "unknown session"),
        ("GET", "/nowhere", None, None, 404, "no endpoint"),
        ("PUT", "/sessions", None, b"{}", 405, "not allowed"),
        ("POST", "/sessions", {"instruction": ""}, None, 400, "instruction"),
        ("POST", "/sessions", {"instruction": "x" * 100_000}, None, 400, "max_instruction_tokens"),
        ("POST", "/sessions", {"instruction": "y" * 200}, None, 400, "at most 64 \\(max_instruction_tokens\\)"),
    ]
    for method, path, body, raw_body, code, message in bad_requests:
        status, answer = request(server, method, path, body, raw_body)
        assert status == code, (path, body, answer)
        assert re.search(message, answer["error"]), answer
        validate(answer, document["components"]["schemas"]["Error"], document)
    assert request(server, "GET", f"/sessions/{sid}")[1]["num_steps"] == 4   # untouched by every bad request

    jpeg = {"image": base64.b64encode(png_bytes(frames[4][camera], "JPEG")).decode()}
    status, answer = request(server, "POST", f"/sessions/{sid}/frames", {"frames": {**good, camera: jpeg}})
    assert status == 200 and answer["timestep"] == 4   # lossy: accepted, values not compared
    status, answer = request(server, "DELETE", f"/sessions/{sid}")
    check_answer(document, "/sessions/{session_id}", "delete", status, answer)
    assert answer == {"deleted": sid} and request(server, "GET", f"/sessions/{sid}")[0] == 404


def test_the_arm_command_query_applies_the_alarms_motion_gate(bundle):
    """``?arm_command=X`` reaches the streaming alarm: with a gated stillness alarm, a frame sent
    again and again alarms from its third still step when the arm was asked to move (or nothing
    is said), never when it was not; a bad value is a 400 naming it, the session untouched."""
    point = {"threshold": 1.0000001, "k": 1, "n": 1, "stillness": {"still_steps": 3, "tolerance": 1.0, "min_command": 0.2}}
    server, thread = _start(dataclasses.replace(bundle, operating_point=point))
    try:
        body = {"frames": {camera: raw(value) for camera, value in episode(bundle, 1, seed=3)[0].items()}}
        alarms = {}
        for command in (None, "0.0", "1.0"):
            sid = request(server, "POST", "/sessions", {"instruction": "close the drawer"})[1]["session_id"]
            query = "" if command is None else f"?arm_command={command}"
            answers = [request(server, "POST", f"/sessions/{sid}/frames{query}", body) for _ in range(6)]
            assert all(status == 200 for status, _ in answers), answers
            alarms[command] = [answer["alarm"] for _, answer in answers]
        assert alarms[None] == alarms["1.0"] == [False] * 3 + [True] * 3
        assert alarms["0.0"] == [False] * 6
        for bad in ("-1", "nan", "x"):
            status, answer = request(server, "POST", f"/sessions/{sid}/frames?arm_command={bad}", body)
            assert status == 400 and "query parameter 'arm_command'" in answer["error"], answer
        assert request(server, "GET", f"/sessions/{sid}")[1]["num_steps"] == 6
        document = request(server, "GET", "/openapi.json")[1]
        parameters = document["paths"]["/sessions/{session_id}/frames"]["parameters"]
        assert [parameter["name"] for parameter in parameters] == ["session_id", "arm_command"]
    finally:
        _stop(server, thread)


def test_any_frame_size_over_http(service):
    """480x640 frames (PNG and raw) answer as the in-process monitor on the same frames (which
    resizes them with the training pipeline's resize: tests/test_streaming.py)."""
    server, bundle = service
    frames = episode(bundle, 3, seed=4, hw=(480, 640))
    expected = expected_steps(bundle, "open the door", frames)
    sid = request(server, "POST", "/sessions", {"instruction": "open the door"})[1]["session_id"]
    for t, frame in enumerate(frames):
        encode = png if t % 2 else raw
        status, answer = request(server, "POST", f"/sessions/{sid}/frames",
                                 {"frames": {camera: encode(value) for camera, value in frame.items()}})
        assert status == 200, answer
        assert_same(answer, expected[t], bundle)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def bomb_png(side: int) -> bytes:
    """A valid 1-bit ``side`` x ``side`` all-black PNG of a few KB (compressed in row chunks)."""
    row = b"\x00" * (1 + (side + 7) // 8)
    compressor, pieces = zlib.compressobj(9), []
    for start in range(0, side, 1024):
        pieces.append(compressor.compress(row * min(1024, side - start)))
    pieces.append(compressor.flush())
    header = struct.pack(">IIBBBBB", side, side, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", b"".join(pieces)) + _chunk(b"IEND", b"")


def test_never_a_500_and_bombs_at_flat_memory(service):
    server, bundle = service
    sid = request(server, "POST", "/sessions", {"instruction": "push the button"})[1]["session_id"]
    frame = episode(bundle, 1, seed=2)[0]
    good = {camera: raw(value) for camera, value in frame.items()}
    camera = bundle.cameras[0]
    process = psutil.Process()
    bombs = {side: bomb_png(side) for side in (9500, 20000)}
    rss_before = process.memory_info().rss
    for side, data in bombs.items():
        for _ in range(3):
            body = {"frames": {**good, camera: {"image": base64.b64encode(data).decode()}}}
            status, answer = request(server, "POST", f"/sessions/{sid}/frames", body)
            assert status == 413 and f"{side}x{side}" in answer["error"] and camera in answer["error"], answer
    rss_growth = (process.memory_info().rss - rss_before) / 2**20
    print(f"decompression bombs ({[len(b) for b in bombs.values()]} bytes): RSS +{rss_growth:.1f} MiB")
    assert rss_growth < 40, rss_growth   # one decoded 9500x9500 RGB frame alone would be 258 MiB

    many = {f"cam{i}": {"image": ""} for i in range(100_000)}
    start = time.perf_counter()
    status, answer = request(server, "POST", f"/sessions/{sid}/frames", {"frames": many})
    assert status == 400 and "the bundle needs exactly" in answer["error"] and time.perf_counter() - start < 30

    probes = [[2**62, 4, 1], [2**70, 0], [True, True, 3], [2**62, 4, 3], [-1, 4, 3], [0, 4, 3], [4, 4, 3.0],
              "4,4,3", None, [], [4, 4, 3, 1], [[4], 4, 3], [{"a": 1}, 4, 3], [4, 4, 2**64]]
    for shape in probes:
        body = {"frames": {**good, camera: {"data": good[camera]["data"], "shape": shape, "dtype": "uint8"}}}
        status, answer = request(server, "POST", f"/sessions/{sid}/frames", body)
        assert 400 <= status < 500 and "shape" in answer["error"], (shape, status, answer)
    for dtype in ("float32", 7, None, ["uint8"]):
        body = {"frames": {**good, camera: {**good[camera], "dtype": dtype}}}
        status, answer = request(server, "POST", f"/sessions/{sid}/frames", body)
        assert status == 400 and "dtype" in answer["error"], (dtype, answer)

    # Random mutations of a valid request (bounded: 150 of them or 30 s).
    rng, deadline, tried = random.Random(0), time.monotonic() + 30, 0
    values = [None, True, 0, -1, 2**63, 1.5, "", "x" * 1000, [], [1, 2], {}, {"a": {}}, "%%%", [None] * 5]

    def mutate(node, depth=0):
        if isinstance(node, dict) and node and rng.random() < 0.8:
            key = rng.choice(sorted(node))
            choice = rng.random()
            if choice < 0.2:
                return {k: v for k, v in node.items() if k != key}
            if choice < 0.35:
                return {**node, rng.choice(["extra", "shape", "image", "", "frames"]): rng.choice(values)}
            return {**node, key: mutate(node[key], depth + 1)}
        if isinstance(node, list) and node and rng.random() < 0.7:
            index = rng.randrange(len(node))
            return node[:index] + [mutate(node[index], depth + 1)] + node[index + 1:]
        if isinstance(node, str) and node and rng.random() < 0.5:
            cut = rng.randrange(len(node))
            return node[:cut] + rng.choice(["", "=", "A", "*"]) + node[cut + 1:]
        return rng.choice(values)

    statuses = {}
    valid = {"frames": good}
    with_session = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=TIMEOUT_S)
    while tried < 150 and time.monotonic() < deadline:
        body = json.dumps(mutate(valid)).encode()
        with_session.request("POST", f"/sessions/{sid}/frames", body, {"Content-Type": "application/json"})
        response = with_session.getresponse()
        answer = json.loads(response.read())
        assert response.status < 500, (body[:300], answer)
        assert response.status == 200 or "error" in answer
        statuses[response.status] = statuses.get(response.status, 0) + 1
        if response.getheader("Connection") == "close":
            with_session.close()
        tried += 1
    with_session.close()
    print(f"{tried} random mutations: {statuses}")
    assert tried >= 30 and set(statuses) - {200} and all(code < 500 for code in statuses)
    assert request(server, "GET", "/health")[0] == 200


def test_limits_timeouts_cap_and_expiry(bundle):
    limits = ServiceLimits(max_sessions=3, session_idle_s=1.0, socket_timeout_s=0.5, workers=4, max_pending=4)
    server, thread = _start(bundle, limits=limits)
    try:
        health = request(server, "GET", "/health")[1]
        assert health["max_sessions"] == 3 and health["session_idle_s"] == 1.0
        assert health["limits"]["socket_timeout_s"] == 0.5 and health["limits"]["workers"] == 4
        # Connections that announce a body and never send it are closed after the read timeout.
        silent = []
        for _ in range(3):
            connection = socket.create_connection(server.server_address[:2], timeout=10)
            connection.sendall(b"POST /sessions HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n")
            silent.append(connection)
        start = time.monotonic()
        for connection in silent:
            assert connection.recv(100) == b""      # closed by the server, no answer owed
            connection.close()
        assert time.monotonic() - start < 5
        ids = [request(server, "POST", "/sessions", {"instruction": f"task {i}"})[1]["session_id"] for i in range(3)]
        status, answer = request(server, "POST", "/sessions", {"instruction": "one too many"})
        assert status == 503 and "max_sessions" in answer["error"]
        time.sleep(2.5)   # every session idles past session_idle_s
        assert request(server, "GET", "/health")[1]["sessions"] == 0
        assert request(server, "GET", f"/sessions/{ids[0]}")[0] == 404
        assert request(server, "POST", "/sessions", {"instruction": "a new one"})[0] == 201
    finally:
        _stop(server, thread)


def test_keep_alive_serves_every_step_on_one_connection(service):
    """HTTP/1.1 keep-alive: six steps go over one TCP connection (the client never reconnects),
    each answer says HTTP/1.1 without ``Connection: close``, and the server's socket has
    TCP_NODELAY (with the one-piece answers of rmjax.serve.http, no Nagle / delayed-ACK stall).
    Whether keep-alive is also faster is a timing, measured by benchmarks/serving_latency.py."""
    server, bundle = service
    sid = request(server, "POST", "/sessions", {"instruction": "wipe the table"})[1]["session_id"]
    body = json.dumps({"frames": {camera: raw(value) for camera, value in episode(bundle, 1, seed=6)[0].items()}})
    connection = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=TIMEOUT_S)
    sockets, ports = set(), set()
    for _ in range(6):
        connection.request("POST", f"/sessions/{sid}/frames", body, {"Content-Type": "application/json"})
        response = connection.getresponse()
        assert response.status == 200 and response.version == 11, (response.status, response.version)
        assert (response.getheader("Connection") or "").lower() != "close"
        assert json.loads(response.read())["timestep"] >= 0
        sockets.add(id(connection.sock))
        ports.add(connection.sock.getsockname()[1])
    nodelay = _server_socket_option(server, connection.sock.getsockname(), socket.TCP_NODELAY)
    connection.close()
    assert len(sockets) == 1 and len(ports) == 1, "the client had to reconnect: keep-alive broken"
    assert nodelay, "the server's socket for this connection has no TCP_NODELAY"


def _server_socket_option(server, client_address, option) -> int:
    """``option`` (IPPROTO_TCP) of the server-side socket accepted from ``client_address``,
    found among this process's sockets (the service runs in the test process)."""
    for candidate in psutil.Process().net_connections(kind="tcp"):
        if candidate.raddr and tuple(candidate.raddr) == tuple(client_address):
            duplicate = socket.socket(fileno=os.dup(candidate.fd))
            try:
                return duplicate.getsockopt(socket.IPPROTO_TCP, option)
            finally:
                duplicate.close()
    raise AssertionError(f"no server-side socket for the client {client_address}")


def test_memory_flat_after_2000_sessions(service):
    server, _ = service
    process = psutil.Process()
    connection = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=TIMEOUT_S)

    def churn(count):
        for i in range(count):
            connection.request("POST", "/sessions", json.dumps({"instruction": f"task {i % 50}"}),
                               {"Content-Type": "application/json"})
            response = connection.getresponse()
            sid = json.loads(response.read())["session_id"]
            connection.request("DELETE", f"/sessions/{sid}")
            assert connection.getresponse().read()

    churn(200)   # warm: caches, allocator pools
    before = process.memory_info().rss
    start = time.monotonic()
    churn(2000)
    growth = (process.memory_info().rss - before) / 2**20
    connection.close()
    print(f"2000 sessions created and deleted in {time.monotonic() - start:.1f} s: RSS +{growth:.1f} MiB")
    assert growth < 10 and request(server, "GET", "/health")[1]["sessions"] <= 5


def test_concurrent_sessions_are_isolated_and_batched(service):
    server, bundle = service
    instructions = ["pick the red cube", "push the button", "open the door", "close the lid"]
    frames = {name: episode(bundle, 4, seed=10 + index) for index, name in enumerate(instructions)}
    expected = {name: expected_steps(bundle, name, frames[name]) for name in instructions}
    sessions = {name: request(server, "POST", "/sessions", {"instruction": name})[1]["session_id"]
                for name in instructions}
    before = request(server, "GET", "/health")[1]
    answers = {name: [] for name in instructions}
    errors = []
    start = threading.Barrier(len(instructions))

    def client(name):
        try:
            start.wait(timeout=TIMEOUT_S)
            for frame in frames[name]:
                status, answer = request(server, "POST", f"/sessions/{sessions[name]}/frames",
                                         {"frames": {camera: raw(value) for camera, value in frame.items()}})
                assert status == 200, answer
                answers[name].append(answer)
        except Exception as error:  # reported by the main thread
            errors.append(error)

    threads = [threading.Thread(target=client, args=(name,)) for name in instructions]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=5 * TIMEOUT_S)
    assert not errors, errors
    for name in instructions:
        assert len(answers[name]) == len(frames[name])
        for answer, reference in zip(answers[name], expected[name]):
            assert_same(answer, reference, bundle)
    after = request(server, "GET", "/health")[1]
    steps, calls = after["steps"] - before["steps"], after["device_calls"] - before["device_calls"]
    print(f"{steps} steps of {len(instructions)} sessions in {calls} device calls")
    assert steps == 16 and calls < steps   # some steps of different sessions shared a call


def test_graceful_shutdown_finishes_the_step_in_flight(bundle, monkeypatch):
    server, thread = _start(bundle)
    sid = request(server, "POST", "/sessions", {"instruction": "hold the cup"})[1]["session_id"]
    body = {"frames": {camera: raw(value) for camera, value in episode(bundle, 1, seed=9)[0].items()}}
    started = threading.Event()
    step_batch = bundle.step_batch

    def slow_step(*args):
        started.set()
        time.sleep(1.0)
        return step_batch(*args)

    monkeypatch.setattr(bundle, "step_batch", slow_step)
    result = {}
    client = threading.Thread(target=lambda: result.update(answer=request(server, "POST", f"/sessions/{sid}/frames",
                                                                          body)))
    client.start()
    assert started.wait(TIMEOUT_S)
    _stop(server, thread)            # returns only after the step in flight was answered
    client.join(TIMEOUT_S)
    status, answer = result["answer"]
    assert status == 200 and answer["timestep"] == 0
    with pytest.raises(OSError):
        socket.create_connection(server.server_address[:2], timeout=2).recv(1)
