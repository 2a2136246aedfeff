"""What the retained state costs a scan (docs/reliability.md, "Restarts"; issue 30's density): the built-in
CSTH controller with FTCS, as `apc serve --check` builds it, its state built (`Supervisor.retained_state`, on
the scan thread) and saved as every scan saves it (`RetainedStore.save(..., durable=False)`: the scan slot,
on the writer thread).

    .venv/bin/python benchmarks/retain_cost.py

CPU of the calling thread (`time.thread_time`), best of 3 × 2000 calls, and the save's wall time over 1000;
prints one JSON line. Run it as it is, no pytest (timing goals are not unit tests).
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from service.config import ServiceConfig
from service.runtime.host import would_start
from service.runtime.retain import RetainedStore


def cpu_us(fn: Callable[[], object], calls: int = 2000, repeats: int = 3) -> float:
    """Microseconds of this thread's CPU per call, best of `repeats` runs of `calls` calls."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(calls):
            fn()
        best = min(best, (time.thread_time() - t0) / calls * 1e6)
    return round(best, 1)


def main() -> None:
    sup = would_start(ServiceConfig.builtin_csth()).sup
    state = sup.retained_state()
    store = RetainedStore(Path(tempfile.mkdtemp(prefix="apc-retain-cost-")))
    t0 = time.perf_counter()
    for _ in range(1000):
        store.save(state, durable=False)
    wall_us = (time.perf_counter() - t0) / 1000 * 1e6
    print(json.dumps({"state_bytes": len(json.dumps(state)), "retained_state_us": cpu_us(sup.retained_state),
                      "save_slot_cpu_us": cpu_us(lambda: store.save(state, durable=False)),
                      "save_slot_wall_us": round(wall_us, 1)}))


if __name__ == "__main__":
    main()
