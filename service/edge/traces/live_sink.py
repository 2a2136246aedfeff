"""The live sinks: a running viewer reached over gRPC (`connect_grpc`), and/or a gRPC proxy
served by the service with the web viewer in front of it (`serve_web`)."""

from __future__ import annotations

from urllib.parse import quote

import rerun as rr

from service.config.sections import RerunSettings
from service.edge.traces.logger import Names, TraceLogger


def served_grpc_url(settings: RerunSettings, host: str = "127.0.0.1") -> str:
    """The gRPC proxy URL of the server `serve_web` starts."""
    return f"rerun+http://{host}:{settings.grpc_port}/proxy"


def web_viewer_url(settings: RerunSettings, host: str = "127.0.0.1") -> str:
    """The page an operator opens: the served web viewer, pointed at the served gRPC proxy."""
    return f"http://{host}:{settings.web_port}/?url={quote(served_grpc_url(settings, host), safe='')}"


def live_logger(settings: RerunSettings, recording_id: str, names: Names) -> TraceLogger:
    """One stream to the live sinks, with the blueprint sent. Rerun waits up to 5 s here for a
    viewer that is not there: call it on the sink's own thread."""
    rec = rr.RecordingStream(settings.application_id, recording_id=recording_id)
    sinks: list = []
    if settings.connect_grpc:
        sinks.append(rr.GrpcSink(settings.connect_grpc))
    if settings.serve_web:
        sinks.append(rr.GrpcServerSink(port=settings.grpc_port, server_memory_limit=settings.server_memory_limit))
    rec.set_sinks(*sinks)
    if settings.serve_web:
        rr.serve_web_viewer(web_port=settings.web_port, open_browser=False, connect_to=served_grpc_url(settings))
    logger = TraceLogger(rec, *names)
    logger.begin()
    return logger
