"""The project's hypothesis strategies, for the tests: a re-export of `town_fuzz.strategies`.

The strategies are public (users test their own builds with them); this module keeps the
`tests.strategies` import path that the test suite uses.
"""

from __future__ import annotations

from town_fuzz.strategies import *  # noqa: F403
from town_fuzz.strategies import __all__ as __all__
