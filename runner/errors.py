"""Errors of the train package (one module that everything else imports, so imports stay one-way)."""

from __future__ import annotations

from funnel_env.errors import ParamError

__all__ = ["CheckpointError", "LegacyFormatError", "UserPolicyError"]


class CheckpointError(ValueError):
    """A saved agent or checkpoint is missing, corrupt or does not fit the environment (the message names the file)."""


class LegacyFormatError(CheckpointError):
    """A saved agent, checkpoint or attacker in a pickled format (stable-baselines3's own ``.zip``, a VecNormalize
    ``.pkl``): refused without reading it, since unpickling can run code. The message names the file;
    :attr:`path` is it. A user who trusts the file converts it once (:func:`train.convert.convert_agent`)."""

    def __init__(self, message: str, path: object = None) -> None:
        super().__init__(message)
        self.path = path


class UserPolicyError(ParamError):
    """A user policy's ``predict`` raised; the user's exception is the ``__cause__`` (its traceback is the one to
    read: ``funnel-arm --debug`` shows it). A :class:`~funnel_env.errors.ParamError` of the parameter that named
    the policy (``factory``)."""
