"""Shared vocabulary of magfg: the rig description, samples, estimates, error metrics.

The lowest layer of ``magfg``: imports nothing from the other subpackages.
"""
