"""The OPC UA bridge's pure parts: bridge file validation, status classes, sample assembly,
the command-age gate, scaling; and that the core product does not import asyncua."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from asyncua import ua

from apc_common.wire import Command
from service.edge.opcua.config import BridgeConfigError, load_bridge_config, parse_bridge_config
from service.edge.opcua.mapping import SampleAssembler, classify, raw_writes

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "docker" / "opcua" / "bridge.toml"
GOOD, UNCERTAIN, BAD = (ua.StatusCodes.Good, ua.StatusCodes.UncertainLastUsableValue, ua.StatusCodes.BadSensorFailure)


def config(readbacks: bool = False, **changes):
    """The shipped bridge file without security, without the measured disturbance (the assembler's cases are
    written for the two CVs) and, unless asked, without the inputs' read-backs."""
    data = tomllib.loads(SHIPPED.read_text()) | {"time_scale": 1.0}
    data["outputs"] = [o for o in data["outputs"] if o["name"] in ("level", "temperature")]
    data["opcua"]["security"] = {"mode": "none"}
    if not readbacks:
        data["inputs"] = [{k: v for k, v in m.items() if k != "readback"} for m in data["inputs"]]
    data.update(changes)
    return parse_bridge_config(data)


def test_shipped_bridge_file_loads_and_bad_fields_are_named(tmp_path) -> None:
    cfg = load_bridge_config(SHIPPED)
    assert [m.name for m in cfg.outputs] == ["level", "temperature", "hot_water_flow"]  # the last: feedforward
    assert cfg.opcua.security.mode == "sign_encrypt"
    assert cfg.opcua.security.certificate == SHIPPED.parent / "certs" / "bridge-cert.der"  # relative to the file
    assert cfg.opcua.security.resolved_password() == (SHIPPED.parent / "bridge-password.txt").read_text().strip()
    outputs = tomllib.loads(SHIPPED.read_text())["outputs"]
    cases = {
        "outputs[1]: range": {"outputs": [outputs[0], outputs[1] | {"range": [5.0, 1.0]}]},
        "outputs: duplicate": {"outputs": [outputs[0], outputs[0]]},
        "opcua.endpoint": {"opcua": {"endpoint": "tcp://x"}},
        "outputs[0]: scale": {"outputs": [outputs[0] | {"scale": 0.0}]},
        "opcua.security: certificate": {"opcua": {"endpoint": "opc.tcp://h:1", "security": {"mode": "sign"}}},
        "no_such": {"no_such": 1},
    }
    for field, change in cases.items():
        with pytest.raises(BridgeConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
            config(**change)


def test_status_classes_match_the_standard_codes() -> None:
    assert [classify(c) for c in (GOOD, UNCERTAIN, BAD, ua.StatusCodes.BadNodeIdUnknown,
                                  ua.StatusCodes.GoodClamped, ua.StatusCodes.UncertainSensorNotAccurate)] == \
        ["good", "uncertain", "bad", "bad", "good", "uncertain"]
    for code in (GOOD, UNCERTAIN, BAD, ua.StatusCodes.GoodClamped, ua.StatusCodes.BadOutOfRange):
        status = ua.StatusCode(code)
        assert (classify(code) == "good") == status.is_good() and (classify(code) == "bad") == status.is_bad()


def test_samples_assembled_per_scan_with_validity_scaling_and_source_time() -> None:
    outputs = tomllib.loads(SHIPPED.read_text())["outputs"]
    cfg = config(outputs=[outputs[0] | {"scale": 2.0, "offset": 1.0}, outputs[1] | {"uncertain": "valid"}],
                 time_origin_unix=100.0)
    asm = SampleAssembler(cfg)
    assert asm.report("level", 5.0, GOOD, 110.0, 1000.0) is None  # temperature not yet reported
    s = asm.report("temperature", 11.0, UNCERTAIN, 110.5, 1000.2)
    assert s is not None and (s.seq, s.t_s, s.wall_time) == (0, 10.5, 1000.0)
    assert s.values == {"level": 11.0, "temperature": 11.0}  # 5 × 2 + 1; uncertain accepted here
    # Bad quality, a value outside the range, a non-number: left out of the sample.
    asm.report("level", 3.0, BAD, 111.0, 1001.0)
    s = asm.report("temperature", 30.0, GOOD, 111.0, 1001.0)
    assert s.seq == 1 and s.values == {}
    asm.report("level", None, GOOD, 112.0, 1002.0)
    s = asm.report("temperature", 10.0, GOOD, 112.0, 1002.0)
    assert s.values == {"temperature": 10.0}
    assert dict(asm.invalid) == {"bad": 1, "out_of_range": 1, "not_a_number": 1}
    # A silent output: its sample goes out without it when the other reports again, or after a period.
    assert asm.report("level", 5.0, GOOD, 113.0, 1003.0) is None
    s = asm.report("level", 5.5, GOOD, 114.0, 1004.0)
    assert (s.seq, s.t_s, s.values) == (3, 13.0, {"level": 11.0})
    assert asm.expire(1004.9) is None
    s = asm.expire(1005.1)
    assert (s.seq, s.values) == (4, {"level": 12.0}) and asm.invalid["silent"] == 2
    # Uncertain is invalid by default.
    strict = SampleAssembler(config())
    strict.report("level", 5.0, UNCERTAIN, 1.0, 1.0)
    assert strict.report("temperature", 5.0, GOOD, 1.0, 1.0).values == {"temperature": 5.0}


def test_read_backs_complete_a_sample_and_go_out_as_its_inputs_all_or_none() -> None:
    asm = SampleAssembler(config(readbacks=True))
    asm.report("level", 12.0, GOOD, 1.0, 1.0)
    asm.report("temperature", 11.0, GOOD, 1.0, 1.0)
    assert asm.report("readback:level_setpoint", 12.5, GOOD, 1.0, 1.0) is None  # steam_valve's not yet in
    s = asm.report("readback:steam_valve", 11.25, GOOD, 1.0, 1.0)
    assert s.values == {"level": 12.0, "temperature": 11.0}
    assert s.inputs == {"level_setpoint": 12.5, "steam_valve": 11.25}
    # One read-back bad: none is sent (a controller corrects its estimator from all of them or none).
    for name, value, code in (("level", 12.0, GOOD), ("temperature", 11.0, GOOD),
                              ("readback:level_setpoint", 12.5, BAD), ("readback:steam_valve", 11.0, GOOD)):
        s = asm.report(name, value, code, 2.0, 2.0)
    assert s.inputs is None and s.values == {"level": 12.0, "temperature": 11.0}


def test_raw_writes_invert_the_scaling() -> None:
    inputs = tomllib.loads(SHIPPED.read_text())["inputs"]
    cfg = config(inputs=[inputs[0], inputs[1] | {"scale": 0.5, "offset": 4.0}])
    c = Command(plant_id="csth", seq=1, t_s=1.0, values={"steam_valve": 12.0, "nope": 1.0}, source="apc")
    writes, unknown = raw_writes(c, cfg.inputs)
    m, raw = writes["steam_valve"]
    assert raw * m.scale + m.offset == pytest.approx(12.0) and raw == pytest.approx(16.0)
    assert unknown == ["nope"]


def test_the_core_product_does_not_import_asyncua() -> None:
    code = ("import sys, service.cli, service.runtime.host, plant_emulator.process, service.commands.bridge; "
            "[service.cli.build_parser(c) for c in service.cli.SUBCOMMANDS]; print('asyncua' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_bridge_with_a_bad_file_exits_2_naming_the_field(tmp_path) -> None:
    bad = tmp_path / "bridge.toml"
    bad.write_text(SHIPPED.read_text().replace('range = [0.0, 25.0]', 'range = [25.0, 0.0]', 1))
    out = subprocess.run([sys.executable, "-m", "service.cli", "bridge", "opcua", "--config", str(bad)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "outputs[0]: range" in out.stderr, out.stderr
