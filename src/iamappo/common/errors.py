"""The package's error types; each message names the field or file, the problem and the fix."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value is impossible; the message names the field and what is allowed."""


class CheckpointError(ValueError):
    """A checkpoint or artifact cannot be loaded or used; the message names the path and the fix."""


class ConfigMismatchError(CheckpointError):
    """A readable checkpoint was written under another configuration (or other data) than the
    run that wants to resume it: the run must start again, the checkpoint itself is fine."""


class TrainingError(RuntimeError):
    """Training cannot go on (e.g. a non-finite loss); the last good checkpoint is kept."""


class LockError(RuntimeError):
    """Another process holds the lock of a directory this one would write (a second writer is
    refused at once); the message names the directory and the holder's PID."""
