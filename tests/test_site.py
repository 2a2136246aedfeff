"""A site (issue 30): the site file and each host's fleet plan, a pair's instance inside a fleet, the fleet's one
poller of its plants, the wildcard query that tells the plants apart, the plant's count of its longest silence
and the standby's rule after it regains its plant. The drill over real processes is `apc bench site`
(docs/deploy.md, "A site")."""

from __future__ import annotations

import json
import threading
import time

import pytest

from apc_common.bus import Bus
from apc_common.fence import EpochFence
from apc_common.wire import Keys
from service.availability.plant_watch import PlantWatch, _wildcard
from service.availability.redundancy import plant_in_view
from service.availability.site import PREFERENCE_MARGIN_S, SiteFile, load_site, site_plan
from service.availability.standby import Pair
from service.config import ConfigError, ServiceConfig
from service.runtime.host import Controller

SITE = """
[site]
name = "plant-1"
state_dir = "state"
[zenoh]
multicast_scouting = false
[[hosts]]
name = "a"
router = "tcp/10.0.0.1:7447"
local = "tcp/127.0.0.1:7447"
[[hosts]]
name = "b"
router = "tcp/10.0.0.2:7447"
[[hosts]]
name = "c"
router = "tcp/10.0.0.3:7447"
[[controllers]]
plant_id = "csth-1"
prefer = "a"
[[controllers]]
plant_id = "csth-2"
prefer = "b"
standby = "a"
[[controllers]]
plant_id = "csth-3"
prefer = "c"
"""


def write(tmp_path, text=SITE):
    path = tmp_path / "site.toml"
    path.write_text(text)
    return path


