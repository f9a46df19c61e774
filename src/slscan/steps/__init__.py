"""Stage functions: store I/O and per-pose dask tasks over the plain-numpy kernels.

Each module has one ``run(inputs, outputs, params)`` called by the script of the same name
in ``stages/`` (see stages/README.md for the contract).
"""
