"""TFRecord files and ``tf.train.Example`` bytes at the byte level: headers, ranged reads, layouts.

Everything here reads through ``etils.epath`` (local disk, ``gs://`` and whatever other
filesystem tfds and orbax use), never ``open``/``os.pread``, so a dataset on a bucket is read
the same way as one on disk.

* ``index_tfrecord`` walks a TFRecord file's record headers (``[length u64][masked crc u32]
  [data][masked crc u32]``), checking each length's CRC32C.
* ``RangeReader`` reads byte ranges of files from several threads at once (tf.data's), each
  read on a handle no other read holds, and checks each range's CRC32C.
* ``example_layout`` finds, inside one serialized ``tf.train.Example`` (a tfds episode), the
  byte range of every feature and of every value of chosen ``BytesList`` features (the
  encoded frames of a camera), by walking the protobuf wire format; ``join_entries`` turns
  some of those feature ranges back into a valid, smaller ``tf.train.Example``.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import struct
import threading
from collections.abc import Iterable, Sequence

import google_crc32c
from etils import epath

from rmjax.data.validation import EpisodeError

_HEADER = struct.Struct("<QI")  # record length, masked CRC32C of the length
CRC_BYTES = 4
# Ranges closer than this are read with one call (the protobuf framing between two frames of a
# camera is a few bytes; a larger gap costs less than another request to a remote filesystem).
MERGE_GAP = 4096


def masked_crc(data: bytes) -> int:
    """TFRecord's masked CRC32C."""
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def crc32c(data: bytes) -> int:
    return google_crc32c.value(data)


@dataclasses.dataclass(frozen=True)
class RecordLocation:
    """Where one serialized episode lies: ``path``, byte ``offset`` of the data, ``length``."""

    path: str
    offset: int
    length: int


def index_tfrecord(path: str, expected: int | None = None) -> tuple[list[RecordLocation], str | None]:
    """Walks a TFRecord file's headers; returns the records and a problem (or None).

    A truncated tail or a corrupt length header ends the walk: the records before it are
    returned, with the problem described (including how many of ``expected`` are lost).
    """
    records, offset = [], 0
    with epath.Path(path).open("rb") as f:
        size = f.seek(0, 2)
        f.seek(0)
        while offset < size:
            header = f.read(_HEADER.size)
            if len(header) < _HEADER.size:
                return records, _lost(path, offset, "truncated record header", len(records), expected)
            length, length_crc = _HEADER.unpack(header)
            if masked_crc(header[:8]) != length_crc:
                return records, _lost(path, offset, "corrupt record header (length CRC mismatch)", len(records),
                                      expected)
            data_offset = offset + _HEADER.size
            end = data_offset + length + CRC_BYTES
            if end > size:
                return records, _lost(path, offset, f"truncated record ({size - data_offset} of {length} bytes)",
                                      len(records), expected)
            records.append(RecordLocation(path, data_offset, length))
            offset = end
            f.seek(offset)
    if expected is not None and len(records) != expected:
        return records, f"{path}: holds {len(records)} records, dataset_info.json says {expected}"
    return records, None


def _lost(path, offset, what, found, expected):
    lost = "" if expected is None else f"; {expected - found} of {expected} episodes in this shard are lost"
    return f"{path} at byte {offset}: {what}{lost}"


class RangeReader:
    """Reads byte ranges of files through ``epath``; safe to call from several threads.

    A handle has one file position, so each read borrows a handle of its file that no other
    read holds (opening one when none is free) and gives it back; the ``max_idle`` most recently
    used idle handles stay open (tf.data threads come and go: nothing is tied to a thread).
    """

    def __init__(self, max_idle: int = 64):
        self._lock = threading.Lock()
        self._idle: collections.OrderedDict = collections.OrderedDict()  # handle -> path, least recent first
        self._max_idle = max_idle

    @contextlib.contextmanager
    def _handle(self, path: str):
        with self._lock:
            handle = next((h for h, p in reversed(self._idle.items()) if p == path), None)
            if handle is not None:
                del self._idle[handle]
        if handle is None:
            handle = epath.Path(path).open("rb")
        try:
            yield handle
        finally:
            with self._lock:
                self._idle[handle] = path
                evicted = self._idle.popitem(last=False)[0] if len(self._idle) > self._max_idle else None
            if evicted is not None:
                evicted.close()

    def read(self, path: str, offset: int, length: int, what: str) -> bytes:
        """``length`` bytes at ``offset``; EpisodeError(``what``) when the file is shorter."""
        with self._handle(path) as handle:
            handle.seek(offset)
            data = handle.read(length)
        if len(data) != length:
            raise EpisodeError(what, "record", f"truncated record: {path} ends before byte {offset + length} (or "
                               "the episode index is stale: rebuild it with python -m data_pipelines.build_index)")
        return data

    def read_checked(self, path: str, base: int, ranges: Sequence[tuple[int, int, int]], what: str) -> list[bytes]:
        """The bytes of each ``(offset, length, crc32c)`` range (offsets relative to ``base``).

        Ranges closer than ``MERGE_GAP`` are read together; every range's CRC32C is checked
        (a mismatch is an EpisodeError naming the file and byte).
        """
        order = sorted(range(len(ranges)), key=lambda i: ranges[i][0])
        out: list[bytes] = [b""] * len(ranges)
        group: list[int] = []

        def flush():
            start = ranges[group[0]][0]
            stop = max(ranges[i][0] + ranges[i][1] for i in group)
            data = self.read(path, base + start, stop - start, what)
            for i in group:
                offset, length, crc = ranges[i]
                piece = data[offset - start: offset - start + length]
                if crc32c(piece) != crc:
                    raise EpisodeError(what, "record", f"corrupt data (CRC mismatch) in {path} at byte "
                                       f"{base + offset}")
                out[i] = piece

        for i in order:
            if group and ranges[i][0] > max(ranges[j][0] + ranges[j][1] for j in group) + MERGE_GAP:
                flush()
                group = []
            group.append(i)
        if group:
            flush()
        return out

    def close(self) -> None:
        """Closes the idle handles (a read still running keeps its own until it ends)."""
        with self._lock:
            handles = list(self._idle)
            self._idle.clear()
        for handle in handles:
            handle.close()


