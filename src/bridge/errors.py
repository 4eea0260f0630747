"""Errors that reach the user as one clear line (file, key, episode, field) and a non-zero exit."""


class BridgeError(Exception):
    """A user-facing error: bad input, bad configuration, missing file."""


class DataError(BridgeError):
    """A dataset is malformed; the message names file, key, episode and frame."""


class ConfigError(BridgeError):
    """A configuration file or field is invalid."""
