"""The paper's agent (section 4), component by component, trained from scratch on a release.

- **Language** (4.1.1): a transformer token classifier (:class:`TokenClassifier`,
  the stand-in for BERT, which cannot be downloaded here) is trained first on
  the release's token labels (``instruction.token_classes``: 0 landmark, 1
  direction); its accuracy is reported beside the paper's 91.4 %. Its labels
  group the tokens into the pairs T(X) = ((L^1, D^1), ...) (:func:`segment_ids`);
  an encoder LSTM over the tokens gives each segment's feature (the mean of its
  tokens' states). ``--text-weights DIR`` puts a local BERT folder in place of
  the classifier (:mod:`navigation.agents._weights`; needs ``transformers``).
- **Attention** (eqs. 2-3): L-bar and D-bar are the segments weighted by
  e^{-|eta_t - j|}, eta_0 = the first pair.
- **Visual features**: the SphereNet-style CNN of "Network details" (five 5x5
  conv blocks, 3x3/2 max-pool, ReLU, then a fully-connected layer) on the
  panorama thumbnail turned to the agent's heading. It is pre-trained on the
  paper's pretext task (two neighbouring, overlapping panoramas at random
  headings: regress the heading difference and the bearing of the line joining
  them relative to the second heading, as sin/cos), then frozen; its features
  are cached per node and 45-degree heading. ``--visual-weights FILE`` puts a
  local ResNet state dict (frozen) in place of the conv blocks.
- **Memory** (4.1.3): the write module of :mod:`navigation.memory` (200 px,
  5 m/px, grown with a 10 px margin) draws the path walked since the latest
  landmark; it is reduced to a path and a marker channel of ``memory_px`` and
  read by its own CNN, with log(scale) appended.
- **Matching** (4.1.4): two transformer captioning decoders score the attended
  landmark description given the view and the attended directional instruction
  given the memory (mean log-probability of the words). They are pre-trained
  on the training split's landmark views and ground-truth memory images
  (:class:`navigation.dataset.NavigationDataset`'s ``memory``) with their
  segments, then fine-tuned at ``finetune_lr_scale`` x lr, from their matching
  losses only: the scores reach the controller and the fusion detached.
- **Indicator controller**: an LSTM whose halting unit fires when the aimed
  landmark is reached (ACT's halting unit, one ponder step a node); a firing
  advances eta and resets the memory, and the firing at the last pair is the
  stop (the paper's implicit stop). It reads the scores and, beyond the paper,
  the road sectors, the distance walked since the landmark and two
  discriminative match vectors (:class:`~navigation.agents._t2n_nets.Controller`).
- **Action module** (eq. a_t): a^e from (view, L-bar), a^m from (memory, D-bar)
  (with the node's road sectors), fused with positive weights learned from the scores.
- **Losses** (eq. 5): the action cross-entropy towards the next landmark, the two
  matching losses at the landmarks, and the weighted BCE of the controller.

During training eta follows the landmarks the agent actually reaches (the
teacher's), so the controller learns from its labels; at a landmark the teacher
turns to the next one, and an episode ends at the route's end or its budget; at
inference eta is the controller's.

Ablations (paper table 6; ``python -m navigation train --ablate``): an ablated
module is not built (no parameters) and its input is never computed.
``use_memory=False``: no memory image, memory CNN, direction captioner or a^m;
``use_matching=False``: no captioners and no match vectors (the controller reads
the roads and the distance, a^e and a^m are averaged evenly);
``use_segments=False``: no token classifier, one pair whose landmark and
direction parts are both the whole text.

Where this differs from the paper: the language model is a small transformer
trained from scratch unless a local BERT is given; the view CNN is frozen
after its pretext training (features cached per 45-degree heading), not
fine-tuned; the memory CNN is a small 4-block CNN, not a ResNet-101; the
captioners score the segment at eta (where the attention peaks: eta moves in
whole steps) rather than a soft mixture of words; the controller ponders once
per node and reads more than the scores (above); the road sectors of the node
(``road_mask``) and the distance walked since the landmark are extra inputs of
the action heads.
"""

from __future__ import annotations

import logging

import numpy as np
import torch  # noqa: TID253  (the agents' torch side: loaded only by navigation.agents.train, when a command runs)
from torch import nn  # noqa: TID253  (the same)

