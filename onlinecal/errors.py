"""The error types users see. Every message names the field (and the file,
where there is one) and says what would be accepted."""

from __future__ import annotations

__all__ = ["CheckpointError", "ConfigError", "LogError", "OnlinecalError", "SetupError"]


class OnlinecalError(ValueError):
    """Base class of every user-input error onlinecal raises."""


class ConfigError(OnlinecalError):
    """A config file (TOML) or config dict is invalid; the message names the key."""


class SetupError(OnlinecalError):
    """A robot, rig, object or motion description is invalid; names the field."""


class LogError(OnlinecalError):
    """A recorded log directory is missing, truncated or inconsistent; names the file."""


class CheckpointError(OnlinecalError):
    """A checkpoint blob is malformed, of another version, or was made with
    another setup/config than the one given; names what differs."""
