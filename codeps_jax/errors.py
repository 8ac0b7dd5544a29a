"""Exceptions that mean "the user gave us something that cannot work" (the CLI prints one line, exit 2)."""


class UserError(Exception):
    """Bad input from the user: a missing file, an unknown config key, invalid intrinsics, ..."""


class ConfigError(UserError):
    """A config file or override that does not fit the schema; the message names the key."""


class BadFrameError(UserError):
    """One frame of a stream cannot be used; the message names the path and the reason.

    Streams raise it for a single frame; the online loop logs it, skips the frame and goes on.
    """


class CheckpointError(UserError):
    """A checkpoint that is missing, incomplete, or does not fit the configured architecture."""
