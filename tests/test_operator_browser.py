"""The served web viewer in headless Chromium: does it open on the operator blueprint, with live
data? The viewer draws on a canvas (its panel titles are not in the DOM or the accessibility
tree), so the test asks the page's viewer handle (`window._handle`, set by the bundled
index.html) for what it actually holds: `save_blueprint()` (the active blueprint) and
`save_recording()` (the active recording), both .rrd bytes, read back with rerun's reader.

Needs Debian's chromium and the playwright package (see the skip messages); the screenshot
is kept as test-artifacts/operator-view.png.
"""

from __future__ import annotations

import base64
import importlib.util
import threading
import time
from pathlib import Path

import pytest
from rerun.chunk import RrdReader
from test_traces import CONFIRM_SCAN, EVENTS, HYP, INP, OUT, blueprint_tabs, read_rrd, synthetic

from service.edge.traces import RerunSettings, TraceSink, web_viewer_url

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACT = Path(__file__).resolve().parents[1] / "test-artifacts" / "operator-view.png"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--no-first-run",
]
# Every panel title the operator blueprint sets (an automatic layout has none of them), by tab.
OVERVIEW = {*(f"CV {y}" for y in OUT), *(f"MV {u}" for u in INP), "Mode and alarms to act on", "KPIs (last hour)"}
ENGINEERING = {
    *(f"Output {y}" for y in OUT),
    *(f"Input {u}" for u in INP),
    "Predicted outputs",
    "FDT statistic vs threshold",
    "FCT sum vs threshold",
    "GLR statistic per hypothesis",
    "Innovations",
    "Divergence guard: window energy vs threshold",
    "Alarms",
    "Variables",
    "Steady state",  # the economic layer's panel (issue 27), empty without an [optimizer] section
    "Events",
    "Compensation in force",
    "Scan health",
}
TITLES = OVERVIEW | ENGINEERING
# Reads one of the handle's .rrd exports as base64 (bytes do not cross evaluate() well).
EXPORT_JS = """(what) => {
    const h = window._handle;
    if (!h) return null;
    try {
        const bytes = what === "blueprint" ? h.save_blueprint() : h.save_recording();
        let s = "";
        for (let i = 0; i < bytes.length; i += 0x8000) {
            s += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
        }
        return btoa(s);
    } catch (e) {
        return null;  // no active recording yet
    }
}"""

pytestmark = [
    pytest.mark.hil,
    pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} missing: apt-get install -y chromium"),
    pytest.mark.skipif(
        importlib.util.find_spec("playwright") is None,
        reason="playwright missing: .venv/bin/pip install playwright",
    ),
]


def export(page, what: str, tmp_path: Path) -> Path | None:
    data = page.evaluate(EXPORT_JS, what)
    if data is None:
        return None
    path = tmp_path / f"{what}-{time.monotonic_ns()}.rrd"
    path.write_bytes(base64.b64decode(data))
    return path


