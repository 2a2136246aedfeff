"""A fleet's one poller of its plants' counters (plant/<id>/status), for the pairs it hosts.

Each instance of a pair asks its plant, every `PLANT_POLL_S`, for the newest epoch it applied
(service.availability.pair_link). One `apc serve` with a pair does that on a thread of its own; a fleet of
hundreds of pairs would run hundreds of threads and queries a second. A `PlantWatch` asks once per poll
for every plant (`plant/*/status`, answered by each plant with its own key: `Scope.query_keyed`) and
hands each pair its plant's answer."""

from __future__ import annotations

import threading
from collections.abc import Callable

from apc_common.bus import Scope
from apc_common.wire import Keys
from service.availability.pair_link import PLANT_POLL_S


def _wildcard(status_key: str) -> str:
    """plant/<id>/status (under any namespace) → plant/*/status."""
    head, _plant, tail = status_key.rsplit("/", 2)
    return f"{head}/*/{tail}"


class PlantWatch:
    """One thread: every `period_s`, one wildcard query per namespace, each reply to its pair's callback."""

    def __init__(self, bus: Scope, period_s: float = PLANT_POLL_S) -> None:
        self.bus, self.period_s = bus, period_s
        self._lock = threading.Lock()
        self._takers: dict[str, Callable[[bytes], None]] = {}  # plant/<id>/status → the pair's callback
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="apc-plant-watch", daemon=True)
        self.polls = 0

    def start(self) -> None:
        self._thread.start()

    def add(self, keys: Keys, take: Callable[[bytes], None]) -> None:
        with self._lock:
            self._takers[keys.plant_status] = take

    def remove(self, keys: Keys) -> None:
        with self._lock:
            self._takers.pop(keys.plant_status, None)

    def poll(self) -> None:
        """One round: each namespace's plants asked once, each answer to the pair of its key."""
        with self._lock:
            wildcards = {_wildcard(k) for k in self._takers}
        for wildcard in sorted(wildcards):
            try:
                replies = self.bus.query_keyed(wildcard, timeout=self.period_s)
            except Exception:  # the session closing under it (a stop): the next round, or none
                continue
            for key, payload in replies:
                with self._lock:
                    take = self._takers.get(key)
                if take is not None:
                    take(payload)
        self.polls += 1

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.poll()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2 * self.period_s + 1)
