"""Controller performance monitoring, pure numerics: the minimum-variance (Harris) benchmark of each
output (`harris`), per-pair model–plant mismatch from the closed-loop innovations (`mismatch`), the
innovations' whiteness and correlation with the inputs (`whiteness`), and limit hysteresis over a block
of scans (`hysteresis`). The scan's policy around them (windows, the watch, the alarm) is
service.scan.kpi (docs/kpi.md)."""
