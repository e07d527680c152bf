"""One batch of instructions as tensors: the token ids, their classes and their (L^j, D^j) pair indices."""

from __future__ import annotations

import numpy as np
import torch  # noqa: TID253  (the agents' torch side: loaded only by navigation.agents.train, when a command runs)

from .episodes import Vocab, segment_ids, token_labels


def encode_batch(records, vocab: Vocab, max_tokens: int, device) -> dict:
    """Return the padded token tensors of a batch: ``tokens``, ``lengths``, ``labels`` (token classes), ``segments``."""
    seqs = [vocab.encode(r, max_tokens) for r in records]
    labels = [token_labels(r, max_tokens) for r in records]
    n = max(len(s) for s in seqs)
    tokens = np.zeros((len(seqs), n), dtype=np.int64)
    lab = np.full((len(seqs), n), -100, dtype=np.int64)
    seg = np.zeros((len(seqs), n), dtype=np.int64)
    for i, (s, c) in enumerate(zip(seqs, labels)):
        tokens[i, : len(s)] = s
        lab[i, : len(c)] = c
        seg[i, : len(c)] = segment_ids(c)
    return {"tokens": torch.from_numpy(tokens).to(device), "labels": torch.from_numpy(lab).to(device),
            "segments": torch.from_numpy(seg).to(device), "lengths": torch.tensor([len(s) for s in seqs]),
            "records": records}
