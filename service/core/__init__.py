"""The numeric core: model-based estimation, the MPC and its QP, fault detection and
isolation, identification. Plain, deterministic, I/O free code that steps on arrays."""
