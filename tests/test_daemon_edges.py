"""The daemon's edges that need no bus: the state/event writer's queue, and how `apc serve`
flags change the configuration."""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

from service.commands import serve
from service.runtime.eventlog import EventLog, read_all
from service.runtime.retain import RetainedStore
from service.runtime.statewriter import StateWriter
from service.scan.events import SolverFallback


class StalledStore(RetainedStore):
    """A retained store whose disk stalls: `save` waits until released."""

    def __init__(self, directory: Path) -> None:
        super().__init__(directory)
        self.entered, self.release = threading.Event(), threading.Event()

    def save(self, state: dict, durable: bool = True) -> None:
        self.entered.set()
        self.release.wait()
        super().save(state, durable=durable)


def test_writer_submit_never_waits_on_a_stalled_disk(tmp_path: Path) -> None:
    """`submit` runs under the scan lock: with the writer stuck on the disk it still returns at
    once; the newest state snapshot replaces the ones not yet written, no event is lost."""
    store = StalledStore(tmp_path)
    writer = StateWriter(store, EventLog(tmp_path), publish_event=lambda rec: None)
    writer.start()
    scans = 50
    done = threading.Event()

    def scan_thread() -> None:
        for k in range(scans):
            writer.submit({"scan": k}, [SolverFallback(t_s=float(k), scan=k, solver_status="test")])
        done.set()

    try:
        writer.submit({"scan": -1}, [])
        assert store.entered.wait(60)  # the writer is inside save() and stays there
        threading.Thread(target=scan_thread, daemon=True).start()
        assert done.wait(60) and not store.release.is_set()  # every submit returned meanwhile
    finally:
        store.release.set()
    writer.close()
    assert [r["scan"] for r in read_all(tmp_path)] == list(range(scans))
    assert writer.errors == 0
    assert store.load() == {"scan": scans - 1}  # the newest snapshot won


def _serve_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    serve.add_controller_arguments(parser)
    return parser.parse_args(list(argv))


def test_rrd_flag_adds_the_file_sink_and_keeps_the_configured_ones(tmp_path: Path) -> None:
    config = tmp_path / "service.toml"
    example = Path(serve.__file__).resolve().parents[2] / "examples" / "csth-service.toml"
    config.write_text(example.read_text() + '[rerun]\nserve_web = true\nweb_port = 9091\nqueue_max = 50\n')
    cfg = serve.config_from_args(_serve_args("--config", str(config), "--rrd", str(tmp_path / "also.rrd")))
    assert cfg.rerun.file == tmp_path / "also.rrd"
    assert (cfg.rerun.serve_web, cfg.rerun.web_port, cfg.rerun.queue_max) == (True, 9091, 50)
    # Without a [rerun] table the flag alone configures the file sink.
    alone = serve.config_from_args(_serve_args("--rrd", str(tmp_path / "only.rrd"))).rerun
    assert alone.file == tmp_path / "only.rrd" and not alone.serve_web and alone.connect_grpc is None


def test_bad_start_up_arguments_are_clear_messages_with_exit_code_2(tmp_path: Path) -> None:
    """Review finding: a zero or NaN time scale and a state directory that is a file ended in tracebacks."""
    import subprocess
    import sys

    not_a_dir = tmp_path / "state"
    not_a_dir.write_text("")
    for args, says in ((["--time-scale", "0"], "must be a finite number above 0"),
                       (["--time-scale", "nan"], "must be a finite number above 0"),
                       (["--state-dir", str(not_a_dir)], str(not_a_dir))):
        done = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--max-scans", "1", *args],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and says in done.stderr and "Traceback" not in done.stderr, done.stderr


class FailingLog(EventLog):
    """An event log whose disk fails until `heal` is set."""

    def __init__(self, directory: Path) -> None:
        super().__init__(directory)
        self.heal = threading.Event()
        self.attempts = 0

    def append(self, records: list) -> list:
        self.attempts += 1
        if not self.heal.is_set():
            raise OSError(28, "No space left on device")
        return super().append(records)


def test_events_are_kept_and_retried_while_the_disk_fails(tmp_path: Path) -> None:
    """Review finding: a batch whose write failed was thrown away, so a fallback alarm raised while the disk
    failed was never logged nor published. Now it is retried, in order, and goes out once the disk is back."""
    log = FailingLog(tmp_path)
    published: list[dict] = []
    writer = StateWriter(RetainedStore(tmp_path), log, publish_event=published.append)
    writer.RETRY_S = 0.05
    writer.start()
    try:
        for k in range(3):
            writer.submit({"scan": k}, [SolverFallback(t_s=float(k), scan=k, solver_status="test")])
        deadline = time.monotonic() + 30
        while log.attempts < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert published == [] and writer.errors >= 1
        log.heal.set()
        while len(published) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        writer.close()
    assert [r["scan"] for r in published] == [0, 1, 2] and [r["id"] for r in published] == [1, 2, 3]
    assert [r["scan"] for r in read_all(tmp_path)] == [0, 1, 2]
