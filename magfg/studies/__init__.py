"""The paper's claims as reproducible studies (``magfg study ...``).

One module per study — observability, conditioning, observer (the m × n sweep),
observer10k, motion — on shared helpers: batched_sim (many poses on one EPM path),
runs (the batched paper EKF and the optional fixed-lag smoother over a scenario),
parallel (joblib chunks, cache, progress) and report (summary.json, figures, Markdown).
"""
