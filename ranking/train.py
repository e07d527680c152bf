"""Train the Siamese Huber-rank landmark scorer from preference judgements (``make ranker``).

Input: ``crowd/judgements.jsonl`` (the annotation app's export, or the simulated
crowd's) and the panos folder(s) its images live in. Output in ``--out``:
``model.pt`` (state dict, config, data hash, metrics), ``metrics.json``,
``curve.png`` and, unless ``--no-score``, ``scores.parquet`` for every indexed view.

- Rejected judgements (``review = rejected``) are dropped; ties are excluded
  from the loss and counted in the report.
- The train/validation split is by pair (seeded), so no pair's judgements sit
  on both sides; accuracy is pairwise agreement on held-out pairs (chance 0.5).
- Early stopping keeps the epoch of best validation accuracy.
- The run is seeded and deterministic on one device: fixed seeds,
  ``torch.use_deterministic_algorithms``, batches drawn in the main process
  from a uint8 image cache decoded once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import ConfigError, InputFileError

from ._errors import NoJudgementsError, UnknownImagesError

log = logging.getLogger(__name__)

HOW_TO_GET_JUDGEMENTS = (
    "collect them with the annotation app (`python -m annotation_ui export --out data/<region>/crowd`), "
    "or simulate them offline with `python -m pipeline simulate-rank --tasks data/<region>/pairs/tasks.jsonl "
    "--panos data/<region>/panos --out data/<region>/crowd/judgements.jsonl` (`make pairs ranker` does this "
    "with the labelled simulated crowd)"
)


@dataclass(frozen=True)
class TrainConfig:
    """Training settings; with the model's they form the ``[ranker]`` section of a region config."""

    epochs: int = 12
    batch_size: int = 32  # pairs per step
    lr: float = 2e-3  # Adam
    lr_schedule: str = "cosine"  # cosine (to 5% by the last epoch) | constant
    weight_decay: float = 0.0
    val_fraction: float = 0.2  # of pairs
    patience: int = 4  # epochs without a better validation accuracy before stopping
    seed: int = 0
    flip: bool = True  # random horizontal flips (a mirrored street is as good a landmark)
    device: str = "auto"  # auto | cpu | cuda
    threads: int = 0  # torch intra-op threads; 0 = torch's default
    unit: str = "front"  # front | panorama: what the judged images were

    def __post_init__(self):
        problems = []
        if self.epochs < 1:
            problems.append(f"epochs must be at least 1, got {self.epochs!r}")
        if self.batch_size < 1:
            problems.append(f"batch_size must be at least 1, got {self.batch_size!r}")
        if not 0 <= self.val_fraction < 1:
            problems.append(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if self.lr_schedule not in {"cosine", "constant"}:
            problems.append(f"lr_schedule must be cosine or constant, got {self.lr_schedule!r}")
        if self.device not in {"auto", "cpu", "cuda"}:
            problems.append(f"device must be auto, cpu or cuda, got {self.device!r}")
        if problems:
            msg = "ranker training: " + "; ".join(problems) + "."
            raise ConfigError(msg)


# ---------------------------------------------------------------------------------------------
# Judgements


_JUDGEMENT_FIELDS = ("pair_id", "image_a", "image_b", "winner")


def load_judgements(path: str | Path) -> list[dict]:
    """Read and validate a judgements file; raise with how to get one when there is none."""
    from core.io import read_jsonl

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


def pick_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        msg = "--device cuda was asked for but torch sees no CUDA GPU; use --device auto or cpu."
        raise ConfigError(msg)
    return torch.device(name)


class _Deterministic:
    """Turn on deterministic torch algorithms for a block and restore the caller's setting.

    On CUDA a few kernels have no deterministic version; there it warns instead of failing.
    """

    def __init__(self, device=None):
        self._warn_only = getattr(device, "type", "cpu") == "cuda"

    def __enter__(self):
        import os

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
    from .model import huber_rank_loss

    sp, sn = scores[pos], scores[neg]
    acc = ((sp > sn).float() + 0.5 * (sp == sn).float()).mean().item()
    return acc, huber_rank_loss(sp, sn, delta).item()


def train_ranker(images, pos, neg, val_pos, val_neg, model_cfg, cfg: TrainConfig, *,
                 init_state: dict | None = None, progress: bool = True):
    """Train on (pos[k] preferred over neg[k]) rows of the uint8 ``images`` cache; return (model, report).

    ``pos``/``neg`` index the training pairs, ``val_pos``/``val_neg`` the held-out ones
    (all ``int64`` tensors into ``images``). Keeps the epoch of best validation accuracy.
    """
    import torch

    device = pick_device(cfg.device)
    threads = torch.get_num_threads()
    try:
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        return _train(images, pos, neg, val_pos, val_neg, model_cfg, cfg, device, init_state, progress)
    finally:
        torch.set_num_threads(threads)


def _train(images, pos, neg, val_pos, val_neg, model_cfg, cfg, device, init_state, progress):
    import copy

    import torch
    from tqdm import tqdm

    from .model import build_model

    with _Deterministic(device):
        torch.manual_seed(cfg.seed)
        model = build_model(model_cfg).to(device)
        if init_state is not None:
            model.load_state_dict(init_state)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        total_steps = cfg.epochs * -(-len(pos) // cfg.batch_size)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: _lr_factor(k, total_steps, cfg.lr_schedule))
        gen = torch.Generator().manual_seed(cfg.seed)
        images_dev = images.to(device) if device.type == "cuda" else images
        val_idx = torch.unique(torch.cat([val_pos, val_neg])) if len(val_pos) else torch.empty(0, dtype=torch.long)
        # Position of each image id inside val_idx, to index the per-image val scores.
        remap = torch.full((images.shape[0],), -1, dtype=torch.long)
        remap[val_idx] = torch.arange(len(val_idx))
        history, best, best_state, bad, stopped = [], None, None, 0, False
        t0 = time.perf_counter()
        n_seen = 0
        bar = tqdm(range(1, cfg.epochs + 1), desc="ranker", unit="epoch", disable=not progress, leave=False)
        for epoch in bar:
            model.train()
            perm = torch.randperm(len(pos), generator=gen)
            total, steps = 0.0, 0
            for b in perm.split(cfg.batch_size):
                p, n = images_dev[pos[b].to(images_dev.device)], images_dev[neg[b].to(images_dev.device)]
                if cfg.flip:
                    fp = torch.rand(len(b), generator=gen) < 0.5
                    fn = torch.rand(len(b), generator=gen) < 0.5
                    p = torch.where(fp.view(-1, 1, 1, 1).to(p.device), p.flip(-1), p)
                    n = torch.where(fn.view(-1, 1, 1, 1).to(n.device), n.flip(-1), n)
                _, loss = model(p.to(device, non_blocking=True), n.to(device, non_blocking=True))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += loss.item() * len(b)
                steps += len(b)
            n_seen += steps
            row = {"epoch": epoch, "train_loss": total / max(steps, 1)}
            if len(val_pos):
                s = _score_all(model, images_dev, val_idx, device)
                row["val_accuracy"], row["val_loss"] = _pair_metrics(s, remap[val_pos], remap[val_neg],
                                                                     model_cfg.huber_delta)
                key = (row["val_accuracy"], -row["val_loss"])
            else:
                key = (epoch, 0.0)  # nothing held out: keep the last epoch
            history.append(row)
            bar.set_postfix({k: round(v, 3) for k, v in row.items() if k != "epoch"})
            if best is None or key > best:
                best, best_state, bad = key, copy.deepcopy(model.state_dict()), 0
                best_epoch = epoch
            else:
                bad += 1
                if bad >= cfg.patience:
                    stopped = True
                    break
        seconds = time.perf_counter() - t0
        model.load_state_dict(best_state)
        train_idx = torch.unique(torch.cat([pos, neg])) if len(pos) else torch.empty(0, dtype=torch.long)
        s_train = _score_all(model, images_dev, train_idx, device)
        remap_t = torch.full((images.shape[0],), -1, dtype=torch.long)
        remap_t[train_idx] = torch.arange(len(train_idx))
        train_acc, train_loss = _pair_metrics(s_train, remap_t[pos], remap_t[neg], model_cfg.huber_delta)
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
    return model.eval(), report


def write_curve(path: str | Path, history: list[dict], *, best_epoch: int, title: str) -> None:
    """Draw training loss, validation loss and validation accuracy per epoch to a small PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from core.io import atomic_path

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


def fit_from_files(judgements_path: str | Path, panos_dirs: list[str | Path], out_dir: str | Path, *,
                   model_cfg=None, cfg: TrainConfig = TrainConfig(), regions: list[str] | None = None,
                   resume: bool = False, progress: bool = True) -> dict:
    """Train from a judgements file and panos folders; write model.pt, metrics.json, curve.png. Return metrics."""
    import torch

    from core.io import write_json

    from ._data import load_image_cache, load_index, sha256_file
    from .model import RankerConfig, load_checkpoint, save_checkpoint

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
    rejected = sum(j.get("review") == "rejected" for j in judgements)
    judgements = [j for j in judgements if j.get("review") != "rejected"]
    if not judgements:
        msg = f"All {n_all:,} judgements in {str(judgements_path)!r} were rejected in review; {HOW_TO_GET_JUDGEMENTS}."
        raise NoJudgementsError(msg)
    loc_a, loc_b = resolve_images(judgements, indexes)

    # Cache only the images the judgements use, each decoded once.
    used = sorted(set(loc_a) | set(loc_b))
    slot = {loc: k for k, loc in enumerate(used)}
    paths = [indexes[k]["image_path"].iat[row] for k, row in used]
    images = load_image_cache(paths, model_cfg.input_size, desc="loading judged images")
    dhash = data_hash(judgements_path, [sha256_file(p) for p in paths])

    val_ids = split_pairs([j["pair_id"] for j in judgements], cfg.val_fraction, cfg.seed)
    rows = {"train": ([], []), "val": ([], [])}
    ties = {"train": 0, "val": 0}
    pairs = {"train": set(), "val": set()}
    for j, la, lb in zip(judgements, loc_a, loc_b):
        side = "val" if j["pair_id"] in val_ids else "train"
        pairs[side].add(j["pair_id"])
        if j["winner"] == "tie":
            ties[side] += 1  # excluded from the loss and the accuracy
            continue
        win, lose = (la, lb) if j["winner"] == "a" else (lb, la)
        rows[side][0].append(slot[win])
        rows[side][1].append(slot[lose])
    if not rows["train"][0]:
        msg = (f"{str(judgements_path)!r} has no decided (non-tie) judgements on training pairs "
               f"({ties['train'] + ties['val']:,} ties); {HOW_TO_GET_JUDGEMENTS}.")
        raise NoJudgementsError(msg)
    t = {k: (torch.tensor(v[0], dtype=torch.long), torch.tensor(v[1], dtype=torch.long)) for k, v in rows.items()}

    model, report = train_ranker(images, *t["train"], *t["val"], model_cfg, cfg,
                                 init_state=init_state, progress=progress)
    sources: dict[str, int] = {}
    for j in judgements:
        sources[j.get("source", "human")] = sources.get(j.get("source", "human"), 0) + 1
    metrics = {
        "n_judgements": n_all,
        "n_rejected": rejected,
        "n_ties": ties["train"] + ties["val"],
        "n_ties_train": ties["train"],
        "n_ties_val": ties["val"],
        "n_pairs": len(pairs["train"]) + len(pairs["val"]),
        "n_train_pairs": len(pairs["train"]),
        "n_val_pairs": len(pairs["val"]),
        "n_train_judgements": len(rows["train"][0]),
        "n_val_judgements": len(rows["val"][0]),
        "n_images": len(used),
        "chance_accuracy": 0.5,
        "sources": dict(sorted(sources.items())),
        "data_hash": dhash,
        "model_config": model_cfg.to_dict(),
        "train_config": dataclasses.asdict(cfg),
        "resumed": bool(resume),
        **report,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics["model_hash"] = save_checkpoint(out_dir / "model.pt", model, data_hash=dhash, metrics=metrics,
                                            train_config=dataclasses.asdict(cfg))
    write_json(out_dir / "metrics.json", metrics)
    acc = metrics["val_accuracy"]
    title = (f"Siamese ranker, {metrics['n_train_judgements']:,} train / {metrics['n_val_judgements']:,} val "
             f"judgements; best val acc {acc:.3f}" if acc is not None else "Siamese ranker (no held-out pairs)")
    if sources.get("simulated"):
        title += f" (simulated crowd: {sources['simulated']:,})"
    write_curve(out_dir / "curve.png", report["history"], best_epoch=report["best_epoch"], title=title)
    return metrics


# ---------------------------------------------------------------------------------------------
# CLI


def configs_for(regions: list[str] | None, overrides: dict):
    """Return (RankerConfig, TrainConfig) from the region's ``[ranker]`` section plus CLI overrides."""
    from pipeline.config import REGIONS_DIR, dataclass_from_section, load_region

    from .model import RankerConfig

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


def add_arguments(parser) -> None:
    parser.add_argument("--judgements", required=True, metavar="FILE",
                        help="preference judgements (crowd/judgements.jsonl: app export or simulate-rank)")
    parser.add_argument("--panos", action="append", required=True, metavar="DIR",
                        help="panos folder holding the judged images (repeat for several regions)")
    parser.add_argument("--region", action="append", metavar="NAME",
                        help="region name per --panos (default: the folder above panos/); its config's [ranker] sets defaults")
    parser.add_argument("--out", required=True, metavar="DIR", help="ranker folder to write (model.pt, metrics.json, curve.png)")
    parser.add_argument("--epochs", type=int, help="maximum epochs (default 12, or the config's)")
    parser.add_argument("--seed", type=int, help="random seed (default 0, or the config's)")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], help="where to train (default auto: a GPU when present)")
    parser.add_argument("--batch-size", type=int, help="pairs per step (default 32)")
    parser.add_argument("--lr", type=float, help="Adam learning rate (default 2e-3, cosine-decayed)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's; 1 is fastest on a busy machine)")
    parser.add_argument("--input-size", type=int, help="image side in pixels (default 128)")
    parser.add_argument("--backbone", choices=["small", "resnet101"], help="small (the paper's CNN) or resnet101 (extra install)")
    parser.add_argument("--resnet-weights", metavar="FILE", help="torchvision ResNet-101 state dict for --backbone resnet101")
    parser.add_argument("--unit", choices=["front", "panorama"], help="what the judged images are (default front)")
    parser.add_argument("--resume", action="store_true", help="start from --out/model.pt (must match the config)")
    parser.add_argument("--no-score", action="store_true", help="skip scoring every indexed view after training")


