"""Append-only event log: JSON lines, fsynced, rotated by size, numbered so nothing repeats.

Every record gets `id` = previous id + 1; on start the log finds the last id it wrote
(current file, else the newest rotated one) by reading backwards to the last complete line,
however long that record is, so a restarted service continues the sequence instead of
writing anything twice. Rotation renames the full file
(events.jsonl → events.1.jsonl → …, keeping `keep` files) after its last record was
fsynced, so no record is lost across a rotation.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any


class EventLog:
    def __init__(self, directory: Path, max_bytes: int = 10_000_000, keep: int = 10, name: str = "events") -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.name, self.max_bytes, self.keep = name, max_bytes, keep
        self.path = self.directory / f"{name}.jsonl"
        self._drop_torn_tail()
        self.last_id = self._find_last_id()
        self._file = open(self.path, "ab")  # noqa: SIM115 - held open for the life of the log

    def _drop_torn_tail(self) -> None:
        """A kill -9 mid-write can leave a partial last line (never fsynced, never published): cut it."""
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        with open(self.path, "rb+") as f:
            data = f.read()
            if not data.endswith(b"\n"):
                f.truncate(data.rfind(b"\n") + 1)

    def rotated(self, i: int) -> Path:
        return self.directory / f"{self.name}.{i}.jsonl"

    def _find_last_id(self) -> int:
        for path in [self.path] + [self.rotated(i) for i in range(1, self.keep + 1)]:
            for line in _lines_backwards(path):
                try:
                    return int(json.loads(line)["id"])
                except (ValueError, KeyError, TypeError):
                    continue  # a torn last line (kill -9 mid-write): look further back
        return 0

    def append(self, records: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Number, write and fsync the records; returns them with their ids (ready to publish)."""
        if not records:
            return []
        out = []
        lines = []
        for rec in records:
            self.last_id += 1
            full = {"id": self.last_id, **rec}
            out.append(full)
            lines.append(json.dumps(full, sort_keys=True, default=str) + "\n")
        self._file.write("".join(lines).encode())
        self._file.flush()
        os.fsync(self._file.fileno())
        if self._file.tell() >= self.max_bytes:
            self._rotate()
        return out

    def mirror(self, records: list[dict[str, Any]], last_id: int | None = None) -> None:
        """Records another log numbered (a hot standby mirrors its primary's, service.availability.standby): those
        above this log's last id are written with their own ids and fsynced; `last_id` (the other
        log's last id) then moves the numbering past records this log never received, so the next
        record appended here repeats no id of the pair."""
        lines = []
        for rec in sorted(records, key=lambda r: int(r["id"])):
            if int(rec["id"]) > self.last_id:
                self.last_id = int(rec["id"])
                lines.append(json.dumps(rec, sort_keys=True, default=str) + "\n")
        if lines:
            self._file.write("".join(lines).encode())
            self._file.flush()
            os.fsync(self._file.fileno())
            if self._file.tell() >= self.max_bytes:
                self._rotate()
        if last_id is not None:
            self.last_id = max(self.last_id, last_id)

    def _rotate(self) -> None:
        self._file.close()
        oldest = self.rotated(self.keep)
        if oldest.exists():
            oldest.unlink()
        for i in range(self.keep - 1, 0, -1):
            if self.rotated(i).exists():
                os.replace(self.rotated(i), self.rotated(i + 1))
        os.replace(self.path, self.rotated(1))
        self._file = open(self.path, "ab")  # noqa: SIM115
        dfd = os.open(self.directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    def close(self) -> None:
        self._file.close()


def _lines_backwards(path: Path, block: int = 65536) -> Iterator[bytes]:
    """The non-empty lines of a file, last first, read in blocks from the end: a line is
    yielded whole whatever its length (only the lines read so far are held)."""
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below, also when the caller stops early
    except FileNotFoundError:
        return
    with f:
        pos = f.seek(0, os.SEEK_END)
        partial = b""
        while pos > 0:
            step = min(block, pos)
            pos -= step
            f.seek(pos)
            chunk = f.read(step) + partial
            lines = chunk.split(b"\n")
            partial = lines[0]  # may continue in the previous block
            for line in reversed(lines[1:]):
                if line.strip():
                    yield line
        if partial.strip():
            yield partial


def read_all(directory: Path, name: str = "events", keep: int = 10) -> list[dict[str, Any]]:
    """Every record in the log, oldest first (for tests and tools; skips a torn last line)."""
    directory = Path(directory)
    paths = [directory / f"{name}.{i}.jsonl" for i in range(keep, 0, -1)] + [directory / f"{name}.jsonl"]
    out = []
    for path in paths:
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    continue
    return out
