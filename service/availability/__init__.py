"""Availability: the hot-standby pair, the fleet of controllers in one process."""