def poll(fn, timeout_s: float, what: str):
    """fn() until it returns something truthy; a failure names what never arrived."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if result := fn():
            return result
        time.sleep(1.0)
    pytest.fail(f"the viewer never showed {what() if callable(what) else what} within {timeout_s:.0f} s")


def accepts_connections(port: int) -> bool:
    import socket

    with socket.socket() as sock:
        sock.settimeout(1.0)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def held(page, tmp_path: Path) -> dict:
    """The temporal data of the recording the page holds now (read_rrd's shape); {} before it has one."""
    path = export(page, "recording", tmp_path)
    if path is None or not RrdReader(path).recordings():
        return {}
    return read_rrd(path)[0]


def rows_of(temporal: dict, entity: str, component: str = "Scalars:scalars") -> list:
    return temporal.get(entity, {}).get(component, [])


def live_scans(page, tmp_path: Path, entity: str = "/outputs/temperature/truth") -> list[int]:
    """Scan numbers of `entity` in the recording the page holds now."""
    return [s for s, _, _ in rows_of(held(page, tmp_path), entity)]


def wait_for_blueprint(page, tmp_path: Path, titles: set[str]) -> Path:
    """Until the page's active blueprint has exactly these panel titles; the exported blueprint."""
    seen: list = [set(), None]

    def operator_view() -> bool:
        path = export(page, "blueprint", tmp_path)
        seen[0], seen[1] = (set(read_rrd(path)[2]), path) if path else (set(), None)
        return seen[0] == titles

    poll(operator_view, 90.0, lambda: f"the operator blueprint (last panels seen: {seen[0]})")
    return seen[1]


def check_tabs(blueprint: Path, overview: set[str], engineering: set[str]) -> None:
    """The viewer opens on the overview tab; each tab holds its panels."""
    tabs, active = blueprint_tabs(blueprint)
    assert active == "Overview"
    assert tabs == {"Overview": overview, "Engineering": engineering}


def test_web_viewer_opens_on_operator_view(free_port, tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    settings = RerunSettings(serve_web=True, web_port=free_port(), grpc_port=free_port())
    sink = TraceSink(settings, OUT, INP, HYP)
    sink.start()
    traces = synthetic(3000)
    submitted: list[int] = []
    stop = threading.Event()

    def feed() -> None:  # a scan loop, faster than real time
        for tr in traces:
            if stop.is_set():
                return
            sink.submit(tr)
            submitted.append(tr.scan)
            for ev in EVENTS:
                if ev.scan == tr.scan:
                    sink.event(ev)
            time.sleep(0.02)

    feeder = threading.Thread(target=feed, daemon=True)
    try:
        assert sink.wait_ready(30.0) and sink.errors == []
        feeder.start()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(web_viewer_url(settings))
            check_tabs(wait_for_blueprint(page, tmp_path, TITLES), OVERVIEW, ENGINEERING)

            # Live: scans keep arriving while the page is open.
            first = poll(lambda: live_scans(page, tmp_path), 60.0, "output data")
            poll(lambda: max(live_scans(page, tmp_path) or [-1]) > max(first), 60.0, "new scans")
            stop.set()
            feeder.join(5.0)
            # Then every submitted scan reaches the viewer, with the values submitted. A busy machine's
            # headless viewer takes its time over the last scans (a generous wait, and a failure says how
            # far it had got), and loads each entity's rows on its own schedule (once, the limit's last two
            # rows came after the truth's): the wait is for everything compared below, in one export.
            compared = ("/outputs/temperature/truth", "/outputs/temperature/limit_high")
            seen: list[dict] = [{}]

            def scans_of(entity: str) -> list[int]:
                return [s for s, _, _ in rows_of(seen[0], entity)]

            def all_scans() -> bool:  # how much has arrived; what arrived is compared below
                seen[0] = held(page, tmp_path)
                alarm_scans = {s for s, _, _ in rows_of(seen[0], "/alarms", "TextDocument:text")}
                return (all(scans_of(entity) == submitted for entity in compared)
                        and len(rows_of(seen[0], "/events", "TextLog:text")) >= sum(e.scan in submitted for e in EVENTS)
                        and {0, CONFIRM_SCAN} <= alarm_scans
                        and bool(rows_of(seen[0], "/status/variables", "TextDocument:text")))

            poll(all_scans, 180.0, lambda: f"all {len(submitted)} scans of {compared} (it had "
                 + ", ".join(f"{len(scans_of(e))} with last {scans_of(e)[-1:]}" for e in compared)
                 + f"; {len(rows_of(seen[0], '/events', 'TextLog:text'))} events)")
            assert sink.dropped == 0
            temporal = seen[0]
            rows = temporal["/outputs/temperature/truth"]["Scalars:scalars"]
            assert [v[0] for _, _, v in rows] == [float(traces[s].truth[0]) for s in submitted]
            events = temporal["/events"]["TextLog:text"]
            assert [(s, v[0]) for s, _, v in events] == [(e.scan, e.text) for e in EVENTS if e.scan in submitted]
            # The limits panels' data and the alarm list are in what the viewer holds.
            high = temporal["/outputs/temperature/limit_high"]["Scalars:scalars"]
            assert [v[0] for _, _, v in high] == [float(traces[s].output_limits[1][0]) for s in submitted]
            alarms = {s: v[0] for s, _, v in temporal["/alarms"]["TextDocument:text"]}
            assert alarms[0] == "No alarms."
            assert "| 2 | fault_isolated | active unacknowledged |" in alarms[CONFIRM_SCAN]
            variables = temporal["/status/variables"]["TextDocument:text"]
            assert "| level | CV | enabled |" in variables[0][2][0]
            # The overview's own panels: the mode with the alarms to act on, the KPIs.
            overview = {s: v[0] for s, _, v in temporal["/overview/status"]["TextDocument:text"]}
            assert overview[0].startswith("# AUTO") and "No alarm needs action." in overview[0]
            assert "| 2 | fault_isolated | active unacknowledged |" in overview[CONFIRM_SCAN]
            assert rows_of(temporal, "/kpi", "TextDocument:text")

            time.sleep(3.0)  # the plots draw the last data a few frames later
            ARTIFACT.parent.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACT))
            browser.close()
    finally:
        stop.set()
        if feeder.is_alive():
            feeder.join(5.0)
        sink.close()


