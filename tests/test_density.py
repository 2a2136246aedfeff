"""The per-scan cuts of issue 30 (density): the retained state built without validation on the way out and
written in place (the scan slot), proved against the pydantic schema, a torn write and a kill's view of the
files; the figures are `apc bench fleet` (docs/fleet.md)."""

from __future__ import annotations

import gc
import json
import os
import tracemalloc

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.wire import Measurement, encode
from plant_emulator.csth import CsthConfig, CsthPlant
from service.cli import main
from service.config import ServiceConfig
from service.core.ftcs import StateCorrection, signatures, state_correction
from service.core.ftcs.locations import Location
from service.runtime.retain import RetainedStore, slot_path
from service.scan.alarms import RetainedAlarms
from service.scan.retained import RetainedSupervisor
from service.scan.supervisor import Supervisor


def _json(data: object) -> object:
    return json.loads(json.dumps(data))


def _run(sup: Supervisor, scans: int) -> None:
    plant = CsthPlant(CsthConfig(noise="generated"), rng=3)
    names = plant.spec.measurement_names
    for k in range(scans):
        measured, _ = plant.measure()
        values = dict(zip(names[:2], map(float, measured[:2]), strict=True))
        out = sup.scan([encode(Measurement(plant_id="csth", seq=k, t_s=float(k), values=values))])
        plant.step(np.array([out.command[n] for n in plant.spec.input_names]), np.zeros(1))


@pytest.mark.parametrize("silent", [False, True])
def test_the_retained_state_built_directly_is_what_the_schema_dumps(silent):
    """Against the pydantic models it used to be built through: the same document, field for field (after a
    silence the fallback alarm is active and an alarm is shelved, so the alarm book's part is not all normal)."""
    cfg = ServiceConfig.builtin_csth()
    sup = Supervisor(cfg, model_io.load(cfg.model))
    _run(sup, 60)
    if silent:
        for _ in range(cfg.fallback.after_scans + 1):
            sup.scan([])
        reply, _, _ = sup.handle_op(json.dumps({"op": "shelve_alarm", "alarm": "scan_error", "duration_s": 600.0,
                                                "reason": "maintenance"}).encode())
        assert reply["accepted"], reply
    state = sup.retained_state()
    assert _json(RetainedSupervisor.model_validate(state).model_dump()) == _json(state)
    assert _json(RetainedAlarms.model_validate(state["alarms"]).model_dump()) == _json(state["alarms"])
    if silent:
        assert sup.mode == "fallback"
        assert any(a["state"] != "normal" for a in state["alarms"]["alarms"])
        assert any(a["shelve_reason"] == "maintenance" for a in state["alarms"]["alarms"])
    # and it restores into a fresh supervisor (the read side validates)
    other = Supervisor(cfg, model_io.load(cfg.model))
    other.restore(_json(state))
    kept = {k: v for k, v in _json(other.retained_state()).items() if k not in ("mode", "last_seq", "last_t_s")}
    assert kept == {k: v for k, v in _json(state).items() if k not in ("mode", "last_seq", "last_t_s")}


def test_a_scan_save_writes_the_slot_in_place_and_leaves_the_document_alone(tmp_path):
    """Every scan's save is one write into the slot: retained.json is not replaced (its inode and content
    stay), no temporary file is made; a reader gets the newest state; a durable save writes both."""
    store = RetainedStore(tmp_path)
    store.save({"scan": 1}, durable=True)
    doc = tmp_path / "retained.json"
    inode = doc.stat().st_ino
    for k in range(2, 50):
        store.save({"scan": k, "pad": "x" * (50 - k)}, durable=False)  # shorter each time: no stale tail
    assert doc.stat().st_ino == inode and json.loads(doc.read_text()) == {"scan": 1}
    assert not (tmp_path / "retained.tmp").exists()
    assert RetainedStore.read(doc) == {"scan": 49, "pad": "x"}
    store.save({"scan": 50}, durable=True)
    assert json.loads(doc.read_text()) == {"scan": 50} == RetainedStore.read(doc)
    store.close()


