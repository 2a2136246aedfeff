"""What the control service and the plant side (the emulator, the OPC UA bridge, any other driver)
share, below both: neither `service` nor `plant_emulator` is imported from here (docs/architecture.md)."""
