"""Sensors and wire formats: the ground floor of edge. Imports nothing from ``edge``."""
