"""Benchmarks that print figures (``python -m benchmarks.NAME``; some also as ``funnel-arm bench*``).

Importing the package imports :mod:`funnel_env` first, which pins the numerics
(:mod:`funnel_env.numerics`) before a benchmark loads numpy or torch; each report starts with a line
saying whether they are pinned (``FUNNEL_ARM_NATIVE_MATH=1`` times the native code paths).
"""

import funnel_env  # noqa: F401  # first: it pins the numerics before numpy and torch load
