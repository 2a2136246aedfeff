"""The Rerun adapter: what a recording holds, read back with rerun's own .rrd reader
(rerun.chunk.RrdReader), against the synthetic traces that went in; file rollover; a sink
whose viewer is not there."""

from __future__ import annotations

import multiprocessing
import threading
import time
from collections import defaultdict, deque
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from service.edge.traces import (
    NullSink,
    RerunSettings,
    ScanTrace,
    TraceEvent,
    TraceSink,
    make_sink,
    web_viewer_url,
    write_recording,
)
from service.edge.traces import sink as trace_sink
from service.scan.trace import TRACE_LEVELS, AlarmRow

OUT = ("temperature", "level")
INP = ("steam valve", "flow")  # a space: names are escaped into one path part
HYP = ("sensor:temperature", "actuator:flow")
P = 4
MISSING_SCAN = 17  # the measurement sample was invalid at this scan
CONFIRM_SCAN = 30  # GLR statistics are logged on this scan only
LEVEL_OUT_SCAN = 25  # level leaves the controller
FLOW_OUT_SCAN = 35  # flow is taken out of service
ACK_SCAN = 45  # the alarm is acknowledged and shelved
TEMPERATURE_LIMITS = (58.5, 61.5)  # level has none: no limit lines for it
STEAM_HIGH = 0.32  # the steam valve command reaches it at scan 20


def alarm_rows(k: int) -> tuple[AlarmRow, ...]:
    if k < CONFIRM_SCAN:
        return ()
    acked = k >= ACK_SCAN
    return (AlarmRow("fault_isolated", 2, "active_acknowledged" if acked else "active_unacknowledged", acked,
                     "fault isolated: sensor:temperature"),
            AlarmRow("solver_fallback", 1, "returned_unacknowledged", False, "solver fell back"))


def synthetic(n: int, seed: int = 7) -> list[ScanTrace]:
    rng = np.random.default_rng(seed)
    traces = []
    for k in range(n):
        truth = np.array([60.0 + np.sin(k / 5), 20.0 + 0.1 * k])
        measured = truth + rng.normal(0, 0.05, 2)
        traces.append(
            ScanTrace(
                scan=k,
                t_s=2.0 * k,
                output_names=OUT,
                input_names=INP,
                measured=None if k == MISSING_SCAN else measured,
                compensated=None if k == MISSING_SCAN else measured - 0.01,
                truth=truth,
                setpoint=np.array([61.0, 20.0]),
                reference=truth + 0.5,
                command=np.array([0.3, 0.7]) + 0.001 * k,
                input_true=np.array([0.31, 0.7]),
                predicted=truth[None, :] + np.arange(1, P + 1)[:, None],
                innovation=rng.normal(0, 0.1, 2),
                fdt_stat=float(k % 9),
                fdt_threshold=6.6,
                fct_sum=None,
                fct_threshold=None,
                glr={"sensor:temperature": 12.5, "actuator:flow": 1.5} if k == CONFIRM_SCAN else None,
                compensation={"sensor:temperature": 0.0 if k < CONFIRM_SCAN else -0.8},
                scan_ms=3.0 + 0.01 * k,
                jitter_ms=0.2,
                overruns=k // 20,
                mode="auto" if k < 40 else "fallback",
                output_limits=(np.array([TEMPERATURE_LIMITS[0], -np.inf]), np.array([TEMPERATURE_LIMITS[1], np.inf])),
                input_limits=(np.array([0.0, 0.0]), np.array([STEAM_HIGH, 1.0])),
                cv_enabled=(True, k < LEVEL_OUT_SCAN),
                mv_in_service=(True, k < FLOW_OUT_SCAN),
                alarms=alarm_rows(k),
                compensation_interval_95={"sensor:temperature": [-0.9, -0.7]} if k >= CONFIRM_SCAN else {},
            )
        )
    return traces


EVENTS = [
    TraceEvent(scan=12, t_s=24.0, level="WARN", text="FDT alarm"),
    TraceEvent(scan=CONFIRM_SCAN, t_s=2.0 * CONFIRM_SCAN, level="ERROR", text="fault isolated: sensor:temperature"),
]


