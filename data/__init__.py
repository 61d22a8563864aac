"""Rig, magnet and sensor specifications and small sample recordings (package data)."""
