"""Compatibility name: the evaluator (and the ``python -m pipeline evaluate`` stage) moved to :mod:`navigation.evaluate`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation.evaluate` (the same module object), so every old import,
attribute and monkeypatch keeps working.
"""

import sys

import navigation.evaluate

sys.modules[__name__] = navigation.evaluate
