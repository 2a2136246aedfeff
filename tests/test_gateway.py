"""The plant half of the wire contract (apc_common.gateway), which the emulator and the OPC UA bridge share:
what a driver applies, refuses, limits and counts."""

from __future__ import annotations

import pytest

from apc_common.gateway import PlantGateway, SampleGate
from apc_common.wire import Command, Measurement, StaleCommand, encode


def cmd(values: dict[str, float], seq: int = 0, epoch: int | None = None, instance: str | None = None,
        plant_id: str = "p") -> bytes:
    return encode(Command(plant_id=plant_id, seq=seq, t_s=float(seq), values=values, source="apc", epoch=epoch,
                          instance=instance))


def sample(seq: int, inputs: dict[str, float] | None = None) -> Measurement:
    return Measurement(plant_id="p", seq=seq, t_s=float(seq), values={"y": 1.0}, inputs=inputs)


def test_refusals_are_counted_by_reason_and_another_plant_apart() -> None:
    g = PlantGateway("p", ["u", "v"])
    for payload in (b"junk", b'{"plant_id": "p"}', b'{"plant_id":"p","seq":1,"t_s":1,"values":{"u":NaN},'
                    b'"source":"a"}', cmd({"w": 1.0}), cmd({"u": 1.0}, plant_id="q"), b"x" * 70000):
        assert g.admit(payload) is None
    assert g.counters()["rejected"] == {"json": 1, "schema": 1, "non_finite": 1, "unknown_input": 1, "size": 1}
    assert g.counters()["other_plant"] == 1 and g.counters()["applied"] == 0
    assert g.admit(cmd({"u": 1.0})).values == {"u": 1.0} and g.counters()["applied"] == 1


def test_the_rate_limit_starts_from_the_read_back_else_from_what_is_held() -> None:
    g = PlantGateway("p", ["u", "v"], rate_limits={"u": 0.1})
    assert g.admit(cmd({"u": 5.0})).values == {"u": 5.0}  # nothing known in force yet: as asked
    g.step_done(sample(0, inputs={"u": 1.0, "v": 2.0}), held={"u": 9.0})
    out = g.admit(cmd({"u": 5.0, "v": 7.0}, seq=0))
    assert out.values == pytest.approx({"u": 1.1, "v": 7.0})  # v has no limit
    assert g.admit(cmd({"u": 0.0}, seq=0)).values == pytest.approx({"u": 0.9})  # two in one step: same base
    g.step_done(sample(1), held={"u": 1.1})  # no read-backs: what the driver holds
    assert g.admit(cmd({"u": 2.0}, seq=1)).values == pytest.approx({"u": 1.2})
    assert g.counters()["rate_limited"] == 3


def test_an_older_epoch_is_refused_noticed_and_fenced() -> None:
    notices: list[StaleCommand] = []
    g = PlantGateway("p", ["u"], on_stale=notices.append)
    new = g.admit(cmd({"u": 1.0}, epoch=3, instance="b"))
    g.applied(["u"], new)
    assert g.admit(cmd({"u": 2.0}, seq=4, epoch=2, instance="a")) is None
    assert notices == [StaleCommand(plant_id="p", seq=4, epoch=2, newest_epoch=3)]
    g.step_done(None, {"u": 1.0})
    c = g.counters()
    assert (c["epoch"], c["stale_commands"], c["steps_with_two_epochs"]) == (3, 1, 0)


def test_the_sample_gate_refuses_answers_to_old_samples_and_to_an_earlier_session() -> None:
    g = PlantGateway("p", ["u"], gate=SampleGate(period_wall_s=1.0))
    for k in range(5):  # sample k published at 10 + k, superseded at 11 + k
        g.step_done(sample(k), {}, wall=10.0 + k)
    assert g.admit(cmd({"u": 1.0}, seq=4), now_wall=14.5) is not None  # the newest
    assert g.admit(cmd({"u": 1.0}, seq=3), now_wall=14.5) is not None  # superseded 0.5 s ago
    assert g.admit(cmd({"u": 1.0}, seq=2), now_wall=14.5) is None  # superseded 1.5 s ago
    assert g.admit(cmd({"u": 1.0}, seq=9), now_wall=14.5) is None
    g.new_session()
    assert g.admit(cmd({"u": 1.0}, seq=4), now_wall=14.5) is None  # computed before the session was lost
    assert g.counters()["rejected"] == {"stale": 1, "unknown_sample": 2}