def test_each_host_runs_the_controllers_it_prefers_and_those_it_stands_by_for(tmp_path):
    path = write(tmp_path)
    site = load_site(path)
    assert [site.standby_of(c) for c in site.controllers] == ["b", "a", "a"]  # default: the next host, wrapping
    plan = site_plan(path, "a")
    assert plan.name == "plant-1-a"
    assert [m.name for m in plan.members] == ["csth-1", "csth-2", "csth-3"]
    cfgs = {m.name: m.load() for m in plan.members}
    for name, cfg in cfgs.items():
        assert cfg.redundancy.mode == "auto" and cfg.redundancy.instance == "a"
        assert cfg.state_dir == tmp_path / "state" / "a" / name
    # the preferred host takes the role at a cold start; the other defers to it
    assert cfgs["csth-1"].redundancy.defer_start_s == 0.0
    assert cfgs["csth-2"].redundancy.defer_start_s == cfgs["csth-3"].redundancy.defer_start_s == PREFERENCE_MARGIN_S
    # its own router first (as this host reaches it), the others' while it is down
    assert plan.zenoh.connect == ["tcp/127.0.0.1:7447", "tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    assert plan.zenoh.mode == "client" and plan.zenoh.multicast_scouting is False
    assert [m.name for m in site_plan(path, "b").members] == ["csth-1", "csth-2"]
    # the routers are meshed: each listens on its endpoint and connects to every other
    router = site.router_settings("b")
    assert router.mode == "router" and router.listen == ["tcp/10.0.0.2:7447"]
    assert router.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.3:7447"]


@pytest.mark.parametrize(("change", "named"), [
    (('prefer = "c"\n"""', 'prefer = "d"\n"""'), "controllers.csth-3.prefer: 'd' is not one of the hosts"),
    (('standby = "a"', 'standby = "b"'), "controllers.csth-2: its standby must be on another host"),
    (('plant_id = "csth-3"', 'plant_id = "csth-1"'), "controllers: each plant_id once"),
    (('name = "c"', 'name = "a"'), "hosts: each needs its own name"),
])
def test_a_bad_site_file_is_refused_naming_the_field(tmp_path, change, named):
    text = (SITE + '"""').replace(*change).removesuffix('"""')
    with pytest.raises(ConfigError, match="invalid site file") as err:
        load_site(write(tmp_path, text))
    assert named in str(err.value)
    with pytest.raises(ConfigError, match="not one of the site's hosts"):
        SiteFile.model_validate({"hosts": [{"name": "a", "router": "x"}, {"name": "b", "router": "y"}],
                                 "controllers": [{"plant_id": "p", "prefer": "a"}]}).host("z")


def test_the_fence_counts_the_longest_run_of_steps_without_a_command():
    """Commands at steps 0-4, none at 5-9 (a takeover's gap), then every step: 5, against a hand count; the
    steps before the first command are not a silence."""
    fence = EpochFence()
    for step in range(20):
        if step < 3:
            fence.end_step([])
            continue
        if not 8 <= step < 13:
            assert fence.admit(1 if step < 8 else 2, "a" if step < 8 else "b")
        fence.end_step([1 if step < 8 else 2])
    assert fence.silent_steps_max == 5 == fence.as_dict()["silent_steps_max"]


def test_a_standby_that_regains_its_plant_listens_before_it_takes_over():
    assert plant_in_view(100.0, 100.0 + 6.0, 6.0)  # the plant seen for the whole wait: at once
    assert not plant_in_view(100.0, 103.0, 6.0)  # back from a split 3 s ago: the other hosts may not be back yet
    assert not plant_in_view(None, 1e9, 6.0)  # never saw it: never commands it


class _Scope:
    """What a PlantWatch uses of a scope: a wildcard query answered per plant."""

    def __init__(self, replies):
        self.replies, self.asked = replies, []

    def query_keyed(self, key, payload=b"", timeout=2.0):
        self.asked.append(key)
        return [(k, p) for k, p in self.replies if k.startswith(key.split("*")[0])]


def test_the_plant_watch_asks_once_per_namespace_and_hands_each_pair_its_own_plant():
    scope = _Scope([("plant/a/status", b"A"), ("plant/b/status", b"B"), ("plant/c/status", b"C"),
                    ("ns/plant/a/status", b"nsA")])
    watch = PlantWatch(scope)
    got: dict[str, list[bytes]] = {}
    for keys in (Keys("a"), Keys("b"), Keys("a", "ns")):
        watch.add(keys, lambda p, k=keys.plant_status: got.setdefault(k, []).append(p))
    watch.poll()
    assert sorted(scope.asked) == ["ns/plant/*/status", "plant/*/status"]
    assert got == {"plant/a/status": [b"A"], "plant/b/status": [b"B"], "ns/plant/a/status": [b"nsA"]}
    watch.remove(Keys("b"))
    watch.poll()
    assert got["plant/b/status"] == [b"B"] and got["plant/a/status"] == [b"A", b"A"]
    assert _wildcard("x/y/plant/p-1/status") == "x/y/plant/*/status"


def test_a_wildcard_query_tells_the_plants_apart(zenoh_loopback, free_port):
    """Each queryable answers with its own key, and no reply is merged away (plant/*/status of many plants)."""
    port = free_port()
    with Bus(zenoh_loopback(listen=port)) as a, Bus(zenoh_loopback(connect=[port])) as b:
        for name in ("p1", "p2", "p3"):
            a.queryable(f"plant/{name}/status", lambda _p, n=name: json.dumps({"plant_id": n}).encode())
        assert b.wait_for_token("nothing/*", 0.5) is False  # let the declarations travel
        replies = b.query_keyed("plant/*/status", timeout=3.0)
    assert sorted(k for k, _ in replies) == ["plant/p1/status", "plant/p2/status", "plant/p3/status"]
    assert all(json.loads(p)["plant_id"] == k.split("/")[1] for k, p in replies)


def test_a_pair_instance_runs_on_a_controllers_scope_of_a_shared_session(tmp_path, zenoh_loopback, free_port):
    """A fleet's controller gets a scope of the fleet's session, not a session of its own: before, a Pair
    refused it ("one controller per process"). Alone on the bus it takes the primary role and commands."""
    cfg = ServiceConfig.builtin_csth().model_copy(update={"state_dir": tmp_path / "csth"})
    cfg = cfg.model_copy(update={"redundancy": cfg.redundancy.model_copy(
        update={"mode": "auto", "instance": "a", "startup_wait_s": 0.3})})
    watch_polls = threading.Event()
    with Bus(zenoh_loopback(listen=free_port())) as bus:
        scope = bus.scope()
        watch = PlantWatch(scope, period_s=0.1)
        ctl = Controller(cfg, quiet=True, pairing=lambda c: Pair(c, watch))
        t0 = time.monotonic()
        ctl.attach(bus.scope())
        watch.start()
        try:
            assert ctl.pairing.status()["role"] == "primary" and ctl.pairing.epoch == 1
            assert time.monotonic() - t0 >= 0.3  # it listened for another primary first
            watch_polls.wait(0.5)
            assert watch.polls >= 1 and ctl.keys.plant_status in watch._takers
        finally:
            ctl.close()
            watch.close()
        assert ctl.keys.plant_status not in watch._takers

