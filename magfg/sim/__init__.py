"""The rig simulator: EPM paths, sensor pose and motion, the sensor model, recordings."""
