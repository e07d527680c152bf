"""Training from judgement files: the simulated-crowd accuracy bar, determinism, ties, bad input."""

import json
import shutil
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest

from core.io import write_jsonl
from pipeline.__main__ import main
from ranking._errors import CheckpointError, NoJudgementsError, UnknownImagesError
from ranking._synthetic import make_synthetic_panos
from ranking.holdout import Holdout, held_out_views
from ranking.model import RankerConfig, load_checkpoint
from ranking.pairs import PairsConfig, sample_pairs
from ranking.simulate import CrowdConfig, simulate_judgements
from ranking.train import TrainConfig, fit_from_files

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
# The paper's five-block CNN at reduced width and input size, so the test is fast on two cores.
SMALL = RankerConfig(input_size=32, channels=(16, 32, 64, 64, 32))
#: The claim: the ranker learns a crowd that flips 10% of its answers to this held-out pairwise accuracy.
BAR = 0.80
N_PAIRS = 4000
# A crowd that says "tie" (as a person says "about the same") when two images' salience is
# within 0.06 of each other, and flips 10% of the answers it does give. Ties are neither trained
# on nor scored. With the default near-tie margin and 800 pairs (160 held out, one judgement =
# 0.006) the figure was 0.7987-0.8113 depending on the CPU's float32 kernels (issue 14).
NOISY_CROWD = CrowdConfig(noise=0.1, tie_margin=0.06, tie_rate=1.0, seed=0)
# Half of 4,000 pairs held out: the figure is a mean over ~1,650 decided judgements, so another
# CPU's kernels (another training trajectory) move it by thousandths, not by the margin.
ACCURACY_TRAIN = TrainConfig(epochs=4, val_fraction=0.5, threads=1, seed=0)