def test_running_service_serves_the_operator_view(free_port, tmp_path: Path) -> None:
    """`apc serve` with `[rerun] serve_web = true` against the CSTH emulator (separate processes,
    Zenoh on loopback, ×10): the browser opens on the operator blueprint with the service's data."""
    import subprocess
    import sys

    from playwright.sync_api import sync_playwright

    root = Path(__file__).resolve().parents[1]
    web, grpc, zport = free_port(), free_port(), free_port()
    config = tmp_path / "service.toml"
    config.write_text((root / "examples" / "csth-service.toml").read_text()
                      + f"[rerun]\nserve_web = true\nweb_port = {web}\ngrpc_port = {grpc}\n")
    endpoint = f"tcp/127.0.0.1:{zport}"
    apc = [sys.executable, "-m", "service.cli"]
    service = subprocess.Popen([*apc, "serve", "--config", str(config), "--time-scale", "10", "--quiet",
                                "--state-dir", str(tmp_path / "state"), "--listen", endpoint, "--no-multicast"],
                               cwd=root)
    # The service serves the viewer once it has built its controller: on a busy machine that takes
    # longer than any fixed wait (a fixed 2 s failed under load with "connection refused").
    poll(lambda: accepts_connections(web) and accepts_connections(grpc), 90.0, "the service's web server")
    emulator = subprocess.Popen([*apc, "emulate", "--scenario", str(root / "scenarios" / "csth-temperature-bias.toml"),
                                 "--time-scale", "10", "--quiet", "--connect", endpoint, "--no-multicast"], cwd=root)
    engineering = {"Output level", "Output temperature", "Input level_setpoint", "Input steam_valve"} | {
        t for t in ENGINEERING if not t.startswith(("Output ", "Input "))}
    overview = {"CV level", "CV temperature", "MV level_setpoint", "MV steam_valve", "Mode and alarms to act on",
                "KPIs (last hour)"}
    titles = overview | engineering
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(web_viewer_url(RerunSettings(serve_web=True, web_port=web, grpc_port=grpc)))
            check_tabs(wait_for_blueprint(page, tmp_path, titles), overview, engineering)

            def measured_scans() -> list[int]:
                return live_scans(page, tmp_path, "/outputs/temperature/measured")

            first = poll(measured_scans, 60.0, "the service's measured temperature")
            poll(lambda: max(measured_scans() or [-1]) > max(first), 60.0, "new scans from the service")
            # The service draws its MVs' limits in force (4–20 mA) and its variables' status. The viewer
            # loads each entity on its own schedule: the wait is for both, in one export.
            def limits_and_status() -> dict | None:
                temporal = held(page, tmp_path)
                return temporal if (rows_of(temporal, "/inputs/steam_valve/limit_high")
                                    and rows_of(temporal, "/status/variables", "TextDocument:text")) else None

            temporal = poll(limits_and_status, 60.0, "the steam valve's limits and the variables' status")
            assert {v[0] for _, _, v in temporal["/inputs/steam_valve/limit_high"]["Scalars:scalars"]} == {20.0}
            variables = temporal["/status/variables"]["TextDocument:text"][0][2][0]
            assert "| steam_valve | MV | in service | 4 … 20 |" in variables
            time.sleep(3.0)
            page.screenshot(path=str(ARTIFACT.with_name("operator-view-service.png")))
            browser.close()
    finally:
        emulator.terminate()
        emulator.wait(timeout=20)
        service.terminate()
        service.wait(timeout=30)


def test_the_shift_report_opens_and_its_plots_render(tmp_path: Path) -> None:
    """`apc report` on an event log the service's scan wrote (600 scans of the CSTH, a setpoint move, a
    silence into fallback): Chromium opens the file offline, every chart's SVG draws its series with a
    real size on the page, and nothing on the page errs."""
    from kpi_helpers import csth_supervisor, run
    from playwright.sync_api import sync_playwright

    from service.cli import main

    sup = csth_supervisor(bucket_s=60.0)
    run(sup, {"kind": "csth", "seed": 5, "duration_s": 700}, 600,
        {200: [{"op": "set_setpoint", "signal": "temperature", "value": 11.4}]}, drop=range(400, 406),
        log=tmp_path / "state")
    report = tmp_path / "report.html"
    assert main(["report", "--state-dir", str(tmp_path / "state"), "--out", str(report)]) == 0
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1000, "height": 1400})
        errors: list[str] = []
        page.on("pageerror", lambda err: errors.append(str(err)))
        page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
        page.goto(report.as_uri())
        figures = page.evaluate("""() => [...document.querySelectorAll('figure')].map(f => {
            const svg = f.querySelector('svg').getBoundingClientRect();
            const drawn = [...f.querySelectorAll('path.series, rect.bar, polygon.band')]
                .map(e => e.getBoundingClientRect()).filter(b => b.width > 0 || b.height > 0);
            return {title: f.querySelector('figcaption').textContent, width: svg.width, height: svg.height,
                    drawn: drawn.length, widest: Math.max(0, ...drawn.map(b => b.width))};
        })""")
        ARTIFACT.parent.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACT.with_name("shift-report.png")), full_page=True)
        browser.close()
    titles = [f["title"] for f in figures]
    assert {"CV level", "CV temperature", "MV level_setpoint", "MV steam_valve", "Timeline"} <= set(titles), titles
    assert len(figures) == 9, titles  # 2 CVs, 2 MVs, 4 KPI charts, the timeline
    for f in figures:
        assert f["width"] > 800 and f["height"] > 100, f
        assert f["drawn"] >= 2 and f["widest"] > 400, f  # series across the plot, not a dot
    assert errors == []
