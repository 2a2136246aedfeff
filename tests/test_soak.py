"""Soak: the real daemon for 100,000 scans at a 1 ms period (time scale 1000), with FTCS, the
event log rotating and a rolling trace file. Memory must stay flat and the scan clock must not
drift. Measurements come from an in-process feeder standing in for the Zenoh inbox (Zenoh
itself is exercised by the HIL tests); the bus session, writer thread, watchdog and trace sink
are the real ones."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.wire import Measurement, encode
from apc_common.zenoh_settings import ZenohSettings
from service.config import ServiceConfig
from service.edge.traces import RerunSettings
from service.runtime.host import Daemon

SCANS = 100_000


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class Feeder:
    """One fresh measurement per drain, like a plant publishing once per period."""

    def __init__(self, y0: np.ndarray, names: tuple[str, ...]) -> None:
        self.rng = np.random.default_rng(0)
        self.y0, self.names, self.seq = y0, names, 0
        self.dropped = 0

    def drain(self) -> list[bytes]:
        self.seq += 1
        y = self.y0 + self.rng.normal(scale=0.03, size=self.y0.size)
        values = dict(zip(self.names, map(float, y), strict=True))
        return [encode(Measurement(plant_id="csth", seq=self.seq, t_s=float(self.seq), values=values,
                                   wall_time=time.time()))]


class SoakDaemon(Daemon):
    def _open(self) -> None:
        super()._open()
        self.meas_inbox = Feeder(self.model.y0, self.model.output_names)

    def _scan(self, jitter_ms: float) -> None:
        super()._scan(jitter_ms)
        n = self.sup.counters.scans
        if n in (20_000, SCANS):
            self.samples[n] = rss_mb()
        if n == SCANS:  # how late the last scan started against its grid deadline start + k·period
            self.last_lateness_s = time.monotonic() - (self.clock.start + self.clock.k * self.period_wall)


@pytest.mark.slow
def test_soak_memory_flat_and_no_clock_drift(tmp_path, free_port):
    base = ServiceConfig.builtin_csth()
    cfg = base.model_copy(update={
        "state_dir": tmp_path / "state",
        "zenoh": ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"], multicast_scouting=False),
        "rerun": RerunSettings(file=tmp_path / "traces.rrd", file_max_bytes=2_000_000, keep_files=3),
        "eventlog": base.eventlog.model_copy(update={"max_bytes": 100_000, "keep": 3}),
    })
    daemon = SoakDaemon(cfg, time_scale=1000.0, quiet=True)
    daemon.samples = {}
    started = time.monotonic()
    daemon.run(SCANS)
    stats = daemon.clock.stats
    # No drift: after 100,000 scans the scan still starts on its grid deadline start + k·period.
    drift_s = daemon.last_lateness_s
    print(f"soak: {SCANS} scans in {time.monotonic() - started:.1f} s, rss {daemon.samples}, "
          f"drift {drift_s * 1e3:.2f} ms, overruns {stats.overruns}, max scan {stats.max_scan_ms:.2f} ms")
    assert stats.scans == SCANS
    # A clock that slept relative periods would be seconds late by now (100,000 × the scan time);
    # 20 ms allows one OS scheduling hiccup on the last scan.
    assert abs(drift_s) < 0.02
    assert daemon.samples[SCANS] - daemon.samples[20_000] < 15.0  # MB: flat, nothing grows per scan
    # Bounded files: the event log rotated and kept at most `keep` old files; traces rolled over.
    state = tmp_path / "state"
    assert len(list(state.glob("events.*.jsonl"))) <= 3 and (state / "events.1.jsonl").exists()
    assert len(list(tmp_path.glob("traces*.rrd"))) <= 4
    assert model_io.load(cfg.model)  # the shipped model still loads (sanity of the fixture)
