"""The soft-PLC runtime around the numeric core: scan clock, scan scheduler (with its watchdog), retained state,
event log.

Each unit is small and testable alone; `service.commands.daemon` composes them.
"""
