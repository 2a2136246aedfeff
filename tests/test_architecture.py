"""The import rule of docs/architecture.md, checked on the source: the core never reaches an
adapter or a command, zenoh and rerun stay in their adapters, and no two parts import each
other. Plus what importing the core loads at run time (a fresh interpreter, sys.modules)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("service", "plant_emulator", "dashboards")

# Entry points (commands): they compose everything and may import anything.
COMMANDS = ("service.cli", "service.daemon", "service.fleet", "service.fleet_bench", "service.simulate",
            "service.reproduce", "service.demo", "service.bench", "service.identification.run",
            "plant_emulator.process", "service.opcua.cli", "service.opcua.bench", "service.opcua.__main__",
            "service.check", "service.excite", "service.state_cli", "service.ctl",
            "service.standby")
# Adapters: the only code that touches a transport or a viewer library.
ADAPTERS = ("service.bus", "service.traces", "dashboards", "service.opcua.bridge", "service.opcua.certs",
            "plant_emulator.opcua_server")
# Which adapter may import which outside library.
LIBRARY_OWNERS = {"zenoh": ("service.bus",), "rerun": ("service.traces", "dashboards"),
                  "asyncua": ("service.opcua.bridge", "service.opcua.certs", "service.opcua.bench",
                              "plant_emulator.opcua_server")}
# The one import of zenoh outside the bus: ZenohSettings.to_config builds the session's
# configuration and imports zenoh inside that method, when a session opens (the settings
# table itself loads no zenoh; test_core_loads_no_adapter checks that at run time).
ALLOWED = {("service.settings", "zenoh")}


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            parts = path.relative_to(REPO).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at any depth (an import inside a function counts too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}  # `from service import model`
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: {i for i in _imports(p) if i in modules or i.split(".")[0] in LIBRARY_OWNERS}
            for m, p in modules.items()}


def _part(module: str) -> str:
    """What the drawing in docs/architecture.md shows as one box."""
    for prefix in ("service.simulate", "service.traces", "service.runtime", "service.identification", "service.ftcs",
                   "service.opcua",
                   "plant_emulator", "dashboards"):
        if _within(module, (prefix,)):
            return prefix
    return module


def test_the_core_imports_no_adapter_and_no_command() -> None:
    bad = [(m, i) for m, imports in _graph().items() if not _within(m, COMMANDS + ADAPTERS)
           for i in imports
           if (_within(i, COMMANDS + ADAPTERS) or i.split(".")[0] in LIBRARY_OWNERS) and (m, i) not in ALLOWED]
    assert bad == []


def test_adapters_import_no_command() -> None:
    bad = [(m, i) for m, imports in _graph().items() if _within(m, ADAPTERS)
           for i in imports if _within(i, COMMANDS)]
    assert bad == []


def test_zenoh_and_rerun_only_in_their_adapters() -> None:
    bad = [(m, i) for m, imports in _graph().items() for i in imports
           if (lib := i.split(".")[0]) in LIBRARY_OWNERS and not _within(m, LIBRARY_OWNERS[lib])
           and (m, lib) not in ALLOWED]
    assert bad == []


def test_no_two_parts_import_each_other() -> None:
    ties = defaultdict(set)
    for m, imports in _graph().items():
        for i in imports:
            if i.split(".")[0] not in LIBRARY_OWNERS and _part(i) != _part(m):
                ties[_part(m)].add(_part(i))
    both_ways = sorted({tuple(sorted((a, b))) for a, targets in ties.items() for b in targets if a in ties.get(b, ())})
    assert both_ways == []


def test_the_rule_sees_a_violation(tmp_path: Path) -> None:
    """The checks above can fail: a core module with a lazy import of the bus is caught."""
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from service.bus import Bus\n    import rerun\n")
    imports = _imports(probe)
    assert {"service.bus", "service.bus.Bus", "rerun"} <= imports
    assert _within("service.bus", ADAPTERS) and not _within("service.supervisor", COMMANDS + ADAPTERS)


def test_core_loads_no_adapter() -> None:
    """Importing the numeric core, the supervisor and the configuration in a fresh interpreter
    loads neither zenoh nor rerun nor dashboards nor identification."""
    core = ["service.model", "service.estimator", "service.divergence", "service.mpc", "service.ftcs",
            "service.controller", "service.supervisor", "service.config", "service.scan_trace"]
    code = (f"import json, sys\nfor m in {core!r}:\n    __import__(m)\n"
            "print(json.dumps(sorted(sys.modules)))")
    loaded = json.loads(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                                       cwd=REPO).stdout)
    assert set(core) <= set(loaded)  # the probe did import them
    unwanted = [m for m in loaded if m.split(".")[0] in ("zenoh", "rerun", "dashboards")
                or _within(m, ("service.identification", "service.bus", "service.traces"))]
    assert unwanted == []
