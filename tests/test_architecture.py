"""The layer rule of docs/architecture.md, checked on the source: each part imports only the parts
below it (never upward, so no two parts import each other), zenoh, rerun and asyncua stay in their
adapters, `service` and `plant_emulator` are not tied both ways (what both need is `apc_common`), and
no product file or function outgrows what one reader can hold. Plus what importing the core loads
at run time (a fresh interpreter, sys.modules)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("apc_common", "service", "plant_emulator", "dashboards")

# Each part and the parts it may import: a part lower in this table never imports one above it.
LAYERS: dict[str, tuple[str, ...]] = {
    "apc_common": (),
    "plant_emulator": ("apc_common",),
    "dashboards": ("apc_common",),
    "service.core": ("apc_common",),
    "service.config": ("apc_common", "service.core"),
    "service.scan": ("apc_common", "service.core", "service.config"),
    "service.edge": ("apc_common", "service.core", "service.config", "service.scan", "dashboards"),
    "service.runtime": ("apc_common", "service.core", "service.config", "service.scan", "service.edge"),
    "service.availability": ("apc_common", "service.core", "service.config", "service.scan", "service.edge",
                             "service.runtime"),
    "service.commands": ("apc_common", "plant_emulator", "dashboards", "service.core", "service.config",
                         "service.scan", "service.edge", "service.runtime", "service.availability"),
    # The `apc` entry point imports its subcommands by name (importlib), so it imports no part itself.
    "service.cli": (),
    "service": (),  # the package itself
}
# Which modules may import which outside library.
LIBRARY_OWNERS = {"zenoh": ("apc_common.bus",), "rerun": ("service.edge.traces", "dashboards"),
                  "asyncua": ("service.edge.opcua.bridge", "service.edge.opcua.certs", "service.commands.opcua_bench",
                              "plant_emulator.opcua_server")}
# The one import of zenoh outside the bus: ZenohSettings.to_config builds the session's
# configuration and imports zenoh inside that method, when a session opens (the settings
# table itself loads no zenoh; test_core_loads_no_adapter checks that at run time).
ALLOWED = {("apc_common.zenoh_settings", "zenoh")}
MAX_FILE_LINES = 400
MAX_FUNCTION_LINES = 60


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
            out |= {f"{node.module}.{a.name}" for a in node.names}  # `from service.core import ftcs`
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: {i for i in _imports(p) if i in modules or i.split(".")[0] in LIBRARY_OWNERS}
            for m, p in modules.items()}


def _part(module: str) -> str | None:
    """The part of `module`: the longest entry of LAYERS it is within."""
    within = [p for p in LAYERS if _within(module, (p,))]
    return max(within, key=len) if within else None


def _upward(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    bad = []
    for m, imports in graph.items():
        me = _part(m)
        for i in imports:
            it = _part(i)
            if i.split(".")[0] in LIBRARY_OWNERS or it is None or it == me:
                continue
            if it not in LAYERS[me]:
                bad.append((m, i))
    return sorted(bad)


def test_every_module_is_in_a_part() -> None:
    assert [m for m in _modules() if _part(m) is None] == []
    # No flat modules at the service package's root but the entry point.
    assert sorted(m for m in _modules() if _part(m) == "service") == ["service"]


def test_no_part_imports_a_part_above_it() -> None:
    assert _upward(_graph()) == []


def test_the_layers_are_a_hierarchy() -> None:
    """The table itself: every part a part may import is listed before it (no cycle can be allowed)."""
    order = list(LAYERS)
    assert all(order.index(low) < order.index(part) for part, lows in LAYERS.items() for low in lows)


def test_service_and_plant_emulator_are_not_tied_both_ways() -> None:
    graph = _graph()
    assert not [(m, i) for m, imports in graph.items() if _within(m, ("plant_emulator", "apc_common"))
                for i in imports if _within(i, ("service",))]
    assert not [(m, i) for m, imports in graph.items() if _within(m, ("apc_common",))
                for i in imports if _within(i, ("plant_emulator", "dashboards"))]


def test_zenoh_rerun_and_asyncua_only_in_their_adapters() -> None:
    bad = [(m, i) for m, imports in _graph().items() for i in imports
           if (lib := i.split(".")[0]) in LIBRARY_OWNERS and not _within(m, LIBRARY_OWNERS[lib])
           and (m, lib) not in ALLOWED]
    assert bad == []


def test_the_rule_sees_a_violation(tmp_path: Path) -> None:
    """The checks above can fail: a core module with a lazy import of the bus and of the scan is caught."""
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from service.scan.supervisor import Supervisor\n    import rerun\n")
    imports = _imports(probe)
    assert {"service.scan.supervisor", "service.scan.supervisor.Supervisor", "rerun"} <= imports
    assert _upward({"service.core.mpc": {"service.scan.supervisor"}}) == [("service.core.mpc",
                                                                          "service.scan.supervisor")]
    assert _upward({"service.scan.supervisor": {"service.core.mpc"}}) == []


def _sizes(path: Path) -> tuple[int, list[tuple[str, int]]]:
    text = path.read_text(encoding="utf-8")
    long = [(node.name, node.end_lineno - node.lineno + 1) for node in ast.walk(ast.parse(text))
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    return len(text.splitlines()), long


def test_no_product_file_or_function_outgrows_one_reader() -> None:
    too_long = {}
    for m, path in _modules().items():
        lines, functions = _sizes(path)
        if lines > MAX_FILE_LINES or functions:
            too_long[m] = (lines, functions)
    assert too_long == {}


def test_core_loads_no_adapter() -> None:
    """Importing the numeric core, the scan and the configuration in a fresh interpreter loads neither
    zenoh nor rerun nor dashboards nor the identification."""
    core = ["apc_common.model", "service.core.estimator", "service.core.divergence", "service.core.mpc",
            "service.core.ftcs", "service.core.controller", "service.scan.supervisor", "service.config",
            "service.scan.trace"]
    code = (f"import json, sys\nfor m in {core!r}:\n    __import__(m)\n"
            "print(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout)
    assert set(core) <= set(loaded)  # the probe did import them
    assert not [m for m in loaded if m.split(".")[0] in ("zenoh", "rerun", "dashboards", "asyncua")]
    assert not [m for m in loaded if m.startswith("service.core.identification")]