def run(args) -> int:
    from ._data import quiet, region_of
    from .score import scores_for

    regions = args.region or [region_of(p) for p in args.panos]
    if len(regions) != len(args.panos):
        msg = f"Give one --region per --panos folder; got {len(regions)} for {len(args.panos)}."
        raise ConfigError(msg)
    model_cfg, cfg = configs_for(regions, {
        "epochs": args.epochs, "seed": args.seed, "device": args.device, "batch_size": args.batch_size,
        "lr": args.lr, "threads": args.threads, "input_size": args.input_size, "backbone": args.backbone,
        "resnet_weights": args.resnet_weights, "unit": args.unit,
    })
    metrics = fit_from_files(args.judgements, args.panos, args.out, model_cfg=model_cfg, cfg=cfg,
                             regions=regions, resume=args.resume, progress=not (getattr(args, "quiet", False) or quiet()))
    acc = metrics["val_accuracy"]
    log.info("Trained the ranker on %s judgements of %s pairs (%s ties excluded): held-out pairwise accuracy %s "
             "on %s pairs (chance 0.50), best epoch %d of %d -> %s",
             f"{metrics['n_train_judgements']:,}", f"{metrics['n_train_pairs']:,}", f"{metrics['n_ties']:,}",
             "n/a" if acc is None else f"{acc:.3f}", f"{metrics['n_val_pairs']:,}",
             metrics["best_epoch"], metrics["epochs_run"], args.out)
    if not args.no_score:
        for panos, region in zip(args.panos, regions):
            name = "scores.parquet" if len(args.panos) == 1 else f"scores_{region}.parquet"
            df = scores_for(panos, args.out, unit=cfg.unit, device=cfg.device, out=Path(args.out) / name)
            log.info("Scored %s %s views of %s -> %s", f"{len(df):,}", cfg.unit, region, Path(args.out) / name)
    return 0
