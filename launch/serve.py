r"""Serves a bundle over HTTP/JSON (``rmjax.serve.http``; stdlib server, loopback by default).

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.serve --bundle=BUNDLE \
        [--host=127.0.0.1] [--port=8080] [--batching] [--max_wait_ms=2] [--batch_sizes=1,2,4,8,16] \
        [--max_sessions=256] [--session_idle_s=600] [--socket_timeout_s=10] [--workers=32]

Loads and verifies the bundle, compiles the step functions, then answers::

  curl -s localhost:8080/health
  curl -s -XPOST localhost:8080/sessions -d '{"instruction": "pick up the block"}'
  curl -s -XPOST localhost:8080/sessions/ID/frames \
       -d '{"frames": {"front": {"image": "<base64 PNG>"}, "wrist": {"image": "..."}}}'
  curl -s localhost:8080/sessions/ID;  curl -s -XDELETE localhost:8080/sessions/ID

(see ``rmjax/serve/http.py`` for the frame formats, limits and error codes; the schema is at
``/openapi.json``). SIGTERM (or Ctrl-C) stops accepting, finishes the requests in flight and
exits 0. Binding to anything but
loopback exposes an unauthenticated service: put it behind your own access control.
"""

from __future__ import annotations

import os
import signal
import socket
import threading

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

from rmjax import logs  # noqa: E402

FLAGS = flags.FLAGS


def check_port(host: str, port: int) -> None:
    """Ends the process at once, before the bundle loads, when ``host:port`` cannot be listened on
    (taken by another server, or a privileged port); port 0 picks a free one later."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server itself binds
        try:
            probe.bind((host, port))
        except OSError as error:
            raise SystemExit(f"FATAL: --host={host} --port={port}: cannot listen there ({error.strerror}); "
                             "choose another --port (0: any free one)") from None


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("bundle", None, "Bundle directory (python -m launch.export).")
    flags.DEFINE_string("host", "127.0.0.1", "Address to bind (default: loopback only).")
    flags.DEFINE_integer("port", 8080, "Port (0: an ephemeral port, printed at start).")
    flags.DEFINE_bool("batching", True, "Batch the steps of different sessions (False: one global lock).")
    flags.DEFINE_float("max_wait_ms", 2.0, "Longest wait for more sessions' steps before a device call.")
    flags.DEFINE_list("batch_sizes", ["1", "2", "4", "8", "16"], "Session batch sizes compiled at start.")
    flags.DEFINE_integer("max_sessions", 256, "Session cap (a create beyond it is a 503).")
    flags.DEFINE_float("session_idle_s", 600.0, "Idle sessions expire after this many seconds.")
    flags.DEFINE_float("socket_timeout_s", 10.0, "A connection silent this long is closed.")
    flags.DEFINE_integer("workers", 32, "Threads serving connections.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.bundle:
        raise app.UsageError("--bundle is required")
    check_port(FLAGS.host, FLAGS.port)
    logs.setup(None)  # console only: no run directory
    from rmjax.serve.bundle import load_bundle
    from rmjax.serve.http import ServiceLimits, make_server

    limits = ServiceLimits(max_sessions=FLAGS.max_sessions, session_idle_s=FLAGS.session_idle_s,
                           socket_timeout_s=FLAGS.socket_timeout_s, workers=FLAGS.workers)
    bundle = load_bundle(FLAGS.bundle, batch_sizes=tuple(int(n) for n in FLAGS.batch_sizes))
    server = make_server(bundle, FLAGS.host, FLAGS.port, limits=limits, batching=FLAGS.batching,
                         max_wait_ms=FLAGS.max_wait_ms)
    stopping = threading.Thread(target=server.graceful_shutdown, name="graceful-shutdown")
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stopping.is_alive() or stopping.ident or stopping.start())
    print(f"serving {FLAGS.bundle} on {server.url}", flush=True)
    server.serve_forever()
    stopping.join()
    print("stopped: every request in flight was answered", flush=True)


if __name__ == "__main__":
    define_flags()
    app.run(main)
