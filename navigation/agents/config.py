"""Every setting of each agent, in one dataclass per agent; importing this module imports no torch.

The defaults of :class:`Talk2NavConfig` are the paper's (section 4, "Implementation
details": Adam, lr 0.01, 20 epochs, mini-batch 16, 512-wide features; the
SphereNet-style CNN of 5 blocks with 32/64/128/256/128 filters of 5x5 and 3x3/2
max-pooling; memory images of 200 px at 5 m/px). :class:`Seq2SeqConfig` follows
Anderson et al.'s R2R baseline, sized for a small release. ``make agent`` and the
tests pass smaller values through ``python -m navigation train --set KEY=VALUE``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError
from ..options import MODES

#: Which records an agent trains on: full routes (4), one difficulty level, or all of them mixed.
TRAIN_LEVELS = (1, 2, 3, 4, "all")


@dataclass(frozen=True)
class _Training:
    """The settings every agent shares: which records, how actions are read, and the training loop."""

    #: Records trained on (``"all"``: levels 1-4 mixed, the paper's mixed set).
    level: int | str = "all"
    #: Action directions: relative to the heading (the paper's agent) or compass sectors.
    mode: str = "relative"
    embed_dim: int = 64
    hidden_dim: int = 128
    dropout: float = 0.1
    #: Append the 8 road sectors of the node (which of the 8 directions have a road) to the visual feature.
    road_mask: bool = True
    #: "sample" (student forcing: the next action is drawn from the agent's own distribution) or "teacher".
    feedback: str = "sample"
    lr: float = 3e-3
    epochs: int = 30
    batch_size: int = 16
    grad_clip: float = 5.0
    #: Score the training and validation splits (greedy) every this many epochs (0: only after the last).
    eval_every: int = 5
    #: Instruction tokens kept (the first ones).
    max_tokens: int = 200
    seed: int = 0
    #: torch threads (0: torch's default). One by default: these small models gain nothing from more on a CPU,
    #: and OpenMP's spinning threads are many times slower on a busy machine.
    threads: int = 1
    #: Train on a seeded sample of this many training records (0: all of them), and score a quarter as many
    #: validation records: a quick run on a large release.
    subset: int = 0

    def problems(self) -> list[str]:
        return _common_problems(self)


@dataclass(frozen=True)
class Seq2SeqConfig(_Training):
    """R2R's sequence-to-sequence agent trained with student forcing (Anderson et al. 2018)."""

    #: Width of the previous-action embedding.
    action_dim: int = 16


@dataclass(frozen=True)
class Talk2NavConfig(_Training):
    """The paper's agent (section 4); the defaults are the paper's settings."""

    #: Width of the token embeddings, the segment encoders, the visual and memory features (paper: 512).
    embed_dim: int = 512
    hidden_dim: int = 512
    #: Token classifier (the paper's BERT stand-in, trained from scratch): a transformer encoder.
    lang_layers: int = 2
    lang_heads: int = 4
    lang_epochs: int = 20
    #: SphereNet-style CNN: five conv blocks (5x5 kernels, stride 1) each followed by 3x3/2 max-pool and ReLU.
    cnn_channels: tuple[int, ...] = (32, 64, 128, 256, 128)
    #: Panorama thumbnail fed to the CNN (height, width), cached once per release.
    image_hw: tuple[int, int] = (64, 128)
    #: Bearing pretext pretraining of the CNN (pairs of neighbouring panoramas): epochs and pairs per epoch.
    pretext_epochs: int = 5
    pretext_pairs: int = 512
    #: Memory image side fed to its CNN: the 200 px image is averaged over blocks, so a divisor of 200.
    memory_px: int = 50
    #: Filters of the memory CNN's conv blocks (5x5, 3x3/2 max-pool, ReLU; the paper used a ResNet-101).
    memory_cnn_channels: tuple[int, ...] = (16, 32, 64, 64)
    #: Matching transformers (captioning decoders): layers, heads, pretraining epochs.
    match_layers: int = 1
    match_heads: int = 4
    match_epochs: int = 10
    #: Weight of the positive label in the ACT indicator's binary cross-entropy.
    act_pos_weight: float = 10.0
    #: At inference the controller fires (a landmark reached; at the last pair, the stop) above this probability.
    halt_threshold: float = 0.5
    #: The pre-trained captioners are fine-tuned at this fraction of ``lr`` (lr 0.01 undoes their pre-training).
    finetune_lr_scale: float = 0.1
    #: Ablations (paper table 6): without memory, without the matching modules, without segmentation.
    use_memory: bool = True
    use_matching: bool = True
    use_segments: bool = True
    #: The action heads also read the controller's LSTM state (a recurrent action state, as seq2seq's decoder
    #: has; the paper's heads are feed-forward, so off by default).
    recurrent_actions: bool = False
    #: Local weights (nothing is downloaded): a Hugging Face BERT folder for the token classifier (needs the
    #: transformers package) and a torchvision-style ResNet state dict (torch.save) for the view features.
    text_weights: str = ""
    visual_weights: str = ""
    lr: float = 0.01
    epochs: int = 20

    def problems(self) -> list[str]:
        out = super().problems()
        if len(self.cnn_channels) != 5 or any(int(c) < 1 for c in self.cnn_channels):
            out.append(f"cnn_channels must be 5 positive filter counts, got {self.cnn_channels!r}")
        h, w = self.image_hw
        if h < 32 or w < 32 or h % 4 or w % 16:
            out.append(f"image_hw must be at least (32, 32) for five 3x3/2 pools, the height a multiple of 4 and the "
                       f"width of 16, got {self.image_hw!r}")
        if not self.memory_cnn_channels or any(int(c) < 1 for c in self.memory_cnn_channels):
            out.append(f"memory_cnn_channels must be positive filter counts, got {self.memory_cnn_channels!r}")
        if self.memory_px < 20 or 200 % self.memory_px:
            out.append(f"memory_px must be a divisor of 200 of at least 20 (20, 25, 40, 50, 100, 200), "
                       f"got {self.memory_px!r}")
        if self.text_weights and not Path(self.text_weights, "config.json").is_file():
            out.append(f"text_weights {self.text_weights!r} is no Hugging Face BERT folder (no config.json in it)")
        if self.visual_weights and not Path(self.visual_weights).is_file():
            out.append(f"visual_weights {self.visual_weights!r} is not a file (a ResNet state dict saved with "
                       "torch.save)")
        if self.embed_dim % self.lang_heads or self.embed_dim % self.match_heads:
            out.append(f"embed_dim ({self.embed_dim}) must be a multiple of lang_heads and match_heads")
        return out


