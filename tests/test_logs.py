"""rmjax.logs: library INFO lines (orbax, jax, absl) stay off the console but reach log.txt.

A launcher-like script (absl ``app.run``, ``logs.setup(DIR)`` in ``main``) saves an orbax
checkpoint, which logs a few dozen INFO lines, then logs a line of its own.
"""

from __future__ import annotations

import logging
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

from rmjax import logs

ROOT = pathlib.Path(__file__).resolve().parents[1]
OWN_LINE = "own line from the launcher"


def _run_launcher(tmp_path, *flags_) -> tuple[str, str]:
    """(stderr, log.txt) of the script run with ``flags_``."""
    run = tmp_path / "run"
    script = tmp_path / "launcher.py"
    script.write_text(textwrap.dedent(f"""
        import logging
        from absl import app
        import numpy as np
        import orbax.checkpoint as ocp
        from rmjax import logs

        def main(argv):
            logs.setup({str(run)!r})
            with ocp.StandardCheckpointer() as checkpointer:
                checkpointer.save({str(run / "ckpt")!r}, {{"a": np.zeros(3)}}, force=True)
            logging.info({OWN_LINE!r})
            logging.warning("a warning is always shown")

        app.run(main)
    """))
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", XLA_FLAGS="")
    done = subprocess.run([sys.executable, str(script), *flags_], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stderr, (run / logs.LOG_FILE).read_text()


def test_library_info_goes_to_the_file_not_the_console(tmp_path):
    stderr, log = _run_launcher(tmp_path)
    orbax_lines = [line for line in log.splitlines() if " INFO absl " in line and "checkpoint" in line]
    assert len(orbax_lines) >= 5, log
    assert OWN_LINE in log and "a warning is always shown" in log
    assert OWN_LINE in stderr and "a warning is always shown" in stderr
    assert len(stderr.splitlines()) == 2, stderr
    for line in orbax_lines:
        assert line.split("] ", 1)[1][:60] not in stderr


def test_verbosity_shows_library_lines_on_the_console(tmp_path):
    stderr, log = _run_launcher(tmp_path, "--verbosity=1")
    assert "orbax-checkpoint version" in stderr and OWN_LINE in stderr
    assert "orbax-checkpoint version" in log


@pytest.fixture
def root_logger():
    """The root logger with one console handler writing to a list; restored afterwards."""
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    lines = []

    class ListHandler(logging.StreamHandler):
        def emit(self, record):
            lines.append(record.getMessage())

    root.handlers = [ListHandler()]
    yield root, lines
    for handler in root.handlers:
        if isinstance(handler, logging.FileHandler):
            handler.close()
    root.handlers, root.level = saved


def test_filter_by_logger_name_and_file(root_logger, tmp_path):
    root, lines = root_logger
    path = logs.setup(str(tmp_path))
    logging.getLogger("orbax.checkpoint").info("library info")
    logging.getLogger("jax._src.xla_bridge").warning("library warning")
    logging.getLogger("rmjax.train.checkpoint").info("rmjax info")
    assert lines == ["library warning", "rmjax info"]
    text = pathlib.Path(path).read_text()
    assert "library info" in text and "library warning" in text and "rmjax info" in text
    assert logs.setup(None, show_libraries=True) is None   # replaces the filter and the file
    logging.getLogger("orbax.checkpoint").info("library info again")
    assert lines[-1] == "library info again"
    assert "again" not in pathlib.Path(path).read_text()