from ..dataset import NavigationDataset
from ..env import STOP
from ..memory import render_memory, xy_from_latlon
from ._batch import encode_batch
from ._progress import bar
from ._t2n_nets import (
    ActionModule,
    Captioner,
    Controller,
    MemoryCNN,
    PretextHead,
    TokenClassifier,
    ViewCNN,
    angle_targets,
    attention_weights,
    controller_width,
)
from ._weights import BertTokenClassifier, ResNetView
from .config import Talk2NavConfig
from .episodes import Walks, roll_thumbnails, segment_ids
from .seq2seq import choose

log = logging.getLogger(__name__)

#: The teacher heads for each landmark in turn (section 4.2), not for the route's end.
LANDMARK_GOALS = True
#: The paper's token-classification accuracy (BERT, section 4.3).
PAPER_TOKEN_ACCURACY = 0.914
#: Learning rate of the pre-training stages (the token classifier, the pretext task, the captioners).
PRETRAIN_LR = 1e-3
#: The token classifier's learning rate and batch (on the demo release: 78.6 % test accuracy after 20 epochs with
#: 2 layers, against 71.3 % at lr 1e-3 with batches of 32).
LANG_LR, LANG_BATCH = 3e-3, 8


class Talk2Nav(nn.Module):
    def __init__(self, cfg: Talk2NavConfig, vocab_size: int):
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        # An ablated module is not built at all (paper table 6): no parameters, no inputs.
        self.classifier = None if not cfg.use_segments else BertTokenClassifier(cfg.text_weights, cfg.max_tokens) \
            if cfg.text_weights else TokenClassifier(cfg, vocab_size)
        self.view_cnn = ResNetView(cfg.visual_weights, d) if cfg.visual_weights else ViewCNN(cfg)
        self.pretext = PretextHead(d)
        self.memory_cnn = MemoryCNN(cfg) if cfg.use_memory else None
        self.embed = nn.Embedding(vocab_size, d, padding_idx=0)
        self.segment_lstm = nn.LSTM(d, d, batch_first=True)
        self.cap_landmark = Captioner(cfg, vocab_size) if cfg.use_matching else None
        self.cap_direction = Captioner(cfg, vocab_size) if cfg.use_matching and cfg.use_memory else None
        self.controller = Controller(cfg)
        self.action = ActionModule(cfg)
        self.views: torch.Tensor | None = None  # (N, 8, d) frozen CNN features per node and heading bin

    # ------------------------------------------------------------------ language

    def labels(self, batch: dict) -> torch.Tensor:
        """Return each token's class (B, L) as the classifier predicts it (eval mode)."""
        with torch.no_grad():
            was = self.classifier.training
            self.classifier.eval()
            out = self.token_logits(batch).argmax(2)
            self.classifier.train(was)
        return out

    def token_logits(self, batch: dict) -> torch.Tensor:
        """Return the classifier's token-class logits (B, L, 2)."""
        return self.classifier(batch if isinstance(self.classifier, BertTokenClassifier) else batch["tokens"])

    def segments(self, batch: dict):
        """Return L^j, D^j (B, J, d), the segment count (B,) and the words of each segment's two parts (B, J, W)."""
        tokens = batch["tokens"]
        if not self.cfg.use_segments:
            return self._one_pair(batch)
        labels = self.labels(batch).masked_fill(tokens == 0, 1)
        lab_np, tok_np = labels.cpu().numpy(), tokens.cpu().numpy()
        seg_np = np.zeros_like(lab_np)
        for i, n in enumerate(batch["lengths"].tolist()):
            seg_np[i, :n] = segment_ids(lab_np[i, :n].tolist())
        nseg = np.array([seg_np[i, : n].max() + 1 for i, n in enumerate(batch["lengths"].tolist())])
        j_max = int(nseg.max())
        states, _ = self.segment_lstm(self.embed(tokens))  # (B, L, d)
        seg = torch.from_numpy(seg_np).to(tokens.device)
        valid = tokens != 0
        onehot = (seg[:, None, :] == torch.arange(j_max, device=tokens.device)[None, :, None]) & valid[:, None, :]
        parts, words = [], []
        for cls in (0, 1):
            m = (onehot & (labels[:, None, :] == cls)).float()  # (B, J, L)
            parts.append(torch.bmm(m / m.sum(2, keepdim=True).clamp(min=1.0), states))  # (B, J, d)
            words.append(_segment_words(tok_np, seg_np, lab_np, cls, j_max, batch["lengths"].tolist()))
        return parts[0], parts[1], torch.from_numpy(nseg).to(tokens.device), \
            [torch.from_numpy(w).to(tokens.device) for w in words]

    def _one_pair(self, batch: dict):
        """Without segmentation (ablation): one pair whose landmark and direction parts are both the whole text."""
        tokens = batch["tokens"]
        states, _ = self.segment_lstm(self.embed(tokens))
        m = (tokens != 0).float()
        whole = ((m[:, :, None] * states).sum(1) / m.sum(1, keepdim=True).clamp(min=1.0))[:, None]  # (B, 1, d)
        words = tokens[:, None, :]  # (B, 1, L)
        return whole, whole, torch.ones(len(tokens), dtype=torch.int64, device=tokens.device), [words, words]


