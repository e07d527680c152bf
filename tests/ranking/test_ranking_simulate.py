"""The simulated crowd: its visible rule, its noise, its labels, its determinism."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageDraw

from pipeline.__main__ import main
from ranking._data import read_image_rgb
from ranking._synthetic import make_synthetic_panos
from ranking.pairs import PairsConfig, sample_pairs
from ranking.simulate import CrowdConfig, salience, salience_parts, simulate_judgements

JUDGEMENT_FIELDS = {"pair_id", "image_a", "image_b", "winner", "worker_id", "assignment_id", "time_s",
                    "served_left", "created_at", "review", "source"}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    panos = make_synthetic_panos(tmp_path_factory.mktemp("sim") / "gamma" / "panos",
                                 n_routes=3, nodes_per_route=20, size=48, seed=5)
    tasks, _ = sample_pairs([panos], cfg=PairsConfig(n=400, seed=0))
    return panos, tasks


def _truth(panos, tasks):
    sal = {}
    for t in tasks:
        for s in "ab":
            p = t[f"path_{s}"]
            sal.setdefault(p, salience(read_image_rgb(Path(panos) / p)))
    return [sal[t["path_a"]] - sal[t["path_b"]] for t in tasks]


def test_rule_prefers_signs_and_colour_contrast():
    grey = np.full((100, 100, 3), 128, np.uint8)
    facade = grey.copy()
    facade[:, :50] = (168, 92, 70)  # a brick façade (saturated, but a wall: large) beside a grey one
    facade[60:90, 70:74] = (20, 150, 40)  # a green post: saturated, but tall
    im = Image.fromarray(facade.copy())
    ImageDraw.Draw(im).rectangle([55, 5, 74, 14], fill=(230, 20, 20))  # a 20 x 10 sign board
    sign = np.asarray(im)
    assert salience_parts(grey) == (0.0, 0.0)
    assert salience_parts(facade)[0] == 0.0 and salience_parts(facade)[1] > 0.1
    assert salience_parts(sign)[0] == pytest.approx(20 * 10 / 10_000)
    assert salience(grey) < salience(facade) < salience(sign)


def test_a_small_far_sign_with_lettering_counts():
    """A far board whose lettering blends into it (S about 0.5 once rendered) is still a sign."""
    wall = np.full((100, 100, 3), (196, 196, 190), np.uint8)
    im = Image.fromarray(wall.copy())
    ImageDraw.Draw(im).rectangle([30, 40, 51, 45], fill=(106, 61, 128))  # 22 x 6 px, S 0.52
    assert salience_parts(np.asarray(im))[0] == pytest.approx(22 * 6 / 10_000)


def test_noiseless_crowd_follows_the_rule_and_labels_itself(setup):
    panos, tasks = setup
    recs = simulate_judgements(tasks, {"gamma": panos}, CrowdConfig(noise=0.0, tie_rate=0.0))
    diff = _truth(panos, tasks)
    assert len(recs) == len(tasks)
    for r, t, d in zip(recs, tasks, diff):
        assert JUDGEMENT_FIELDS <= set(r)
        assert r["source"] == "simulated" and r["worker_id"].startswith("sim-") and len(r["worker_id"]) == 6
        assert r["pair_id"] == t["pair_id"] and r["served_left"] == t["left"]
        assert r["winner"] == ("a" if d >= 0 else "b")
        assert 1.0 <= r["time_s"] <= 30.0 and r["created_at"].endswith("Z")
    assert {r["worker_id"] for r in recs} == {f"sim-0{k}" for k in range(1, 6)}
    assert 4.0 < np.median([r["time_s"] for r in recs]) < 6.0


def test_noise_flips_that_share_and_ties_only_near_equal(setup):
    panos, tasks = setup
    diff = np.array(_truth(panos, tasks))
    clean = simulate_judgements(tasks, {"gamma": panos}, CrowdConfig(noise=0.0, tie_rate=1.0, tie_margin=0.01))
    noisy = simulate_judgements(tasks, {"gamma": panos}, CrowdConfig(noise=0.25, tie_rate=1.0, tie_margin=0.01))
    tie = np.array([r["winner"] == "tie" for r in clean])
    assert tie.sum() > 0 and np.array_equal(tie, np.abs(diff) < 0.01)
    flipped = [a["winner"] != b["winner"] for a, b in zip(clean, noisy) if a["winner"] != "tie"]
    assert 0.18 < np.mean(flipped) < 0.32
    always = simulate_judgements(tasks, {"gamma": panos}, CrowdConfig(noise=1.0, tie_rate=0.0))
    assert all(r["winner"] == ("b" if d >= 0 else "a") for r, d in zip(always, diff))


def test_per_pair_uses_distinct_workers(setup):
    panos, tasks = setup
    recs = simulate_judgements(tasks[:50], {"gamma": panos}, CrowdConfig(per_pair=3))
    assert len(recs) == 150
    for k in range(50):
        assert len({r["worker_id"] for r in recs[3 * k: 3 * k + 3]}) == 3


def test_cli_is_deterministic_and_rejects_bad_settings(setup, tmp_path, capsys):
    panos, tasks = setup
    tfile = tmp_path / "tasks.jsonl"
    tfile.write_text("".join(json.dumps(t) + "\n" for t in tasks[:40]))
    outs = []
    for k in range(2):
        out = tmp_path / f"j{k}.jsonl"
        assert main(["-q", "simulate-rank", "--tasks", str(tfile), "--panos", str(panos), "--out", str(out),
                     "--seed", "4"]) == 0
        outs.append(out.read_text())
    assert outs[0] == outs[1] and len(outs[0].splitlines()) == 40
    assert main(["-q", "simulate-rank", "--tasks", str(tfile), "--panos", str(panos), "--out",
                 str(tmp_path / "x.jsonl"), "--noise", "1.5"]) == 2
    assert "noise must be in [0, 1], got 1.5" in capsys.readouterr().err
    assert not (tmp_path / "x.jsonl").exists()


def test_never_overwrites_human_judgements(setup, tmp_path, capsys):
    panos, tasks = setup
    tfile = tmp_path / "tasks.jsonl"
    tfile.write_text("".join(json.dumps(t) + "\n" for t in tasks[:5]))
    out = tmp_path / "judgements.jsonl"
    human = json.dumps({"pair_id": tasks[0]["pair_id"], "winner": "a", "source": "human"}) + "\n"
    out.write_text(human)
    args = ["-q", "simulate-rank", "--tasks", str(tfile), "--panos", str(panos), "--out", str(out)]
    assert main(args) == 2
    assert "holds 1 human judgements; the simulated crowd will not overwrite them" in capsys.readouterr().err
    assert out.read_text() == human
    assert main([*args, "--force"]) == 0 and len(out.read_text().splitlines()) == 5
