"""Lock-step closed-loop simulation, the performance measures of METHOD.md §5, and Monte Carlo studies.

`apc simulate` runs a scenario's plant (plant_emulator.scenario) and the very same `ControlCore`
the service runs, stepped in lock-step (no bus, no clock), so a run is a pure function of its
settings and seed. Trial i of a study uses plant seed = scenario seed + i for every controller,
so compared controllers see identical noise realisations.

    setup.py      SimulationSettings (the CLI's boundary), Setup (scenario + model + tunings)
    loop.py       simulate(): one closed-loop run → ClosedLoopRun
    metrics.py    ISE, J, PI, PST, FAI; isolations classified against the introduced faults
    study.py      trials, Monte Carlo summaries, the JSON document
    recording.py  a run as a Rerun recording (imports rerun; only `--rrd` loads it)
    cli.py        the flags and `run(args)`
"""

from service.commands.simulate.cli import add_arguments, document, run, settings_from_args
from service.commands.simulate.loop import ClosedLoopRun, simulate
from service.commands.simulate.metrics import (
    Classification,
    IntroducedFault,
    classify,
    cost_j,
    fai,
    introduced_faults,
    ise,
    match_isolation,
    max_abs_dev,
    performance_index,
    pst,
)
from service.commands.simulate.setup import Setup, SimulationSettings, make_setup, setup_from_settings
from service.commands.simulate.study import run_metrics, run_trials, study, summarise, trial
from service.config.paths import paper_model_path as default_model_path  # the name callers use

__all__ = [
    "Classification",
    "ClosedLoopRun",
    "IntroducedFault",
    "Setup",
    "SimulationSettings",
    "add_arguments",
    "classify",
    "cost_j",
    "default_model_path",
    "document",
    "fai",
    "introduced_faults",
    "ise",
    "make_setup",
    "match_isolation",
    "max_abs_dev",
    "performance_index",
    "pst",
    "run",
    "run_metrics",
    "run_trials",
    "settings_from_args",
    "setup_from_settings",
    "simulate",
    "study",
    "summarise",
    "trial",
]
