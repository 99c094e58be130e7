r"""Serves a bundle over HTTP/JSON (``rmjax.serve.http``; stdlib server, loopback by default).

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.serve --bundle=BUNDLE \
        [--host=127.0.0.1] [--port=8080]

Loads and verifies the bundle, compiles the step functions, then answers::

  curl -s localhost:8080/health
  curl -s -XPOST localhost:8080/sessions -d '{"instruction": "pick up the block"}'
  curl -s -XPOST localhost:8080/sessions/ID/frames \
       -d '{"frames": {"front": {"image": "<base64 PNG>"}, "wrist": {"image": "..."}}}'
  curl -s localhost:8080/sessions/ID;  curl -s -XDELETE localhost:8080/sessions/ID

(see ``rmjax/serve/http.py`` for the frame formats and error codes). Binding to anything but
loopback exposes an unauthenticated service: put it behind your own access control.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

from rmjax import logs  # noqa: E402

FLAGS = flags.FLAGS

def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("bundle", None, "Bundle directory (python -m launch.export).")
    flags.DEFINE_string("host", "127.0.0.1", "Address to bind (default: loopback only).")
    flags.DEFINE_integer("port", 8080, "Port (0: an ephemeral port, printed at start).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.bundle:
        raise app.UsageError("--bundle is required")
    logs.setup(None)  # console only: no run directory
    from rmjax.serve.bundle import load_bundle
    from rmjax.serve.http import make_server

    server = make_server(load_bundle(FLAGS.bundle), FLAGS.host, FLAGS.port)
    print(f"serving {FLAGS.bundle} on {server.url}", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


if __name__ == "__main__":
    define_flags()
    app.run(main)
