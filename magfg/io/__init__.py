"""Files on disk: HDF5 recordings and the estimate CSV. Builds on ``magfg.core``."""
