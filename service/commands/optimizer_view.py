"""The steady-state layer as `apc ctl status` shows it (status.optimizer, docs/optimizer.md): one row per MV
and CV, its value now against its target, its state, what is given up and what a unit of relaxation is worth."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def optimizer_lines(opt: dict[str, Any], table: Callable[[list[str], list[list[Any]]], list[str]]) -> list[str]:
    """The layer's lines; `table` lays out rows (the console's own)."""
    head = (f"steady-state layer {'on' if opt.get('enabled') else 'off'}: objective now "
            f"{_num(opt.get('objective_now'))}, at target {_num(opt.get('objective_at_target'))}"
            + (", MV targets held (deadband)" if opt.get("deadband_held") else "")
            + (f", {opt['failures']} failed solves" if opt.get("failures") else ""))
    targets = opt.get("targets") or {}
    if not targets:
        return [head + " (no target yet)"]
    relaxed, prices, now = opt.get("relaxed") or {}, opt.get("shadow_prices") or {}, opt.get("now") or {}
    rows = []
    for name, target in targets.items():
        given_up = ", ".join(f"{k.rpartition(':')[2]} {v:.4g}" for k, v in relaxed.items() if k.startswith(f"{name}:"))
        binding = ", ".join(f"{k.rpartition(':')[2]} {v:.4g}" for k, v in prices.items()
                            if k.startswith(f"{name}:") and v)
        rows.append([name, now.get(name), target, (opt.get("state") or {}).get(name), given_up or "-", binding or "-"])
    return [head, *table(["variable", "now", "target", "state", "relaxed", "shadow price"], rows)]


def _num(value: Any) -> str:
    return "-" if value is None else f"{value:.4g}"