def read_rrd(path: Path) -> tuple[dict, dict, list[str]]:
    """(temporal, static, view names): temporal[entity][component] = [(scan, plant_time_s, value)]."""
    reader = RrdReader(path)
    temporal: dict = defaultdict(lambda: defaultdict(list))
    static: dict = defaultdict(dict)
    chunks = [c for store in reader.recordings() for c in reader.stream(store=store)]
    for chunk in chunks:
        batch = chunk.to_record_batch()
        comps = [n for n in batch.schema.names if ":" in n]
        if chunk.is_static:
            for c in comps:
                static[chunk.entity_path][c] = batch.column(c).to_pylist()[-1]
            continue
        scans = batch.column("scan").to_pylist()
        times = [t.total_seconds() for t in batch.column("plant_time").to_pylist()]
        for c in comps:
            for s, t, v in zip(scans, times, batch.column(c).to_pylist(), strict=True):
                temporal[chunk.entity_path][c].append((s, t, v))
    views = []
    for bp in reader.blueprints():
        for chunk in reader.stream(store=bp):
            batch = chunk.to_record_batch()
            if "ViewBlueprint:display_name" in batch.schema.names:
                views += [v[0] for v in batch.column("ViewBlueprint:display_name").to_pylist() if v]
    return temporal, static, views


def blueprint_tabs(path: Path) -> tuple[dict[str, set[str]], str | None]:
    """The tabs of a recording's blueprint: {tab name: the view titles under it}, and the active tab's name."""
    reader = RrdReader(path)
    fields: dict[str, dict[str, list]] = defaultdict(dict)
    for bp in reader.blueprints():
        for chunk in reader.stream(store=bp):
            batch = chunk.to_record_batch()
            for name in ("ContainerBlueprint:display_name", "ContainerBlueprint:contents",
                         "ContainerBlueprint:container_kind", "ContainerBlueprint:active_tab",
                         "ViewBlueprint:display_name"):
                if name in batch.schema.names:
                    values = [v for v in batch.column(name).to_pylist() if v]
                    if values:
                        fields[chunk.entity_path.lstrip("/")][name.split(":")[1]] = values[-1]

    def views_under(entity: str) -> set[str]:
        f = fields.get(entity, {})
        if "contents" not in f:
            return set(f.get("display_name", []))
        return set().union(*(views_under(child) for child in f["contents"]))

    tabs = [f for f in fields.values() if f.get("container_kind") == [1]]
    assert len(tabs) == 1, f"expected one Tabs container, found {len(tabs)}"
    names = {child: fields[child]["display_name"][0] for child in tabs[0]["contents"]}
    active = tabs[0].get("active_tab", [None])[0]
    return {names[c]: views_under(c) for c in tabs[0]["contents"]}, names.get(active)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict, list[str]]:
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    write_recording(path, synthetic(50), EVENTS, OUT, INP, HYP)
    return read_rrd(path)


def test_entity_layout(recording: tuple) -> None:
    temporal, static, _ = recording
    expected = {
        *(f"/outputs/{y}/{r}" for y in OUT for r in ("measured", "compensated", "truth", "setpoint", "reference",
                                                      "predicted_end")),
        "/outputs/temperature/limit_low", "/outputs/temperature/limit_high",  # level has no limits
        *(f"/inputs/{u}/{r}" for u in (r"steam\ valve", "flow")
          for r in ("command", "true", "limit_low", "limit_high")),
        "/status/variables",
        "/alarms",
        *(f"/predictions/{y}" for y in OUT),
        *(f"/innovations/{y}" for y in OUT),
        "/fdi/fdt/stat",
        "/fdi/fdt/threshold",
        "/fdi/glr/sensor/temperature",
        "/fdi/glr/actuator/flow",
        "/fault/compensation/sensor/temperature",
        "/fault/compensation/sensor/temperature/low95",
        "/fault/compensation/sensor/temperature/high95",
        "/events",
        "/health/scan_ms",
        "/health/jitter_ms",
        "/health/overruns",
        "/health/mode",
        "/overview/status",
        "/kpi",
    }
    assert set(temporal) == expected  # FCT was None throughout: nothing logged for it
    assert static["/outputs/temperature/measured"]["SeriesPoints:names"] == ["temperature measured"]
    assert static["/fdi/fdt/threshold"]["SeriesLines:names"] == ["threshold"]
    assert len(static["/predictions/level"]["SeriesLines:names"]) == P


