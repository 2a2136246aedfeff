"""`apc ctl kpi`: the KPIs of a running service's status (here a real supervisor's, 300 scans of the CSTH),
as a table and as JSON, without loading the numeric core."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from kpi_helpers import csth_supervisor, run
from test_console import KEYS, FakeLink, _args

from service.commands import ctl


@pytest.fixture(scope="module")
def status() -> dict:
    sup = csth_supervisor(bucket_s=60.0)
    run(sup, {"kind": "csth", "seed": 2, "duration_s": 400}, 300,
        {100: [{"op": "set_setpoint", "signal": "temperature", "value": 11.3}]})
    return json.loads(json.dumps(sup.status()))  # as it crosses the wire


def test_the_table_of_a_window(status: dict, capsys: pytest.CaptureFixture) -> None:
    assert ctl.execute(_args("kpi", "--window", "8h"), FakeLink([status], True), KEYS) == ctl.EXIT_APPLIED
    out = capsys.readouterr().out
    w = status["kpi"]["windows"]["8h"]
    assert f"service factor {100 * w['service_factor']:.1f} %" in out
    assert "interventions 12 /h (setpoint 1, limits 0, mode 0, cv_mv 0)" in out  # 1 in 300 s
    assert "output (CV)" in out and "temperature" in out and "input (MV)" in out and "steam_valve" in out
    assert "model quality: watching" in out  # 300 scans: no block judged yet


def test_json_and_a_service_without_kpis(status: dict, capsys: pytest.CaptureFixture) -> None:
    assert ctl.execute(_args("kpi", "--json"), FakeLink([status], True), KEYS) == ctl.EXIT_APPLIED
    doc = json.loads(capsys.readouterr().out)
    assert doc["window"] == "1h" and doc["figures"] == status["kpi"]["windows"]["1h"]
    assert doc["model_quality"] == status["kpi"]["model_quality"] and "windows" not in doc
    older = {k: v for k, v in status.items() if k != "kpi"}
    assert ctl.execute(_args("kpi"), FakeLink([older], True), KEYS) == ctl.EXIT_REJECTED
    assert "reports no KPIs" in capsys.readouterr().err
    assert ctl.execute(_args("kpi"), FakeLink([], False), KEYS) == ctl.EXIT_ABSENT


def test_the_kpi_action_loads_no_numerics() -> None:
    code = ("import sys, service.cli as c; c.build_parser('ctl').parse_args(['ctl', 'kpi', '--window', '24h']); "
            "print(sorted(m for m in sys.modules if m.startswith(('numpy', 'scipy', 'service.core', "
            "'service.config', 'service.scan.kpi'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout
