"""Train the Siamese Huber-rank landmark scorer from preference judgements (``make ranker``).

Input: ``crowd/judgements.jsonl`` (the annotation app's export, or the simulated
crowd's) and the panos folder(s) its images live in. Output in ``--out``:
``model.pt`` (state dict, config, data hash, metrics), ``metrics.json``,
``curve.png`` and, unless ``--no-score``, ``scores.parquet`` for every indexed view.

- Rejected judgements (``review = rejected``) are dropped; ties are excluded
  from the loss and counted in the report.
- The train/validation split is by pair (seeded, ``split = "pair"``), so no
  pair's judgements sit on both sides, or by view (``split = "view"``): whole
  city blocks of views are held out (``ranking.holdout``), a held-out pair has
  both views there, a training pair neither, and a pair across the line is
  dropped (counted). Accuracy is pairwise agreement on held-out pairs (chance 0.5);
  ``n_val_images_in_training`` says how many held-out views training also saw.
- Judgements that all carry a ``group`` (``[pairs] group_size``) are trained on a
  few whole groups per step, each image scored once for all its pairs in the
  step (the same shared-weight Siamese loss, fewer forward passes).
- Early stopping keeps the epoch of best validation accuracy.
- The run is seeded and deterministic on one device: fixed seeds,
  ``torch.use_deterministic_algorithms``, batches drawn in the main process
  from a uint8 image cache decoded once.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from core.errors import ConfigError, InputFileError
from core.io import atomic_path, read_jsonl, sha256_file, write_json
from pipeline.compute import connected, resolve_scheduler
from pipeline.config import REGIONS_DIR, dataclass_from_section, load_region

from ._data import load_image_cache, load_index, quiet, region_of
from ._errors import NoJudgementsError, UnknownImagesError
from .config import RankerConfig, TrainConfig
from .holdout import Holdout, held_out_views
from .model import build_model, huber_rank_loss, load_checkpoint, pick_device, save_checkpoint
from .score import scores_for

__all__ = ["HOW_TO_GET_JUDGEMENTS", "TrainConfig", "TrainingPairs", "configs_for", "data_hash", "fit_from_files",
           "fit_pairs", "load_judgements", "pick_device", "resolve_images", "run", "split_pairs", "train_ranker",
           "write_curve"]

log = logging.getLogger(__name__)

HOW_TO_GET_JUDGEMENTS = (
    "collect them with the annotation app (`python -m annotation_ui export --out data/<region>/crowd`), "
    "or simulate them offline with `python -m pipeline simulate-rank --tasks data/<region>/pairs/tasks.jsonl "
    "--panos data/<region>/panos --out data/<region>/crowd/judgements.jsonl` (`make pairs ranker` does this "
    "with the labelled simulated crowd)"
)


# ---------------------------------------------------------------------------------------------
# Judgements


_JUDGEMENT_FIELDS = ("pair_id", "image_a", "image_b", "winner")


def load_judgements(path: str | Path) -> list[dict]:
    """Read and validate a judgements file; raise with how to get one when there is none."""
    path = Path(path)
    if not path.is_file():
        msg = f"No preference judgements at {str(path)!r}; {HOW_TO_GET_JUDGEMENTS}."
        raise NoJudgementsError(msg)
    recs = read_jsonl(path)
    if not recs:
        msg = f"{str(path)!r} holds no judgements yet; {HOW_TO_GET_JUDGEMENTS}."
        raise NoJudgementsError(msg)
    problems = []
    for k, r in enumerate(recs, 1):
        miss = [f for f in _JUDGEMENT_FIELDS if f not in r]
        if miss:
            problems.append(f"line {k} lacks {miss!r}")
        elif r["winner"] not in ("a", "b", "tie"):
            problems.append(f"line {k} has winner {r['winner']!r} (expected 'a', 'b' or 'tie')")
        if len(problems) == 5:
            problems.append("...")
            break
    if problems:
        msg = f"{str(path)!r} is not a judgements file (docs/ARTIFACTS.md): " + "; ".join(problems) + "."
        raise InputFileError(msg)
    return recs


def resolve_images(judgements: list[dict], indexes: list) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Map each judgement's image_a / image_b to (index number, row); raise naming unknown images."""
    where: dict[str, list[tuple[int, int]]] = {}
    by_region: dict[tuple[str, str], tuple[int, int]] = {}
    for k, ix in enumerate(indexes):
        for row, (pid, region) in enumerate(zip(ix["pano_id"].tolist(), ix["region"].tolist())):
            where.setdefault(pid, []).append((k, row))
            by_region[(region, pid)] = (k, row)
    unknown, ambiguous = set(), set()

    def find(rec, side):
        pid = rec[f"image_{side}"]
        if rec.get("region") is not None and (rec["region"], pid) in by_region:
            return by_region[(rec["region"], pid)]
        hits = where.get(pid, [])
        if len(hits) == 1:
            return hits[0]
        (ambiguous if hits else unknown).add(pid)
        return (-1, -1)

    a = [find(r, "a") for r in judgements]
    b = [find(r, "b") for r in judgements]
    if unknown:
        some = sorted(unknown)[:5]
        regions = sorted({r for ix in indexes for r in ix["region"].unique().tolist()})
        msg = (f"{len(unknown):,} images named by the judgements are in no panos index given "
               f"(regions {regions!r}), e.g. {some!r}; point --panos at the folder the pairs were sampled from.")
        raise UnknownImagesError(msg)
    if ambiguous:
        msg = (f"{len(ambiguous):,} pano ids are in several panos folders, e.g. {sorted(ambiguous)[:3]!r}, "
               "and the judgements carry no region; train one region at a time.")
        raise UnknownImagesError(msg)
    return a, b


def split_pairs(pair_ids: list[str], val_fraction: float, seed: int) -> set[str]:
    """Return the validation pair ids: a seeded fraction of the distinct pairs."""
    uniq = sorted(set(pair_ids))
    if val_fraction <= 0 or len(uniq) < 2:
        return set()
    n_val = max(1, int(round(val_fraction * len(uniq))))
    perm = np.random.default_rng(seed).permutation(len(uniq))
    return {uniq[i] for i in perm[:n_val]}


def data_hash(judgements_path: str | Path, image_hashes: list[str]) -> str:
    """Return sha256 over the judgements file bytes and the sorted hashes of the images used."""
    h = hashlib.sha256(Path(judgements_path).read_bytes())
    for s in sorted(image_hashes):
        h.update(s.encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# Training


@dataclass(frozen=True)
class TrainingPairs:
    """The uint8 image cache and the judged pairs that index it: ``pos[k]`` was preferred over ``neg[k]``."""

    images: Any  # uint8 (N, 3, S, S) tensor, decoded once
    pos: Any  # int64 (P,) rows of images: the training pairs' preferred images...
    neg: Any  # ...and the others
    val_pos: Any  # int64 (V,): the held-out pairs, likewise
    val_neg: Any
    groups: Any = None  # int64 (P,): each training pair's group (0..G-1), or None: independent pairs


class _Deterministic:
    """Turn on deterministic torch algorithms for a block and restore the caller's setting.

    On CUDA a few kernels have no deterministic version; there it warns instead of failing.
    """

    def __init__(self, device=None):
        self._warn_only = getattr(device, "type", "cpu") == "cuda"

    def __enter__(self):
        import torch

        self._prev = torch.are_deterministic_algorithms_enabled()
        self._prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
        # cuBLAS needs this to be deterministic (CUDA docs, "Reproducibility").
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=self._warn_only)
        self._bench = torch.backends.cudnn.benchmark
        torch.backends.cudnn.benchmark = False
        return self

    def __exit__(self, *exc):
        import torch

        torch.use_deterministic_algorithms(self._prev, warn_only=self._prev_warn)
        torch.backends.cudnn.benchmark = self._bench
        return False


def _lr_factor(step: int, total: int, schedule: str) -> float:
    """Return the learning-rate multiplier: constant, or a cosine from 1 down to 0.05 over the run."""
    if schedule == "constant" or total <= 1:
        return 1.0
    return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total))


def _score_all(model, images, idx, device, batch: int = 128):
    """Return eval-mode scores of ``images[idx]`` as a CPU float tensor."""
    import torch

    model.eval()
    out = []
    with torch.no_grad():
        for chunk in idx.split(batch):
            s, _ = model(images[chunk].to(device, non_blocking=True))
            out.append(s.float().cpu())
    return torch.cat(out) if out else torch.empty(0)