def test_one_value_per_scan_on_both_timelines(recording: tuple) -> None:
    temporal, _, _ = recording
    traces = synthetic(50)
    rows = temporal["/outputs/temperature/truth"]["Scalars:scalars"]
    assert [s for s, _, _ in rows] == list(range(50))
    assert [t for _, t, _ in rows] == [tr.t_s for tr in traces]
    np.testing.assert_allclose([v[0] for _, _, v in rows], [tr.truth[0] for tr in traces])
    measured = temporal["/outputs/level/measured"]["Scalars:scalars"]
    assert [s for s, _, _ in measured] == [k for k in range(50) if k != MISSING_SCAN]
    np.testing.assert_allclose(
        [v[0] for _, _, v in measured], [tr.measured[1] for tr in traces if tr.measured is not None]
    )
    command = temporal[r"/inputs/steam\ valve/command"]["Scalars:scalars"]
    np.testing.assert_allclose([v[0] for _, _, v in command], [tr.command[0] for tr in traces])


def test_predictions_are_the_horizon_per_scan(recording: tuple) -> None:
    temporal, _, _ = recording
    rows = temporal["/predictions/level"]["Scalars:scalars"]
    assert len(rows) == 50
    scan, _, values = rows[10]
    np.testing.assert_allclose(values, synthetic(50)[scan].predicted[:, 1])


def test_fdi_and_faults(recording: tuple) -> None:
    temporal, _, _ = recording
    glr = temporal["/fdi/glr/sensor/temperature"]["Scalars:scalars"]
    assert [(s, v) for s, _, v in glr] == [(CONFIRM_SCAN, [12.5])]
    comp = temporal["/fault/compensation/sensor/temperature"]["Scalars:scalars"]
    assert [v[0] for s, _, v in comp if s >= CONFIRM_SCAN] == [-0.8] * (50 - CONFIRM_SCAN)
    # The estimate's 95 % interval either side, from the isolation on.
    for side, bound in (("low95", -0.9), ("high95", -0.7)):
        drawn = temporal[f"/fault/compensation/sensor/temperature/{side}"]["Scalars:scalars"]
        assert [(s, v[0]) for s, _, v in drawn] == [(k, bound) for k in range(CONFIRM_SCAN, 50)]
    fdt = temporal["/fdi/fdt/stat"]["Scalars:scalars"]
    assert [v[0] for _, _, v in fdt] == [float(k % 9) for k in range(50)]


def test_events_at_their_scans(recording: tuple) -> None:
    temporal, _, _ = recording
    ev = temporal["/events"]
    assert [(s, t) for s, t, _ in ev["TextLog:text"]] == [(12, 24.0), (CONFIRM_SCAN, 60.0)]
    assert [v[0] for _, _, v in ev["TextLog:text"]] == [e.text for e in EVENTS]
    assert [v[0] for _, _, v in ev["TextLog:level"]] == ["WARN", "ERROR"]
    mode = temporal["/health/mode"]["TextLog:text"]
    assert [(s, v[0]) for s, _, v in mode] == [(0, "mode: auto"), (40, "mode: fallback")]


def test_limits_and_the_prediction_end_are_drawn_on_the_variable_plots(recording: tuple) -> None:
    temporal, static, _ = recording
    high = temporal["/outputs/temperature/limit_high"]["Scalars:scalars"]
    assert [v[0] for _, _, v in high] == [TEMPERATURE_LIMITS[1]] * 50
    steam = temporal[r"/inputs/steam\ valve/limit_high"]["Scalars:scalars"]
    assert [v[0] for _, _, v in steam] == [STEAM_HIGH] * 50
    assert static["/outputs/temperature/limit_high"]["SeriesLines:names"] == ["temperature limit high"]
    end = temporal["/outputs/level/predicted_end"]["Scalars:scalars"]
    assert [v[0] for _, _, v in end] == [float(tr.predicted[-1, 1]) for tr in synthetic(50)]


