"""Progress bars: tqdm when it is installed (the pipeline extra), else a silent pass-through."""

from __future__ import annotations

import os


def bar(iterable=None, *, disable: bool = False, **kwargs):
    """Wrap ``iterable`` in a tqdm bar (off with ``disable`` or ``TQDM_DISABLE``); without tqdm, return it."""
    try:
        from tqdm import tqdm  # noqa: PLC0415  (optional: the pipeline extra has it, the torch extra alone does not)
    except ImportError:
        return _Silent(iterable)
    return tqdm(iterable, disable=disable or bool(os.environ.get("TQDM_DISABLE")), leave=False, **kwargs)


class _Silent:
    def __init__(self, iterable):
        self.iterable = iterable

    def __iter__(self):
        return iter(self.iterable if self.iterable is not None else ())

    def set_postfix(self, *args, **kwargs):
        pass

    def update(self, n: int = 1):
        pass

    def close(self):
        pass
