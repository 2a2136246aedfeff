"""Runtime units alone: scan clock, retained store, event log (the scheduler and its watchdog:
test_fleet_scheduler.py)."""

import json

from apc_common.clock import ScanClock
from service.runtime.eventlog import EventLog, read_all
from service.runtime.retain import RetainedStore


class FakeTime:
    def __init__(self):
        self.t = 100.0

    def now(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def test_clock_has_absolute_deadlines_and_no_drift():
    ft = FakeTime()
    clock = ScanClock(1.0, now=ft.now, sleep=ft.sleep)
    for k in range(100_000):
        clock.wait_next()
        start = ft.t
        ft.t += 0.3 if k % 7 else 0.01  # varying scan work
        clock.scan_done(start, 0.0)
    # The 100,000th deadline is exactly start + 100,000 periods: sleeping absorbed the work.
    clock.wait_next()
    assert ft.t == 100.0 + 100_000 * 1.0
    assert clock.stats.overruns == 0 and clock.stats.scans == 100_000


def test_overrun_is_counted_and_missed_deadlines_skipped():
    ft = FakeTime()
    clock = ScanClock(1.0, now=ft.now, sleep=ft.sleep)
    clock.wait_next()
    start = ft.t
    ft.t += 2.5  # a scan that took 2.5 periods
    clock.scan_done(start, 0.0)
    assert clock.stats.overruns == 1 and clock.stats.skipped_deadlines == 2
    clock.wait_next()
    assert ft.t == 103.0  # next deadline on the grid, not a burst of catch-up scans


def test_retained_store_round_trip_and_atomic_replace(tmp_path):
    store = RetainedStore(tmp_path)
    assert store.load() is None
    store.save({"a": 1})
    store.save({"a": 2, "b": [1.5]})
    assert store.load() == {"a": 2, "b": [1.5]}
    assert not (tmp_path / "retained.tmp").exists()
    # A leftover temporary file from a kill -9 mid-write does not affect what is loaded.
    (tmp_path / "retained.tmp").write_text('{"a": 3')
    assert RetainedStore(tmp_path).load() == {"a": 2, "b": [1.5]}


def test_event_log_numbers_continue_after_restart_and_survive_rotation(tmp_path):
    log = EventLog(tmp_path, max_bytes=2000, keep=50)
    for i in range(300):
        log.append([{"kind": "x", "i": i}])
    log.close()
    with open(tmp_path / "events.jsonl", "a") as f:
        f.write('{"id": 999, "kind": "tor')  # torn last line from a kill -9 mid-write
    log = EventLog(tmp_path, max_bytes=2000, keep=50)
    assert log.last_id == 300
    log.append([{"kind": "y"}])
    log.close()
    records = read_all(tmp_path, keep=50)
    assert [r["id"] for r in records] == list(range(1, 302))
    assert len(list(tmp_path.glob("events.*.jsonl"))) > 1  # it did rotate
    assert json.loads((tmp_path / "events.jsonl").read_text().splitlines()[-1])["kind"] == "y"


def test_a_failing_scan_is_reported_and_the_loop_goes_on(tmp_path, free_port):
    """A defect inside one scan (here: the supervisor raises once) becomes a scan_error event;
    the daemon keeps its period and finishes its scans."""
    from apc_common.zenoh_settings import ZenohSettings
    from service.config import ServiceConfig
    from service.runtime.host import Daemon

    cfg = ServiceConfig.builtin_csth().model_copy(update={
        "state_dir": tmp_path,
        "zenoh": ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"], multicast_scouting=False),
    })
    daemon = Daemon(cfg, time_scale=100.0, quiet=True)
    real_scan, calls = daemon.sup.scan, []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise ZeroDivisionError("injected")
        return real_scan(*args, **kwargs)

    daemon.sup.scan = flaky
    daemon.run(max_scans=20)
    # 21 scans ran: 20 completed (what max_scans counts) and the failed one, which counts as none.
    assert daemon.scan_errors == 1 and daemon.sup.counters.scans == 20 and len(calls) == 21
    errors = [e for e in read_all(tmp_path) if e["kind"] == "scan_error"]
    assert len(errors) == 1 and "ZeroDivisionError: injected" in errors[0]["reason"]


def test_drop_oldest_queue_keeps_newest_counts_drops_and_wakes_on_close():
    import threading

    from apc_common.dropqueue import DropOldestQueue

    q: DropOldestQueue[int] = DropOldestQueue(3)
    for i in range(5):
        q.push(i)
    assert (q.received, q.dropped, len(q)) == (5, 2, 3)
    assert q.get(timeout=0) == 2
    assert q.drain() == [3, 4]
    assert q.get(timeout=0.01) is None
    got: list[object] = []
    consumer = threading.Thread(target=lambda: got.append(q.wait_batch()))
    consumer.start()
    q.close()
    consumer.join(timeout=2)
    assert got == [None] and not consumer.is_alive()


def test_event_log_ids_continue_after_a_record_longer_than_any_read_block(tmp_path):
    """The last id is found however long the last record is (it was read from the last 64 KiB
    only: a 200 KB record made the next start number from 1 again)."""
    log = EventLog(tmp_path)
    log.append([{"kind": "x"}, {"kind": "x"}])
    log.append([{"kind": "big", "reason": "r" * 200_000}])
    log.close()
    log = EventLog(tmp_path)
    assert log.last_id == 3
    log.append([{"kind": "y"}])
    log.close()
    assert [r["id"] for r in read_all(tmp_path)] == [1, 2, 3, 4]

