"""magfg: 6-DOF localization of a magnetically actuated robot under multiple EPMs."""

__version__ = "0.1.0"
