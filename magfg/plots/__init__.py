"""Figures of a run: errors with ±3σ bands, 3D paths, field and saturation, quality flags (matplotlib, Agg).

Above ``magfg.io`` and ``magfg.core``, below the commands; nothing here touches pyplot's
global state or needs a display. Import the modules (``magfg.plots.render``) where needed:
matplotlib is not loaded by ``magfg --help``.
"""
