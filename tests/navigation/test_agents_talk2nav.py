"""The paper's agent (navigation/agents/talk2nav.py) on a real release: every component trains, the action loss
falls, it beats the random walk on the training split, and its token accuracy is reported beside the paper's.

Tiny settings and fixed seeds on the session's synthetic release (its full routes, where the random walk's SPL
is 0), so the run takes seconds and the margins hold on any CPU.
"""

from __future__ import annotations

import json

import pytest

from navigation.__main__ import main
from navigation.evaluate import evaluate_release

pytest.importorskip("torch")

TINY = {"level": 4, "batch_size": 4, "lr": 0.003, "embed_dim": 32, "hidden_dim": 64, "lang_layers": 1,
        "lang_heads": 2, "match_heads": 2, "cnn_channels": "8,16,16,32,16", "image_hw": "32x64", "memory_px": 40,
        "memory_cnn_channels": "8,16,16,16",
        "pretext_epochs": 1, "pretext_pairs": 64, "match_epochs": 2, "lang_epochs": 8, "eval_every": 0}


@pytest.fixture(scope="module")
def talk2nav_run(synthetic_release, tmp_path_factory):
    out = tmp_path_factory.mktemp("agents") / "talk2nav"
    sets = [x for k, v in TINY.items() for x in ("--set", f"{k}={v}")]
    assert main(["train", "--release", str(synthetic_release), "--agent", "talk2nav", "--out", str(out),
                 "--device", "cpu", "--epochs", "8", "-q", *sets]) == 0
    return out


def test_talk2nav_learns_and_beats_the_random_walk_on_the_training_split(talk2nav_run):
    m = json.loads((talk2nav_run / "metrics.json").read_text())
    hist = m["history"]
    assert {"loss_action", "loss_act", "loss_match_landmark", "loss_match_direction"} <= set(hist[0])
    first, last = hist[0]["loss_action"], sum(h["loss_action"] for h in hist[-3:]) / 3
    assert last < 0.9 * first  # from about ln 8 = 2.1
    assert m["final"]["train"]["spl"] >= m["random_train"]["spl"] + 0.15, (m["final"], m["random_train"])


def test_its_pretraining_stages_report_their_figures(talk2nav_run):
    pre = json.loads((talk2nav_run / "metrics.json").read_text())["pretraining"]
    assert pre["paper_token_accuracy"] == 0.914
    acc = pre["token_accuracy"]
    assert 0.5 < acc["train"] <= 1.0 and acc["test"] is not None  # a two-class accuracy, measured on test too
    assert pre["pretext_pairs"] > 0 and len(pre["pretext_loss"]) == 1
    assert pre["matching_examples"] > 0 and len(pre["matching_loss"]) == 2


def test_its_predictions_score(talk2nav_run, synthetic_release, tmp_path):
    preds = tmp_path / "preds.json"
    assert main(["predict", "--checkpoint", str(talk2nav_run), "--release", str(synthetic_release), "--split", "test",
                 "--out", str(preds), "--device", "cpu", "-q"]) == 0
    report = evaluate_release(synthetic_release, split="test", predictions=preds, sweeps=False)
    assert report["missing"]["count"] == 0 and report["levels"]["all"]["episodes"] > 0


@pytest.mark.parametrize(("setting", "wanted"), [
    ("cnn_channels=32,64", "cnn_channels must be 5 positive filter counts"),
    ("memory_px=64", "memory_px must be a divisor of 200"),
    ("image_hw=30x60", "image_hw must be at least (32, 32)"),
])
def test_bad_talk2nav_settings_are_one_line(synthetic_release, tmp_path, capsys, setting, wanted):
    assert main(["train", "--release", str(synthetic_release), "--agent", "talk2nav", "--out", str(tmp_path / "r"),
                 "--set", setting]) == 2
    err = capsys.readouterr().err.strip()
    assert wanted in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()
