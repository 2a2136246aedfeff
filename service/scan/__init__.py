"""The scan and its policies: one scan of validate → compensate → estimate → optimise →
publish, the mode arbiter, intake, run-time limits, alarms, operator requests. No I/O."""
