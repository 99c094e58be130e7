"""Where a launcher writes: checked before anything heavy starts (issue 14.6: fail fast).

Every launcher calls ``ensure_writable_dir(FLAGS.out, "--out")`` (or its workdir) first thing
in ``main()``, before loading a model, a bundle or data, so a typo'd or read-only output
directory is a one-line error at second 0, not a traceback after an hour of evaluation.
``ensure_new_dir`` is the same for a directory that must not exist yet (a bundle).
"""

from __future__ import annotations

import os
import uuid


class OutputPathError(ValueError):
    """An output path that cannot be written (the message names the flag and the path)."""


def ensure_writable_dir(path: str | None, what: str) -> str:
    """Creates ``path`` (and its parents) if needed and proves it writable with a probe file.

    Args:
      path: the directory; empty or None is an error naming ``what``.
      what: the flag or field it came from, e.g. ``"--out"``.
    Returns:
      The absolute path.
    """
    if not path:
        raise OutputPathError(f"{what} is empty: give the output directory")
    directory = os.path.abspath(path)
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise OutputPathError(f"{what}={path}: exists and is not a directory")
    try:
        os.makedirs(directory, exist_ok=True)
        probe = os.path.join(directory, f".write_probe_{uuid.uuid4().hex}")
        with open(probe, "wb") as f:
            f.write(b"rmjax")
        os.remove(probe)
    except OSError as error:
        raise OutputPathError(f"{what}={path}: cannot write there ({type(error).__name__}: {error.strerror or error})"
                              ) from None
    return directory


def ensure_new_dir(path: str | None, what: str, *, overwrite: bool = False) -> str:
    """Checks that ``path`` does not exist yet (unless ``overwrite``) and that its parent is
    writable; creates nothing at ``path`` itself. Returns the absolute path."""
    if not path:
        raise OutputPathError(f"{what} is empty: give the directory to create")
    directory = os.path.abspath(path)
    if os.path.exists(directory) and not overwrite:
        raise OutputPathError(f"{what}={path} already exists (pass --overwrite to replace it)")
    ensure_writable_dir(os.path.dirname(directory), f"the parent directory of {what}")
    return directory


def exit_unless_writable(path: str | None, what: str, *, new: bool = False, overwrite: bool = False) -> str:
    """A launcher's first check: ``ensure_writable_dir`` (or ``ensure_new_dir`` with ``new``),
    ending the process with the one-line message instead of a traceback."""
    try:
        return ensure_new_dir(path, what, overwrite=overwrite) if new else ensure_writable_dir(path, what)
    except OutputPathError as error:
        raise SystemExit(f"FATAL: {error}") from None
