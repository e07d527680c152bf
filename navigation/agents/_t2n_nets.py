"""The networks of the paper's agent (section 4), each trained from scratch; :mod:`.talk2nav` wires them.

This module imports torch; only :mod:`navigation.agents.talk2nav` imports it.
"""

from __future__ import annotations

import math

import torch  # noqa: TID253  (the agents' torch side: loaded only by navigation.agents.train, when a command runs)
from torch import nn  # noqa: TID253  (the same)

from ..env import N_MOVES
from .config import Talk2NavConfig


class TokenClassifier(nn.Module):
    """The language module's stand-in for BERT: a small transformer encoder labelling each token landmark/direction."""

    def __init__(self, cfg: Talk2NavConfig, vocab_size: int):
        super().__init__()
        d = cfg.embed_dim
        self.embed = nn.Embedding(vocab_size, d, padding_idx=0)
        self.pos = nn.Embedding(cfg.max_tokens, d)
        layer = nn.TransformerEncoderLayer(d, cfg.lang_heads, 2 * d, dropout=cfg.dropout, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.lang_layers, enable_nested_tensor=False)
        self.head = nn.Linear(d, 2)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """Return the token-class logits (B, L, 2)."""
        pos = torch.arange(tokens.shape[1], device=tokens.device)
        x = self.embed(tokens) + self.pos(pos)[None]
        return self.head(self.encoder(x, src_key_padding_mask=tokens == 0))


def _conv_blocks(channels, in_ch: int) -> nn.Sequential:
    """SphereNet-style blocks: 5x5 conv (stride 1), then 3x3/2 max-pool and ReLU (paper, "Network details")."""
    layers = []
    for c in channels:
        layers += [nn.Conv2d(in_ch, c, 5, stride=1, padding=2), nn.MaxPool2d(3, stride=2, padding=1), nn.ReLU()]
        in_ch = c
    return nn.Sequential(*layers)


