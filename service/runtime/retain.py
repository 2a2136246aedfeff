"""Retained-state store: one JSON document that survives a restart, including kill -9 at any moment.

Write: temporary file in the same directory → fsync → rename over the old one → fsync the
directory. A reader therefore sees either the old or the new document, never a torn one.
`save(state, durable=False)` skips both fsyncs: the rename is still atomic and the page cache
outlives a killed process (kill -9), so only a power loss or a kernel crash can take the
document back to the last durable one. That makes it cheap enough for every scan.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


class RetainedStore:
    def __init__(self, directory: Path, name: str = "retained.json") -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / name

    def load(self) -> dict[str, Any] | None:
        """The last document written, or None when there is none (first start)."""
        return self.read(self.path)

    @staticmethod
    def read(path: Path) -> dict[str, Any] | None:
        """The document at `path` without creating anything (`apc serve --check`, `apc state`)."""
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
        tmp = self.path.with_suffix(".tmp")
        data = json.dumps(state, sort_keys=True).encode()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, data)
            if durable:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, self.path)
        if not durable:
            return
        dfd = os.open(self.directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
