"""Simulation core: Taichi fields and kernels, one module per pipeline stage.

Nothing here imports from ``app``; every input arrives through explicit arguments.
"""
