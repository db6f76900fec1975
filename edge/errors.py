"""Typed exceptions of the library; the CLI maps them to exit codes (InputError -> 2, else 1)."""


class EdgeError(Exception):
    """Base of every error the library raises on purpose."""


class InputError(EdgeError):
    """Bad input from the user: a file, an argument or a value. The message names the file, the
    place in it and what to do."""


class ConfigError(InputError):
    """A configuration or rig file that is malformed, has an unknown key or lacks a required one."""


class RecordingError(InputError):
    """A recording that cannot be opened or read (not MCAP, unreadable, no usable channels)."""
