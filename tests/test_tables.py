"""The extension points are tables: each is walked here, so a new entry that misses a part fails a test
instead of a run. Requests (service.scan.requests.REQUESTS), alarm sources
(service.scan.alarm_sources.SOURCES), QP solvers (service.core.qpsolvers.SOLVERS), the status reply's
fields (service.scan.status)."""

from __future__ import annotations

import json
import typing

import pytest

from service import cli
from service.commands import ctl
from service.core.qpsolvers import SOLVERS
from service.scan.alarm_sources import SOURCES, alarm_ids, condition_changes, source_of
from service.scan.events import Event
from service.scan.operations import Operations
from service.scan.requests import CONSOLE, REQUESTS, ROLE_RANK, parse_op
from service.scan.status import RedundancyStatus, RuntimeStatus, ScanStatus, StatusReply

# One console call per request kind: a request kind without one here fails the walk below.
CONSOLE_EXAMPLES = {
    "set_setpoint": ["set-setpoint", "level", "12.5"],
    "set_mode": ["mode", "manual", "--output", "steam_valve=11.5"],
    "set_ftcs": ["ftcs", "off"],
    "reset_compensation": ["reset-compensation", "sensor:temperature"],
    "set_limits": ["limits", "steam_valve", "--low", "5", "--high", "18"],
    "set_cv": ["cv", "temperature", "disable"],
    "set_mv": ["mv", "steam_valve", "out"],
    "set_optimizer": ["optimizer", "on", "--cost", "steam_valve=1.5", "--rank", "temperature:low=2"],
    "ack_alarm": ["alarms", "ack", "fallback"],
    "shelve_alarm": ["alarms", "shelve", "fallback", "--for", "60", "--reason", "maintenance"],
    "unshelve_alarm": ["alarms", "unshelve", "fallback"],
}


@pytest.mark.parametrize("op", sorted(REQUESTS))
def test_every_request_has_a_role_a_handler_and_a_console_call_that_round_trips(op: str) -> None:
    kind = REQUESTS[op]
    assert kind.role in ROLE_RANK
    assert callable(getattr(Operations, kind.handler, None)), f"{op}: no Operations.{kind.handler}"
    assert CONSOLE[kind.console.action] is kind.console
    args = cli.build_parser("ctl").parse_args(["ctl", *CONSOLE_EXAMPLES[op]])
    request = ctl.request_of(args)
    assert request["op"] == op
    parsed = parse_op(json.dumps(request).encode(), role=kind.role)
    assert parsed.error is None and isinstance(parsed.request, kind.model)
    assert parsed.request.model_dump(exclude_none=True) == request  # the console sends exactly the model's fields
    # A role below the least one is refused, unread.
    below = [r for r, rank in ROLE_RANK.items() if rank < ROLE_RANK[kind.role]]
    for role in below:
        assert parse_op(json.dumps(request).encode(), role=role).request is None


def test_every_console_action_sends_a_known_request_or_none() -> None:
    for action in CONSOLE:
        assert any(k.console.action == action for k in REQUESTS.values())


# Every event kind of the union the log and the bus carry.
EVENT_KINDS = {m.model_fields["kind"].default for m in typing.get_args(typing.get_args(Event)[0])}


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_every_alarm_source_is_complete(name: str) -> None:
    s = SOURCES[name]
    assert s.name == name and s.priority in (1, 2, 3) and s.why and s.watches
    assert s.raised_by, f"{name}: nothing raises it"
    for kind in (*s.raised_by, *s.returned_by):
        assert kind in EVENT_KINDS, f"{name}: {kind!r} is not an event kind"
    # It returns somehow: events, clean scans (with the [alarms] count), the MPC solving, or a mode left.
    assert s.returned_by or s.returns_after is not None
    if s.returns_after == "clean_scans":
        assert s.clean_scans_field and s.clean_of
    if s.returns_after == "mode_left":
        assert s.mode_left in ("auto", "manual", "fallback")
    ids = alarm_ids({"location": ["sensor:x"], "bounded_location": ["sensor:x"], "variable": ["x"], "mv": ["x"],
                     "disturbance": ["x"], "constraint": ["x:low"]})
    mine = [a for a in ids if source_of(a) is s]
    assert len(mine) == 1 and (s.subject is None) == (":" not in mine[0])