# --------------------------------------------------------------------------------------------
# The protobuf wire format of tf.train.Example:
#   Example  { Features features = 1; }
#   Features { map<string, Feature> feature = 1; }   (each entry: string key = 1; Feature value = 2)
#   Feature  { oneof { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3 } }
#   *List    { repeated value = 1; }                  (floats and ints packed by TF's writers)

_KINDS = {1: "bytes", 2: "float", 3: "int64"}


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if pos >= len(data):
            raise ValueError("truncated varint")
        byte = data[pos]
        value |= (byte & 0x7F) << shift
        pos += 1
        if byte < 0x80:
            return value, pos
        shift += 7


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _fields(data: bytes, start: int, end: int):
    """``(field number, wire type, value start, value end)`` of each field in ``data[start:end]``."""
    pos = start
    while pos < end:
        tag, pos = _varint(data, pos)
        number, wire = tag >> 3, tag & 7
        if wire == 2:
            length, pos = _varint(data, pos)
            value_start, pos = pos, pos + length
        elif wire == 0:
            value_start = pos
            _, pos = _varint(data, pos)
        elif wire in (1, 5):
            value_start, pos = pos, pos + (8 if wire == 1 else 4)
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if pos > end:
            raise ValueError("field runs past its message")
        yield number, wire, value_start, pos


@dataclasses.dataclass(frozen=True)
class FeatureLayout:
    """One feature of a serialized Example.

    ``entry``: ``(start, end)`` of its whole map entry (framing included: ``join_entries``
    concatenates entries); ``kind``: ``bytes``/``float``/``int64``; ``count``: number of values;
    ``values``: ``(start, end)`` of each value (``bytes`` features asked for, else None).
    """

    entry: tuple[int, int]
    kind: str
    count: int
    values: tuple[tuple[int, int], ...] | None = None


def example_layout(record: bytes, value_keys: Iterable[str] = ()) -> dict[str, FeatureLayout]:
    """The layout of every feature of one serialized ``tf.train.Example``.

    ``value_keys``: ``bytes`` features whose individual values are located (e.g. the image
    keys). Raises ValueError on bytes that are not an Example.
    """
    value_keys = set(value_keys)
    layout = {}
    for number, wire, start, end in _fields(record, 0, len(record)):
        if number != 1 or wire != 2:
            continue
        for entry_number, entry_wire, entry_start, entry_end in _fields(record, start, end):
            if entry_number != 1 or entry_wire != 2:
                continue
            key, feature = None, None
            for field, field_wire, value_start, value_end in _fields(record, entry_start, entry_end):
                if field == 1 and field_wire == 2:
                    key = record[value_start:value_end].decode("utf-8")
                elif field == 2 and field_wire == 2:
                    feature = (value_start, value_end)
            if key is None:
                raise ValueError("a feature map entry without a key")
            prefix = 1 + len(_encode_varint(entry_end - entry_start))  # tag byte + length varint
            layout[key] = _feature_layout(record, (entry_start - prefix, entry_end), feature, key in value_keys)
    return layout


def _feature_layout(record, entry, feature, want_values) -> FeatureLayout:
    if feature is None or feature[0] == feature[1]:
        return FeatureLayout(entry, "bytes", 0, () if want_values else None)
    kind_number, _, list_start, list_end = list(_fields(record, *feature))[-1]  # the oneof's one field
    kind = _KINDS.get(kind_number)
    if kind is None:
        raise ValueError(f"unknown Feature kind {kind_number}")
    count, values = 0, []
    for _, wire, start, end in _fields(record, list_start, list_end):
        if kind == "bytes":
            values.append((start, end))
            count += 1
        elif wire != 2:
            count += 1  # one unpacked value
        elif kind == "float":
            count += (end - start) // 4
        else:
            count += sum(1 for byte in record[start:end] if byte < 0x80)  # one varint ends at each such byte
    return FeatureLayout(entry, kind, count, tuple(values) if want_values and kind == "bytes" else None)


def join_entries(entries: Iterable[bytes]) -> bytes:
    """Map entries (``FeatureLayout.entry`` bytes) -> a serialized ``tf.train.Example`` of just them."""
    features = b"".join(entries)
    return b"\x0a" + _encode_varint(len(features)) + features
