"""`apc bench fleet --controllers N`: N CSTH controllers in this process (the fleet `apc serve`
hosts) against N CSTH plants emulated by one `apc emulate --count N` process, all through one
Zenoh router (a Zenoh session in router mode, in a process of its own), at the real period for a
fixed number of scans per controller.

Figures: the CPU of the controllers' process over the scans (all N together, as a share of one
core) and of the router and the emulator; scan-start jitter (start − deadline); command latency
(scan start → the command received by its plant, on the machine's monotonic clock, from the
emulator's `--command-log`); the whole daemon scan and its numeric core (`ControlCore.scan`)
measured inside the same scans; resident memory per controller. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from apc_common.bus import Bus
from apc_common.wire import Keys
from apc_common.zenoh_settings import ZenohSettings
from service.availability.fleet import Fleet, FleetPlan, Member, rss_mb
from service.config import ServiceConfig
from service.runtime.host import Controller

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "csth-regulatory.toml"
# Scans left out of the figures at the start of each controller (the plants' first samples).
WARMUP_SCANS = 5
# Plant seconds the emulator runs beyond the scans: the fleet's start (500 controllers built on a busy
# machine took over 3 minutes) comes first; the bench ends the emulator when the scans are done.
PLANT_MARGIN_S = 3600
ROUTER = """
import sys
from apc_common.bus import Bus
from apc_common.zenoh_settings import ZenohSettings
bus = Bus(ZenohSettings(mode="router", listen=[sys.argv[1]], multicast_scouting=False))
print("ready", flush=True)
sys.stdin.read()
bus.close()
"""


class TimedController(Controller):
    """A controller that keeps, per scan: its start (monotonic), start jitter, whole scan time, the
    time inside the numeric core (None: the core did not run, a scan in fallback holds its command), and
    the sequence number of the new sample it answered (or None)."""

    def __init__(self, config: ServiceConfig, window: Window, scans: int) -> None:
        super().__init__(config, quiet=True)
        self.window, self.scans = window, scans
        self.records: list[tuple[float, float, float, float | None, int | None]] = []
        self.core_s: float | None = None
        core_scan = self.sup.core.scan

        def timed_core_scan(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return core_scan(*args, **kwargs)
            finally:
                self.core_s = (self.core_s or 0.0) + time.perf_counter() - t0

        self.sup.core.scan = timed_core_scan  # type: ignore[method-assign]

    def _scan(self, jitter_ms: float) -> None:
        started, t0 = time.monotonic(), time.perf_counter()
        valid, self.core_s = self.sup.counters.valid_samples, None
        super()._scan(jitter_ms)
        new_seq = self.sup.last_seq if self.sup.counters.valid_samples > valid else None
        core_ms = None if self.core_s is None else self.core_s * 1e3
        self.records.append((started, jitter_ms, (time.perf_counter() - t0) * 1e3, core_ms, new_seq))
        if len(self.records) in (1, self.scans):
            self.window.scanned(len(self.records) == self.scans)


class Window:
    """The measurement window: from the first scan of any controller to the last scan of the last
    one; CPU (per thread, and of the router and emulator processes), wall clock and memory at both
    ends. The controllers mark it, so nothing polls."""

    def __init__(self, controllers: int, pids: dict[str, int]) -> None:
        self.controllers, self.pids = controllers, pids
        self.done = 0
        self.start: dict[str, Any] | None = None
        self.end: dict[str, Any] | None = None
        self._lock = threading.Lock()

    def scanned(self, last: bool) -> None:
        with self._lock:
            if self.start is None:
                self.start = self._snapshot()
            if last:
                self.done += 1
                if self.done == self.controllers:
                    self.end = self._snapshot()

    def _snapshot(self) -> dict[str, Any]:
        return {"t": time.monotonic(), "cpu": time.process_time(), "threads": _thread_cpu_s(), "rss": rss_mb(),
                **{name: _process_cpu_s(pid) for name, pid in self.pids.items()}}


def _process_cpu_s(pid: int, task: int | None = None) -> float:
    """utime + stime of a process, or of one of its threads (Linux /proc)."""
    path = f"/proc/{pid}/stat" if task is None else f"/proc/{pid}/task/{task}/stat"
    fields = Path(path).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _thread_group(name: str) -> str:
    """Which part of the process a thread is: the scheduler's clock and workers, the controllers'
    writers and trace sinks, Zenoh's runtime (its threads are native), or other."""
    if name == "MainThread":
        return "clock"
    for prefix, group in (("apc-scan", "scan_workers"), ("apc-writer", "writers"), ("apc-", "other_apc")):
        if name.startswith(prefix):
            return group
    return "other"