def test_condition_changes_say_what_the_table_says() -> None:
    """Each raising event raises its source's alarm, through the one table (no second list of events)."""
    from service.scan.events import FallbackEntered, ScanError, SolverFallback, WatchdogStall

    for ev, alarm in ((FallbackEntered(t_s=0, scan=1, reason="r", action="hold"), "fallback"),
                      (WatchdogStall(t_s=0, scan=1, reason="r"), "watchdog"),
                      (ScanError(t_s=0, scan=1, reason="r", command="held"), "scan_error"),
                      (SolverFallback(t_s=0, scan=1, solver_status="s"), "solver_fallback")):
        assert [(a, active) for a, active, _ in condition_changes(ev)] == [(alarm, True)]


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_every_solver_builds_and_solves_a_small_qp(name: str) -> None:
    import numpy as np

    kind = SOLVERS[name]
    solver = kind.build(np.eye(2) * 2.0, np.array([[1.0, 1.0]]), 1000, 1e-9)
    out = solver.solve(np.array([-2.0, -4.0]), np.full(2, -10.0), np.full(2, 10.0), np.array([-np.inf]),
                       np.array([1.0]), None)
    # min x1² + x2² − 2 x1 − 4 x2 with x1 + x2 ≤ 1: x = (0, 1) (the KKT point, by hand).
    np.testing.assert_allclose(out.x, [0.0, 1.0], atol=1e-6 if kind.exact else 1e-3)
    assert kind.exact or kind.no_solution_hint


def test_every_status_field_comes_from_one_part() -> None:
    scan, runtime = set(ScanStatus.model_fields), set(RuntimeStatus.model_fields)
    assert not scan & runtime
    assert set(StatusReply.model_fields) == scan | runtime | {"redundancy"}
    assert StatusReply.model_fields["redundancy"].annotation == RedundancyStatus | None


def test_the_console_bounds_a_cost_as_the_layer_does() -> None:
    """set_optimizer's cost bound (requests.py cannot import the core) is the layer's own, at both ends."""
    from service.core.optimizer import MAX_COST, OptimizerConfig
    from service.scan.requests import parse_op

    for cost, ok in ((MAX_COST, True), (-MAX_COST, True), (MAX_COST * 1.01, False), (-1e308, False)):
        parsed = parse_op(json.dumps({"op": "set_optimizer", "costs": {"steam_valve": cost}}).encode(), "engineer")
        assert (parsed.request is not None) is ok, (cost, parsed)
        try:
            OptimizerConfig(costs={"steam_valve": cost})
            assert ok, cost
        except ValueError:
            assert not ok, cost


def test_an_alarm_is_listed_only_for_the_variables_it_can_name() -> None:
    """Hostile review: the built-in controller listed readback_mismatch:level (a CV), feedforward_held:steam_valve
    (an MV) and variable_taken_out:hot_water_flow (a measured disturbance): alarms that can never fire."""
    from apc_common import model as model_io
    from service.config import ServiceConfig
    from service.scan.supervisor import Supervisor

    cfg = ServiceConfig.builtin_csth()
    ids = {a["alarm"] for a in Supervisor(cfg, model_io.load(cfg.model)).alarms.status()}
    assert {"readback_mismatch:steam_valve", "feedforward_held:hot_water_flow", "variable_taken_out:level"} <= ids
    assert not ids & {"readback_mismatch:level", "feedforward_held:steam_valve", "variable_taken_out:hot_water_flow"}
