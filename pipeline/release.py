"""Compatibility name: the release reader (``NavigationDataset`` and ``collate_routes`` still import torch lazily) moved to :mod:`navigation.release`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation.release` (the same module object), so every old import,
attribute and monkeypatch keeps working.
"""

import sys

import navigation.release

sys.modules[__name__] = navigation.release
