"""System identification: from input/output data to an innovations-form model.

`data` loads and checks recorded data, `excitation` designs PRBS/GBN experiments and runs
them on a plant in lock-step, `subspace` (CVA) and `gobf` (the paper's generalised
orthonormal basis filter route) estimate models, `reduction` does balanced truncation,
`validation` measures fit and residual tests, `run` is the `apc identify` command.
"""
