"""``python -m pipeline ranker``: train the Siamese Huber-rank landmark scorer (``ranking.train``)."""

from __future__ import annotations

from pipeline.compute import add_scheduler_argument


def add_arguments(parser) -> None:
    """Add the ``ranker`` stage's options to ``parser``; flags left out take the region config's ``[ranker]``."""
    parser.add_argument("--judgements", required=True, metavar="FILE",
                        help="preference judgements (crowd/judgements.jsonl: app export or simulate-rank)")
    parser.add_argument("--panos", action="append", required=True, metavar="DIR",
                        help="panos folder holding the judged images (repeat for several regions)")
    parser.add_argument("--region", action="append", metavar="NAME",
                        help="region name per --panos (default: the folder above panos/); "
                             "its config's [ranker] sets defaults")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="ranker folder to write (model.pt, metrics.json, curve.png)")
    parser.add_argument("--epochs", type=int, help="maximum epochs (default 12, or the config's)")
    parser.add_argument("--seed", type=int, help="random seed (default 0, or the config's)")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"],
                        help="where to train (default auto: a GPU when present)")
    parser.add_argument("--batch-size", type=int, help="pairs per step (default 32)")
    parser.add_argument("--lr", type=float, help="Adam learning rate (default 2e-3, cosine-decayed)")
    parser.add_argument("--threads", type=int,
                        help="torch CPU threads (default: torch's; 1 is fastest on a busy machine)")
    parser.add_argument("--input-size", type=int, help="image side in pixels (default 128)")
    parser.add_argument("--backbone", choices=["small", "resnet101"],
                        help="small (the paper's CNN) or resnet101 (extra install)")
    parser.add_argument("--resnet-weights", metavar="FILE",
                        help="torchvision ResNet-101 state dict for --backbone resnet101")
    parser.add_argument("--unit", choices=["front", "panorama"], help="what the judged images are (default front)")
    parser.add_argument("--resume", action="store_true", help="start from --out/model.pt (must match the config)")
    parser.add_argument("--no-score", action="store_true", help="skip scoring every indexed view after training")
    add_scheduler_argument(parser)  # where the views are scored (pipeline/compute.py)


def run(args) -> int:
    """Train the ranker, then score every indexed view (:func:`ranking.train.run`)."""
    from ranking import train

    return train.run(args)