CONFIGS = {"seq2seq": Seq2SeqConfig, "talk2nav": Talk2NavConfig}


def _common_problems(cfg) -> list[str]:
    out = []
    if cfg.level not in TRAIN_LEVELS:
        out.append(f"level must be one of {TRAIN_LEVELS}, got {cfg.level!r}")
    if cfg.mode not in MODES:
        out.append(f"mode must be one of {MODES}, got {cfg.mode!r}")
    if cfg.feedback not in ("sample", "teacher"):
        out.append(f"feedback must be 'sample' (student forcing) or 'teacher', got {cfg.feedback!r}")
    for name in ("embed_dim", "hidden_dim", "epochs", "batch_size"):
        if not (isinstance(getattr(cfg, name), int) and getattr(cfg, name) >= 1):
            out.append(f"{name} must be a whole number >= 1, got {getattr(cfg, name)!r}")
    if not (isinstance(cfg.subset, int) and cfg.subset >= 0):
        out.append(f"subset must be a whole number >= 0 (0: every training record), got {cfg.subset!r}")
    if not cfg.lr > 0:
        out.append(f"lr must be > 0, got {cfg.lr!r}")
    if not 0 <= cfg.dropout < 1:
        out.append(f"dropout must be in [0, 1), got {cfg.dropout!r}")
    return out


def _coerce(field: dataclasses.Field, default, text: str):
    """Read ``text`` (a ``--set`` value) as the type of the field's default."""
    if field.name == "level":
        return text if text == "all" else int(text)
    if isinstance(default, bool):
        if text.lower() not in ("1", "0", "true", "false", "yes", "no"):
            raise ValueError(text)
        return text.lower() in ("1", "true", "yes")
    if isinstance(default, tuple):
        return tuple(int(x) for x in text.replace("x", ",").split(",") if x)
    return type(default)(text)


def make_config(agent: str, overrides: dict | None = None, *, where: str = "--set"):
    """Return ``agent``'s config with ``overrides`` (name -> value or its text) applied; raise on any bad one."""
    if agent not in CONFIGS:
        msg = f"--agent must be one of {tuple(CONFIGS)}, got {agent!r}."
        raise ConfigError(msg)
    cls = CONFIGS[agent]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    base = cls()
    values, problems = {}, []
    for key, value in (overrides or {}).items():
        if key not in fields:
            problems.append(f"{key!r} is not a {agent} setting (known: {', '.join(fields)})")
            continue
        default = getattr(base, key)
        try:
            values[key] = _coerce(fields[key], default, value) if isinstance(value, str) else \
                (tuple(value) if isinstance(default, tuple) else value)
        except ValueError:
            problems.append(f"{key}={value!r} is not a {type(default).__name__}")
    cfg = cls(**values) if not problems else base
    problems += cfg.problems() if not problems else []
    if problems:
        msg = f"{agent} settings ({where}): " + "; ".join(problems) + "."
        raise ConfigError(msg)
    return cfg


def require_transformers(flag: str = "--text-weights") -> None:
    """Raise one line when the ``transformers`` package (needed for a local BERT) is not installed."""
    if importlib.util.find_spec("transformers") is None:
        msg = (f"{flag} loads a local BERT with the transformers package, which is not installed here; "
               "pip install transformers (no weights are downloaded: the folder is read as it is).")
        raise ConfigError(msg)


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    """Read ``KEY=VALUE`` strings (``--set``) into a dict; raise on one without ``=``."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            msg = f"--set takes KEY=VALUE (e.g. --set epochs=5), got {item!r}."
            raise ConfigError(msg)
        out[key.strip()] = value.strip()
    return out


def config_to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)