def _segment_words(tokens, seg, labels, cls: int, j_max: int, lengths) -> np.ndarray:
    """Return (B, J, W) the word ids of class ``cls`` in each pair (0 = padding; a pair without any gets UNK)."""
    rows = [[[int(t) for t, s, c in zip(tokens[i, :n], seg[i, :n], labels[i, :n]) if s == j and c == cls] or [1]
             for j in range(j_max)] for i, n in enumerate(lengths)]
    w = max(len(x) for r in rows for x in r)
    out = np.zeros((len(rows), j_max, w), dtype=np.int64)
    for i, r in enumerate(rows):
        for j, x in enumerate(r):
            out[i, j, : len(x)] = x
    return out


def build(cfg: Talk2NavConfig, vocab_size: int, inputs) -> Talk2Nav:
    """Return a fresh agent (its pre-training happens in :func:`pretrain`)."""
    return Talk2Nav(cfg, vocab_size)


def param_groups(model: Talk2Nav, cfg: Talk2NavConfig) -> list[dict]:
    """The optimiser's groups: the pre-trained captioners are fine-tuned at ``finetune_lr_scale`` x lr."""
    tuned = [p for m in (model.cap_landmark, model.cap_direction) if m is not None for p in m.parameters()]
    ids = {id(p) for p in tuned}
    rest = [p for p in model.parameters() if id(p) not in ids and p.requires_grad]
    return [{"params": rest}] + ([{"params": tuned, "lr": cfg.lr * cfg.finetune_lr_scale}] if tuned else [])


# --------------------------------------------------------------------------- inputs of a step


def memory_channels(rgb: np.ndarray, px: int) -> np.ndarray:
    """(..., 200, 200, 3) uint8 memory images -> (..., 2, px, px) float32: the red path and the blue markers."""
    x = rgb.astype(np.float32) / 255.0
    path = np.clip(x[..., 0] - x[..., 1], 0, 1)
    marks = np.clip(x[..., 2] - x[..., 1], 0, 1)
    s, k = rgb.shape[-2], rgb.shape[-2] // px
    both = np.stack([path, marks], axis=-3)  # (..., 2, S, S)
    return both.reshape(*both.shape[:-2], px, k, px, k).mean(axis=(-3, -1)) if k * px == s else both


#: Memory images kept per run (path since the landmark -> reduced image); 2 x 50 x 50 float16 = 10 kB each.
MEMORY_CACHE = 20_000


def render_memories(graph, walks: Walks, starts: np.ndarray, px: int, active: np.ndarray,  # noqa: PLR0913
                    cache: dict | None = None):
    """Draw each active episode's path since ``starts`` (its latest landmark); return (A, 2, px, px), (A,) scale.

    ``cache`` ((px, *path) -> image, scale) skips the drawing of a path already drawn: the
    walks of one run repeat the ground truth's prefixes epoch after epoch.
    """
    idx = np.flatnonzero(active)
    out = np.zeros((len(idx), 2, px, px), dtype=np.float32)
    scale = np.full(len(idx), 5.0, dtype=np.float32)
    for k, i in enumerate(idx):
        path = walks.trajectories[i][starts[i]:]
        key = (px, *path)
        hit = cache.get(key) if cache is not None else None
        if hit is None:
            nodes = np.asarray(path)
            m = render_memory(xy_from_latlon(graph.lat[nodes], graph.lon[nodes]))
            img = m.image  # (S, S) palette: 1 the red path, 2 the blue markers
            f = img.shape[0] // px
            both = np.stack([img == 1, img == 2]).astype(np.float32)  # (2, S, S)
            hit = (both.reshape(2, px, f, px, f).mean(axis=(2, 4)).astype(np.float16), m.scale_m_per_px)
            if cache is not None:
                if len(cache) >= MEMORY_CACHE:
                    cache.pop(next(iter(cache)))  # the oldest
                cache[key] = hit
        out[k], scale[k] = hit
    return out, scale


