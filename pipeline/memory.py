"""Compatibility name: the ground-truth memory images (the export writes them, the environment renders them) moved to :mod:`navigation.memory`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation.memory` (the same module object), so every old import,
attribute and monkeypatch keeps working.
"""

import sys

import navigation.memory

sys.modules[__name__] = navigation.memory
