"""The control core a configuration describes: its controller, its FTCS with a bound on every location,
the run-time limits' QP rows (`build_core`). The supervisor builds its core with it, so the service, its
`--check`, the standby and the lock-step simulator run the same one."""

from __future__ import annotations

from apc_common.model import InnovationsModel
from service.config import FtcsSection, ServiceConfig, measurement_ranges
from service.core.controller import ControlCore
from service.core.ftcs import default_compensation_bounds
from service.core.mpc import MpcProblem
from service.scan.limits import LimitBook


def bounded_ftcs(config: ServiceConfig, model: InnovationsModel) -> FtcsSection:
    """The [ftcs] section with a compensation bound on every location (docs/ftcs.md): a quarter of
    each transmitter range, half of each input span; bounds set in the section win. Beyond its
    bound an estimate raises `compensation_beyond_bound` instead of being compensated, so forged
    or wild samples cannot drive a compensation past what the instrument could need."""
    assert config.ftcs is not None
    qp = MpcProblem.from_config(config.controller, model)
    limits = dict(zip(model.input_names, zip(qp.u_low + model.u0, qp.u_high + model.u0, strict=True), strict=True))
    # An output without a finite range gets no default bound (default_compensation_bounds skips it).
    ranges = {n: r for n, r in measurement_ranges(config, model).items() if n in model.output_names}  # sensors
    bounds = default_compensation_bounds(ranges, limits) | config.ftcs.compensation_bounds
    return config.ftcs.model_validate(config.ftcs.model_dump() | {"compensation_bounds": bounds})


def build_core(config: ServiceConfig, model: InnovationsModel, limits: LimitBook) -> ControlCore:
    """The core of `config` on `model`: the controller, the bounded FTCS (switched on as [ftcs] active says,
    settling its scans), the QP rows of every CV whose limits may be set at run time."""
    ftcs = None if config.ftcs is None else bounded_ftcs(config, model)
    return ControlCore(model, config.controller, ftcs, ftcs_enabled=bool(ftcs and ftcs.active),
                       ftcs_settle_scans=ftcs.settling if ftcs else 0, limitable_outputs=limits.limitable_outputs,
                       optimizer=config.optimizer)
