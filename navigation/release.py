"""Read a release into typed records, and serve it to PyTorch models.

>>> from navigation.release import load_release, NavigationDataset
>>> rel = load_release("data/helsinki/release/v1")
>>> rel.records("train")[0].segments[0].landmark          # T(X) pair 1
>>> ds = NavigationDataset(rel, "train", level=2, load_images=True)
>>> item = ds[0]; item["actions"], item["memory"].shape      # (T,), (J, 3, 200, 200)

``level`` is 4 (the full routes), 1, 2 or 3 (the difficulty sub-routes of
paper section 5) or ``"all"`` (the mixed set: levels 1-4). Action targets
follow the paper's action space (:mod:`navigation.env`): 0..7 = move towards
``i * 45`` degrees (+-22.5, 0 = north, clockwise), 8 = stop at the end.

Reading records needs numpy and pyarrow only (the reader is
:mod:`navigation._records`, public here). :class:`NavigationDataset` and
:func:`collate_routes` live in :mod:`navigation.dataset`, which imports torch;
they are importable from here too, and torch is imported only when one of
them is first asked for, so ``import navigation.release`` works without torch.
(``navigation.release`` is the old name of this module and still works.)
"""

from __future__ import annotations

from ._records import (
    LEVELS,
    SPLITS,
    VIEWS,
    Instruction,
    Landmark,
    MemoryRef,
    Release,
    RouteRecord,
    Segment,
    load_release,
    panoid_nodes,
)

__all__ = ["LEVELS", "SPLITS", "VIEWS", "Instruction", "Landmark", "MemoryRef", "Release", "RouteRecord", "Segment",
           "load_release", "panoid_nodes"]

#: The torch-only names, served from navigation.dataset on first use (PEP 562).
_TORCH_NAMES = ("NavigationDataset", "collate_routes")


def __getattr__(name: str):
    if name in _TORCH_NAMES:
        from . import dataset  # noqa: PLC0415  (it imports torch, which loads only when a torch name is asked for)

        return getattr(dataset, name)
    msg = f"module {__name__!r} has no attribute {name!r}"
    raise AttributeError(msg)


def __dir__():
    return sorted([*globals(), *_TORCH_NAMES])
