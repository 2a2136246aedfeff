"""The edges of the service: the message contract, the Rerun traces, the OPC UA gateway."""
