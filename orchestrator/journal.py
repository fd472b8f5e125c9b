"""The record's journal: what the recorder receives, appended to disk as the run goes.

The sorted record files (``telemetry.csv``, ``channel.csv``, ...) can only be written
once a run is over: a row's formation error needs its leader's row, and the files are
sorted so that two runs can be compared byte for byte. Until then the record lives in
``journal.msgpack`` in the run folder: a stream of msgpack arrays, one per thing
recorded, in arrival order:

- ``["m", fields]``: a record message (telemetry, channel records, a vehicle's event,
  an ack), its fields as the control codec packs them (``type`` is the message code);
- ``["c", sample, receiver, rows]``: channel decisions handed over without a message
  (the in-process engine);
- ``["e", event]``: an event of the orchestrator (a JSON object).

The engines flush it after every sample (one ``write`` to the kernel: a crash of any
process, SIGKILL included, loses at most the sample in progress; an ``fsync`` at the
end makes it durable). A journal cut in the middle of an entry is read up to the last
whole entry. When the record files are written the journal is removed; a run folder
that still has one was cut, and ``fleet summarize`` rebuilds the record from it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack

from fleet_agents.errors import RecordError
from fleet_agents.wire.messages import MESSAGE_TYPES, Message

__all__ = ["JOURNAL_NAME", "Entry", "Journal", "read_journal"]

JOURNAL_NAME = "journal.msgpack"


def _fields(msg: Message) -> dict[str, Any]:
    fields = msg.model_dump(mode="python", exclude={"kind"})
    fields["type"] = msg.TYPE
    return fields


class Journal:
    """An append-only journal file; entries are buffered until :meth:`flush`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)
        self._buffer = bytearray()
        self._packer = msgpack.Packer(use_bin_type=True)

    def message(self, msg: Message) -> None:
        self._buffer += self._packer.pack(("m", _fields(msg)))

    def channel(self, sample: int, receiver: int, rows: list[tuple[Any, ...]]) -> None:
        self._buffer += self._packer.pack(("c", sample, receiver, rows))

    def event(self, event: dict[str, Any]) -> None:
        self._buffer += self._packer.pack(("e", event))

    def flush(self) -> None:
        """Hand what was recorded since the last flush to the kernel (one write)."""
        if self._fd is None or not self._buffer:
            return
        data, self._buffer = bytes(self._buffer), bytearray()
        written = 0
        while written < len(data):
            written += os.write(self._fd, data[written:])

    def close(self, *, remove: bool = False) -> None:
        """Flush, fsync and close; ``remove`` deletes the file (the record is written)."""
        if self._fd is not None:
            self.flush()
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None
        if remove:
            self.path.unlink(missing_ok=True)


Entry = Message | tuple[int, int, list[tuple[Any, ...]]] | dict[str, Any]
"""A journal entry as read: a message, channel rows ``(sample, receiver, rows)``, or an
orchestrator event."""


def read_journal(
    path: Path, on_bad: Callable[[RecordError], None] | None = None
) -> Iterator[Entry]:
    """Every whole entry of a journal, in order: a :class:`Message`, a
    ``(sample, receiver, rows)`` triple, or an orchestrator event (a dict). A cut last
    entry is ignored. An entry that does not read is a :class:`RecordError`, or, with
    ``on_bad``, reported to it and the end of what is read (a tail of garbage, as a
    power cut can leave, loses only itself)."""
    unpacker = msgpack.Unpacker(raw=False, use_list=False, strict_map_key=False)
    n = 0
    with path.open("rb") as fh:
        while chunk := fh.read(1 << 20):
            unpacker.feed(chunk)
            try:
                for raw in unpacker:
                    entry = _entry(path, raw, n)
                    yield entry
                    n += 1
            except (RecordError, ValueError, msgpack.UnpackException) as exc:
                error = (
                    exc
                    if isinstance(exc, RecordError)
                    else RecordError(f"{path}: entry {n} does not read: {exc}")
                )
                if on_bad is None:
                    raise error from None
                on_bad(error)
                return


def _entry(path: Path, entry: Any, n: int) -> Entry:
    try:
        tag = entry[0]
        if tag == "m":
            fields = dict(entry[1])
            return MESSAGE_TYPES[fields.pop("type")].model_validate(fields)
        if tag == "c":
            return int(entry[1]), int(entry[2]), [tuple(r) for r in entry[3]]
        if tag == "e":
            return dict(entry[1])
    except Exception as exc:
        raise RecordError(f"{path}: entry {n} does not read: {exc}") from None
    raise RecordError(f"{path}: entry {n}: expected a tag m, c or e, got {tag!r}")
