"""R2R's sequence-to-sequence agent (Anderson et al. 2018), "student forcing" in the paper's tables 3 and 5.

An LSTM encodes the instruction's tokens; an LSTM decoder reads, at every step,
the embedding of the previous action and the visual feature of the current node
(the fixed sector encoding of :mod:`navigation.agents.episodes`, with the node's
road sectors), attends over the encoder's states (Luong's dot attention, as
R2R's ``AttnDecoderLSTM``) and scores the nine actions. Student forcing: the
next action is sampled from the agent's own distribution, and the loss is the
cross-entropy towards the teacher action at the node it reached.

This module imports torch; only :mod:`navigation.agents.train` imports it.
"""

from __future__ import annotations

import numpy as np
import torch  # noqa: TID253  (the agents' torch side: loaded only by navigation.agents.train, when a command runs)
from torch import nn  # noqa: TID253  (the same)

from ..env import STOP
from .config import Seq2SeqConfig
from .episodes import START_ACTION, Walks

N_ACTIONS = STOP + 1
#: The teacher heads for the route's end (R2R), not for each landmark in turn.
LANDMARK_GOALS = False


def build(cfg: Seq2SeqConfig, vocab_size: int, inputs) -> Seq2Seq:
    """Return a fresh agent for ``inputs`` (:class:`navigation.agents.train.Inputs`)."""
    width = inputs.sector_visual(np.zeros(1, dtype=np.int64), np.zeros(1)).shape[1]
    return Seq2Seq(cfg, vocab_size, width)


class Seq2Seq(nn.Module):
    """The encoder-decoder; ``visual_dim`` is the width of one step's visual feature."""

    def __init__(self, cfg: Seq2SeqConfig, vocab_size: int, visual_dim: int):
        super().__init__()
        e, h = cfg.embed_dim, cfg.hidden_dim
        self.embed = nn.Embedding(vocab_size, e, padding_idx=0)
        self.encoder = nn.LSTM(e, h, batch_first=True)
        self.init_h = nn.Linear(h, h)
        self.action_embed = nn.Embedding(START_ACTION + 1, cfg.action_dim)
        self.visual = nn.Linear(visual_dim, e)
        self.decoder = nn.LSTMCell(cfg.action_dim + e, h)
        self.attn_in = nn.Linear(h, h, bias=False)
        self.attn_out = nn.Linear(2 * h, h, bias=False)
        self.logits = nn.Linear(h, N_ACTIONS)
        self.drop = nn.Dropout(cfg.dropout)

    def encode(self, tokens: torch.Tensor, lengths: torch.Tensor):
        """Return the encoder states (B, L, H), their mask (B, L) and the decoder's first state."""
        from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

        x = self.drop(self.embed(tokens))  # (B, L, E)
        packed = pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
        out, (h, c) = self.encoder(packed)
        ctx, _ = pad_packed_sequence(out, batch_first=True, total_length=tokens.shape[1])  # (B, L, H)
        mask = tokens != 0
        h0 = torch.tanh(self.init_h(h[-1]))  # (B, H)
        return ctx, mask, (h0, c[-1])

    def step(self, prev_action: torch.Tensor, visual: torch.Tensor, state, ctx: torch.Tensor, mask: torch.Tensor):
        """One decoder step; return the action logits (B, 9) and the new state."""
        x = torch.cat([self.action_embed(prev_action), torch.relu(self.visual(visual))], dim=1)
        h, c = self.decoder(self.drop(x), state)
        scores = torch.bmm(ctx, self.attn_in(h).unsqueeze(2)).squeeze(2)  # (B, L)
        alpha = torch.softmax(scores.masked_fill(~mask, float("-inf")), dim=1)
        weighted = torch.bmm(alpha.unsqueeze(1), ctx).squeeze(1)  # (B, H)
        h_tilde = torch.tanh(self.attn_out(torch.cat([weighted, h], dim=1)))
        return self.logits(self.drop(h_tilde)), (h, c)


def choose(logits: torch.Tensor, *, sample: bool, generator: torch.Generator | None) -> np.ndarray:
    """Return the next actions: sampled from the softmax (student forcing) or the arg-max (greedy)."""
    if sample:
        probs = torch.softmax(logits.detach().float().cpu(), dim=1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(1).numpy()
    return logits.detach().argmax(dim=1).cpu().numpy()


def rollout(model: Seq2Seq, batch: dict, walks: Walks, inputs, *, cfg: Seq2SeqConfig, train: bool,
            generator: torch.Generator | None = None) -> dict:
    """Walk a batch; return ``{"loss": mean CE per decision (train only), "steps": decisions made}``.

    ``batch`` holds ``tokens`` (B, L) and ``lengths`` (B,); ``inputs`` gives the visual features.
    """
    feedback = cfg.feedback
    device = batch["tokens"].device
    ctx, mask, state = model.encode(batch["tokens"], batch["lengths"])
    prev = torch.full((len(walks),), START_ACTION, dtype=torch.int64, device=device)
    losses, steps = [], 0
    ce = nn.CrossEntropyLoss(ignore_index=-100, reduction="sum")
    while not walks.done.all():
        visual = torch.from_numpy(inputs.sector_visual(walks.nodes, walks.headings)).to(device)
        logits, state = model.step(prev, visual, state, ctx, mask)
        active = ~walks.done
        steps += int(active.sum())
        if train:
            target = torch.from_numpy(walks.teacher()).to(device)
            losses.append(ce(logits, target))
            actions = target.cpu().numpy() if feedback == "teacher" else choose(logits, sample=True,
                                                                                generator=generator)
        else:
            actions = choose(logits, sample=False, generator=None)
        actions = np.where(active, actions, STOP)
        walks.step(actions)
        prev = torch.from_numpy(actions.astype(np.int64)).to(device)
    loss = torch.stack(losses).sum() / max(steps, 1) if losses else None
    return {"loss": loss, "steps": steps}
