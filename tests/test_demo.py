"""`apc demo` end to end on a short scenario (issue 25: every demo ended in fallback, with the fallback
alarm retained, because the emulator finished first and its silence read as a plant loss; and it was
silent for 80 s)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from service.runtime.eventlog import read_all
from service.runtime.retain import RetainedStore

pytestmark = pytest.mark.hil
ROOT = Path(__file__).resolve().parents[1]


def test_the_demo_stops_the_service_before_the_plant_and_reports_progress(tmp_path: Path) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text('[plant]\nkind = "csth"\nseed = 7\nduration_s = 300\n\n[[faults]]\nkind = "sensor_bias"\n'
                        'signal = "temperature"\nat_s = 100\nmagnitude = 0.4\n')
    out = tmp_path / "demo"
    done = subprocess.run([sys.executable, "-m", "service.cli", "demo", "--scenario", str(scenario), "--out", str(out),
                           "--time-scale", "20"], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout + done.stderr
    progress = [line for line in done.stdout.splitlines() if line.startswith("demo: plant time")]
    assert len(progress) >= 6 and progress[-1].endswith("the scenario's last sample: stopping the service, then "
                                                         "the plant"), done.stdout
    assert "fault isolated at sensor:temperature" in done.stdout  # the service's own console line
    kinds = [e["kind"] for e in read_all(out / "state")]
    assert "fault_isolated" in kinds
    # What the demo guarantees is its end: never in fallback (it used to end there, the plant gone first). A
    # late sample on a busy machine may send it to fallback and back mid-run (docs/reliability.md, "HIL tests
    # on a loaded machine"; seen once under the stress-suite): each such entry has its return.
    fallbacks = [k for k in kinds if k in ("fallback_entered", "fallback_left")]
    assert not fallbacks or fallbacks[-1] == "fallback_left", fallbacks
    retained = RetainedStore(out / "state").load()  # as a restart reads it: the scan slot, else retained.json
    assert retained["mode"] == "auto" and retained["last_t_s"] >= 299.0
