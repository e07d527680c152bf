"""The paper's agent (navigation/agents/talk2nav.py) on a real release: every component trains, the action loss
falls, it beats the random walk on the training split, its token accuracy is reported beside the paper's, and each
ablation of table 6 really removes its module.

Tiny settings and fixed seeds on the session's synthetic release (its full routes, where the random walk's SPL
is 0), so the run takes seconds and the margins hold on any CPU (checked with ``ATEN_CPU_CAPABILITY=default``
and ``=avx2``).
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
EPOCHS = 8


def _sets(settings: dict) -> list[str]:
    return [x for k, v in settings.items() for x in ("--set", f"{k}={v}")]


@pytest.fixture(scope="module")
def talk2nav_run(synthetic_release, tmp_path_factory):
    out = tmp_path_factory.mktemp("agents") / "talk2nav"
    assert main(["train", "--release", str(synthetic_release), "--agent", "talk2nav", "--out", str(out),
                 "--device", "cpu", "--epochs", str(EPOCHS), "-q", *_sets(TINY)]) == 0
    return out


def test_talk2nav_learns_and_beats_the_random_walk_on_the_training_split(talk2nav_run):
    m = json.loads((talk2nav_run / "metrics.json").read_text())
    hist = m["history"]
    assert {"loss_action", "loss_act", "loss_match_landmark", "loss_match_direction"} <= set(hist[0])
    first, last = hist[0]["loss_action"], sum(h["loss_action"] for h in hist[-3:]) / 3
    assert last < 0.9 * first  # from about ln 8 = 2.1
    train, rand, ahead = m["final"]["train"], m["random_train"], m["ahead_train"]
    assert train["episodes"] == rand["episodes"] == ahead["episodes"] == m["train_records"] > 0
    assert train["spl"] >= rand["spl"] + 0.15, (train, rand)
    assert 0 <= ahead["spl"] <= 1  # measured on the same records; not passed at these budgets (test_agents.py)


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


#: What each ablation removes: the parameters (state-dict prefixes) and the one function that would read its input.
ABLATED = {
    "memory": (("memory_cnn.", "cap_direction.", "action.memory_head.", "action.weights.", "controller.keys.memory."),
               "navigation.agents.talk2nav.render_memories"),
    "matching": (("cap_landmark.", "cap_direction.", "action.weights.", "controller.keys."),
                 "navigation.agents._t2n_nets.Captioner.forward"),
    "segments": (("classifier.",), "navigation.agents._t2n_nets.TokenClassifier.forward"),
}


@pytest.mark.parametrize("ablation", sorted(ABLATED))
def test_each_ablation_trains_predicts_scores_and_really_lacks_its_module(ablation, synthetic_release, tmp_path,
                                                                          monkeypatch):
    import torch

    prefixes, reader = ABLATED[ablation]

    def refuse(*args, **kwargs):
        msg = f"--ablate {ablation} still ran {reader}"
        raise AssertionError(msg)

    monkeypatch.setattr(reader, refuse)  # the ablated module's input is never computed
    brief = {**TINY, "lang_epochs": 1, "match_epochs": 1}
    out = tmp_path / ablation
    assert main(["train", "--release", str(synthetic_release), "--agent", "talk2nav", "--out", str(out),
                 "--device", "cpu", "--epochs", "1", "-q", "--ablate", ablation, *_sets(brief)]) == 0
    state = torch.load(out / "model.pt", weights_only=True)["state_dict"]
    assert not [k for k in state if k.startswith(prefixes)], ablation
    assert any(k.startswith("action.view_head.") for k in state) and any(k.startswith("controller.") for k in state)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg[f"use_{ablation}"] is False and all(cfg[f"use_{a}"] for a in ABLATED if a != ablation)
    m = json.loads((out / "metrics.json").read_text())
    assert m["final"]["train"]["episodes"] == m["train_records"] > 0
    preds = tmp_path / "preds.json"
    assert main(["predict", "--checkpoint", str(out), "--release", str(synthetic_release), "--split", "test",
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


def test_recurrent_actions_feed_the_controllers_state_to_both_action_heads(synthetic_release, tmp_path):
    """``recurrent_actions``: the heads read the controller's LSTM state too (wider inputs); it trains and predicts."""
    import torch

    from navigation.agents._t2n_nets import controller_width
    from navigation.agents.config import make_config
    from navigation.env import N_MOVES

    brief = {**TINY, "lang_epochs": 1, "match_epochs": 1}
    out = tmp_path / "recurrent"
    assert main(["train", "--release", str(synthetic_release), "--agent", "talk2nav", "--out", str(out),
                 "--device", "cpu", "--epochs", "1", "-q", "--set", "recurrent_actions=true", *_sets(brief)]) == 0
    state = torch.load(out / "model.pt", weights_only=True)["state_dict"]
    cfg = make_config("talk2nav", {k: str(v) for k, v in brief.items()})
    plain = 2 * cfg.embed_dim + N_MOVES + 1  # view (or memory) and its segment, the road sectors, the distance
    for head in ("view_head", "memory_head"):
        assert state[f"action.{head}.0.weight"].shape[1] == plain + controller_width(cfg)
    assert json.loads((out / "config.json").read_text())["recurrent_actions"] is True
    preds = tmp_path / "preds.json"
    assert main(["predict", "--checkpoint", str(out), "--release", str(synthetic_release), "--split", "test",
                 "--out", str(preds), "--device", "cpu", "-q"]) == 0
    report = evaluate_release(synthetic_release, split="test", predictions=preds, sweeps=False)
    assert report["missing"]["count"] == 0 and report["levels"]["all"]["episodes"] > 0