def _pair_metrics(scores, pos, neg, delta: float) -> tuple[float, float]:
    """Return (pairwise accuracy, mean Huber rank loss) given per-image scores; a tie in score counts half."""
    sp, sn = scores[pos], scores[neg]
    acc = ((sp > sn).float() + 0.5 * (sp == sn).float()).mean().item()
    return acc, huber_rank_loss(sp, sn, delta).item()


class _Trainer:
    """One seeded training run: the model, its Adam optimiser and schedule, the batch generator.

    Built inside :class:`_Deterministic`; the order of the seeded steps (model init,
    then every epoch's permutation and flips from one generator) fixes the result.
    """

    def __init__(self, data: TrainingPairs, model_cfg: RankerConfig, cfg: TrainConfig, device, init_state):
        import torch

        self.data, self.cfg, self.device, self.delta = data, cfg, device, model_cfg.huber_delta
        torch.manual_seed(cfg.seed)
        self.model = build_model(model_cfg).to(device)
        if init_state is not None:
            self.model.load_state_dict(init_state)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        total_steps = cfg.epochs * -(-len(data.pos) // cfg.batch_size)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda k: _lr_factor(k, total_steps, cfg.lr_schedule))
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.images = data.images.to(device) if device.type == "cuda" else data.images
        self.margin = model_cfg.margin
        self.group_rows = None
        if data.groups is not None and len(data.groups):
            order = torch.argsort(data.groups, stable=True)
            counts = torch.bincount(data.groups).tolist()
            self.group_rows = [rows for rows in order.split(counts) if len(rows)]

    def epoch(self) -> tuple[float, int]:
        """Run one epoch over the training pairs in a seeded order; return (summed loss, pairs seen)."""
        import torch

        if self.group_rows is not None:
            return self._group_epoch()
        cfg, images, pos, neg = self.cfg, self.images, self.data.pos, self.data.neg
        self.model.train()
        perm = torch.randperm(len(pos), generator=self.gen)
        total, steps = 0.0, 0
        for b in perm.split(cfg.batch_size):
            p, n = images[pos[b].to(images.device)], images[neg[b].to(images.device)]
            if cfg.flip:
                fp = torch.rand(len(b), generator=self.gen) < 0.5
                fn = torch.rand(len(b), generator=self.gen) < 0.5
                p = torch.where(fp.view(-1, 1, 1, 1).to(p.device), p.flip(-1), p)
                n = torch.where(fn.view(-1, 1, 1, 1).to(n.device), n.flip(-1), n)
            _, loss = self.model(p.to(self.device, non_blocking=True), n.to(self.device, non_blocking=True))
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            self.sched.step()
            total += loss.item() * len(b)
            steps += len(b)
        return total, steps

    def _group_epoch(self) -> tuple[float, int]:
        """One epoch over whole groups in a seeded order, about ``batch_size`` pairs per step."""
        import torch

        self.model.train()
        total, steps, batch, n_in = 0.0, 0, [], 0
        for g in torch.randperm(len(self.group_rows), generator=self.gen).tolist():
            batch.append(self.group_rows[g])
            n_in += len(self.group_rows[g])
            if n_in >= self.cfg.batch_size:
                total += self._group_step(torch.cat(batch))
                steps += n_in
                batch, n_in = [], 0
        if batch:
            total += self._group_step(torch.cat(batch))
            steps += n_in
        return total, steps

    def _group_step(self, rows) -> float:
        """One optimiser step on training pairs ``rows``, each distinct image scored once; return loss x pairs."""
        import torch

        p, n = self.data.pos[rows], self.data.neg[rows]
        uniq, inv = torch.unique(torch.cat([p, n]), return_inverse=True)
        x = self.images[uniq.to(self.images.device)]
        if self.cfg.flip:
            f = torch.rand(len(uniq), generator=self.gen) < 0.5
            x = torch.where(f.view(-1, 1, 1, 1).to(x.device), x.flip(-1), x)
        s, _ = self.model(x.to(self.device, non_blocking=True))  # (U,): one score per distinct image
        inv = inv.to(s.device)
        loss = huber_rank_loss(s[inv[:len(rows)]], s[inv[len(rows):]], self.delta, margin=self.margin)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        return loss.item() * len(rows)

    def evaluate(self, pos, neg) -> tuple[float, float]:
        """Return (pairwise accuracy, mean Huber rank loss) of ``pos[k]`` over ``neg[k]``; score each image once."""
        import torch

        idx = torch.unique(torch.cat([pos, neg])) if len(pos) else torch.empty(0, dtype=torch.long)
        # Position of each image id inside idx, to index the per-image scores.
        remap = torch.full((self.data.images.shape[0],), -1, dtype=torch.long)
        remap[idx] = torch.arange(len(idx))
        scores = _score_all(self.model, self.images, idx, self.device)
        return _pair_metrics(scores, remap[pos], remap[neg], self.delta)


def train_ranker(  # noqa: PLR0913 (the public call, five tensors positional; fit_pairs takes them bundled)
    images, pos, neg, val_pos, val_neg, model_cfg: RankerConfig, cfg: TrainConfig, *,
    init_state: dict | None = None, progress: bool = True,
):
    """Train on (pos[k] preferred over neg[k]) rows of the uint8 ``images`` cache; return (model, report).

    ``pos``/``neg`` index the training pairs, ``val_pos``/``val_neg`` the held-out ones
    (all ``int64`` tensors into ``images``). Keeps the epoch of best validation accuracy.
    """
    return fit_pairs(TrainingPairs(images, pos, neg, val_pos, val_neg), model_cfg, cfg,
                     init_state=init_state, progress=progress)


def fit_pairs(data: TrainingPairs, model_cfg: RankerConfig, cfg: TrainConfig, *,
              init_state: dict | None = None, progress: bool = True):
    """Train on ``data`` (see :func:`train_ranker`) with ``cfg.threads`` torch threads; return (model, report)."""
    import torch

    device = pick_device(cfg.device)
    threads = torch.get_num_threads()
    try:
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        return _train(data, model_cfg, cfg, device, init_state, progress)
    finally:
        torch.set_num_threads(threads)


def _train(data: TrainingPairs, model_cfg: RankerConfig, cfg: TrainConfig, device, init_state, progress):
    """Run the epochs with early stopping on held-out accuracy; return the best epoch's model and the report."""
    with _Deterministic(device):
        run = _Trainer(data, model_cfg, cfg, device, init_state)
        history, best, best_state, bad, stopped = [], None, None, 0, False
        t0 = time.perf_counter()
        n_seen = 0
        bar = tqdm(range(1, cfg.epochs + 1), desc="ranker", unit="epoch", disable=not progress, leave=False)
        for epoch in bar:
            total, steps = run.epoch()
            n_seen += steps
            row = {"epoch": epoch, "train_loss": total / max(steps, 1)}
            if len(data.val_pos):
                row["val_accuracy"], row["val_loss"] = run.evaluate(data.val_pos, data.val_neg)
                key = (row["val_accuracy"], -row["val_loss"])
            else:
                key = (epoch, 0.0)  # nothing held out: keep the last epoch
            history.append(row)
            bar.set_postfix({k: round(v, 3) for k, v in row.items() if k != "epoch"})
            if best is None or key > best:
                best, best_state, bad = key, copy.deepcopy(run.model.state_dict()), 0
                best_epoch = epoch
            else:
                bad += 1
                if bad >= cfg.patience:
                    stopped = True
                    break
        seconds = time.perf_counter() - t0
        run.model.load_state_dict(best_state)
        train_acc, train_loss = run.evaluate(data.pos, data.neg)
    best_row = history[best_epoch - 1]
    report = {
        "best_epoch": best_epoch,
        "epochs_run": len(history),
        "stopped_early": stopped,
        "val_accuracy": best_row.get("val_accuracy"),
        "val_loss": best_row.get("val_loss"),
        "train_accuracy": train_acc,
        "train_loss_eval": train_loss,
        "history": history,
        "device": device.type,
        "timing": {"train_seconds": round(seconds, 3), "pairs_per_s": round(n_seen / max(seconds, 1e-9), 2)},
    }
    return run.model.eval(), report


def write_curve(path: str | Path, history: list[dict], *, best_epoch: int, title: str) -> None:
    """Draw training loss, validation loss and validation accuracy per epoch to a small PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(8, 3), dpi=100)
    ax1.plot(ep, [h["train_loss"] for h in history], "o-", label="train")
    if any("val_loss" in h for h in history):
        ax1.plot(ep, [h.get("val_loss") for h in history], "s-", label="validation")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("Huber rank loss")
    ax1.legend()
    ax1.grid(alpha=0.3)
    if any("val_accuracy" in h for h in history):
        ax2.plot(ep, [h.get("val_accuracy") for h in history], "o-", color="C2")
    ax2.axhline(0.5, color="grey", ls="--", lw=1, label="chance")
    ax2.axvline(best_epoch, color="C3", ls=":", lw=1, label=f"kept (epoch {best_epoch})")
    ax2.set_ylim(0.0, 1.02)
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("held-out pairwise accuracy")
    ax2.legend(loc="lower right")
    ax2.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _decided_rows(judgements: list[dict], loc_a: list, loc_b: list, slot: dict, sides: list[str]):
    """Split the judgements into train / val (winner slot, loser slot) rows by ``sides``; count ties and pairs.

    ``sides[k]`` is ``train``, ``val`` or ``cross`` (a pair across a split by view: counted, not used).
    Also return, per training row, the judgement's group key (None where it has none).
    """
    rows = {"train": ([], []), "val": ([], [])}
    ties = {"train": 0, "val": 0, "cross": 0}
    pairs = {"train": set(), "val": set(), "cross": set()}
    groups = []
    for j, la, lb, side in zip(judgements, loc_a, loc_b, sides):
        pairs[side].add(j["pair_id"])
        if j["winner"] == "tie" or side == "cross":
            ties[side] += j["winner"] == "tie"  # excluded from the loss and the accuracy
            continue
        win, lose = (la, lb) if j["winner"] == "a" else (lb, la)
        rows[side][0].append(slot[win])
        rows[side][1].append(slot[lose])
        if side == "train":
            groups.append(None if j.get("group") is None else (j.get("region"), j["group"]))
    return rows, ties, pairs, groups


def _sides(judgements: list[dict], loc_a: list, loc_b: list, indexes: list, cfg: TrainConfig) -> list[str]:
    """Return ``train``, ``val`` or ``cross`` per judgement: by pair (seeded) or by held-out view blocks."""
    holdout = Holdout.of(cfg)
    if holdout is None:
        val_ids = split_pairs([j["pair_id"] for j in judgements], cfg.val_fraction, cfg.seed)
        return ["val" if j["pair_id"] in val_ids else "train" for j in judgements]
    held = [held_out_views(ix["lat"].to_numpy(float), ix["lon"].to_numpy(float), holdout,
                           what=f"the panos index of {ix['region'].iat[0]!r}") for ix in indexes]
    out = []
    for (ka, ra), (kb, rb) in zip(loc_a, loc_b):
        va, vb = bool(held[ka][ra]), bool(held[kb][rb])
        out.append("val" if va and vb else "train" if not (va or vb) else "cross")
    return out


def _group_tensor(keys: list):
    """Return int64 group numbers for the training rows' group keys, or None unless every row has one."""
    import torch

    if not keys or any(k is None for k in keys):
        return None
    number: dict = {}
    return torch.tensor([number.setdefault(k, len(number)) for k in keys], dtype=torch.long)


def _reviewed(judgements_path: str | Path, judgements: list[dict]) -> tuple[list[dict], int]:
    """Return the judgements not rejected in review, and how many were rejected; raise when none is left."""
    rejected = sum(j.get("review") == "rejected" for j in judgements)
    kept = [j for j in judgements if j.get("review") != "rejected"]
    if not kept:
        msg = (f"All {len(judgements):,} judgements in {str(judgements_path)!r} were rejected in review; "
               f"{HOW_TO_GET_JUDGEMENTS}.")
        raise NoJudgementsError(msg)
    return kept, rejected


def _write_outputs(out_dir: Path, model, metrics: dict, cfg: TrainConfig, history: list[dict]) -> None:
    """Write model.pt, metrics.json (with the model hash) and curve.png into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics["model_hash"] = save_checkpoint(out_dir / "model.pt", model, data_hash=metrics["data_hash"],
                                            metrics=metrics, train_config=dataclasses.asdict(cfg))
    write_json(out_dir / "metrics.json", metrics)
    acc, sources = metrics["val_accuracy"], metrics["sources"]
    title = (f"Siamese ranker, {metrics['n_train_judgements']:,} train / {metrics['n_val_judgements']:,} val "
             f"judgements; best val acc {acc:.3f}" if acc is not None else "Siamese ranker (no held-out pairs)")
    if sources.get("simulated"):
        title += f" (simulated crowd: {sources['simulated']:,})"
    write_curve(out_dir / "curve.png", history, best_epoch=metrics["best_epoch"], title=title)


def fit_from_files(judgements_path: str | Path, panos_dirs: list[str | Path], out_dir: str | Path, *,
                   model_cfg=None, cfg: TrainConfig = TrainConfig(), regions: list[str] | None = None,
                   resume: bool = False, progress: bool = True) -> dict:
    """Train from a judgements file and panos folders; write model.pt, metrics.json, curve.png. Return metrics."""
    import torch

    model_cfg = model_cfg or RankerConfig()
    out_dir = Path(out_dir)
    pick_device(cfg.device)  # fail before any slow work
    init_state = None
    if resume:
        _, payload = load_checkpoint(out_dir / "model.pt", expect=model_cfg)
        init_state = payload["state_dict"]
    judgements = load_judgements(judgements_path)
    regions = regions or [None] * len(panos_dirs)
    indexes = [load_index(p, unit=cfg.unit, region=r) for p, r in zip(panos_dirs, regions)]
    n_all = len(judgements)
    judgements, rejected = _reviewed(judgements_path, judgements)
    loc_a, loc_b = resolve_images(judgements, indexes)

    # Cache only the images the judgements use, each decoded once.
    used = sorted(set(loc_a) | set(loc_b))
    slot = {loc: k for k, loc in enumerate(used)}
    paths = [indexes[k]["image_path"].iat[row] for k, row in used]
    images = load_image_cache(paths, model_cfg.input_size, desc="loading judged images")
    dhash = data_hash(judgements_path, [sha256_file(p) for p in paths])

    sides = _sides(judgements, loc_a, loc_b, indexes, cfg)
    rows, ties, pairs, group_keys = _decided_rows(judgements, loc_a, loc_b, slot, sides)
    if not rows["train"][0]:
        msg = (f"{str(judgements_path)!r} has no decided (non-tie) judgements on training pairs "
               f"({ties['train'] + ties['val']:,} ties); {HOW_TO_GET_JUDGEMENTS}.")
        raise NoJudgementsError(msg)
    t = {k: (torch.tensor(v[0], dtype=torch.long), torch.tensor(v[1], dtype=torch.long)) for k, v in rows.items()}
    groups = _group_tensor(group_keys)
    seen_in_training = set(rows["train"][0]) | set(rows["train"][1])
    val_images = set(rows["val"][0]) | set(rows["val"][1])

    model, report = fit_pairs(TrainingPairs(images, *t["train"], *t["val"], groups=groups), model_cfg, cfg,
                              init_state=init_state, progress=progress)
    sources: dict[str, int] = {}
    for j in judgements:
        sources[j.get("source", "human")] = sources.get(j.get("source", "human"), 0) + 1
    metrics = {
        "n_judgements": n_all,
        "n_rejected": rejected,
        "n_ties": ties["train"] + ties["val"] + ties["cross"],
        "n_ties_train": ties["train"],
        "n_ties_val": ties["val"],
        "n_pairs": len(pairs["train"]) + len(pairs["val"]) + len(pairs["cross"]),
        "n_train_pairs": len(pairs["train"]),
        "n_val_pairs": len(pairs["val"]),
        "n_cross_pairs": len(pairs["cross"]),
        "n_train_judgements": len(rows["train"][0]),
        "n_val_judgements": len(rows["val"][0]),
        "n_images": len(used),
        "n_train_images": len(seen_in_training),
        "n_val_images": len(val_images),
        "n_val_images_in_training": len(val_images & seen_in_training),
        "n_groups": 0 if groups is None else int(groups.max()) + 1,
        "chance_accuracy": 0.5,
        "sources": dict(sorted(sources.items())),
        "data_hash": dhash,
        "model_config": model_cfg.to_dict(),
        "train_config": dataclasses.asdict(cfg),
        "resumed": bool(resume),
        **report,
    }
    _write_outputs(out_dir, model, metrics, cfg, report["history"])
    return metrics


# ---------------------------------------------------------------------------------------------
# CLI


def configs_for(regions: list[str] | None, overrides: dict):
    """Return (RankerConfig, TrainConfig) from the region's ``[ranker]`` section plus CLI overrides."""
    raw, where = {}, "defaults"
    if regions and regions[0] and (REGIONS_DIR / f"{regions[0]}.toml").is_file():
        rc = load_region(regions[0])
        raw, where = rc.section("ranker"), f"{rc.path} [ranker]"
    mfields = {f.name for f in dataclasses.fields(RankerConfig)}
    tfields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(raw) - mfields - tfields)
    if unknown:
        msg = f"{where}: unknown setting(s) {unknown!r} (known: {', '.join(sorted(mfields | tfields))})."
        raise ConfigError(msg)
    m = dataclass_from_section(RankerConfig, {k: v for k, v in raw.items() if k in mfields}, where=where)
    t = dataclass_from_section(TrainConfig, {k: v for k, v in raw.items() if k in tfields}, where=where)
    m = dataclasses.replace(m, **{k: v for k, v in overrides.items() if k in mfields and v is not None})
    t = dataclasses.replace(t, **{k: v for k, v in overrides.items() if k in tfields and v is not None})
    return m, t


