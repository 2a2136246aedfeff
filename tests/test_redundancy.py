"""The hot-standby pair's rules without a bus: the plant's epoch fence, roles and epochs, the
standby's follow-and-catch-up against the primary that ran every sample, the mirrored event log,
and the writer's replication before an accepted request is answered."""

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from apc_common import model as model_io
from apc_common.fence import EpochFence
from apc_common.wire import MAX_EPOCH, Command, Measurement, WireError, decode
from plant_emulator.csth import CsthConfig, CsthPlant
from service.availability.redundancy import (
    RolePolicy,
    clock_offset,
    may_take_over,
    mirrorable,
    pair_digest,
    replica_refusal,
)
from service.config import ServiceConfig
from service.config.sections import RedundancySettings
from service.runtime.eventlog import EventLog, read_all
from service.runtime.retain import RetainedStore
from service.runtime.statewriter import StateWriter
from service.scan.events import ClockSkew, ModeChanged, record
from service.scan.retained import Replica
from service.scan.supervisor import Supervisor


def test_the_fence_applies_only_epochs_at_least_the_newest_applied():
    steps = [[None, 1], [1, 0], [None, 2], [1, 2], [3, 2]]
    epochs = [e for step in steps for e in step]
    fence = EpochFence()
    applied = []
    for step in steps:
        applied += [fence.admit(e) for e in step]
        fence.end_step([fence.newest])  # each command sets every input: the newest applied is in force
    # Brute force: a command is applied iff its epoch (None = 0) is ≥ every epoch applied before it.
    expected, newest = [], 0
    for e in epochs:
        ok = (e or 0) >= newest
        expected.append(ok)
        newest = max(newest, e or 0) if ok else newest
    assert applied == expected
    assert fence.stale == expected.count(False) == 4 and fence.newest == 3
    # Only the first step took two epochs' commands (0, then 1); in the others the older one was
    # refused. The plant ran on one commander's inputs in every step.
    assert fence.handover_steps == 1 and fence.steps_with_two_epochs == 0
    fence.end_step([3, 2])  # one input still set by epoch 2 while another is epoch 3's
    assert fence.steps_with_two_epochs == 1
    assert fence.as_dict()["applied_by_epoch"] == {"0": 1, "1": 2, "2": 2, "3": 1}


def test_the_fence_counts_two_commanders_of_one_epoch_and_the_steps_of_each_epoch():
    fence = EpochFence()
    # (epoch, instance) per command, one list per plant step: a's epoch 1, then b's epoch 2, then a
    # twin that also commands with epoch 2 (a second instance the pair did not refuse), then b alone.
    steps = [[(1, "a")], [(1, "a")], [(1, "a"), (2, "b")], [(2, "b")], [(2, "c")], [(2, "b")], [(None, None)]]
    for step in steps:
        for epoch, instance in step:
            fence.admit(epoch, instance)
        fence.end_step([fence.newest])
    # Brute force: an epoch's owner is the first instance seen with it; a step counts when a command
    # of that epoch came from another instance.
    owners: dict[int, str] = {}
    expected = sum(any(i is not None and owners.setdefault(e, i) != i for e, i in step if e is not None)
                   for step in steps)
    assert fence.steps_with_two_commanders == expected == 1  # the step of c's command
    # The hand-over step (a's last, b's first) is no two commanders: one replaced the other.
    assert fence.handover_steps == 1
    # First and last plant step of each epoch's applied commands (the old epoch-2 command after
    # the None one is refused: it does not move epoch 2's last step).
    assert fence.as_dict()["steps_by_epoch"] == {"1": [0, 2], "2": [2, 5]}
    assert fence.stale == 1


def test_epochs_are_bounded_on_the_wire_and_a_takeover_never_passes_the_bound():
    ok = {"plant_id": "csth", "seq": 1, "t_s": 1.0, "values": {"u": 1.0}, "source": "apc", "instance": "a"}
    assert decode(Command, json.dumps(ok | {"epoch": MAX_EPOCH}).encode()).epoch == MAX_EPOCH
    with pytest.raises(WireError):
        decode(Command, json.dumps(ok | {"epoch": MAX_EPOCH + 1}).encode())
    with pytest.raises(WireError):
        decode(Command, json.dumps(ok | {"epoch": 1e30}).encode())
    p = RolePolicy("a", seen=MAX_EPOCH - 1)
    assert p.become_primary() == MAX_EPOCH
    p.step_down()
    with pytest.raises(ValueError, match="no new epoch"):
        p.become_primary()


