"""The PyTorch side of a release: :class:`NavigationDataset` and :func:`collate_routes`.

>>> from navigation.release import load_release, NavigationDataset   # or from navigation.dataset
>>> ds = NavigationDataset(load_release("data/helsinki/release/v1"), "train", level=2, load_images=True)

This module imports torch; :mod:`navigation.release` does not (it serves these
two names lazily).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch  # noqa: TID253  (this module is the torch extra: navigation.release serves its names on first use)
from torch.utils.data import Dataset  # noqa: TID253  (the base class of NavigationDataset)

from ._records import Release, load_release


def _image_tensor(path: Path | None, size: tuple[int, int] | None) -> torch.Tensor | None:
    from PIL import Image

    if path is None or not path.exists():
        return None
    with Image.open(path) as img:
        img = img.convert("RGB")
        if size is not None:
            img = img.resize(size)
        arr = np.asarray(img, dtype=np.uint8)
    return torch.from_numpy(arr.copy()).permute(2, 0, 1).float().div_(255.0)  # (3, H, W)


class NavigationDataset(Dataset):
    """Routes or sub-routes of one split, as tensors for a VLN model.

    Each item is a dict:

    - ``id``, ``route_id``, ``level``, ``segments`` (list of ``(landmark, direction)``), ``text``;
    - ``nodes`` (T,) int64 and ``pano_ids`` (list of T, None where no imagery);
    - ``views``: a list of T paths (``load_images=False``) or a (T, 3, H, W) float tensor in [0, 1]
      with zeros where an image is missing (``load_images=True``; ``image_size=(W, H)`` resizes);
    - ``memory``: (J, 3, 200, 200) float tensor, the ground-truth memory image at the end of each
      segment, and ``memory_scale`` (J,) metres per pixel;
    - ``actions`` (T,) int64: 0..7 moves (bin of the bearing to the next node), 8 = stop;
    - ``segment_of_step`` (T,) int64: which segment (0-based) each node belongs to (a landmark
      node closes the segment that reaches it);
    - ``memory_steps`` (T, 3, 200, 200), with ``memory_steps=True`` on a release exported with
      ``--memory-steps``: the memory image at every node (the path since the latest landmark).
    """

    def __init__(self, release: Release | str | Path, split: str, *, level: int | str = 4, view: str = "front",
                 load_images: bool = False, image_size: tuple[int, int] | None = None, memory: bool = True,
                 memory_steps: bool = False):
        self.release = release if isinstance(release, Release) else load_release(release)
        self.split, self.level, self.view = split, level, view
        self.load_images, self.image_size, self.memory = load_images, image_size, memory
        self.memory_steps = memory_steps
        self.items = self.release.records(split, level)
        if memory_steps and self.items and not self.items[0].memory[0].steps:
            msg = f"{str(self.release.root)!r} has no per-step memory images; export it with --memory-steps."
            raise ValueError(msg)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        r = self.items[i]
        paths = [self.release.view_path(p, self.view) for p in r.pano_ids]
        if self.load_images:
            imgs = [_image_tensor(p, self.image_size) for p in paths]
            ref = next((x for x in imgs if x is not None), None)
            shape = ref.shape if ref is not None else (3, *(self.image_size[::-1] if self.image_size else (1, 1)))
            views = torch.stack([x if x is not None else torch.zeros(shape) for x in imgs])  # (T, 3, H, W)
        else:
            views = paths
        seg = np.zeros(len(r.nodes), dtype=np.int64)
        for j, (a, b) in enumerate(r.sub_routes):
            seg[a + (1 if j else 0) : b + 1] = j
        item = {
            "id": r.id, "route_id": r.route_id, "level": r.level,
            "segments": [(s.landmark, s.direction) for s in r.segments], "text": r.instruction.text,
            "nodes": torch.tensor(r.nodes, dtype=torch.int64), "pano_ids": list(r.pano_ids), "views": views,
            "actions": torch.tensor(r.actions, dtype=torch.int64), "segment_of_step": torch.from_numpy(seg),
            "headings_deg": torch.tensor(r.headings_deg, dtype=torch.float32),
        }
        if self.memory_steps:
            # The memory the agent holds at each node: step (position - segment start) of its segment.
            steps = [r.memory[j].steps[p - r.sub_routes[j][0]][0] for p, j in enumerate(seg.tolist())]
            # (T, 3, 200, 200)
            item["memory_steps"] = torch.stack([_image_tensor(self.release.root / q, None) for q in steps])
        if self.memory:
            mem = [_image_tensor(self.release.root / m.path, None) for m in r.memory]
            item["memory"] = torch.stack(mem)  # (J, 3, 200, 200)
            item["memory_scale"] = torch.tensor([m.scale_m_per_px for m in r.memory], dtype=torch.float32)
        return item


def collate_routes(batch: list[dict]) -> dict:
    """Batch variable-length items: actions padded with -100 (ignored by cross-entropy), the rest as lists."""
    from torch.nn.utils.rnn import pad_sequence

    out = {k: [b[k] for b in batch] for k in batch[0]}
    out["actions"] = pad_sequence(out["actions"], batch_first=True, padding_value=-100)  # (B, T_max)
    out["nodes"] = pad_sequence(out["nodes"], batch_first=True, padding_value=-1)  # (B, T_max)
    return out
