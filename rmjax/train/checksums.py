"""CRC32C manifests of a directory's files: what a checkpoint step was, checked before restore.

Orbax/tensorstore keep no checksums of array data, so a flipped byte inside an intact file
restores silently. ``Checkpointer`` writes ``checksums.json`` into each step just before orbax
commits it and calls ``first_mismatch`` before restoring it.

Manifest (JSON)::

    {"format": 1, "algorithm": "crc32c",
     "files": {"state/ocdbt.process_0/d/3f2a...": {"bytes": 2560, "crc32c": "9a0b1c2d"}, ...}}

Paths are relative to the directory, ``/``-separated, sorted. CRC32C (the checksum of
TFRecord and GCS) runs at ~1 ms/MB on one core with its C implementation; every file is read
once per ``compute_manifest`` and once per ``first_mismatch``. Files are read through
``etils.epath`` (``rmjax.paths``), so a checkpoint on ``gs://`` is checked where it lies.
"""

from __future__ import annotations

import json
import os
from collections.abc import Collection

import google_crc32c

from rmjax import paths

MANIFEST_FILE = "checksums.json"
ALGORITHM = "crc32c"
FORMAT = 1
_CHUNK_BYTES = 8 << 20


def file_crc32c(path: str | os.PathLike) -> str:
    """CRC32C of a file's bytes as 8 hex digits, read in 8 MiB chunks."""
    checksum = google_crc32c.Checksum()
    with paths.as_path(path).open("rb") as f:
        while chunk := f.read(_CHUNK_BYTES):
            checksum.update(chunk)
    return checksum.hexdigest().decode()


def compute_manifest(directory: str | os.PathLike, *, exclude: Collection[str] = ()) -> dict:
    """The manifest of every file under ``directory`` except ``exclude`` (relative paths)."""
    directory = paths.as_path(directory)
    files = {}
    for relative in paths.relative_files(directory, (MANIFEST_FILE, *exclude)):
        path = directory / relative
        files[relative] = {"bytes": path.stat().length, ALGORITHM: file_crc32c(path)}
    return {"format": FORMAT, "algorithm": ALGORITHM, "files": files}


def write_manifest(directory: str | os.PathLike, manifest: dict) -> str:
    """Writes ``directory/checksums.json`` atomically (temporary file + rename; fsync'd when
    local); returns its path."""
    path = paths.as_path(directory) / MANIFEST_FILE
    return str(paths.write_text_atomic(path, json.dumps(manifest, indent=1, sort_keys=True)))


def read_manifest(directory: str | os.PathLike) -> dict | None:
    """The manifest in ``directory``, None when it has none; ValueError when it is unreadable."""
    path = paths.as_path(directory) / MANIFEST_FILE
    if not path.exists():
        return None
    try:
        with path.open() as f:
            manifest = json.load(f)
        entries = manifest["files"]
        if manifest["algorithm"] != ALGORITHM or not all(
            isinstance(e, dict) and set(e) == {"bytes", ALGORITHM} for e in entries.values()
        ):
            raise ValueError(f"algorithm {manifest['algorithm']!r} or file entries not as written")
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        raise ValueError(f"{path} is not a checksum manifest ({type(error).__name__}: {error})") from error
    return manifest


def first_mismatch(directory: str | os.PathLike, manifest: dict) -> str | None:
    """None when every file of ``manifest`` is in ``directory`` with its size and checksum.

    Otherwise a sentence naming the first file (in path order) that is missing, has another size
    or another checksum. Sizes are checked for all files before any file is read. Files that
    the manifest does not list are not checked.
    """
    directory = paths.as_path(directory)
    entries = sorted(manifest["files"].items())
    for relative, entry in entries:
        path = directory / relative
        if not path.is_file():
            return f"{relative} is missing"
        size = path.stat().length
        if size != entry["bytes"]:
            return f"{relative} has {size} bytes, {entry['bytes']} when saved"
    for relative, entry in entries:
        actual = file_crc32c(directory / relative)
        if actual != entry[ALGORITHM]:
            return f"{relative} has crc32c {actual}, {entry[ALGORITHM]} when saved"
    return None
