"""Performance KPIs over rolling windows and the model-quality watch (docs/kpi.md): `Performance` is what
the supervisor holds (`NoPerformance` with `[kpi] enabled = false`); `layout` the per-scan row and the
bucket tally, `recorder` the windows, `watch` the model-quality watch, `status` the typed `status.kpi`."""

from __future__ import annotations

from typing import Any

from service.scan.kpi.performance import Performance


class NoPerformance:
    """`[kpi] enabled = false`: records nothing, shows nothing."""

    watch = None

    def scan(self, *args: Any) -> list[Any]:
        return []

    def note(self, events: list[Any]) -> None:
        pass

    def note_overruns(self, total: int) -> None:
        pass

    def status(self, optimizer: dict[str, Any] | None = None) -> None:
        return None

    def summary(self) -> None:
        return None


__all__ = ["NoPerformance", "Performance"]
