"""The scan scheduler alone (service.runtime.scheduler): phases, a stuck or failing task never holds
up the others, one stall report per stall, removal. No timing assertions: every wait is for a
count to be reached, with a generous bound for a busy machine."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest

from apc_common.clock import ScanClock
from service.runtime.scheduler import Scheduler

PERIOD_S = 0.02
PATIENCE_S = 60.0  # bound on any wait: a busy machine is slow, never this slow


class Task:
    def __init__(self, name: str, body: Callable[[Task], None] = lambda task: None, watchdog_s: float = 10.0,
                 max_scans: int | None = None) -> None:
        self.name, self.body, self.watchdog_s, self.max_scans = name, body, watchdog_s, max_scans
        self.clock = ScanClock(PERIOD_S)
        self.deadlines: list[float] = []
        self.stalls: list[float] = []

    def scan(self, jitter_ms: float) -> None:
        self.deadlines.append(self.clock.deadline())
        self.body(self)

    def on_stall(self, stuck_s: float) -> None:
        self.stalls.append(stuck_s)

    def finished(self) -> bool:
        return self.max_scans is not None and len(self.deadlines) >= self.max_scans


def wait_until(predicate: Callable[[], bool]) -> None:
    deadline = time.monotonic() + PATIENCE_S
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


@pytest.fixture
def running() -> Callable[..., tuple[Scheduler, threading.Event]]:
    stops: list[tuple[threading.Event, threading.Thread]] = []

    def start(scheduler: Scheduler, until_idle: bool = False) -> tuple[Scheduler, threading.Event]:
        stop = threading.Event()
        thread = threading.Thread(target=scheduler.run, args=(stop, until_idle), daemon=True)
        thread.start()
        stops.append((stop, thread))
        return scheduler, stop

    yield start
    for stop, thread in stops:
        stop.set()
        thread.join(timeout=PATIENCE_S)


def test_each_task_scans_on_its_own_phase_grid_until_it_is_done(running) -> None:
    scheduler = Scheduler(workers=1)
    tasks = [Task(f"t{i}", max_scans=5) for i in range(3)]
    for i, task in enumerate(tasks):
        scheduler.add(task, phase_s=i * PERIOD_S / 3)
    running(scheduler, until_idle=True)
    wait_until(lambda: all(t.finished() for t in tasks))
    for i, task in enumerate(tasks):
        assert task.clock.start == pytest.approx(scheduler.origin + i * PERIOD_S / 3)
        # Every deadline lies on the task's grid origin + phase + k·period, k increasing.
        ks = [(d - task.clock.start) / PERIOD_S for d in task.deadlines]
        assert all(abs(k - round(k)) < 1e-6 for k in ks) and ks == sorted(set(ks)), ks
    assert [len(t.deadlines) for t in tasks] == [5, 5, 5]  # finished tasks get no more scans


def test_a_stuck_task_is_reported_once_and_never_holds_up_the_others(running) -> None:
    """Stuck in its 2nd scan: one report however long it stays stuck; the other tasks keep
    scanning on a single worker (it is replaced); stuck again in its 6th scan: one more report."""
    release, release_again = threading.Event(), threading.Event()
    blocks = {2: release, 6: release_again}
    stuck = Task("stuck", body=lambda task: blocks[len(task.deadlines)].wait(PATIENCE_S)
                 if len(task.deadlines) in blocks else None, watchdog_s=3 * PERIOD_S)
    others = [Task(f"ok{i}") for i in range(2)]
    # One worker: without replacement the stuck scan would hold every other task.
    scheduler = Scheduler(workers=1, replace_after_s=2 * PERIOD_S)
    for i, task in enumerate([stuck, *others]):
        scheduler.add(task, phase_s=i * PERIOD_S / 3)
    running(scheduler)
    wait_until(lambda: len(stuck.deadlines) == 2)
    counts = [len(t.deadlines) for t in others]
    wait_until(lambda: all(len(t.deadlines) >= c + 20 for t, c in zip(others, counts, strict=True)))
    assert len(stuck.deadlines) == 2 and len(stuck.stalls) == 1  # still stuck, reported once
    assert scheduler.replaced_workers == 1 and scheduler.figures("stuck")["watchdog_stalls"] == 1
    release.set()
    wait_until(lambda: len(stuck.deadlines) == 6 and len(stuck.stalls) == 2)  # back, and stuck again
    release_again.set()
    wait_until(lambda: len(stuck.deadlines) >= 8)
    assert len(stuck.stalls) == 2 and scheduler.replaced_workers == 2


def test_an_exception_escaping_a_task_is_counted_and_scans_go_on(running) -> None:
    def fail(task: Task) -> None:
        raise RuntimeError("defect")

    failing, healthy = Task("failing", body=fail), Task("healthy")
    scheduler = Scheduler(workers=1)
    scheduler.add(failing)
    scheduler.add(healthy, phase_s=PERIOD_S / 2)
    running(scheduler)
    wait_until(lambda: len(failing.deadlines) >= 10 and len(healthy.deadlines) >= 10)
    assert scheduler.figures("failing")["escaped_errors"] >= 10
    assert scheduler.figures("healthy")["escaped_errors"] == 0


def test_a_removed_task_gets_no_more_scans_and_the_rest_go_on(running) -> None:
    gone, kept = Task("gone"), Task("kept")
    scheduler = Scheduler(workers=2)
    scheduler.add(gone)
    scheduler.add(kept, phase_s=PERIOD_S / 2)
    running(scheduler)
    wait_until(lambda: len(gone.deadlines) >= 3)
    assert scheduler.remove("gone", timeout_s=PATIENCE_S)
    after, kept_count = len(gone.deadlines), len(kept.deadlines)
    wait_until(lambda: len(kept.deadlines) >= kept_count + 10)
    assert len(gone.deadlines) == after and scheduler.names() == ["kept"]
    with pytest.raises(ValueError, match="already scheduled"):
        scheduler.add(kept)
