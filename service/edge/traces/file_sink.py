"""The .rrd file sink: numbered file parts rolled over by size, each written by its own child
process (`FilePartProcess`), so that Rerun's per-chunk native memory goes back to the OS with
each part."""

from __future__ import annotations

import contextlib
import multiprocessing
import re
from multiprocessing.connection import Connection
from pathlib import Path

import rerun as rr

from service.config.sections import RerunSettings
from service.edge.traces.logger import Names, TraceLogger
from service.scan.trace import ScanTrace, TraceEvent

# Files are flushed by scan count (RerunSettings.file_flush_scans), not by Rerun's clock: its
# tick is only a backstop.
_FILE_FLUSH_BACKSTOP_S = 600.0
# What the child says once its part has reached file_max_bytes.
_FULL = "full"


class RollingFile:
    """Numbered parts beside `settings.file`, a new part (with its own blueprint and styling, so
    each part opens on its own) once the current one reaches file_max_bytes. Without
    file_max_bytes `file` itself is written, unless `numbered`: a part that continues one
    whose process died is numbered, so that it does not overwrite what that one wrote."""

    def __init__(self, settings: RerunSettings, recording_id: str, names: Names, single_part: bool = False,
                 numbered: bool = False) -> None:
        assert settings.file is not None
        self.single_part = single_part
        self._s = settings
        self._rid = recording_id
        self._names = names
        self._logger: TraceLogger | None = None
        self.path: Path = settings.file
        self._open(self._next_index() if settings.file_max_bytes or numbered else None)

    def _parts(self) -> list[tuple[int, Path]]:
        base = self._s.file
        pattern = re.compile(rf"^{re.escape(base.stem)}\.(\d+){re.escape(base.suffix)}$")
        found = [(int(m.group(1)), p) for p in base.parent.glob("*") if (m := pattern.match(p.name))]
        return sorted(found)

    def _next_index(self) -> int:
        parts = self._parts()
        return parts[-1][0] + 1 if parts else 1

    def _open(self, index: int | None) -> None:
        base = self._s.file
        base.parent.mkdir(parents=True, exist_ok=True)
        self.path = base if index is None else base.with_name(f"{base.stem}.{index:06d}{base.suffix}")
        rec = rr.RecordingStream(
            self._s.application_id,
            recording_id=self._rid,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=_FILE_FLUSH_BACKSTOP_S),
        )
        rec.save(self.path)
        self._logger = TraceLogger(rec, *self._names)
        self._logger.begin()
        self._unflushed = 0
        for _, old in self._parts()[: -self._s.keep_files]:
            old.unlink(missing_ok=True)

    @property
    def full(self) -> bool:
        """The current part has reached file_max_bytes (checked after each flush)."""
        limit = self._s.file_max_bytes
        return limit is not None and self._unflushed == 0 and self.path.stat().st_size >= limit

    def scan(self, tr: ScanTrace) -> None:
        self._logger.scan(tr)
        self._unflushed += 1
        if self._unflushed < self._s.file_flush_scans:
            return
        self._logger.rec.flush(timeout_sec=10.0)
        self._unflushed = 0
        # Checked after a flush, so the size is what the file holds: a part ends at most one
        # flush past the limit, wherever the scheduler ran the sink thread.
        if self.single_part:
            return  # the owning process ends with the part (see FilePartProcess)
        if self.full:
            self._logger.close(timeout_s=10.0)
            self._open(self._next_index())

    def event(self, ev: TraceEvent) -> None:
        self._logger.event(ev)

    def close(self, timeout_s: float) -> None:
        self._logger.close(timeout_s)


def _file_part_main(conn: Connection, settings: RerunSettings, recording_id: str, names: Names,
                    numbered: bool) -> None:
    """Child process: log what arrives on `conn` into one file part; say "full" once it reaches
    file_max_bytes, and end when the parent sends None."""
    part = RollingFile(settings, recording_id, names, single_part=True, numbered=numbered)
    told = False
    while (item := conn.recv()) is not None:
        part.scan(item) if isinstance(item, ScanTrace) else part.event(item)
        if not told and part.full:
            conn.send(_FULL)
            told = True
    part.close(10.0)


class FilePartProcess:
    """The file sink, one child process per file part. Rerun 0.41's SDK keeps native memory for
    every chunk it has written (measured: ≈ 120–280 B per scan of this layout, never returned,
    not even when the stream is dropped); a service that runs for months must not carry that,
    so the memory goes back to the OS with each part's process. Same calls as RollingFile.
    A part whose process has died (disk error, killed) is replaced by a new part."""

    def __init__(self, settings: RerunSettings, recording_id: str, names: Names) -> None:
        self._args = (settings, recording_id, names)
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._start()

    def _start(self, after_death: bool = False) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process that runs Zenoh threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_file_part_main, args=(child, *self._args, after_death),
                                 name="rerun-file-part", daemon=True)
        self._proc.start()
        child.close()

    def _end_part(self, timeout_s: float) -> None:
        with contextlib.suppress(OSError):  # the child may already be gone
            self._conn.send(None)
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()

    def _said_full(self) -> bool:
        # A child that has ended makes the pipe readable too, and reading it then raises
        # EOFError: that is "gone", for the liveness check below, not "full".
        try:
            return self._conn.poll() and self._conn.recv() == _FULL
        except (EOFError, OSError):
            return False

    def _send(self, item: ScanTrace | TraceEvent) -> None:
        if self._said_full():
            self._end_part(10.0)
            self._start()
        elif not self._proc.is_alive():  # died: a new part, not a dead sink
            self._end_part(0.0)
            self._start(after_death=True)
            raise RuntimeError("file part process had ended; started a new part")
        self._conn.send(item)

    def scan(self, tr: ScanTrace) -> None:
        self._send(tr)

    def event(self, ev: TraceEvent) -> None:
        self._send(ev)

    def close(self, timeout_s: float) -> None:
        self._end_part(timeout_s)
