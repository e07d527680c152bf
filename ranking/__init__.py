"""Landmark mining's learned part (paper section 3.2.1): preference pairs to a scorer.

The modules, in the order data flows through them:

- ``pairs``: sample "which is the better landmark?" image pairs for the crowd
  (``python -m pipeline pairs``) -> ``pairs/tasks.jsonl``;
- ``simulate``: the labelled simulated crowd that answers them offline
  (``python -m pipeline simulate-rank``) -> ``crowd/judgements.jsonl``;
- ``model``: the Siamese ranker (the paper's small CNN, or ResNet-101) and the
  Huber rank loss;
- ``train``: fit the ranker from judgements (``python -m pipeline ranker``) ->
  ``ranker/model.pt``, ``metrics.json``, ``curve.png``;
- ``score``: score every indexed view, cached by image and model hash
  (``ranking.score.scores_for``) -> ``ranker/scores.parquet``.

Beside them: ``config`` holds every setting's dataclass and default, ``cli``
the stages' command-line options (``ranking.cli.pairs``, ``.simulate``,
``.train``), which load the stage only when it runs.

``model``, ``train`` and ``score`` import torch, so every module here is loaded
on first use (``ranking.pairs`` or ``from ranking import pairs``) rather than
by ``import ranking``: ``python -m pipeline <stage> --help`` stays fast.
"""

import importlib

__all__ = ["config", "model", "pairs", "score", "simulate", "train"]


def __getattr__(name):
    if name in __all__:
        return importlib.import_module(f".{name}", __name__)
    msg = f"module {__name__!r} has no attribute {name!r}"
    raise AttributeError(msg)