def test_a_torn_slot_falls_back_to_the_durable_document(tmp_path):
    """A power loss mid-write leaves a slot whose length or CRC does not match: the last durable document."""
    store = RetainedStore(tmp_path)
    store.save({"scan": 1}, durable=True)
    store.save({"scan": 2, "text": "a" * 200}, durable=False)
    store.close()
    slot = slot_path(tmp_path / "retained.json")
    raw = slot.read_bytes()
    for torn in (raw[: len(raw) // 2], raw[:-1] + b"b", b"junk\n" + raw, b""):
        slot.write_bytes(torn)
        assert RetainedStore.read(tmp_path / "retained.json") == {"scan": 1}
    slot.write_bytes(raw)
    assert RetainedStore.read(tmp_path / "retained.json")["scan"] == 2


def test_state_reset_sets_the_slot_aside_too(tmp_path, capsys):
    """Otherwise the slot, the newer of the two, would bring the reset state back at the next start."""
    store = RetainedStore(tmp_path)
    store.save({"plant_id": "csth"}, durable=False)  # a young controller: only the slot exists yet
    store.close()
    assert main(["state", "reset", "--state-dir", str(tmp_path)]) == 0
    assert RetainedStore.read(tmp_path / "retained.json") is None
    assert len(list(tmp_path.glob("retained.scan.reset-*"))) == 1
    assert "retained.scan moved to" in capsys.readouterr().out
    assert not os.path.exists(slot_path(tmp_path / "retained.json"))


def test_the_state_correction_signatures_by_age_are_those_of_every_age():
    """The controller's predictors no longer keep J of every age (the FTCS's state correction reads one age
    after an isolation): each age computed when asked is the full recursion's, to the last bit, and a
    correction of a tracked predictor moves its state as `state_correction` on the full arrays does."""
    cfg = ServiceConfig.builtin_csth()
    core = Supervisor(cfg, model_io.load(cfg.model)).core
    for tracked in core._stepped:
        aug, horizon = tracked.aug, core.ftcs.signature_horizon
        for kind, lazy in (("sensor", tracked.j_sensor), ("actuator", tracked.j_actuator)):
            full = signatures(aug.phi, aug.gamma, aug.c, aug.k, horizon, kind)[1]
            assert lazy.shape == full.shape
            assert all(np.array_equal(lazy[age], full[age]) for age in (0, 1, 2, 37, horizon - 1, horizon))
            with pytest.raises(IndexError):
                lazy[horizon + 1]
        full_s, full_a = (signatures(aug.phi, aug.gamma, aug.c, aug.k, horizon, k)[1] for k in ("sensor", "actuator"))
        corrections = [StateCorrection(Location(type="sensor", signal="temperature"), 1, 0.4, 37),
                       StateCorrection(Location(type="actuator", signal="steam_valve"), 1, -2.9, horizon)]
        x0 = tracked.predictor.x.copy()
        tracked.correct(corrections)
        assert np.array_equal(tracked.predictor.x - x0, state_correction(corrections, full_s, full_a))


def test_a_csth_controller_with_ftcs_keeps_under_2_mb():
    """Issue 30's ≤ 2 MB per controller, as Python's allocations count it (the process's RSS per controller is
    `apc bench fleet`'s): 2 supervisors of the built-in CSTH with FTCS after 60 scans each. It was 2.6 MB with
    J of every age kept for both predictors; 1.6 MB without."""
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        sups = []
        for _ in range(2):
            cfg = ServiceConfig.builtin_csth()
            sups.append(Supervisor(cfg, model_io.load(cfg.model)))
            _run(sups[-1], 60)
        gc.collect()
        per_controller = (tracemalloc.get_traced_memory()[0] - before) / len(sups)
    finally:
        tracemalloc.stop()
    assert per_controller < 2e6, per_controller
