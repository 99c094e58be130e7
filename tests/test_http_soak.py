"""A service that stays up: a bounded soak (16 sessions coming and going, errors 0, memory before and
after) and ``launch/serve.py``'s SIGTERM, which finishes the steps in flight and exits 0.

The soak runs ``RMJAX_SOAK_S`` seconds (default 20 in CI; 60 for the issue's full soak, also
``benchmarks/serving_latency.py --mode concurrency --soak 60``). All traffic goes to 127.0.0.1.
"""

from __future__ import annotations

import http.client
import json
import os
import signal
import subprocess
import sys
import threading
import time

import psutil
import pytest

from test_http_service import _start, _stop, episode, raw, shared_service_bundle
from tiny_monitor import shared_loaded_tiny_bundle, shared_tiny_bundle

SOAK_S = float(os.environ.get("RMJAX_SOAK_S", "20"))
SESSIONS = 16
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _call(connection, method, path, body=None):
    connection.request(method, path, body, {"Content-Type": "application/json"})
    response = connection.getresponse()
    return response.status, json.loads(response.read())


@pytest.mark.slow
def test_soak_16_sessions_errors_0_memory_flat():
    bundle = shared_service_bundle()
    server, thread = _start(bundle)
    bodies = [json.dumps({"frames": {camera: raw(value) for camera, value in frame.items()}})
              for frame in episode(bundle, 4, seed=21)]
    process = psutil.Process()
    errors, steps, sessions = [], [0] * SESSIONS, [0] * SESSIONS
    deadline = time.monotonic() + SOAK_S
    warm = threading.Event()

    def client(index):
        connection = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=60)
        try:
            while time.monotonic() < deadline:
                status, created = _call(connection, "POST", "/sessions", json.dumps({"instruction": f"task {index}"}))
                assert status == 201, created
                for step in range(5 + (index + sessions[index]) % 11):   # sessions of different lengths
                    status, answer = _call(connection, "POST", f"/sessions/{created['session_id']}/frames",
                                           bodies[step % len(bodies)])
                    assert status == 200 and answer["timestep"] == step, answer
                    steps[index] += 1
                assert _call(connection, "DELETE", f"/sessions/{created['session_id']}")[0] == 200
                sessions[index] += 1
                warm.set()
        except Exception as error:  # reported by the main thread
            errors.append(f"client {index}: {type(error).__name__}: {error}")
        finally:
            connection.close()

    try:
        threads = [threading.Thread(target=client, args=(i,)) for i in range(SESSIONS)]
        for worker in threads:
            worker.start()
        warm.wait(SOAK_S)
        before = process.memory_info().rss / 2**20   # after the first sessions: caches and pools are warm
        for worker in threads:
            worker.join(SOAK_S + 120)
        after = process.memory_info().rss / 2**20
        connection = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=60)
        health = _call(connection, "GET", "/health")[1]
        connection.close()
    finally:
        _stop(server, thread)
    print(f"soak {SOAK_S:.0f} s x {SESSIONS} sessions: {sum(sessions)} sessions, {sum(steps)} steps in "
          f"{health['device_calls']} device calls, errors {len(errors)}, RSS {before:.0f} -> {after:.0f} MiB")
    assert errors == [] and sum(steps) > SESSIONS and health["sessions"] == 0
    assert after - before < 50


@pytest.mark.slow
def test_sigterm_finishes_steps_in_flight_and_exits_0():
    _, path = shared_tiny_bundle()
    command = [sys.executable, "-m", "launch.serve", f"--bundle={path}", "--port=0", "--batch_sizes=1"]
    server = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env={**os.environ, "OMP_NUM_THREADS": "1", "TF_CPP_MIN_LOG_LEVEL": "2"})
    try:
        started = time.monotonic()
        line = ""
        while "serving" not in line and time.monotonic() - started < 600:
            line = server.stdout.readline()
            assert line or server.poll() is None, "launch.serve exited before serving"
        port = int(line.rsplit(":", 1)[1])
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        sid = _call(connection, "POST", "/sessions", json.dumps({"instruction": "stack the cups"}))[1]["session_id"]
        bundle = shared_loaded_tiny_bundle()
        bodies = [json.dumps({"frames": {camera: raw(value) for camera, value in frame.items()}})
                  for frame in episode(bundle, 40, seed=22)]
        answers = []

        def stream():
            for body in bodies:
                try:
                    status, answer = _call(connection, "POST", f"/sessions/{sid}/frames", body)
                except (ConnectionError, http.client.HTTPException):
                    return                      # the server closed the connection after draining
                answers.append(status)
                if status != 200:
                    return

        client = threading.Thread(target=stream)
        client.start()
        while len(answers) < 3 and client.is_alive():
            time.sleep(0.01)
        server.send_signal(signal.SIGTERM)      # steps keep arriving while the service drains
        client.join(120)
        assert server.wait(120) == 0
        output = server.stdout.read()
        assert "every request in flight was answered" in output, output[-2000:]
        assert answers[:3] == [200] * 3 and set(answers) <= {200, 503}, answers   # no request dropped unanswered
    finally:
        if server.poll() is None:
            server.kill()
            server.wait(30)
