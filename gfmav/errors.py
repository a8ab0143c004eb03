"""The error hierarchy. The CLI turns each into one line and a non-zero exit."""

__all__ = ["GfmavError", "ConfigError", "DesignError", "RecordingError", "LinkError"]


class GfmavError(Exception):
    """Base of every error gfmav reports to a user as one line."""


class ConfigError(GfmavError, ValueError):
    """A mission or vehicle file is malformed or violates a stated limit."""


class DesignError(GfmavError, ValueError):
    """Algorithm 1 cannot be completed for the given mission (names agent and equation)."""


class RecordingError(GfmavError, ValueError):
    """A run recording cannot be read."""


class LinkError(GfmavError, OSError):
    """A MAVLink or Zenoh endpoint cannot be opened."""
