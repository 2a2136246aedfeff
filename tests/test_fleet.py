"""The fleet's edges that need no bus: which controllers the command line and a fleet file
describe, the process-level requests refused before they touch a controller, the emulator's ids."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from plant_emulator import process
from service.availability import fleet
from service.commands import serve
from service.config import ConfigError
from service.runtime.eventlog import read_all
from service.scan.events import parse_record


def serve_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    serve.add_arguments(parser)
    return parser.parse_args(list(argv))


EXAMPLE = (Path(__file__).resolve().parents[1] / "examples" / "csth-service.toml").read_text()


def write_config(path: Path, plant_id: str, extra: str = "") -> Path:
    """The shipped example configuration with its own plant id (and `extra` top-level keys)."""
    path.write_text(EXAMPLE.replace('plant_id = "csth"', f'plant_id = "{plant_id}"\n{extra}', 1))
    return path


def test_config_given_once_is_one_controller_and_several_are_a_fleet(tmp_path: Path) -> None:
    a, b = write_config(tmp_path / "a.toml", "csth-a"), write_config(tmp_path / "b.toml", "csth-b")
    one = serve_args("--config", str(a))
    assert one.config == a and one.configs == [a]  # the single-controller path reads args.config as before
    args = serve_args("--config", str(a), "--config", str(b), "--state-dir", str(tmp_path / "state"))
    plan = serve.plan_from_args(args, env={})
    assert [m.name for m in plan.members] == ["csth-a", "csth-b"] and plan.name == "fleet"
    # --state-dir is the root: each controller gets its own directory under it.
    assert [m.load().state_dir for m in plan.members] == [tmp_path / "state" / "csth-a", tmp_path / "state" / "csth-b"]
    env_plan = serve.plan_from_args(serve_args("--config", str(a), "--config", str(b)),
                                    env={"APC_STATE_DIR": str(tmp_path / "env")})
    assert env_plan.members[1].load().state_dir == tmp_path / "env" / "csth-b"


@pytest.mark.parametrize(("extra", "message"), [
    (("--id", "x"), "--id and --rrd"),
    (("--rrd", "x.rrd"), "--id and --rrd"),
])
def test_per_controller_flags_are_refused_for_a_fleet(tmp_path: Path, extra: tuple[str, ...], message: str) -> None:
    a, b = write_config(tmp_path / "a.toml", "csth-a"), write_config(tmp_path / "b.toml", "csth-b")
    with pytest.raises(ConfigError, match=message):
        serve.plan_from_args(serve_args("--config", str(a), "--config", str(b), *extra), env={})


def test_two_controllers_never_share_a_plant_id_or_a_state_dir(tmp_path: Path) -> None:
    a, b = write_config(tmp_path / "a.toml", "same"), write_config(tmp_path / "b.toml", "same")
    with pytest.raises(ConfigError, match="plant_id"):
        serve.plan_from_args(serve_args("--config", str(a), "--config", str(b)), env={})
    c = write_config(tmp_path / "c.toml", "other", 'state_dir = "shared"\n')
    d = write_config(tmp_path / "d.toml", "another", 'state_dir = "shared"\n')
    with pytest.raises(ConfigError, match="state_dir"):
        serve.plan_from_args(serve_args("--config", str(c), "--config", str(d)), env={})


def test_fleet_file_names_members_resolves_paths_and_names_bad_fields(tmp_path: Path) -> None:
    write_config(tmp_path / "one.toml", "from-file")
    spec = tmp_path / "fleet.toml"
    spec.write_text('[fleet]\nname = "site-a"\nworkers = 3\n'
                    '[[controllers]]\nconfig = "one.toml"\nstate_dir = "state/one"\n'
                    '[[controllers]]\nplant_id = "builtin-2"\n'
                    '[[controllers]]\nconfig = "missing.toml"\nplant_id = "broken"\n')
    plan = serve.plan_from_args(serve_args("--fleet", str(spec)), env={})
    assert (plan.name, plan.workers) == ("site-a", 3)
    assert [m.name for m in plan.members] == ["from-file", "builtin-2", "broken"]
    assert plan.members[0].load().state_dir == tmp_path / "state" / "one"
    with pytest.raises(ConfigError, match="cannot read"):  # reported as that controller's failure at start
        plan.members[2].load()
    assert serve.plan_from_args(serve_args("--fleet", str(spec), "--workers", "1", "--fleet-name", "b"),
                                env={}).workers == 1
    spec.write_text('[fleet]\nworkerz = 3\n[[controllers]]\n')
    with pytest.raises(ConfigError, match="workerz"):
        serve.plan_from_args(serve_args("--fleet", str(spec)), env={})
    with pytest.raises(ConfigError, match="one or the other"):
        serve.plan_from_args(serve_args("--fleet", str(spec), "--config", str(tmp_path / "one.toml")), env={})


def test_process_requests_are_refused_with_a_reason_before_touching_a_controller(tmp_path: Path) -> None:
    a = write_config(tmp_path / "a.toml", "csth-a")
    plan = serve.plan_from_args(serve_args("--config", str(a), "--config", str(a.with_name("b.toml")),
                                           "--state-dir", str(tmp_path / "state")), env={})
    host = fleet.Fleet(plan)
    host.log = plan.ops_log()
    refused = [
        (b"{nonsense", "malformed request"),
        (json.dumps({"op": "restart", "controller": "csth-a"}).encode(), "malformed request"),
        (json.dumps({"op": "stop", "controller": "csth-a", "extra": 1}).encode(), "malformed request"),
        (json.dumps({"op": "stop", "controller": "nobody"}).encode(), "is not one of"),
        (b"x" * 5000, "too large"),
    ]
    for payload, reason in refused:
        reply = json.loads(host._on_ops(payload, "7a3f"))
        assert reply["accepted"] is False and reason in reply["reason"], (payload[:40], reply)
        assert reply["durable"] is True
    # A request for a controller that is not running: refused, with its state as the request found it.
    stop = json.dumps({"op": "stop", "controller": "csth-a"}).encode()
    assert json.loads(host._on_ops(stop, None))["reason"] == "csth-a: not running (stopped)"
    assert all(m.controller is None for m in plan.members)

    # Each one is in the process's log under the state root, as the engineer's (the key's role).
    records = read_all(tmp_path / "state", name="fleet-fleet")
    assert [(r["kind"], r["role"], r["requester"]) for r in records] == (
        [("op_rejected", "engineer", "7a3f")] * len(refused) + [("op_rejected", "engineer", None)])
    assert [reason in r["reason"] for r, (_, reason) in zip(records, refused, strict=False)] == [True] * len(refused)
    assert all(r["before"] is None and r["after"] is None for r in records[:-1])  # refused unread
    assert records[-1]["before"] == {"controllers.csth-a.state": "stopped", "controllers.csth-a.error": None,
                                     "controllers.csth-a.starts": 0}
    assert records[-1]["request"] == stop.decode() and records[-1]["after"] is None
    for rec in records:
        parse_record(rec)


def test_the_process_log_is_in_its_own_state_dir(tmp_path: Path) -> None:
    a = write_config(tmp_path / "a.toml", "csth-a")
    spec = tmp_path / "site.toml"
    spec.write_text('[fleet]\nname = "site-a"\nstate_dir = "fleet-state"\n[[controllers]]\nconfig = "a.toml"\n')
    assert serve.plan_from_args(serve_args("--fleet", str(spec)), env={}).state_dir == tmp_path / "fleet-state"
    spec.write_text('[fleet]\nname = "site-a"\n[[controllers]]\nconfig = "a.toml"\n')
    plan = serve.plan_from_args(serve_args("--fleet", str(spec)), env={"APC_STATE_DIR": str(tmp_path / "root")})
    assert plan.state_dir == tmp_path / "root"
    assert plan.ops_log().path == tmp_path / "root" / "fleet-site-a.jsonl"
    without_root = serve.plan_from_args(serve_args("--config", str(a), "--config", str(tmp_path / "b.toml")), env={})
    assert without_root.state_dir == Path("state")  # as a controller's default state_dir


def test_emulator_ids_from_count_or_repeated_id() -> None:
    def ids(*argv: str) -> list[str]:
        parser = argparse.ArgumentParser()
        process.add_arguments(parser)
        return process.plant_ids(parser.parse_args(["--scenario", "s.toml", *argv]), "csth")

    assert ids() == ["csth"]
    assert ids("--id", "a", "--id", "b") == ["a", "b"]
    assert ids("--count", "3") == ["csth-0", "csth-1", "csth-2"]
    assert ids("--count", "2", "--id", "p") == ["p-0", "p-1"]
    with pytest.raises(ValueError, match="--count"):
        ids("--count", "0")
    with pytest.raises(ValueError, match="--count"):
        ids("--count", "2", "--id", "a", "--id", "b")


def test_a_reload_that_would_not_start_leaves_the_running_controller_alone(tmp_path: Path) -> None:
    """A reload is refused before the running controller is stopped when what it would start cannot
    start: a retained state it cannot restore (here another plant's), or a configuration that loads
    but whose solver finds no first move at the operating point (OSQP with CV limits on the CSTH)."""
    a = write_config(tmp_path / "a.toml", "csth-a")
    plan = serve.plan_from_args(serve_args("--config", str(a), "--config", str(write_config(tmp_path / "b.toml",
                                           "csth-b")), "--state-dir", str(tmp_path / "state")), env={})
    host = fleet.Fleet(plan)
    host.log = plan.ops_log()
    member = host.members["csth-a"]
    running = fleet.Controller(member.load())  # built, not attached: the reload must not get as far as stopping it
    member.controller, member.state, member.starts = running, "running", 1
    reload = json.dumps({"op": "reload", "controller": "csth-a"}).encode()
    retained = Path(member.load().state_dir) / "retained.json"
    retained.parent.mkdir(parents=True, exist_ok=True)
    retained.write_text(json.dumps(running.sup.retained_state() | {"plant_id": "other"}))
    reply = json.loads(host._on_ops(reload, None))
    assert reply["accepted"] is False and reply["reason"].startswith(f"reload: {retained}: written for"), reply
    assert (member.controller, member.state, member.error) == (running, "running", None)
    retained.unlink()
    a.write_text(a.read_text().replace("[controller]\n", '[controller]\nsolver = "osqp"\ny_low = [5.0, 5.0]\n'
                                       "y_high = [19.0, 19.0]\n", 1))
    reply = json.loads(host._on_ops(reload, None))
    assert reply["accepted"] is False
    assert reply["reason"].startswith(f"reload: {a} [controller]: the solver found no solution at the operating point")
    assert (member.controller, member.state, member.error) == (running, "running", None)
    assert [r["kind"] for r in read_all(tmp_path / "state", name="fleet-fleet")] == ["op_rejected"] * 2
