"""The filesystem layer: every user path goes through ``etils.epath``, and launchers check theirs first.

User paths (workdirs, data, stage-1 exports, bundles, reports, plots, operating points,
metrics and TensorBoard, calibration and closed-loop outputs) are turned into an
``epath.Path`` by ``as_path`` and read and written only through its methods (``open``,
``mkdir``, ``exists``, ``replace``, ``rmtree``, ...), the layer orbax and tfds use as well.
Libraries that take a path string (orbax, ``tf.summary``, tfds) get ``str(as_path(...))``.
The rules:

* a URI (``scheme://...``) is kept intact: ``gs://``, ``s3://``, ``az://``, ``hf://`` and any
  scheme registered with ``epath.register_path_cls``. With TensorFlow installed, epath sends
  ``gs://`` through ``tf.io.gfile``, as ``tf.summary`` does; orbax writes array data through
  TensorStore's own GCS driver. A scheme no backend handles (``foo://x``), or a local path that
  looks like a mangled URI (``gs:/bucket``, what ``os.path.normpath("gs://bucket")`` gives), is
  an ``UnsupportedPathError`` naming the flag, never a local folder named ``foo:`` or ``gs:``.
* a local path is made absolute (orbax refuses relative ones) and otherwise left as it is.

Every launcher calls ``exit_unless_writable(FLAGS.out, "--out")`` (or its workdir) first thing in
``main()``, before loading a model, a bundle or data, so a typo'd, read-only or unsupported output
path is a one-line error at second 0, not a traceback after an hour of evaluation (issue 14.6).
``ensure_new_dir`` is the same for a directory that must not exist yet (a bundle).
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Collection

from etils import epath
from etils.epath import register

# RFC 3986 scheme, then "://".
_URI = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
# "gs:", "s3:" ... as the first component of a local path: a URI that lost a slash.
_MANGLED_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:(/|$)")


class PathError(ValueError):
    """A user path that cannot be used (the message names the flag and the path)."""


class UnsupportedPathError(PathError):
    """A path that no filesystem backend can open (an unknown ``scheme://``)."""


class OutputPathError(PathError):
    """An output path that cannot be written (the message names the flag and the path)."""


def _label(path, what: str | None) -> str:
    return f"{what}={path}" if what else str(path)


def is_local(path: str | os.PathLike) -> bool:
    """True for a local path, False for a URI (``gs://bucket/run``); reads nothing."""
    return _URI.match(os.fspath(path)) is None


def known_schemes() -> list[str]:
    """The URI prefixes epath has a backend for (``gs://``, ``s3://``, ...)."""
    return sorted(register._URI_PREFIXES_TO_CLS)  # noqa: SLF001 - epath keeps its table there


def as_path(path: str | os.PathLike, what: str | None = None) -> epath.Path:
    """``path`` as an ``epath.Path``: a URI intact, a local path made absolute.

    Args:
      path: a local path or a URI with a registered backend.
      what: the flag or field it came from (``"--workdir"``), named in errors.
    Raises:
      UnsupportedPathError: an unknown scheme or a mangled URI (module docstring).
      PathError: an empty path.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise PathError(f"{_label(path, what)}: a path must be a string, got {type(path).__name__}")
    text = os.fspath(path)
    if not text:
        raise PathError(f"{what or 'the path'} is empty")
    match = _URI.match(text)
    if match is None:
        if _MANGLED_URI.match(text):
            raise UnsupportedPathError(
                f"{_label(text, what)}: looks like a URI missing a slash (write {text.split(':')[0]}://...); "
                "refusing to use it as a local folder")
        return epath.Path(os.path.abspath(text))
    try:
        return epath.Path(text)
    except KeyError:
        raise UnsupportedPathError(
            f"{_label(text, what)}: no filesystem backend handles {match.group(1)}:// (known: "
            f"{', '.join(known_schemes())} and local paths)") from None


def relative_files(directory: str | os.PathLike, exclude: Collection[str] = ()) -> list[str]:
    """Every file under ``directory`` but ``exclude``, as sorted ``/``-joined relative paths."""
    directory = as_path(directory)
    files = []
    for root, _, names in directory.walk():
        for name in names:
            relative = (root / name).relative_to(directory).as_posix()
            if relative not in exclude:
                files.append(relative)
    return sorted(files)


def copy_file(source: str | os.PathLike, destination: str | os.PathLike, *, chunk_bytes: int = 16 << 20) -> None:
    """Copies one file's bytes between any two backends (local to ``gs://`` and back), in chunks
    (``epath.Path.copy`` picks one backend for both ends)."""
    with as_path(source).open("rb") as reader, as_path(destination).open("wb") as writer:
        while chunk := reader.read(chunk_bytes):
            writer.write(chunk)


def write_text_atomic(path: str | os.PathLike, text: str) -> epath.Path:
    """Writes ``text`` to ``path`` through ``PATH.tmp`` and a replace (a reader never sees half a
    file); a local file is fsync'd before the replace (it survives a crash right after)."""
    path = as_path(path)
    staging = path.parent / (path.name + ".tmp")
    with staging.open("w") as f:
        f.write(text)
        if is_local(staging):
            f.flush()
            os.fsync(f.fileno())
    staging.replace(path)
    return path


def ensure_writable_dir(path: str | os.PathLike | None, what: str) -> str:
    """Creates ``path`` (and its parents) if needed and proves it writable with a probe file.

    Args:
      path: the directory (local or a URI); empty or None is an error naming ``what``.
      what: the flag or field it came from, e.g. ``"--out"``.
    Returns:
      The path as ``as_path`` gives it (absolute when local), as a string.
    """
    if not path:
        raise OutputPathError(f"{what} is empty: give the output directory")
    directory = as_path(path, what)
    try:
        if directory.exists() and not directory.is_dir():
            raise OutputPathError(f"{what}={path}: exists and is not a directory")
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".write_probe_{uuid.uuid4().hex}"
        probe.write_bytes(b"rmjax")
        probe.unlink()
    except OutputPathError:
        raise
    except Exception as error:  # noqa: BLE001 - OSError locally, the backend's own errors remotely
        reason = getattr(error, "strerror", None) or error
        raise OutputPathError(f"{what}={path}: cannot write there ({type(error).__name__}: {reason})") from None
    return str(directory)


def ensure_new_dir(path: str | os.PathLike | None, what: str, *, overwrite: bool = False) -> str:
    """Checks that ``path`` does not exist yet (unless ``overwrite``) and that its parent is
    writable; creates nothing at ``path`` itself. Returns the path as ``ensure_writable_dir``."""
    if not path:
        raise OutputPathError(f"{what} is empty: give the directory to create")
    directory = as_path(path, what)
    if directory.exists() and not overwrite:
        raise OutputPathError(f"{what}={path} already exists (pass --overwrite to replace it)")
    ensure_writable_dir(directory.parent, f"the parent directory of {what}")
    return str(directory)


def exit_unless_writable(path: str | None, what: str, *, new: bool = False, overwrite: bool = False) -> str:
    """A launcher's first check: ``ensure_writable_dir`` (or ``ensure_new_dir`` with ``new``),
    ending the process with the one-line message instead of a traceback."""
    try:
        return ensure_new_dir(path, what, overwrite=overwrite) if new else ensure_writable_dir(path, what)
    except PathError as error:
        raise SystemExit(f"FATAL: {error}") from None


def exit_unless_supported(path: str | None, what: str) -> str | None:
    """A launcher's check of an input path (data, a checkpoint): ``as_path`` or the one-line
    message naming ``what``; an empty path passes (the config reports it where it is needed)."""
    if not path:
        return path
    try:
        return str(as_path(path, what))
    except PathError as error:
        raise SystemExit(f"FATAL: {error}") from None