def view_features(model: Talk2Nav, inputs, nodes: np.ndarray, headings: np.ndarray) -> torch.Tensor:
    bins = np.rint(np.asarray(headings) / 45.0).astype(np.int64) % 8
    return model.views[torch.from_numpy(nodes), torch.from_numpy(bins)]


# --------------------------------------------------------------------------- pre-training


def _train_classifier(model: Talk2Nav, records, inputs, vocab, cfg, device, progress) -> dict:
    if model.classifier is None:  # without segmentation (ablation)
        return {"token_accuracy": {}, "paper_token_accuracy": PAPER_TOKEN_ACCURACY}
    opt = torch.optim.Adam(model.classifier.parameters(), lr=LANG_LR)
    ce = nn.CrossEntropyLoss(ignore_index=-100)
    rng = np.random.default_rng(cfg.seed)
    for _ in bar(range(cfg.lang_epochs), desc="token classifier", unit="epoch", disable=not progress):
        order = rng.permutation(len(records))
        for a in range(0, len(order), LANG_BATCH):
            b = encode_batch([records[i] for i in order[a : a + LANG_BATCH]], vocab, cfg.max_tokens, device)
            loss = ce(model.token_logits(b).flatten(0, 1), b["labels"].flatten())
            opt.zero_grad()
            loss.backward()
            opt.step()
    model.classifier.requires_grad_(False)
    acc = {s: token_accuracy(model, inputs.release.records(s, 4), vocab, cfg, device) for s in ("train", "val", "test")}
    return {"token_accuracy": acc, "paper_token_accuracy": PAPER_TOKEN_ACCURACY}


def token_accuracy(model: Talk2Nav, records, vocab, cfg, device) -> float | None:
    """Return the classifier's token accuracy on ``records`` (None without records)."""
    if not records:
        return None
    right = total = 0
    model.classifier.eval()
    with torch.no_grad():
        for a in range(0, len(records), 32):
            b = encode_batch(records[a : a + 32], vocab, cfg.max_tokens, device)
            pred = model.token_logits(b).argmax(2)
            keep = b["labels"] != -100
            right += int((pred[keep] == b["labels"][keep]).sum())
            total += int(keep.sum())
    return right / max(total, 1)


def _images(thumbs: np.ndarray, nodes: np.ndarray, headings: np.ndarray, device) -> torch.Tensor:
    x = roll_thumbnails(thumbs[nodes], headings)  # (B, H, W, 3)
    return torch.from_numpy(x).to(device).permute(0, 3, 1, 2).float().div_(255.0)


