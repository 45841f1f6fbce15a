"""The one error type of a bad parameter value, raised by every layer and translated by the command line.

The library names its parameters; only the command line knows flags. A function that refuses a value raises
:class:`ParamError` with the parameter's name and a message template in which ``{param}`` stands for it; the
command line (``funnel_arm.cli``) prints the same message with the flag in its place::

    raise ParamError("episodes", f"{{param}} must be an integer in [1, {MAX_EPISODES}], got {n!r}")
    # Python: "episodes must be an integer in [1, 10000], got 0"
    # funnel-arm evaluate: "--episodes must be an integer in [1, 10000], got 0"

A message about a combination names the other parameters as ``{param:NAME}``; they are translated the same way::

    raise ParamError("policies", "nothing to compare: {param} and {param:agents} are both empty")
    # Python: "nothing to compare: policies and agents are both empty"
    # funnel-arm compare: "nothing to compare: --policies and --agents are both empty"

Standard library only.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

__all__ = ["PARAM", "ParamError"]

PARAM = "{param}"
"""The placeholder of the parameter's name in a :class:`ParamError` template."""

_OTHER = re.compile(r"\{param:([A-Za-z_][A-Za-z0-9_]*)\}")
"""The placeholder of another parameter's name: ``{param:NAME}``."""


class ParamError(ValueError):
    """A bad value of the parameter :attr:`param`; ``str()`` is the message naming the parameter.

    Parameters
    ----------
    param : str
        The parameter's name, as the function's signature spells it (``"episodes"``, ``"env_kwargs"``).
    template : str
        The message, with :data:`PARAM` where the parameter's name goes (no placeholder: the name is put in
        front, ``"{param}: " + template``), and ``{param:NAME}`` where another parameter's name goes.
    """

    def __init__(self, param: str, template: str) -> None:
        self.param = param
        self.template = template if PARAM in template else f"{PARAM}: {template}"
        super().__init__(self.naming(param))

    @property
    def others(self) -> list[str]:
        """The other parameters that the message names (``{param:NAME}``), in order."""
        return _OTHER.findall(self.template)

    def naming(self, name: str, others: Mapping[str, str] | None = None) -> str:
        """The message with ``name`` (e.g. a command-line flag) in place of the parameter's name, and each other
        parameter's name (``{param:NAME}``) replaced by ``others[NAME]`` (default: ``NAME``)."""
        text = _OTHER.sub(lambda m: (others or {}).get(m.group(1), m.group(1)), self.template)
        return text.replace(PARAM, name)

    def renamed(self, param: str) -> ParamError:
        """The same error naming ``param`` instead: how a caller tells it about its own parameter.

        ``raise exc.renamed("out") from None`` in a function whose ``out`` it passed on as another name.
        """
        return type(self)(param, self.template)

    def __reduce__(self) -> tuple[type[ParamError], tuple[str, str]]:  # survives a process pool or Ray
        return (type(self), (self.param, self.template))
