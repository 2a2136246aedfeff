"""The site drill's bookkeeping (`apc bench site`, service.commands.site_drill) without processes: its
figures against a plant's epoch fence driven through takeovers counted by hand, and a site that does not
settle ending the drill with its figures said, not with a traceback."""

from __future__ import annotations

import random

from apc_common.fence import EpochFence
from service.commands import site_drill
from service.commands.site_drill import Drill, plant_figures


def _plant(script: list[list[tuple[int, str]]]) -> dict:
    """A plant's counters after steps whose commands are (epoch, instance) each, through the real fence."""
    fence, in_force = EpochFence(), 0
    for commands in script:
        for epoch, instance in commands:
            if fence.admit(epoch, instance):
                in_force = epoch
        fence.end_step([in_force] if fence.applied_by_epoch else [])
    return fence.as_dict()


def test_the_figures_are_the_plants_takeover_gaps_and_refusals():
    a, b = (1, "h0"), (2, "h1")
    plants = {
        # epoch 1 at steps 0-4, nothing at 5-6, epoch 2 from step 7: a takeover of 7 - 4 = 3 steps, 2 silent
        "p1": _plant([[a]] * 5 + [[]] * 2 + [[b]] * 5),
        # the next step straight away, the old primary's commands refused after it (3 stale, none applied)
        "p2": _plant([[a]] * 5 + [[a, b]] + [[a, b]] * 3 + [[b]]),
        # one epoch from two instances: every step it is so counts as two commanders
        "p3": _plant([[a]] * 3 + [[(1, "h1")]] * 2),
    }
    got = plant_figures(plants)
    assert got["takeovers"] == 2 and got["takeover_max_steps"] == 3  # p1: 3; p2: 0 (epoch 1 applied at step 5 too)
    assert got["silent_steps_max"] == 2
    assert got["stale_commands_applied"] == 0 and got["stale_commands_refused"] == 3
    assert got["two_commander_steps"] == 2 and got["handover_steps"] == 1  # p2's step 5 took both
    # an older epoch's command applied after the newer one's first (a fence that failed): counted per step
    broken = {"epoch": 2, "stale_commands": 0, "steps_with_two_epochs": 0, "steps_with_two_commanders": 0,
              "handover_steps": 0, "silent_steps_max": 0, "steps_by_epoch": {"1": [0, 9], "2": [6, 20]}}
    assert plant_figures({"p": broken})["stale_commands_applied"] == 3


class _Obs:
    """An observer whose site pairs up once (the start) and then never settles again."""

    def __init__(self) -> None:
        self.waits = 0

    def wait_paired(self, plants, hosts, timeout=0.0):
        self.waits += 1
        return 1.0 if self.waits == 1 else None

    def plants(self):
        return {}


class _Site:
    controllers = 4


class _Topo:
    hosts = 2


def test_a_site_that_does_not_settle_ends_the_drill_with_the_reason(monkeypatch):
    monkeypatch.setattr(site_drill.time, "sleep", lambda _s: None)
    drill = Drill(_Site(), _Obs(), _Topo(), random.Random(0), 1.0)
    drill.run(kills=5, splits=3)
    assert drill.unsettled == "the site did not settle before fault 1 (kill)" and drill.faults == []