def test_a_standby_takes_over_when_no_commander_shows_itself():
    wait = 2.0
    # No token and never deposed: at once (the primary went).
    assert may_take_over(False, None, now=100.0, wait_s=wait)
    # A live other primary token: never, deposed or not.
    assert not may_take_over(True, None, now=100.0, wait_s=wait)
    assert not may_take_over(True, 0.0, now=100.0, wait_s=wait)
    # Deposed by a newer epoch whose commander never shows (died before its token was seen, a
    # forged command): it re-takes once `wait` passed since the last sign of it, never before.
    for quiet_since in (90.0, 97.5, 98.0, 98.5, 99.9):
        assert may_take_over(False, quiet_since, now=100.0, wait_s=wait) == (100.0 - quiet_since >= wait)


def test_a_standby_mirrors_only_valid_records_the_primary_announced():
    def ev(i: int) -> dict:
        return {"id": i} | record(ModeChanged(t_s=float(i), scan=i, previous="auto", mode="manual"))

    good = [ev(1), ev(2), ev(3)]
    forged = [{"id": 1_000_000_000, "kind": "bogus"}, ev(1_000_000_000), {"id": "4"} | ev(4), ev(0), "x", None]
    accepted, refused = mirrorable([*good, *forged], upto_id=3)
    # Independently: only the records whose id is an int within 1..3 and that are events.
    assert accepted == good and refused == len(forged) == 6
    assert mirrorable([ev(4)], upto_id=3) == ([], 1)  # not (yet) announced by a replica
    # A replica's last_event_id is the last of the consecutive ids of the events it carries.
    Replica(instance="a", epoch=1, last_event_id=3, events=good)
    Replica(instance="a", epoch=1, last_event_id=1_000, events=[])  # a state-only replica
    for events, last in ((good, 1_000_000_000), ([ev(1), ev(3)], 3), ([ev(5)], 4)):
        with pytest.raises(ValueError, match="consecutive"):
            Replica(instance="a", epoch=1, last_event_id=last, events=events)


def test_roles_and_epochs():
    a = RolePolicy("a", epoch=4, seen=4)
    assert a.become_primary() == 5 and a.role == "primary"
    assert not a.observe(5)  # its own epoch on a command: no one else
    assert not a.observe(5, "a")
    assert not a.observe(5, "b")  # a tie: the larger name yields, "a" < "b" stays
    assert a.observe(5, "A")  # "A" < "a": this one yields
    assert a.observe(6) and a.seen == 6
    a.step_down()
    assert a.role == "standby" and not a.observe(9) and a.seen == 9
    assert a.become_primary() == 10  # never an epoch the pair used
    assert a.as_status() == {"role": "primary", "epoch": 10, "instance": "a"}


def test_settings_and_replica_refuse_what_they_should():
    with pytest.raises(ValueError, match="instance"):
        RedundancySettings(mode="auto", instance="a b")
    with pytest.raises(ValueError, match="mode"):
        RedundancySettings(mode="pair")
    assert RedundancySettings().mode == "single"
    with pytest.raises(ValueError, match="epoch"):
        Replica.model_validate({"instance": "a", "epoch": -1, "last_event_id": 0})
    with pytest.raises(ValueError, match="extra"):
        Replica.model_validate({"instance": "a", "epoch": 1, "last_event_id": 0, "more": 1})


def _samples(n: int) -> list[Measurement]:
    """The CSTH's own (noisy) measurements with the commands of a controller held at u0: plausible data."""
    plant = CsthPlant(CsthConfig(), rng=3)
    names = plant.spec.measurement_names
    out = []
    for k in range(n):
        measured, _ = plant.measure()
        out.append(Measurement(plant_id="csth", seq=k, t_s=float(k),
                               values=dict(zip(names, map(float, measured), strict=True))))
        plant.step(np.array([12.0, 12.0]), np.zeros(1))
    return out