def _thread_cpu_s() -> dict[str, float]:
    """CPU seconds per thread group of this process."""
    python = {t.native_id: t.name for t in threading.enumerate()}
    groups: dict[str, float] = {}
    for task in os.listdir("/proc/self/task"):
        try:
            cpu = _process_cpu_s(os.getpid(), int(task))
        except (FileNotFoundError, ProcessLookupError):
            continue  # ended meanwhile
        group = _thread_group(python[int(task)]) if int(task) in python else "zenoh_and_native"
        groups[group] = groups.get(group, 0.0) + cpu
    return groups


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _percentiles(values: list[float]) -> tuple[float, float, float]:
    if not values:
        return (float("nan"),) * 3
    p50, p99 = np.percentile(values, [50, 99])
    return round(float(p50), 4), round(float(p99), 4), round(float(np.max(values)), 4)


@contextlib.contextmanager
def plant_processes(controllers: int, scans: int, endpoint: str, command_log: Path) -> Iterator[dict[str, int]]:
    """A router on `endpoint` and one `apc emulate --count N` process of N CSTH plants (csth-0 … csth-N−1)
    logging each command's receipt to `command_log`; yields their pids once every plant is up."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    router = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    emulator = None
    try:
        assert router.stdout is not None and router.stdout.readline().strip() == "ready", "router did not start"
        emulator = subprocess.Popen(
            [sys.executable, "-m", "plant_emulator.process", "--scenario", str(SCENARIO), "--count", str(controllers),
             "--id", "csth", "--duration-s", str(scans + PLANT_MARGIN_S), "--mode", "client", "--connect", endpoint,
             "--no-multicast", "--quiet", "--command-log", str(command_log)], cwd=ROOT, env=env,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        with Bus(ZenohSettings(mode="client", connect=[endpoint], multicast_scouting=False)) as probe:
            if not probe.wait_for_token(Keys(f"csth-{controllers - 1}").plant_alive, timeout=120):
                raise RuntimeError("the emulator's plants did not come up")
        yield {"router": router.pid, "emulator": emulator.pid}
    finally:
        if emulator is not None and emulator.poll() is None:
            emulator.terminate()
        if emulator is not None:
            emulator.communicate(timeout=60)
        if router.stdin is not None:
            router.stdin.close()
        router.wait(timeout=30)


def _run_fleet(controllers: int, scans: int, workers: int, client: ZenohSettings, tmp: Path,
               window: Window) -> tuple[list[TimedController], float]:
    """The fleet `apc serve` runs, of N built-in CSTH controllers, for `scans` scans each; (them, RSS before)."""
    base = ServiceConfig.builtin_csth()
    configs = [base.model_copy(update={"plant_id": f"csth-{i}", "state_dir": tmp / f"csth-{i}", "zenoh": client})
               for i in range(controllers)]
    members = [Member(cfg.plant_id, i, lambda cfg=cfg: cfg) for i, cfg in enumerate(configs)]
    made: list[TimedController] = []

    def make(cfg: ServiceConfig, _time_scale: float, _quiet: bool) -> TimedController:
        made.append(TimedController(cfg, window, scans))
        return made[-1]

    fleet = Fleet(FleetPlan("bench", workers, client, members, state_dir=tmp), quiet=True, make_controller=make)
    rss_before = rss_mb()
    fleet.run(max_scans=scans)
    return made, rss_before


def bench_fleet(controllers: int, scans: int, workers: int = 2, router_port: int = 0) -> dict[str, Any]:
    """`router_port`: the loopback port of the bench's router (0: a free one). Its state and command logs
    live in a temporary directory, removed at the end whatever happens."""
    endpoint = f"tcp/127.0.0.1:{router_port or _free_port()}"
    client = ZenohSettings(mode="client", connect=[endpoint], multicast_scouting=False)
    tmp = Path(tempfile.mkdtemp(prefix="apc-bench-fleet-"))
    try:
        command_log = tmp / "commands.json"
        with plant_processes(controllers, scans, endpoint, command_log) as pids:
            window = Window(controllers, pids)
            made, rss_before = _run_fleet(controllers, scans, workers, client, tmp, window)
        receipts = {plant: _first_receipts(pairs) for plant, pairs in json.loads(command_log.read_text()).items()}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return _figures(made, receipts, window, rss_before, workers)


def _figures(made: list[TimedController], receipts: dict[str, dict[int, float]], window: Window,
             rss_before: float, workers: int) -> dict[str, Any]:
    """The figures of the scans after the warm-up (docs/fleet.md says what each is)."""
    controllers, scans = len(made), made[0].scans if made else 0
    jitter, latency, scan_ms, core_ms, cored_scan_ms = [], [], [], [], []
    late = 0
    for i, c in enumerate(made):
        firsts = receipts.get(f"csth-{i}", {})
        for started, jitter_ms, whole_ms, inside_ms, seq in c.records[WARMUP_SCANS:]:
            jitter.append(abs(jitter_ms))
            scan_ms.append(whole_ms)
            if seq is None:
                late += 1
                continue
            if inside_ms is not None:  # the shell's ratio over the scans that ran the core, not the held ones
                core_ms.append(inside_ms)
                cored_scan_ms.append(whole_ms)
            if seq in firsts:
                latency.append((firsts[seq] - started) * 1e3)
    start, end = window.start, window.end
    assert start is not None and end is not None, "the fleet did not complete its scans"
    wall = end["t"] - start["t"]
    (j50, j99, jmax), (l50, l99, lmax) = _percentiles(jitter), _percentiles(latency)
    (s50, s99, _), (c50, _, _), (sc50, _, _) = _percentiles(scan_ms), _percentiles(core_ms), _percentiles(cored_scan_ms)
    return {
        "controllers": controllers, "scans": scans, "workers": workers, "period_s": 1.0, "wall_s": round(wall, 2),
        "cpu_core_share": round((end["cpu"] - start["cpu"]) / wall, 4),
        "cpu_ms_per_scan": round((end["cpu"] - start["cpu"]) * 1e3 / (controllers * wall), 4),
        "cpu_core_share_by_thread": {g: round((cpu - start["threads"].get(g, 0.0)) / wall, 4)
                                     for g, cpu in sorted(end["threads"].items())},
        "router_cpu_core_share": round((end["router"] - start["router"]) / wall, 4),
        "emulator_cpu_core_share": round((end["emulator"] - start["emulator"]) / wall, 4),
        "jitter_p50_ms": j50, "jitter_p99_ms": j99, "jitter_max_ms": jmax,
        "cmd_latency_p50_ms": l50, "cmd_latency_p99_ms": l99, "cmd_latency_max_ms": lmax,
        "commands_matched": len(latency), "scan_p50_ms": s50, "scan_p99_ms": s99, "core_p50_ms": c50,
        "shell_ratio": round(sc50 / c50, 2) if c50 else None, "core_scans": len(core_ms),
        "rss_mb_process": round(end["rss"], 1), "rss_mb_before": round(rss_before, 1),
        "rss_mb_per_controller": round((end["rss"] - rss_before) / controllers, 3),
        "late_samples": late, "scan_errors": sum(c.scan_errors for c in made),
    }


def _first_receipts(pairs: list[list[float]]) -> dict[int, float]:
    first: dict[int, float] = {}
    for seq, received in pairs:
        first.setdefault(int(seq), received)
    return first


def run_fleet_bench(args: argparse.Namespace) -> int:
    figures = bench_fleet(args.controllers, args.scans or 60, args.workers, args.router_port)
    if args.json:
        print(json.dumps(figures))
        return 0
    f = figures
    print(f"{f['controllers']} CSTH controllers × {f['scans']} scans at {f['period_s']} s, {f['workers']} workers, "
          f"one router")
    print(f"CPU: controllers {100 * f['cpu_core_share']:.1f} % of one core ({f['cpu_ms_per_scan']:.3f} ms per "
          f"scan), router {100 * f['router_cpu_core_share']:.1f} %, "
          f"emulator {100 * f['emulator_cpu_core_share']:.1f} %")
    print("controllers' CPU by thread (% of one core): " + ", ".join(
        f"{g} {100 * v:.2f}" for g, v in f["cpu_core_share_by_thread"].items()))
    print(f"scan-start jitter p50 {f['jitter_p50_ms']:.3f} ms, p99 {f['jitter_p99_ms']:.3f} ms, "
          f"max {f['jitter_max_ms']:.3f} ms")
    print(f"command latency (scan start → plant) p50 {f['cmd_latency_p50_ms']:.3f} ms, "
          f"p99 {f['cmd_latency_p99_ms']:.3f} ms, max {f['cmd_latency_max_ms']:.3f} ms ({f['commands_matched']} "
          "commands)")
    print(f"daemon scan p50 {f['scan_p50_ms']:.3f} ms (p99 {f['scan_p99_ms']:.3f}), numeric core p50 "
          f"{f['core_p50_ms']:.3f} ms: ratio {f['shell_ratio']}")
    print(f"memory: {f['rss_mb_per_controller']:.2f} MB per controller, process {f['rss_mb_process']:.1f} MB "
          f"({f['rss_mb_before']:.1f} MB before the fleet); late samples {f['late_samples']}, "
          f"scan errors {f['scan_errors']}")
    return 0
