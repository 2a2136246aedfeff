"""The Rerun adapter: with `dashboards/`, the only code that imports rerun.

The scan loop hands one `ScanTrace` per scan, and `TraceEvent`s (both `service.scan.trace`,
free of Rerun), to a `TraceSink`; `submit` and `event` only push onto bounded drop-oldest
queues and return. Each sink has a thread that owns its Rerun calls: it sets the sink up (.rrd
file parts written by a child process, a gRPC connection to a running viewer, a served web
viewer), sends the operator blueprint, logs the static styling once, then drains its queue.
A viewer that is not there therefore never reaches the scan.

    logger.py     TraceLogger: traces onto the entity layout of dashboards.operator; write_recording
    file_sink.py  RollingFile, FilePartProcess: numbered .rrd parts, one child process each
    live_sink.py  live_logger (gRPC viewer, served web viewer) and their URLs
    worker.py     SinkWorker: one sink, one thread, one DropOldestQueue
    sink.py       TraceSink, NullSink, make_sink: what the daemon uses

The settings table is `apc_common.settings.RerunSettings`.
"""

from service.config.sections import RerunSettings
from service.edge.traces.live_sink import served_grpc_url, web_viewer_url
from service.edge.traces.logger import TraceLogger, write_recording
from service.edge.traces.sink import NullSink, TraceSink, make_sink
from service.scan.trace import ScanTrace, TraceEvent

__all__ = [
    "NullSink",
    "RerunSettings",
    "ScanTrace",
    "TraceEvent",
    "TraceLogger",
    "TraceSink",
    "make_sink",
    "served_grpc_url",
    "web_viewer_url",
    "write_recording",
]
