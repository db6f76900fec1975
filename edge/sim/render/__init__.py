"""Modules of the synthetic camera renderer; the public API is ``edge.sim.camera``."""