def run(args) -> int:
    """Run the ``ranker`` stage for parsed arguments (``ranking.cli.train`` defines them); train, then score."""
    regions = args.region or [region_of(p) for p in args.panos]
    if len(regions) != len(args.panos):
        msg = f"Give one --region per --panos folder; got {len(regions)} for {len(args.panos)}."
        raise ConfigError(msg)
    model_cfg, cfg = configs_for(regions, {
        "epochs": args.epochs, "seed": args.seed, "device": args.device, "batch_size": args.batch_size,
        "lr": args.lr, "threads": args.threads, "input_size": args.input_size, "backbone": args.backbone,
        "resnet_weights": args.resnet_weights, "unit": args.unit,
    })
    toml = REGIONS_DIR / f"{regions[0]}.toml"  # [compute]: where the views are scored after training
    scheduler = resolve_scheduler(getattr(args, "scheduler", None), load_region(toml) if toml.is_file() else None)
    progress = not (getattr(args, "quiet", False) or quiet())
    metrics = fit_from_files(args.judgements, args.panos, args.out, model_cfg=model_cfg, cfg=cfg,
                             regions=regions, resume=args.resume, progress=progress)
    acc = metrics["val_accuracy"]
    held = (f"{metrics['n_val_judgements']:,} judgements of {metrics['n_val_images']:,} held-out views "
            f"({metrics['n_cross_pairs']:,} pairs across the split unused)" if cfg.split == "view"
            else f"{metrics['n_val_judgements']:,} judgements of held-out pairs")
    log.info("Trained the ranker on %s judgements of %s pairs (%s ties excluded%s): held-out pairwise accuracy %s "
             "on %s (chance 0.50), best epoch %d of %d, %.0f s -> %s",
             f"{metrics['n_train_judgements']:,}", f"{metrics['n_train_pairs']:,}", f"{metrics['n_ties']:,}",
             f"; {metrics['n_groups']:,} groups" if metrics["n_groups"] else "",
             "n/a" if acc is None else f"{acc:.3f}", held,
             metrics["best_epoch"], metrics["epochs_run"], metrics["timing"]["train_seconds"], args.out)
    if not args.no_score:
        with connected(scheduler) as cluster:
            for panos, region in zip(args.panos, regions):
                name = "scores.parquet" if len(args.panos) == 1 else f"scores_{region}.parquet"
                df = scores_for(panos, args.out, unit=cfg.unit, device=cfg.device, out=Path(args.out) / name,
                                scheduler=cluster)
                log.info("Scored %s %s views of %s -> %s", f"{len(df):,}", cfg.unit, region, Path(args.out) / name)
    return 0