class ViewCNN(nn.Module):
    """psi_1: five conv blocks (32/64/128/256/128) and a fully-connected layer to a ``embed_dim`` feature."""

    def __init__(self, cfg: Talk2NavConfig):
        super().__init__()
        self.blocks = _conv_blocks(cfg.cnn_channels, 3)
        h, w = cfg.image_hw
        for _ in cfg.cnn_channels:
            h, w = (h + 1) // 2, (w + 1) // 2
        self.fc = nn.Linear(cfg.cnn_channels[-1] * h * w, cfg.embed_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, embed_dim)."""
        return torch.relu(self.fc(self.blocks(images).flatten(1)))


class PretextHead(nn.Module):
    """The bearing pretext task: from two views, regress (sin, cos) of the heading change and of the joining line."""

    def __init__(self, d: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2 * d, d), nn.ReLU(), nn.Linear(d, 4))

    def forward(self, fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(torch.cat([fa, fb], dim=1)))  # (B, 4)


class MemoryCNN(nn.Module):
    """psi_2: a small CNN over the memory image (path and marker channels), its scale appended (section 4.1.3)."""

    def __init__(self, cfg: Talk2NavConfig):
        super().__init__()
        chans = cfg.memory_cnn_channels
        self.blocks = _conv_blocks(chans, 2)
        s = cfg.memory_px
        for _ in chans:
            s = (s + 1) // 2
        self.fc = nn.Linear(chans[-1] * s * s, cfg.embed_dim - 1)

    def forward(self, memory: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """(B, 2, S, S), (B,) metres per pixel -> (B, embed_dim): the feature, then log(scale / 5 m)."""
        f = torch.relu(self.fc(self.blocks(memory).flatten(1)))
        return torch.cat([f, torch.log(scale / 5.0).unsqueeze(1)], dim=1)


class Captioner(nn.Module):
    """A matching module: a transformer captioning decoder scoring a description given one image feature.

    The score is the mean log-probability of the description's words (the
    paper's "averaged generative probability over all words", in log form).
    """

    def __init__(self, cfg: Talk2NavConfig, vocab_size: int):
        super().__init__()
        d = cfg.embed_dim
        self.embed = nn.Embedding(vocab_size, d, padding_idx=0)
        self.pos = nn.Embedding(cfg.max_tokens + 1, d)
        self.image = nn.Linear(d, d)
        layer = nn.TransformerDecoderLayer(d, cfg.match_heads, 2 * d, dropout=cfg.dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.match_layers)
        self.out = nn.Linear(d, vocab_size)

    def forward(self, feature: torch.Tensor, words: torch.Tensor) -> torch.Tensor:
        """Return the mean log-probability (B,) of ``words`` (B, L; 0 = padding) given ``feature`` (B, d)."""
        b, n = words.shape
        bos = torch.zeros(b, 1, dtype=words.dtype, device=words.device)
        inp = torch.cat([bos, words[:, :-1]], dim=1)  # shifted right; position 0 is the image's start token
        x = self.embed(inp) + self.pos(torch.arange(n, device=words.device))[None]
        causal = torch.triu(torch.ones(n, n, dtype=torch.bool, device=words.device), diagonal=1)  # True = hidden
        mem = self.image(feature).unsqueeze(1)  # (B, 1, d): the image as the decoder's one memory token
        h = self.decoder(x, mem, tgt_mask=causal, tgt_key_padding_mask=inp == 0)
        h = h.masked_fill(torch.isnan(h), 0.0)
        logp = torch.log_softmax(self.out(h), dim=2).gather(2, words.unsqueeze(2)).squeeze(2)  # (B, L)
        keep = (words != 0).float()
        return (logp * keep).sum(1) / keep.sum(1).clamp(min=1.0)


#: Width of each discriminative match vector the controller reads (view x landmark, memory x direction).
MATCH_KEYS = 16


class Controller(nn.Module):
    """The indicator controller phi: an LSTM whose halting unit fires when the aimed landmark is reached.

    It is ACT's halting unit with one ponder step per node (Graves 2016): the
    sigmoid of the hidden state is the probability that the aimed landmark is
    reached. It reads the matching scores s_t (the paper's input), the node's
    road sectors, the distance walked since the latest landmark and, with the
    matching modules, two discriminative match vectors (tanh(W v) * tanh(W' L-bar)
    and the same of the memory and D-bar; the paper's "Disc." matching, table 7):
    the generative scores of captioners trained from scratch on a small release
    barely tell a landmark from its neighbours. Without the matching modules
    (ablation) it reads only the roads and the distance.
    """

    def __init__(self, cfg: Talk2NavConfig):
        super().__init__()
        d, k = cfg.embed_dim, MATCH_KEYS
        self.keys = nn.ModuleDict()
        if cfg.use_matching:
            self.keys["view"], self.keys["landmark"] = nn.Linear(d, k), nn.Linear(d, k)
            if cfg.use_memory:
                self.keys["memory"], self.keys["direction"] = nn.Linear(d, k), nn.Linear(d, k)
        self.use_scores = cfg.use_matching
        in_dim = (2 if cfg.use_matching else 0) + N_MOVES + 1 + k * (len(self.keys) // 2)
        self.hidden = controller_width(cfg)
        self.cell = nn.LSTMCell(in_dim, self.hidden)
        self.halt = nn.Linear(self.hidden, 1)

    def forward(self, scores, roads, walked, v, l_bar, mf, d_bar, state):  # noqa: PLR0913  (the inputs of phi, by name)
        """Return the halting logits (B,) and the new state; ``walked`` is log(1 + metres since the landmark / 25)."""
        parts = ([scores] if self.use_scores else []) + [roads, walked.unsqueeze(1)]
        if "view" in self.keys:
            parts.append(torch.tanh(self.keys["view"](v)) * torch.tanh(self.keys["landmark"](l_bar)))
        if "memory" in self.keys:
            parts.append(torch.tanh(self.keys["memory"](mf)) * torch.tanh(self.keys["direction"](d_bar)))
        h, c = self.cell(torch.cat(parts, 1), state)
        return self.halt(h).squeeze(1), (h, c)  # logits (B,)


def controller_width(cfg: Talk2NavConfig) -> int:
    return cfg.hidden_dim // 4 or 8


class ActionModule(nn.Module):
    """Two action distributions (view + landmark, memory + direction) fused with weights from the scores (eq. a_t).

    Without memory (ablation) there is only a^e; without the matching modules the
    two are averaged with equal weights (there are no scores to weigh them by).
    """

    def __init__(self, cfg: Talk2NavConfig):
        super().__init__()
        d, extra = cfg.embed_dim, (N_MOVES if cfg.road_mask else 0) + 1  # the road sectors, the distance walked
        extra += controller_width(cfg) if cfg.recurrent_actions else 0  # the controller's LSTM state
        self.view_head = nn.Sequential(nn.Linear(2 * d + extra, cfg.hidden_dim), nn.ReLU(),
                                       nn.Linear(cfg.hidden_dim, N_MOVES))
        self.memory_head = nn.Sequential(nn.Linear(2 * d + extra, cfg.hidden_dim), nn.ReLU(),
                                         nn.Linear(cfg.hidden_dim, N_MOVES)) if cfg.use_memory else None
        self.weights = nn.Sequential(nn.Linear(2, 16), nn.ReLU(), nn.Linear(16, 2)) \
            if cfg.use_memory and cfg.use_matching else None
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, view_in: torch.Tensor, memory_in: torch.Tensor | None, scores: torch.Tensor) -> torch.Tensor:
        """Return log a_t (B, 8): the weighted average of a^e and a^m, weights w_t = softplus(FC(s_t))."""
        a_e = torch.softmax(self.view_head(self.drop(view_in)), dim=1)
        if memory_in is None or self.memory_head is None:
            return torch.log(a_e.clamp(min=1e-8))
        a_m = torch.softmax(self.memory_head(self.drop(memory_in)), dim=1)
        if self.weights is None:
            return torch.log((0.5 * (a_e + a_m)).clamp(min=1e-8))
        w = nn.functional.softplus(self.weights(scores)) + 1e-4  # (B, 2), positive
        a = (w[:, :1] * a_e + w[:, 1:] * a_m) / w.sum(1, keepdim=True)
        return torch.log(a.clamp(min=1e-8))


def attention_weights(eta: torch.Tensor, n_segments: torch.Tensor, j_max: int) -> torch.Tensor:
    """Return e^{-|eta_t - j|} (B, J) over each instruction's segments (paper eqs. 2-3), zero past its last one."""
    j = torch.arange(j_max, device=eta.device, dtype=torch.float32)[None]  # (1, J)
    w = torch.exp(-(eta.float()[:, None] - j).abs())
    return w * (j < n_segments[:, None]).float()


def angle_targets(delta_deg: torch.Tensor) -> torch.Tensor:
    """(B, k) degrees -> (B, 2k) as (sin, cos) pairs: a regression target without the wrap at 360."""
    r = delta_deg * (math.pi / 180.0)
    return torch.cat([torch.sin(r), torch.cos(r)], dim=1)
