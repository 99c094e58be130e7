"""The HTTP service on 127.0.0.1 (ephemeral port, server in a thread): sessions, both frame
formats, 4xx on bad requests with every session intact, concurrent sessions isolated."""

from __future__ import annotations

import base64
import io
import json
import re
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest
from PIL import Image

from rmjax.serve import StreamingMonitor
from rmjax.serve.http import make_server
from tiny_monitor import shared_loaded_tiny_bundle

TIMEOUT_S = 60


@pytest.fixture(scope="module")
def service():
    bundle = shared_loaded_tiny_bundle()
    server = make_server(bundle, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server, bundle
    server.shutdown()
    server.server_close()
    thread.join(timeout=10)


def request(server, method, path, body=None, raw: bytes | None = None):
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(server.url + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=TIMEOUT_S) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read())


def png(frame):
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    return {"image": base64.b64encode(buffer.getvalue()).decode()}


def raw(frame):
    return {"data": base64.b64encode(frame.tobytes()).decode(), "shape": list(frame.shape), "dtype": "uint8"}


def episode(bundle, count, seed):
    rng = np.random.default_rng(seed)
    return [{camera: rng.integers(0, 256, (*bundle.image_hw, 3), dtype=np.uint8) for camera in bundle.cameras}
            for _ in range(count)]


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


def test_session_lifecycle_and_bad_requests(service):
    server, bundle = service
    status, health = request(server, "GET", "/health")
    assert status == 200 and health["status"] == "ok" and health["cameras"] == list(bundle.cameras)
    frames = episode(bundle, 5, seed=0)
    expected = expected_steps(bundle, "close the drawer", frames)
    status, created = request(server, "POST", "/sessions", {"instruction": "close the drawer"})
    assert status == 201
    sid = created["session_id"]
    encoders = [png, raw, png]
    for t in range(3):
        status, answer = request(server, "POST", f"/sessions/{sid}/frames",
                                 {"frames": {camera: encoders[t](frame) for camera, frame in frames[t].items()}})
        assert status == 200, answer
        assert_same(answer, expected[t], bundle)
        assert answer["session_id"] == sid and answer["latency_ms"] > 0

    camera, other = bundle.cameras
    good = {name: png(frame) for name, frame in frames[3].items()}
    half = frames[3][camera][: bundle.image_hw[0] // 2]
    bad_requests = [
        ("POST", f"/sessions/{sid}/frames", None, b"{not json", 400, "malformed JSON"),
        ("POST", f"/sessions/{sid}/frames", [1, 2], None, 400, "JSON object"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {camera: good[camera]}}, None, 400, f"missing \\['{other}'\\]"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {**good, "top": good[camera]}}, None, 400, "unknown"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {**good, camera: png(half)}}, None, 400, "shape"),
        ("POST", f"/sessions/{sid}/frames", {"frames": {**good, camera: raw(half)}}, None, 400, "shape"),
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
        ("POST", "/sessions", {"instruction": ""}, None, 400, "instruction"),
    ]
    for method, path, body, raw_body, code, message in bad_requests:
        status, answer = request(server, method, path, body, raw_body)
        assert status == code, (path, body, answer)
        assert re.search(message, answer["error"]), answer
    status, state = request(server, "GET", f"/sessions/{sid}")
    assert status == 200 and state["num_steps"] == 3 and state["instruction"] == "close the drawer"
    assert_same(state["last_prediction"], expected[2], bundle)

    jpeg_buffer = io.BytesIO()
    Image.fromarray(frames[3][camera]).save(jpeg_buffer, format="JPEG", quality=95)
    jpeg = {"image": base64.b64encode(jpeg_buffer.getvalue()).decode()}
    status, answer = request(server, "POST", f"/sessions/{sid}/frames", {"frames": {**good, camera: jpeg}})
    assert status == 200 and answer["timestep"] == 3   # lossy: accepted, values not compared
    assert request(server, "DELETE", f"/sessions/{sid}") == (200, {"deleted": sid})
    assert request(server, "GET", f"/sessions/{sid}")[0] == 404


def test_concurrent_sessions_are_isolated(service):
    server, bundle = service
    instructions = ["pick the red cube", "push the button", "open the door"]
    frames = {name: episode(bundle, 4, seed=10 + index) for index, name in enumerate(instructions)}
    expected = {name: expected_steps(bundle, name, frames[name]) for name in instructions}
    sessions = {name: request(server, "POST", "/sessions", {"instruction": name})[1]["session_id"]
                for name in instructions}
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
    assert request(server, "GET", "/health")[1]["sessions"] >= len(instructions)