@pytest.mark.parametrize("mode", ["auto", "manual"])
def test_a_standby_that_catches_up_commands_as_the_primary_would(mode):
    """The primary scans every sample; the standby follows its state at sample 30 (a JSON round trip,
    as on the bus) and catches up on samples 31 … 35 in one scan: its command equals the primary's. (A
    controller's own late samples are stepped with the command it held instead: tests/test_supervisor.py.)"""
    cfg = ServiceConfig.builtin_csth()
    model = model_io.load(cfg.model)
    primary, standby = Supervisor(cfg, model), Supervisor(cfg, model)
    samples = _samples(36)
    for s in samples[:20]:
        primary.scan([s])
    reply, _, _ = primary.handle_op(json.dumps({"op": "set_setpoint", "signal": "level", "value": 12.6}).encode())
    assert reply["accepted"]
    if mode == "manual":
        primary.handle_op(b'{"op": "set_mode", "mode": "manual", "outputs": {"steam_valve": 11.0}}')
    for s in samples[20:31]:
        primary.scan([s])
    standby.restore_hot(json.loads(json.dumps(primary.retained_state())))
    assert standby.mode == mode and standby.last_seq == 30  # no fallback: the state is hot
    out = None
    for s in samples[31:]:
        out = primary.scan([s])
    # As the pair's takeover hands them over: the primary answered all but the newest (Paired.answered).
    caught_up = standby.scan(samples[31:], answered=len(samples[31:]) - 1)
    assert caught_up.measurement.seq == 35 and standby.counters.valid_samples == 5
    np.testing.assert_allclose(list(caught_up.command.values()), list(out.command.values()), rtol=1e-9, atol=1e-12)
    assert standby.setpoints.tolist() == primary.setpoints.tolist()
    # Against the restart path, which has no fresh data: fallback (or manual), no command computed.
    restarted = Supervisor(cfg, model)
    restarted.restore(primary.retained_state())
    assert restarted.mode == ("fallback" if mode == "auto" else "manual")


def test_a_replica_for_another_model_changes_nothing():
    cfg = ServiceConfig.builtin_csth()
    model = model_io.load(cfg.model)
    standby = Supervisor(cfg, model)
    state = Supervisor(cfg, model).retained_state()
    state["fingerprint"] = state["fingerprint"] | {"model": "0" * 16}
    state["setpoints"] = [1.0, 2.0]
    before = standby.retained_state()
    with pytest.raises(ValueError, match="model"):
        standby.restore_hot(state)
    assert standby.retained_state() == before


def test_a_replica_whose_core_does_not_fit_changes_neither_alarms_nor_limits_nor_core():
    """Every part of a replica is checked before any is restored: a replica whose limits and alarms
    are fine but whose FTCS part does not fit (x of the wrong length) leaves the standby as it was,
    the alarm it shelved, the limit it set and the estimator state included."""
    cfg = ServiceConfig.model_validate(ServiceConfig.builtin_csth().model_dump()
                                       | {"limits": {"variables": {"steam_valve": {}}}})
    model = model_io.load(cfg.model)
    primary, standby = Supervisor(cfg, model), Supervisor(cfg, model)
    for s in _samples(20):
        primary.scan([s])
    for op in ({"op": "shelve_alarm", "alarm": "watchdog", "duration_s": 600.0, "reason": "maintenance"},
               {"op": "set_limits", "variable": "steam_valve", "low": 6.0, "high": 18.0}):
        reply, _, _ = primary.handle_op(json.dumps(op).encode(), role="engineer")
        assert reply["accepted"], reply
    state = json.loads(json.dumps(primary.retained_state()))
    before = standby.retained_state()
    assert state["alarms"] != before["alarms"] and state["limits"] != before["limits"]
    state["core"]["ftcs"]["x"] = state["core"]["ftcs"]["x"][:-1]
    with pytest.raises(ValueError, match="x/e"):
        standby.restore_hot(state)
    assert standby.retained_state() == before