def test_variables_and_alarms_panels_show_state_on_change(recording: tuple) -> None:
    temporal, _, _ = recording
    docs = temporal["/status/variables"]["TextDocument:text"]
    by_scan = {s: v[0] for s, _, v in docs}
    assert "**Mode: auto**" in by_scan[0] and "| level | CV | enabled |" in by_scan[0]
    assert "| steam valve | MV | in service | 0 … 0.32 |  |" in by_scan[0]
    assert "| steam valve | MV | in service | 0 … 0.32 | high |" in by_scan[20]  # the command reached 0.32
    assert "| level | CV | **disabled** | – … – |" in by_scan[LEVEL_OUT_SCAN]
    assert "| flow | MV | **out of service (held)** |" in by_scan[FLOW_OUT_SCAN]
    assert "**Mode: fallback**" in by_scan[40]
    assert set(by_scan) == {0, 20, LEVEL_OUT_SCAN, FLOW_OUT_SCAN, 40}  # logged when it changes only
    alarms = {s: v[0] for s, _, v in temporal["/alarms"]["TextDocument:text"]}
    assert set(alarms) == {0, CONFIRM_SCAN, ACK_SCAN} and alarms[0] == "No alarms."
    rows = alarms[CONFIRM_SCAN].splitlines()[2:]
    assert rows[0].startswith("| 1 | solver_fallback | returned unacknowledged |")  # priority 1 first
    assert rows[1] == "| 2 | fault_isolated | active unacknowledged |  | fault isolated: sensor:temperature |"
    assert "| 2 | fault_isolated | active acknowledged | shelved |" in alarms[ACK_SCAN]


def test_blueprint_travels_in_the_recording(recording: tuple) -> None:
    _, _, views = recording
    assert {"Output temperature", "Output level", "Input steam valve", "Input flow"} <= set(views)
    assert {"FDT statistic vs threshold", "FCT sum vs threshold", "GLR statistic per hypothesis"} <= set(views)
    assert {"Alarms", "Variables", "Events", "Compensation in force", "Scan health"} <= set(views)


def _file_scans(path: Path) -> list[int]:
    temporal, _, _ = read_rrd(path)
    return [s for s, _, _ in temporal["/outputs/temperature/truth"]["Scalars:scalars"]]


def test_file_rollover_keeps_the_newest_parts(tmp_path: Path) -> None:
    limit, keep, n = 300_000, 2, 300
    settings = RerunSettings(
        file=tmp_path / "trace.rrd", file_max_bytes=limit, keep_files=keep, file_flush_scans=10, queue_max=n
    )
    sink = TraceSink(settings, OUT, INP, HYP)
    sink.start()
    for tr in synthetic(n):
        sink.submit(tr)
    sink.close(timeout_s=30.0)
    assert sink.errors == [] and sink.dropped == 0
    parts = sorted(tmp_path.glob("trace.*.rrd"))
    assert len(parts) == keep
    numbers = [int(p.name.split(".")[1]) for p in parts]
    assert numbers[0] > 1 and numbers[1] == numbers[0] + 1  # older parts were removed
    # A part closes on the first flush that takes it past the limit.
    assert parts[0].stat().st_size >= limit
    older, newer = _file_scans(parts[0]), _file_scans(parts[1])
    assert older + newer == list(range(older[0], n))  # nothing lost or repeated at the rollover
    for part in parts:  # each part opens on its own, with the operator view
        assert "FDT statistic vs threshold" in read_rrd(part)[2]


def test_restart_continues_numbering(tmp_path: Path) -> None:
    settings = RerunSettings(file=tmp_path / "trace.rrd", file_max_bytes=10**9, keep_files=5)
    for _ in range(2):
        sink = TraceSink(settings, OUT, INP)
        sink.start()
        sink.submit(synthetic(1)[0])
        sink.close(timeout_s=60.0)  # the bound only stops a hung test: a part process starts slowly under load
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trace.000001.rrd", "trace.000002.rrd"]


def test_full_queue_drops_the_oldest(tmp_path: Path) -> None:
    settings = RerunSettings(file=tmp_path / "q.rrd", queue_max=5)
    sink = TraceSink(settings, OUT, INP)
    for tr in synthetic(8):  # not started yet: nothing drains the queue
        sink.submit(tr)
    assert (sink.pending(), sink.dropped) == (5, 3)
    sink.start()
    sink.close(timeout_s=60.0)
    assert _file_scans(tmp_path / "q.rrd") == [3, 4, 5, 6, 7]


