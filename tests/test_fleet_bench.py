"""`apc bench fleet`'s figures from its per-scan records (service.commands.fleet_bench._figures), against
hand counts: a scan in fallback holds its command without running the numeric core, and counts neither in
the core's time nor in the shell's ratio (before, it counted as a core scan of 0 ms: with 70 of 100
controllers in fallback on a machine at load 15 the bench printed core_p50_ms 0.0)."""

from __future__ import annotations

from types import SimpleNamespace

from service.commands.fleet_bench import WARMUP_SCANS, Window, _figures


def test_held_scans_are_neither_core_time_nor_the_shells_ratio():
    warm = [(0.0, 0.0, 9.0, 9.0, None)] * WARMUP_SCANS  # left out: the plants' first samples
    # (start, jitter ms, whole scan ms, core ms or None, new sample's seq or None)
    ran = [(10.0 + k, 0.5, 1.2, 0.4, k) for k in range(3)]
    held = [(20.0 + k, 0.5, 0.3, None, 10 + k) for k in range(4)]  # fallback: a sample, no core
    late = [(30.0, 0.5, 0.2, None, None)]
    made = [SimpleNamespace(records=warm + ran + held + late, scans=len(warm) + 8, scan_errors=0)]
    window = Window(1, {})
    snapshot = {"t": 0.0, "cpu": 0.0, "threads": {}, "rss": 100.0, "router": 0.0, "emulator": 0.0}
    window.start, window.end = snapshot, snapshot | {"t": 8.0, "cpu": 0.08, "rss": 102.0}
    receipts = {"csth-0": {0: 10.002, 11: 21.003}}  # the plant got seq 0's and seq 11's commands
    f = _figures(made, receipts, window, rss_before=100.0, workers=2)
    assert f["core_scans"] == 3 and f["core_p50_ms"] == 0.4
    assert f["shell_ratio"] == round(1.2 / 0.4, 2)  # the scans that ran the core only
    assert f["scan_p50_ms"] == 0.3  # every scan after the warm-up, as before: 3 at 1.2, 4 at 0.3, 1 at 0.2
    assert f["late_samples"] == 1 and f["commands_matched"] == 2
    assert f["cmd_latency_p50_ms"] == 2.5 and f["cpu_core_share"] == 0.01 and f["rss_mb_per_controller"] == 2.0
