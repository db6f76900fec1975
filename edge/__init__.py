"""edge: a forestry vehicle's sensors to a tree inventory with honest uncertainty."""

__version__ = "0.1.0"