def _wait_until(condition, what: str, timeout_s: float = 120.0) -> None:
    """Wait for another thread or process to get somewhere; the bound only stops a hung test."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(0.01)


def _scans_written(path: Path) -> list[int] | None:
    """The scans a file part holds so far; None while it cannot be read (not there, mid-write)."""
    try:
        return _file_scans(path)
    except Exception:
        return None


def _produce(sink: TraceSink, items: list[ScanTrace], after_each=None) -> threading.Thread:
    """Submit `items` from a thread of their own (the scan's place); returns it, started."""

    def produce() -> None:
        for tr in items:
            sink.submit(tr)
            if after_each is not None:
                after_each()

    producer = threading.Thread(target=produce, name="producer")
    producer.start()
    return producer


def test_a_viewer_that_never_answers_blocks_neither_the_producer_nor_the_file_sink(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The live sink is held inside its set-up (as Rerun holds it for a viewer that is not there)
    for the whole test: the producer still returns from every submit, the live queue holds
    exactly its newest `queue_max` items and counts the rest as dropped, and the file sink logs
    and closes on its own thread meanwhile."""
    entered, release = threading.Event(), threading.Event()

    def viewer_never_answers(*_args: object) -> None:
        entered.set()
        release.wait()
        raise ConnectionError("the viewer never answered")

    monkeypatch.setattr(trace_sink, "live_logger", viewer_never_answers)
    settings = RerunSettings(connect_grpc="rerun+http://127.0.0.1:9/proxy", file=tmp_path / "also.rrd",
                             queue_max=100)
    sink = TraceSink(settings, OUT, INP, HYP)
    file, live = sink.workers
    sink.start()
    try:
        assert entered.wait(120)
        pending = []
        producer = _produce(sink, [synthetic(1)[0]] * 1000, lambda: pending.append(live.pending()))
        producer.join(120)
        assert not producer.is_alive()  # every submit returned while the live sink was stuck
        assert max(pending) == 100 and (live.pending(), live.dropped, live.logged) == (100, 900, 0)
        file.stop(30.0)
        file.join(120)
        assert not file.alive and not release.is_set()  # closed while the live sink was still stuck
        assert file.logged + file.dropped == 1000 and file.errors == deque() and _file_scans(tmp_path / "also.rrd")
    finally:
        release.set()
    live.stop(5.0)
    live.join(120)
    # It never started: what was queued for it is counted, not silently lost.
    assert not sink.running and (live.logged, live.dropped) == (0, 1000)
    assert [e.split(":")[0] for e in sink.errors] == ["live"]


def test_absent_viewer_every_item_logged_or_counted(free_port) -> None:
    """Against Rerun itself (nothing listens at the URL): the live sink gives up on its own
    thread, and each item was either logged or counted as dropped."""
    settings = RerunSettings(connect_grpc=f"rerun+http://127.0.0.1:{free_port()}/proxy", queue_max=100)
    sink = TraceSink(settings, OUT, INP, HYP)
    sink.start()
    for tr in [synthetic(1)[0]] * 1000:
        sink.submit(tr)
    sink.close(timeout_s=2.0)
    (live,) = sink.workers
    live.join(120)
    assert not sink.running and live.logged + live.dropped + live.failed == 1000


def test_a_sink_that_failed_to_start_counts_what_it_drops() -> None:
    sink = TraceSink(RerunSettings(connect_grpc="not a url", queue_max=100), OUT, INP)
    sink.start()
    for tr in synthetic(30):
        sink.submit(tr)
    sink.close(timeout_s=60.0)
    assert not sink.running
    assert sink.dropped == 30 and len(sink.errors) == 1 and "not a url" in sink.errors[0]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the killed part was never closed
@pytest.mark.parametrize("rollover", [True, False])
def test_a_file_part_process_that_died_is_replaced(tmp_path: Path, rollover: bool) -> None:
    """Its pipe then reads EOF: the next item starts a new part (reported once), and every item
    after it is logged there. Without rollover the new part is numbered too, so that it does not
    overwrite the file the dead one wrote."""
    settings = RerunSettings(file=tmp_path / "trace.rrd", file_max_bytes=10**9 if rollover else None,
                             file_flush_scans=1)
    sink = TraceSink(settings, OUT, INP)
    (file,) = sink.workers
    traces = synthetic(20)
    sink.start()
    for tr in traces[:10]:
        sink.submit(tr)
    first = tmp_path / ("trace.000001.rrd" if rollover else "trace.rrd")
    _wait_until(lambda: _scans_written(first) == list(range(10)), "the first part to hold 10 scans")
    (child,) = [p for p in multiprocessing.active_children() if p.name == "rerun-file-part"]
    child.kill()
    child.join(120)
    for tr in traces[10:]:
        sink.submit(tr)
    sink.close(timeout_s=60.0)
    assert (file.logged, file.failed, file.dropped) == (19, 1, 0)
    assert len(sink.errors) == 1 and "started a new part" in sink.errors[0]
    then = tmp_path / ("trace.000002.rrd" if rollover else "trace.000001.rrd")
    assert sorted(tmp_path.iterdir()) == sorted([first, then])
    assert _file_scans(first) == list(range(10)) and _file_scans(then) == list(range(11, 20))


def test_levels_outside_the_contract_are_refused() -> None:
    with pytest.raises(ValueError, match="level"):
        TraceEvent(scan=1, t_s=1.0, level="warning", text="x")
    assert TRACE_LEVELS == ("INFO", "WARN", "ERROR", "DEBUG")


def test_settings_and_null_sink() -> None:
    with pytest.raises(ValueError, match="file_max_bytes"):
        RerunSettings(file_max_bytes=1000)
    with pytest.raises(ValueError, match="extra"):
        RerunSettings(fiel="x.rrd")
    s = RerunSettings(web_port=9090, grpc_port=9876)
    assert web_viewer_url(s) == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    null = make_sink(None, OUT, INP)
    assert isinstance(null, NullSink)
    null.start()
    null.submit(synthetic(1)[0])
    null.close()
    assert null.dropped == 0


def test_the_viewer_opens_on_the_overview_tab(tmp_path: Path) -> None:
    """Two tabs, the overview first: each CV and MV (against its limits, setpoint and where the plan takes
    it), the mode with the alarms to act on, the KPIs; the engineering panels on the second."""
    import dataclasses

    kpi = {"service_factor": 0.97, "interventions_per_hour": 2.0, "energy_ratio": 0.8,
           "harris": {"temperature": 0.45, "level": 0.6}, "innovation_ratio": {"temperature": 1.1, "level": 0.9},
           "utilisation": {"steam valve": 0.9, "flow": 0.5}, "model_quality": {"state": "degraded",
                                                                              "alarmed": ["temperature<-flow"]}}
    traces = [dataclasses.replace(tr, input_target=tr.command + 0.01, kpi=kpi if tr.scan >= 10 else None)
              for tr in synthetic(50)]
    path = write_recording(tmp_path / "run.rrd", traces, EVENTS, OUT, INP, HYP)
    tabs, active = blueprint_tabs(path)
    assert active == "Overview"
    assert tabs["Overview"] == {"CV temperature", "CV level", r"MV steam valve", "MV flow",
                                "Mode and alarms to act on", "KPIs (last hour)"}
    assert {"Output temperature", "FDT statistic vs threshold", "Predicted outputs", "Steady state",
            "Scan health"} <= tabs["Engineering"] and len(tabs["Engineering"]) == 16
    # 2 outputs, 2 inputs, predictions, 5 FDI; alarms, variables, steady state, events, compensation, health
    temporal, _, _ = read_rrd(path)
    assert len(temporal[r"/inputs/steam\ valve/target"]["Scalars:scalars"]) == 50
    status = {s: v[0] for s, _, v in temporal["/overview/status"]["TextDocument:text"]}
    assert status[0].startswith("# AUTO") and "No alarm needs action." in status[0]
    # The acknowledged, shelved fault alarm needs no action; the returned, unacknowledged one does.
    assert "solver_fallback | returned unacknowledged" in status[ACK_SCAN]
    assert "fault_isolated" not in status[ACK_SCAN] and "fault_isolated" in status[CONFIRM_SCAN]
    panel = {s: v[0] for s, _, v in temporal["/kpi"]["TextDocument:text"]}
    assert panel[0] == "KPIs after the first bucket."
    assert "**Service factor** 97 %" in panel[10] and "re-identify temperature<-flow" in panel[10]
