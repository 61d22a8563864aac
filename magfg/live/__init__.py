"""Live localization: sensors read in a separate process, paired with EPM poses by time, fed to an estimator.

``readings`` the messages between processes; ``pose_stream`` the EPM pose line format;
``epm_sources`` where EPM poses come from; ``emulated`` the emulated rig; ``reader`` the
sensor-reading process; ``pairing`` time pairing; ``account`` where every reading went;
``session`` the recorded session; ``view`` the terminal view; ``pipeline`` all of it together.
"""