def test_the_mirrored_log_continues_the_primary_s_numbering(tmp_path):
    primary = EventLog(tmp_path / "a")
    records = primary.append([{"kind": "x", "n": i} for i in range(3)])
    mirror = EventLog(tmp_path / "b")
    mirror.mirror(records[1:])  # joined late: 2 and 3
    mirror.mirror(records)  # again, from the bus: nothing twice
    mirror.mirror([], last_id=5)  # the primary's last id (4 and 5 never reached this side)
    assert [r["id"] for r in mirror.append([{"kind": "takeover"}])] == [6]
    mirror.close()
    again = EventLog(tmp_path / "b")  # a restart continues after the newest record
    assert again.last_id == 6
    again.close()
    assert [r["id"] for r in read_all(tmp_path / "b")] == [2, 3, 6]
    assert read_all(tmp_path / "b")[0] == records[1]


def test_the_writer_replicates_before_a_request_is_answered(tmp_path):
    seen = []
    done = threading.Event()

    def replicate(state, records):
        seen.append((state, [r["id"] for r in records], done.is_set()))

    writer = StateWriter(RetainedStore(tmp_path), EventLog(tmp_path), lambda rec: None, replicate=replicate)
    writer.start()
    from service.scan.events import ModeChanged

    writer.submit({"s": 1}, [ModeChanged(t_s=0.0, scan=1, previous="auto", mode="manual")], durable=True, done=done)
    assert done.wait(5)
    writer.close()
    assert seen == [({"s": 1}, [1], False)]


def test_the_flags_set_the_redundancy_table_and_a_bad_name_is_named():
    import argparse

    from service.commands.serve import add_controller_arguments, config_from_args
    from service.config import ConfigError

    parser = argparse.ArgumentParser()
    add_controller_arguments(parser)
    cfg = config_from_args(parser.parse_args(["--redundancy", "auto", "--instance", "host-2"]))
    assert (cfg.redundancy.mode, cfg.redundancy.instance) == ("auto", "host-2")
    assert config_from_args(parser.parse_args([])).redundancy.mode == "single"
    with pytest.raises(ConfigError, match=r"redundancy\.instance"):
        config_from_args(parser.parse_args(["--redundancy", "auto", "--instance", "a b"]))


def test_a_standby_refuses_a_replica_of_another_tuning_or_fingerprint():
    cfg = ServiceConfig()
    mine = pair_digest(cfg.model_dump(mode="json"))
    fp = {"model": "m", "plant_id": "csth", "controller": "c", "ftcs": "f"}
    rep = Replica(instance="a", epoch=1, last_event_id=0, state={"fingerprint": fp}, pair_digest=mine)
    assert replica_refusal(rep, mine, fp) is None
    # Per-instance sections may differ: another state directory, another instance name.
    other_host = cfg.model_copy(update={"state_dir": Path("/elsewhere"),
                                        "redundancy": RedundancySettings(mode="auto", instance="b")})
    assert pair_digest(other_host.model_dump(mode="json")) == mine
    # Another controller tuning (a weight, the horizon) or other limits: refused, naming the section.
    tuned = cfg.model_copy(update={"controller": cfg.controller.model_copy(
        update={"prediction_horizon": cfg.controller.prediction_horizon + 1})})
    theirs = pair_digest(tuned.model_dump(mode="json"))
    why = replica_refusal(rep.model_copy(update={"pair_digest": theirs}), mine, fp)
    assert why is not None and "differs in controller" in why
    assert "no pair digest" in replica_refusal(rep.model_copy(update={"pair_digest": None}), mine, fp)
    why = replica_refusal(rep, mine, fp | {"ftcs": "other window"})
    assert why is not None and "ftcs" in why


def test_a_standby_sees_a_clock_skew_before_a_takeover_needs_its_clock():
    period, allowance = 1.0, 2.0
    now = 1000.0
    assert clock_offset([None], now, period, allowance) is None
    # The newest sample counts (an older one only had a longer way). Window: [now - 3, now + 2].
    for newest, outside in ((now, False), (now - 0.5, False), (now + 2.0, False), (now - 3.0, False),
                            (now + 5.0, True), (now - 3.5, True)):
        got = clock_offset([now - 20.0, newest, None], now, period, allowance)
        assert (got is not None) == outside and (got is None or got == newest - now)
    ClockSkew(t_s=0.0, scan=0, instance="b", offset_s=5.0, allowance_s=allowance)  # the event it raises