@pytest.fixture(scope="module")
def crowd(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    panos = make_synthetic_panos(root / "epsilon" / "panos", n_routes=6, nodes_per_route=30, size=48, seed=11)
    tasks, _ = sample_pairs([panos], cfg=PairsConfig(n=N_PAIRS, seed=0))
    judgements = simulate_judgements(tasks, {"epsilon": panos}, NOISY_CROWD)
    path = root / "judgements.jsonl"
    write_jsonl(path, judgements)
    return panos, path, judgements


def _drop_timing(m):
    return {k: v for k, v in m.items() if k not in ("timing", "model_hash")}


def test_learns_the_simulated_crowd_at_ten_percent_noise(crowd, tmp_path):
    panos, path, judgements = crowd
    out = tmp_path / "ranker"
    m = fit_from_files(path, [panos], out, model_cfg=SMALL, cfg=ACCURACY_TRAIN, progress=False)
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(out / "metrics.json", ARTIFACTS / "ranker_metrics.json")  # the figure, for bench/RESULTS.md
    # 0.852-0.858 over CPU kernel settings and thread counts, 0.836-0.859 over training seeds
    # (bench/RESULTS.md, "Trained-model tests across CPU kernels"); the flipped 10% caps it near 0.90.
    assert m["val_accuracy"] >= BAR, m["history"]
    assert m["n_val_pairs"] == N_PAIRS // 2 and m["n_train_pairs"] == N_PAIRS // 2
    assert m["sources"] == {"simulated": N_PAIRS}
    n_tie = sum(j["winner"] == "tie" for j in judgements)
    assert 0 < m["n_ties"] == n_tie < N_PAIRS // 4
    assert m["n_train_judgements"] + m["n_val_judgements"] == N_PAIRS - n_tie
    assert {p.name for p in out.iterdir()} == {"model.pt", "metrics.json", "curve.png"}
    assert json.loads((out / "metrics.json").read_text())["val_accuracy"] == m["val_accuracy"]
    _, payload = load_checkpoint(out / "model.pt", expect=SMALL)
    assert payload["data_hash"] == m["data_hash"] and payload["metrics"]["val_accuracy"] == m["val_accuracy"]
    shutil.copy(out / "curve.png", ARTIFACTS / "ranker_curve.png")


def test_same_seed_same_metrics(crowd, tmp_path, tiny_config):
    panos, _, judgements = crowd
    path = tmp_path / "j.jsonl"
    write_jsonl(path, judgements[:120])
    cfg = TrainConfig(epochs=2, threads=1, seed=3)
    a = fit_from_files(path, [panos], tmp_path / "a", model_cfg=tiny_config, cfg=cfg, progress=False)
    b = fit_from_files(path, [panos], tmp_path / "b", model_cfg=tiny_config, cfg=cfg, progress=False)
    assert _drop_timing(a) == _drop_timing(b)
    assert a["model_hash"] == b["model_hash"]
    c = fit_from_files(path, [panos], tmp_path / "c", model_cfg=tiny_config,
                       cfg=TrainConfig(epochs=2, threads=1, seed=4), progress=False)
    assert c["history"] != a["history"]


def test_ties_are_counted_not_trained_on(crowd, tmp_path, tiny_config):
    panos, _, judgements = crowd
    recs = [dict(j, winner="a") for j in judgements[:60]]
    for j in recs[::3]:
        j["winner"] = "tie"
    recs[1]["review"] = "rejected"
    path = tmp_path / "j.jsonl"
    write_jsonl(path, recs)
    m = fit_from_files(path, [panos], tmp_path / "r", model_cfg=tiny_config,
                       cfg=TrainConfig(epochs=1, threads=1), progress=False)
    assert m["n_judgements"] == 60 and m["n_rejected"] == 1 and m["n_ties"] == 20
    assert m["n_ties_train"] + m["n_ties_val"] == 20
    assert m["n_train_judgements"] + m["n_val_judgements"] == 39
    for j in recs:
        j["winner"] = "tie"
    write_jsonl(path, recs)
    with pytest.raises(NoJudgementsError, match=r"no decided \(non-tie\) judgements"):
        fit_from_files(path, [panos], tmp_path / "r2", model_cfg=tiny_config, cfg=TrainConfig(epochs=1), progress=False)
    assert not (tmp_path / "r2").exists()


def _cli(*args):
    return main(["-q", "ranker", *map(str, args)])


def test_no_judgements_says_how_to_get_them(crowd, tmp_path, capsys):
    panos, _, _ = crowd
    assert _cli("--judgements", tmp_path / "none.jsonl", "--panos", panos, "--out", tmp_path / "r") == 2
    err = capsys.readouterr().err
    assert err.startswith("error: No preference judgements at") and err.count("\n") == 1
    assert "annotation app" in err and "python -m pipeline simulate-rank" in err and "make pairs ranker" in err
    (tmp_path / "empty.jsonl").write_text("")
    assert _cli("--judgements", tmp_path / "empty.jsonl", "--panos", panos, "--out", tmp_path / "r") == 2
    assert "holds no judgements yet" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_unknown_images_are_listed(crowd, tmp_path):
    panos, _, judgements = crowd
    recs = [dict(j) for j in judgements[:10]]
    recs[2]["image_a"] = "render-999-h000"
    recs[5]["image_b"] = "google-XYZ"
    path = tmp_path / "j.jsonl"
    write_jsonl(path, recs)
    with pytest.raises(UnknownImagesError) as e:
        fit_from_files(path, [panos], tmp_path / "r", progress=False)
    assert str(e.value).startswith("2 images named by the judgements are in no panos index given")
    assert "['google-XYZ', 'render-999-h000']" in str(e.value)


def test_bad_judgement_lines_are_reported_together(crowd, tmp_path):
    panos, _, judgements = crowd
    recs = [dict(j) for j in judgements[:4]]
    recs[0]["winner"] = "left"
    del recs[2]["pair_id"]
    path = tmp_path / "j.jsonl"
    write_jsonl(path, recs)
    with pytest.raises(Exception, match=r"line 1 has winner 'left' .*; line 3 lacks \['pair_id'\]"):
        fit_from_files(path, [panos], tmp_path / "r", progress=False)


def test_resume_from_a_different_config_is_refused(crowd, tmp_path, capsys):
    panos, _, judgements = crowd
    path = tmp_path / "j.jsonl"
    write_jsonl(path, judgements[:40])
    out = tmp_path / "r"
    args = ["--judgements", path, "--panos", panos, "--out", out, "--epochs", "1", "--no-score", "--threads", "1"]
    assert _cli(*args, "--input-size", "32") == 0
    before = (out / "model.pt").read_bytes()
    assert _cli(*args, "--input-size", "48", "--resume") == 2
    err = capsys.readouterr().err
    assert "was trained with a different ranker config (input_size: checkpoint 32 vs asked 48)" in err
    assert (out / "model.pt").read_bytes() == before
    with pytest.raises(CheckpointError):
        load_checkpoint(out / "model.pt", expect=RankerConfig(input_size=48))


def test_cuda_without_a_gpu_is_a_clear_error(crowd, tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    panos, path, _ = crowd
    assert _cli("--judgements", path, "--panos", panos, "--out", tmp_path / "r", "--device", "cuda") == 2
    assert "--device cuda was asked for but torch sees no CUDA GPU" in capsys.readouterr().err


# -- held-out views and grouped pairs ------------------------------------------------------
def test_view_split_keeps_held_out_views_out_of_training(crowd, tmp_path, tiny_config):
    panos, path, judgements = crowd
    index = pd.read_parquet(panos / "index.parquet")
    view = TrainConfig(epochs=1, threads=1, split="view", val_fraction=0.3, split_block_m=50.0)
    held = dict(zip(index["pano_id"], held_out_views(index["lat"], index["lon"], Holdout.of(view))))
    side = Counter("val" if held[j["image_a"]] and held[j["image_b"]] else
                   "cross" if held[j["image_a"]] != held[j["image_b"]] else "train" for j in judgements)
    m = fit_from_files(path, [panos], tmp_path / "v", model_cfg=tiny_config, cfg=view, progress=False)
    # The fixture's pairs were drawn without the split, so some straddle it: counted, never used.
    assert (m["n_train_pairs"], m["n_val_pairs"], m["n_cross_pairs"]) == (side["train"], side["val"], side["cross"])
    assert m["n_val_images"] == sum(held.values()) and m["n_val_images_in_training"] == 0
    # Split by pair, nearly every held-out view was also judged in training.
    p = fit_from_files(path, [panos], tmp_path / "p", model_cfg=tiny_config, cfg=TrainConfig(epochs=1, threads=1),
                       progress=False)
    assert p["n_cross_pairs"] == 0 and p["n_val_images_in_training"] > 0.9 * p["n_val_images"]


def test_a_group_step_is_the_siamese_step_with_each_image_scored_once(tiny_config):
    import torch

    from ranking.model import pick_device
    from ranking.train import TrainingPairs, _Trainer

    g = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (6, 3, 32, 32), dtype=torch.uint8, generator=g)
    pos = torch.tensor([0, 0, 1, 3, 4, 2, 5])
    neg = torch.tensor([1, 2, 2, 4, 5, 5, 3])
    data = TrainingPairs(images, pos, neg, pos[:0], neg[:0], groups=torch.tensor([0, 0, 0, 1, 1, 1, 1]))
    cfg = TrainConfig(flip=False, threads=1, batch_size=7)
    grouped = _Trainer(data, tiny_config, cfg, pick_device("cpu"), None)
    paired = _Trainer(TrainingPairs(images, pos, neg, pos[:0], neg[:0]), tiny_config, cfg, pick_device("cpu"), None)
    _, loss = paired.model(images[pos], images[neg])  # two forward passes per pair: 14 images
    assert grouped._group_step(torch.arange(7)) == pytest.approx(loss.item() * 7, rel=1e-5)  # 6 images
    loss.backward()  # the same gradient (the group step has stepped; its .grad is still there)
    ga = torch.cat([p.grad.flatten() for p in grouped.model.parameters()])
    gb = torch.cat([p.grad.flatten() for p in paired.model.parameters()])
    # Equal up to float32 round-off: the sums run in another order.
    assert (ga - gb).norm() <= 1e-4 * gb.norm()
    total, seen = grouped.epoch()
    assert seen == 7 and len(grouped.group_rows) == 2


def test_grouped_judgements_train_by_group(crowd, tmp_path, tiny_config):
    panos, _, _ = crowd
    tasks, _ = sample_pairs([panos], cfg=PairsConfig(n=300, seed=0, group_size=6, gold_n=0))
    path = tmp_path / "g.jsonl"
    write_jsonl(path, simulate_judgements(tasks, {"epsilon": panos}, NOISY_CROWD))
    cfg = TrainConfig(epochs=2, threads=1, batch_size=45, seed=2)
    a = fit_from_files(path, [panos], tmp_path / "a", model_cfg=tiny_config, cfg=cfg, progress=False)
    b = fit_from_files(path, [panos], tmp_path / "b", model_cfg=tiny_config, cfg=cfg, progress=False)
    assert _drop_timing(a) == _drop_timing(b)
    # Split by pair, a group's pairs fall on both sides; the training side keeps most groups.
    assert 0.8 * len({t["group"] for t in tasks}) < a["n_groups"] <= len({t["group"] for t in tasks})
    assert a["history"][0]["train_loss"] != a["history"][1]["train_loss"]
