"""The message contract (service/contract.py): the exported JSON Schema is current, what the
service really sends validates against it, and docs/messages.md names every key, event kind and
field."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import get_args

from apc_common.wire import Measurement, encode
from service.config import ServiceConfig
from service.edge import contract
from service.edge.contract import OpReply
from service.edge.traces import make_sink
from service.runtime.host import Daemon
from service.runtime.statewriter import StateWriter
from service.scan.events import EVENT, parse_record
from service.scan.intake import MeasurementInbox
from service.scan.status import StatusReply

DOC = (Path(__file__).resolve().parents[1] / "docs" / "messages.md").read_text()


def test_the_exported_schema_is_current():
    assert contract.SCHEMA_PATH.read_text() == contract.schema_text(), \
        "run: python -m service.edge.contract --write"


def operating_point(model) -> dict[str, float]:
    """A sample's values at the model's operating point: the outputs at y0, the measured disturbances at d0."""
    names = model.output_names + model.disturbance_names
    return dict(zip(names, map(float, [*model.y0, *model.disturbance_point]), strict=True))


def daemon_without_bus(tmp_path: Path) -> Daemon:
    """The daemon with what `_open` sets up except the Zenoh session (status and ops need no bus)."""
    cfg = ServiceConfig.builtin_csth().model_copy(update={"state_dir": tmp_path})
    d = Daemon(cfg, quiet=True)
    d.meas_inbox = MeasurementInbox(cfg.plant_id, maxlen=16)
    d.sink = make_sink(None, d.model.output_names, d.model.input_names)
    published: list[dict] = []
    d.writer = StateWriter(d.store, d.log, published.append)
    d.writer.start()
    d.published = published  # type: ignore[attr-defined]
    return d


def test_what_the_service_sends_fits_the_contract(tmp_path):
    d = daemon_without_bus(tmp_path)
    try:
        y0 = operating_point(d.model)
        d.sup.scan([encode(Measurement(plant_id="csth", seq=0, t_s=0.0, values=y0))])
        StatusReply.model_validate_json(d._on_status(b""))
        for request in (b'{"op": "set_mode", "mode": "manual"}', b'{"op": "set_mode", "mode": "bogus"}'):
            OpReply.model_validate_json(d._on_ops(request))
    finally:
        d.writer.close()
    records = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in records] == ["op_applied", "mode_changed", "op_rejected"]
    for rec in records:
        contract.EventRecord.model_validate({k: rec[k] for k in ("id", "level")})
        parse_record(rec)


def test_the_doc_names_every_key_event_kind_and_field():
    for key in contract.KEYS:
        assert f"`{key}`" in DOC, key
    models = get_args(get_args(EVENT._type)[0])
    assert len(models) > 15
    common = {"kind", "level", "operator_visible", "t_s", "scan"}
    for model in models:
        kind = model.model_fields["kind"].default
        row = re.search(rf"^\| `{kind}` \|.*$", DOC, flags=re.M)
        assert row, kind
        for name in set(model.model_fields) - common:  # each of its fields in its row
            assert f"`{name}`" in row.group(0), (kind, name)
    for model in (StatusReply, OpReply, contract.EventRecord):
        for name in model.model_fields:
            assert f"`{name}`" in DOC, (model.__name__, name)
