"""Offline replay of recorded chunks: fidelity against a reference solver, calibration of a schedule's setting, and
their configs.
"""
