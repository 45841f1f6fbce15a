"""The one error type of a bad parameter value, raised by every layer and translated by the command line.

The library names its parameters; only the command line knows flags. A function that refuses a value raises
:class:`ParamError` with the parameter's name and a message template in which ``{param}`` stands for it; the
command line (``funnel_arm.cli``) prints the same message with the flag in its place::

    raise ParamError("episodes", f"{{param}} must be an integer in [1, {MAX_EPISODES}], got {n!r}")
    # Python: "episodes must be an integer in [1, 10000], got 0"
    # funnel-arm evaluate: "--episodes must be an integer in [1, 10000], got 0"

Standard library only.
"""

from __future__ import annotations

__all__ = ["PARAM", "ParamError"]

PARAM = "{param}"
"""The placeholder of the parameter's name in a :class:`ParamError` template."""


class ParamError(ValueError):
    """A bad value of the parameter :attr:`param`; ``str()`` is the message naming the parameter.

    Parameters
    ----------
    param : str
        The parameter's name, as the function's signature spells it (``"episodes"``, ``"env_kwargs"``).
    template : str
        The message, with :data:`PARAM` where the parameter's name goes (no placeholder: the name is put in
        front, ``"{param}: " + template``).
    """

    def __init__(self, param: str, template: str) -> None:
        self.param = param
        self.template = template if PARAM in template else f"{PARAM}: {template}"
        super().__init__(self.naming(param))

    def naming(self, name: str) -> str:
        """The message with ``name`` (e.g. a command-line flag) in place of the parameter's name."""
        return self.template.replace(PARAM, name)

    def __reduce__(self) -> tuple[type[ParamError], tuple[str, str]]:  # survives a process pool or Ray
        return (type(self), (self.param, self.template))
