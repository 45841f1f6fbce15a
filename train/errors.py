"""Errors of the train package (one module that everything else imports, so imports stay one-way)."""

from __future__ import annotations

__all__ = ["CheckpointError", "UserPolicyError"]


class CheckpointError(ValueError):
    """A saved agent or checkpoint is missing, corrupt or does not fit the environment (the message names the file)."""


class UserPolicyError(ValueError):
    """A user policy's ``predict`` raised; the user's exception is the ``__cause__`` (its traceback is the one to
    read: ``funnel-arm --debug`` shows it)."""