def _pretext(model: Talk2Nav, inputs, cfg, device, progress) -> dict:
    """Pre-train the view CNN on the bearing pretext task over neighbouring panoramas; then freeze it."""
    g = inputs.graph
    u = np.repeat(np.arange(g.n), np.diff(g.indptr))
    ok = inputs.has_pano[u] & inputs.has_pano[g.indices] & (u != g.indices)
    edges = np.flatnonzero(ok)
    rng = np.random.default_rng(cfg.seed + 1)
    params = list(model.view_cnn.parameters()) + list(model.pretext.parameters())
    opt = torch.optim.Adam(params, lr=PRETRAIN_LR)
    losses, err = [], []
    for _ in bar(range(cfg.pretext_epochs if len(edges) else 0), desc="view CNN pretext", unit="epoch",
                 disable=not progress):
        tot = []
        for _ in range(max(cfg.pretext_pairs // cfg.batch_size, 1)):
            k = rng.choice(edges, cfg.batch_size)
            ha, hb = rng.uniform(0, 360, len(k)), rng.uniform(0, 360, len(k))
            a, b = u[k], g.indices[k]
            target = angle_targets(torch.tensor(np.stack([hb - ha, g.bearings[k] - hb], axis=1), dtype=torch.float32))
            pred = model.pretext(model.view_cnn(_images(inputs.thumbs, a, ha, device)),
                                 model.view_cnn(_images(inputs.thumbs, b, hb, device)))
            loss = nn.functional.mse_loss(pred, target.to(device))
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot.append(float(loss.detach()))
            d = torch.atan2(pred[:, 0], pred[:, 2]).detach().cpu().numpy() * 180 / np.pi - (hb - ha)
            err.append(np.abs((d + 180) % 360 - 180).mean())
        losses.append(float(np.mean(tot)))
    model.view_cnn.requires_grad_(False)
    return {"pretext_loss": losses, "pretext_pairs": len(edges),
            "heading_error_deg_last_epoch": float(np.mean(err[-max(cfg.pretext_pairs // cfg.batch_size, 1):]))
            if err else None, "chance_heading_error_deg": 90.0}


def prepare(model: Talk2Nav, inputs, device) -> None:
    """Cache the frozen view CNN's feature of every node at each 45-degree heading (zeros without a panorama)."""
    model.view_cnn.eval()
    nodes = np.flatnonzero(inputs.has_pano)
    views = torch.zeros(inputs.graph.n, 8, model.cfg.embed_dim)
    with torch.no_grad():
        for b in range(8):
            for a in range(0, len(nodes), 64):
                part = nodes[a : a + 64]
                views[torch.from_numpy(part), b] = model.view_cnn(
                    _images(inputs.thumbs, part, np.full(len(part), 45.0 * b), device)).cpu()
    model.views = views.to(device)


def _matching_examples(records, inputs, cfg):
    """Return the landmark views and the ground-truth memory images of the training split, with their segments."""
    full = [r for r in records if r.level == 4] or records
    ds = NavigationDataset(inputs.release, "train", level=4 if full is not records else cfg.level)
    ex = []
    for i, r in enumerate(ds.items):
        item = ds[i]
        mem = memory_channels((item["memory"].permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8), cfg.memory_px)
        for j, lm in enumerate(r.landmarks[: len(mem)]):
            ex.append((i, j, int(lm.node_id), float(r.headings_deg[lm.position]), mem[j],
                       float(item["memory_scale"][j])))
    return ds.items, ex


def _pretrain_matching(model: Talk2Nav, records, inputs, vocab, cfg, device, progress) -> dict:
    """Pre-train the two captioners on (landmark view, landmark words) and (memory image, direction words)."""
    if model.cap_landmark is None:  # without the matching modules (ablation)
        return {"matching_examples": 0}
    items, ex = _matching_examples(records, inputs, cfg)
    if not ex:
        return {"matching_examples": 0}
    with_memory = model.cap_direction is not None
    params = [p for m in (model.cap_landmark, model.cap_direction, model.memory_cnn) if m is not None
              for p in m.parameters()]
    opt = torch.optim.Adam(params, lr=PRETRAIN_LR)
    rng = np.random.default_rng(cfg.seed + 2)
    curve = []
    for _ in bar(range(cfg.match_epochs), desc="matching", unit="epoch", disable=not progress):
        tot = []
        order = rng.permutation(len(ex))
        for a in range(0, len(order), cfg.batch_size):
            part = [ex[k] for k in order[a : a + cfg.batch_size]]
            batch = encode_batch([items[e[0]] for e in part], vocab, cfg.max_tokens, device)
            lw, dw = _gold_segment_words(batch, [e[1] for e in part])
            v = view_features(model, inputs, np.array([e[2] for e in part]), np.array([e[3] for e in part]))
            loss = -model.cap_landmark(v, lw.to(device)).mean()
            if with_memory:
                mf = model.memory_cnn(torch.from_numpy(np.stack([e[4] for e in part])).to(device),
                                      torch.tensor([e[5] for e in part], device=device))
                loss = loss - model.cap_direction(mf, dw.to(device)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot.append(float(loss.detach()))
        curve.append(float(np.mean(tot)))
    return {"matching_examples": len(ex), "matching_loss": curve}


def _gold_segment_words(batch: dict, js: list[int]):
    """Return (B, W) the landmark and direction words of pair ``js[b]`` of each instruction, from the gold labels."""
    tok = batch["tokens"].cpu().numpy()
    lab = batch["labels"].cpu().numpy()
    out = []
    for cls in (0, 1):
        rows = []
        for i, (n, j) in enumerate(zip(batch["lengths"].tolist(), js)):
            seg = segment_ids(lab[i, :n].tolist())
            rows.append([int(t) for t, s, c in zip(tok[i, :n], seg, lab[i, :n]) if s == j and c == cls] or [1])
        w = max(len(r) for r in rows)
        arr = np.zeros((len(rows), w), dtype=np.int64)
        for i, r in enumerate(rows):
            arr[i, : len(r)] = r
        out.append(torch.from_numpy(arr))
    return out


def pretrain(model: Talk2Nav, records, inputs, vocab, cfg: Talk2NavConfig, device, *, progress: bool = False) -> dict:
    """Train the token classifier, the view CNN (pretext) and the captioners, in the paper's order."""
    out = _train_classifier(model, records, inputs, vocab, cfg, device, progress)
    out.update(_pretext(model, inputs, cfg, device, progress))
    prepare(model, inputs, device)
    out.update(_pretrain_matching(model, records, inputs, vocab, cfg, device, progress))
    log.info("talk2nav pre-training: token accuracy %s (paper %.1f%%), pretext heading error %s deg (chance 90)",
             ", ".join(f"{k} {100 * v:.1f}%" for k, v in out["token_accuracy"].items() if v is not None),
             100 * PAPER_TOKEN_ACCURACY, f"{out['heading_error_deg_last_epoch']:.1f}"
             if out.get("heading_error_deg_last_epoch") is not None else "-")
    return out


# --------------------------------------------------------------------------- the walk


def _pick(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, J, ...) at j = idx (B,) -> (B, ...)."""
    return x[torch.arange(len(idx), device=x.device), idx]


def _memory_feature(model: Talk2Nav, inputs, walks: Walks, mem_from: np.ndarray, active: np.ndarray, device):
    """Return psi_2(M_t) with its scale (B, d) of the active episodes (zeros elsewhere); None without memory."""
    if model.memory_cnn is None:
        return None
    cfg = model.cfg
    mem, scale = render_memories(inputs.graph, walks, mem_from, cfg.memory_px, active,
                                 getattr(inputs, "memory_cache", None))
    idx = torch.from_numpy(np.flatnonzero(active)).to(device)
    feats = model.memory_cnn(torch.from_numpy(mem).to(device), torch.from_numpy(scale).to(device))
    return torch.zeros(len(walks), cfg.embed_dim, device=device).index_copy(0, idx, feats)


def _scores(model: Talk2Nav, v, mf, lwords, dwords, eta: torch.Tensor) -> torch.Tensor:
    """Return s_t = (s^1_t, s^2_t) (B, 2): the captioners' scores of the pair at eta (zeros without them)."""
    if model.cap_landmark is None:
        return torch.zeros(len(eta), 2, device=v.device)
    s1 = model.cap_landmark(v, _pick(lwords, eta))
    s2 = model.cap_direction(mf, _pick(dwords, eta)) if model.cap_direction is not None else torch.zeros_like(s1)
    return torch.stack([s1, s2], dim=1)


def rollout(model: Talk2Nav, batch: dict, walks: Walks, inputs, *, cfg: Talk2NavConfig, train: bool,  # noqa: C901, PLR0915  (one step of the paper's agent, section 4, in order)
            generator: torch.Generator | None = None) -> dict:
    """Walk a batch with the paper's agent; in training return the summed losses of eq. 5 per decision.

    The scores s_t reach the controller and the fusion weights detached: the
    captioners learn only from their matching losses (as in their pre-training),
    so the action and ACT losses cannot trade the matching away.
    """
    device = batch["tokens"].device
    L, D, nseg, (lwords, dwords) = model.segments(batch)
    nseg_np = nseg.cpu().numpy()
    b = len(walks)
    last_goal = np.array([len(g) - 1 for g in walks.goals])
    eta = np.zeros(b, dtype=np.int64)
    mem_from = np.zeros(b, dtype=np.int64)  # where the memory image starts: the latest landmark
    mark_m = np.zeros(b)  # the path length walked at the latest landmark
    hid = controller_width(cfg)
    state = (torch.zeros(b, hid, device=device), torch.zeros(b, hid, device=device))
    nll = nn.NLLLoss(ignore_index=-100, reduction="sum")
    pos_weight = torch.tensor(cfg.act_pos_weight, device=device)
    losses = {"action": [], "act": []}
    if model.cap_landmark is not None:
        losses.update(match_landmark=[], match_direction=[])
    steps = n_reached = 0
    while not walks.done.all():
        active = ~walks.done
        nodes, headings = walks.nodes, walks.headings
        if train:  # the teacher's eta: the landmarks reached so far
            eta = np.minimum(walks.goal_index, nseg_np - 1)
        eta_t = torch.from_numpy(eta).to(device)
        w = attention_weights(eta_t, nseg, L.shape[1])  # (B, J)
        l_bar, d_bar = (w[:, :, None] * L).sum(1), (w[:, :, None] * D).sum(1)  # (B, d)
        v = view_features(model, inputs, nodes, headings)
        roads = torch.from_numpy(inputs.roads_at(nodes, headings)).to(device)
        mf = _memory_feature(model, inputs, walks, mem_from, active, device)
        scores = _scores(model, v, mf, lwords, dwords, eta_t)  # (B, 2)
        walked = torch.from_numpy(np.log1p((walks.path_m - mark_m) / 25.0).astype(np.float32)).to(device)
        halt, state = model.controller(scores.detach(), roads, walked, v, l_bar, mf, d_bar, state)
        extra = [roads, walked[:, None]] if cfg.road_mask else [walked[:, None]]
        if cfg.recurrent_actions:
            extra.append(state[0])  # the controller's hidden state: what the walk has seen since the start
        logp = model.action(torch.cat([v, l_bar, *extra], 1),
                            torch.cat([mf, d_bar, *extra], 1) if mf is not None else None, scores.detach())
        steps += int(active.sum())
        if train:
            # The controller's label: the aimed landmark is reached (one past the instruction's last pair is not).
            at = walks.at_goal() & active
            label = at & ((walks.goal_index >= last_goal) | (eta < nseg_np - 1))
            lab_t = torch.from_numpy(label).to(device)
            bce = nn.functional.binary_cross_entropy_with_logits(halt, lab_t.float(), pos_weight=pos_weight,
                                                                 reduction="none")
            losses["act"].append((bce * torch.from_numpy(active).to(device).float()).sum())
            if "match_landmark" in losses and label.any():
                n_reached += int(label.sum())
                losses["match_landmark"].append(-(scores[:, 0] * lab_t.float()).sum())
                losses["match_direction"].append(-(scores[:, 1] * lab_t.float()).sum())
            hit = walks.advance_goals()  # before the teacher: at a landmark the teacher heads for the next one
            mem_from[hit] = [len(walks.trajectories[i]) - 1 for i in np.flatnonzero(hit)]
            mark_m[hit] = walks.path_m[hit]
            target_np = walks.teacher()  # stop only at the route's end
            target = torch.from_numpy(target_np).to(device)
            losses["action"].append(nll(logp, target.masked_fill(target == STOP, -100)))
            actions = target_np if cfg.feedback == "teacher" else choose(logp, sample=True, generator=generator)
            actions = np.where(target_np == STOP, STOP, actions)  # the route's end ends the episode
        else:
            fire = (torch.sigmoid(halt) > cfg.halt_threshold).cpu().numpy() & active
            last = eta >= nseg_np - 1
            actions = np.where(fire & last, STOP, choose(logp, sample=False, generator=None))
            step_on = fire & ~last
            eta = eta + step_on.astype(np.int64)
            mem_from[step_on] = [len(walks.trajectories[i]) - 1 for i in np.flatnonzero(step_on)]
            mark_m[step_on] = walks.path_m[step_on]
        walks.step(np.where(active, actions, STOP))
    if not train:
        return {"loss": None, "steps": steps}
    parts = {k: torch.stack(v).sum() / max(steps if k in ("action", "act") else n_reached, 1) if v else
             torch.zeros((), device=device) for k, v in losses.items()}  # every part, so each epoch has each key
    return {"loss": sum(parts.values()), "steps": steps, "parts": {k: v.detach() for k, v in parts.items()}}
