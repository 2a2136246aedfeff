"""Lock-step closed-loop simulation, the paper's performance measures (docs/simulate.md), and Monte Carlo studies.

`apc simulate` runs a scenario's plant and the same controller and FTCS the service runs, stepped in
lock-step (no bus, no clock), so a run is a pure function of its settings and seed. Trial i of a study
uses plant seed = scenario seed + i for every controller, so compared controllers see identical noise
realisations. It prints the performance figures and one line per isolation of trial 0; `--json` writes
everything, `--rrd` trial 0 as a recording for the operator view (docs/simulate.md).
"""

# This docstring is `apc simulate --help`. The modules: setup (SimulationSettings, Setup), loop
# (simulate → ClosedLoopRun), metrics, study (trials, the JSON document), recording (the only one that
# imports rerun), cli (the flags); docs/simulate.md has the table.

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
