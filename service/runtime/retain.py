"""Retained-state store: one JSON document that survives a restart, including kill -9 at any moment.

Two files in the state directory:

- `retained.json`, written durably: temporary file in the same directory → fsync → rename over the
  old one → fsync the directory. A reader sees either the old or the new document, never a torn one.
- `retained.scan`, the *scan slot*: the newest document, written in place (`pwrite` at offset 0 of a
  file held open) behind a header with its length and CRC-32. `save(state, durable=False)` — every
  scan — writes only the slot: no file created, renamed or fsynced, so it costs a system call
  instead of four and a directory update (measured in docs/fleet.md). The page cache outlives a
  killed process, so after kill -9 the slot holds the last scan's state; a write torn by a power
  loss or a kernel crash fails its CRC and the reader falls back to `retained.json`.

A durable save writes and fsyncs the slot first, then `retained.json`, so the slot on disk is never
older than `retained.json`: the reader takes a valid slot, else `retained.json`. `apc state reset`
sets both aside.
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path
from typing import Any

import pydantic_core

SLOT_SUFFIX = ".scan"
_SLOT_MAGIC = b"apc-slot/1"


def slot_path(path: Path) -> Path:
    """The scan slot beside a retained document (`retained.json` → `retained.scan`)."""
    return Path(path).with_suffix(SLOT_SUFFIX)


def _read_slot(path: Path) -> dict[str, Any] | None:
    """The slot's document, or None: no slot, or one torn or unreadable (a power loss mid-write)."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    header, _, rest = raw.partition(b"\n")
    parts = header.split()
    if len(parts) != 3 or parts[0] != _SLOT_MAGIC:
        return None
    try:
        size, crc = int(parts[1]), int(parts[2], 16)
    except ValueError:
        return None
    data = rest[:size]
    if len(data) != size or zlib.crc32(data) != crc:
        return None
    try:
        doc = json.loads(data)
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


class RetainedStore:
    def __init__(self, directory: Path, name: str = "retained.json") -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / name
        self._slot_fd: int | None = None

    def load(self) -> dict[str, Any] | None:
        """The last document written, or None when there is none (first start)."""
        return self.read(self.path)

    @staticmethod
    def read(path: Path) -> dict[str, Any] | None:
        """The newest document at `path` (its scan slot when that is intact) without creating anything
        (`apc serve --check`, `apc state`)."""
        slot = _read_slot(slot_path(path))
        if slot is not None:
            return slot
        try:
            text = Path(path).read_text()
        except FileNotFoundError:
            return None
        try:
            data = json.loads(text)  # a torn file cannot exist; a corrupt one is an error to report
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: retained state is not JSON ({err})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: retained state must be a JSON object")
        return data

    def save(self, state: dict[str, Any], durable: bool = True) -> None:
        """The slot always (in place); with `durable`, the slot fsynced and then `retained.json` replaced
        and fsynced."""
        data = pydantic_core.to_json(state)
        self._write_slot(data, durable)
        if not durable:
            return
        tmp = self.path.with_suffix(".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, json.dumps(state, sort_keys=True).encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, self.path)
        dfd = os.open(self.directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    def _write_slot(self, data: bytes, durable: bool) -> None:
        if self._slot_fd is None:
            self._slot_fd = os.open(slot_path(self.path), os.O_RDWR | os.O_CREAT, 0o644)
        block = b"%s %d %08x\n%s" % (_SLOT_MAGIC, len(data), zlib.crc32(data), data)
        written = os.pwrite(self._slot_fd, block, 0)
        if written != len(block):
            raise OSError(f"{slot_path(self.path)}: short write ({written} of {len(block)} bytes)")
        if durable:
            os.fsync(self._slot_fd)

    def close(self) -> None:
        if self._slot_fd is not None:
            os.close(self._slot_fd)
            self._slot_fd = None
