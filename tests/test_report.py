"""`apc report`: a shift report from the event log a service wrote (here the service's scan in lock-step with
the CSTH, its events appended to an event log as the daemon does), checked against the events themselves."""

from __future__ import annotations

import re
from itertools import pairwise
from pathlib import Path

import pytest
from kpi_helpers import csth_supervisor, run

from service.cli import main
from service.commands.report import plant_time, read_records
from service.commands.report_html import summary

SCANS = 1500


@pytest.fixture(scope="module")
def state_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """1500 scans: manual 300–420, a setpoint at 600, a limit at 700, a silence into fallback at 1000."""
    directory = tmp_path_factory.mktemp("state")
    sup = csth_supervisor(bucket_s=60.0)
    requests = {300: [{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 12.5}}],
                420: [{"op": "set_mode", "mode": "auto"}],
                600: [{"op": "set_setpoint", "signal": "temperature", "value": 11.4}],
                700: [{"op": "set_limits", "variable": "steam_valve", "low": 4.0, "high": 12.2}]}
    run(sup, {"kind": "csth", "seed": 5, "duration_s": SCANS + 10}, SCANS, requests, drop=range(1000, 1006),
        log=directory)
    return directory


def test_plant_times() -> None:
    assert plant_time("90m") == (5400.0, False) and plant_time("-8h") == (-28800.0, True)
    assert plant_time("120") == (120.0, False) and plant_time("1.5d") == (129600.0, False)
    with pytest.raises(ValueError, match="plant time"):
        plant_time("8 hours")


def test_the_report_from_the_log(state_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "report.html"
    assert main(["report", "--state-dir", str(state_dir), "--out", str(out)]) == 0
    text = out.read_text()
    records = read_records(state_dir)
    snapshots = [r for r in records if r["kind"] == "kpi_snapshot"]
    assert len(snapshots) == SCANS // 60
    for title in ("CV level", "CV temperature", "MV level_setpoint", "MV steam_valve", "Timeline",
                  "Harris index per CV", "Service factor and MV utilisation"):
        assert f"<figcaption>{title}" in text, title
    # One path per series of each variable's chart, each with as many points as there are snapshots.
    paths = re.findall(r'data-name="mean" d="([^"]+)"', text)
    assert len(paths) == 4 and all(p.count(",") == len(snapshots) for p in paths)
    # The mode timeline and the alarm lanes: the fallback alarm, the manual period.
    # (a request lands between two scans: its event carries the last sample's plant time, 299 s)
    assert "fallback: 999–1010 s" in text and "manual: 299–419 s" in text
    assert text.count('class="bar"') >= 3


def test_the_summary_against_the_events(state_dir: Path) -> None:
    records = read_records(state_dir)
    t0, t1 = records[0]["t_s"], records[-1]["t_s"]
    rows = dict(summary(records, t0, t1))
    # Independently: time in manual from the two mode_changed events, in fallback from fallback_entered to
    # the mode_changed / fallback_left that ended it.
    changes = [(r["t_s"], r.get("mode", "fallback" if r["kind"] == "fallback_entered" else "auto"))
               for r in records if r["kind"] in ("mode_changed", "fallback_entered", "fallback_left")]
    manual = sum(b[0] - a[0] for a, b in pairwise(changes) if a[1] == "manual")
    fallback = sum(b[0] - a[0] for a, b in pairwise(changes) if a[1] == "fallback")
    assert manual == 120 and fallback > 0
    expected = 100 * (t1 - t0 - manual - fallback) / (t1 - t0)
    assert rows["service factor (time in auto)"] == f"{expected:.1f} %"
    assert rows["operator interventions"] == "set_limits 1, set_mode 2, set_setpoint 1"
    assert rows["fallbacks / solver fallbacks"] == "1 / 0"


def test_a_period_and_the_errors(state_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "shift.html"
    assert main(["report", "--state-dir", str(state_dir), "--from=-10m", "--out", str(out)]) == 0
    assert "plant time 899–1499 s" in capsys.readouterr().out  # the last record at 1499 s, 10 min back
    assert main(["report", "--state-dir", str(tmp_path), "--out", str(out)]) == 2
    assert "no event log" in capsys.readouterr().err
    assert main(["report", "--state-dir", str(state_dir), "--from", "900", "--to", "100", "--out", str(out)]) == 2
    assert "is not before" in capsys.readouterr().err
