"""The release: layout, schema, determinism, review policy, imagery terms, Touchdown, Parquet, Croissant."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pandas as pd
import pytest
from jsonschema import Draft202012Validator

from core import io as _io
from core.errors import EmptyRegionError, InputFileError
from pipeline import config, export
from pipeline.synthetic import synthesize_curated_region as make_region
from pipeline.synthetic import write_region_config


@pytest.fixture(scope="module")
def release(synthetic_export):
    """The session's synthetic release (tests/conftest.py): (folder, summary, region)."""
    return synthetic_export


REQUIRED = ["schema.json", "routes/train.jsonl", "routes/val.jsonl", "routes/test.jsonl", "touchdown/train.jsonl",
            "touchdown/dev.jsonl", "touchdown/test.jsonl", "touchdown/train.json", "touchdown/dev.json",
            "touchdown/test.json", "graph/nodes.txt", "graph/links.txt", "graph/nodes_precise.csv",
            "graph/links_precise.csv", "graph/nodes.parquet",
            "graph/edges.parquet", "graph/pois.parquet", "graph/buildings.parquet", "stats.json", "STATS.md",
            "croissant.json", "checksums.sha256",
            "DATASHEET.md", "manifest.json", "figures/length_landmark.png", "figures/length_directional.png",
            "figures/length_navigational.png", "parquet/train.parquet", "levels/1/train.jsonl", "levels/all.json",
            "panos/index.parquet"]


def test_release_has_every_interface_file(release):
    out, summary, _ = release
    missing = [p for p in REQUIRED if not (out / p).is_file()]
    assert missing == []
    assert summary["records"] == 10 and summary["splits"] == {"train": 7, "val": 1, "test": 2}
    assert summary["levels"] == {"1": 40, "2": 30, "3": 20, "4": 10}


def test_every_record_validates_against_the_shipped_schema(release):
    out, _, _ = release
    schema = json.loads((out / "schema.json").read_text())
    Draft202012Validator.check_schema(schema)
    v = Draft202012Validator(schema)
    n = 0
    for pattern in ("routes/*.jsonl", "levels/*/*.jsonl", "touchdown/*.jsonl"):
        for p in out.glob(pattern):
            for rec in _io.read_jsonl(p):
                assert list(v.iter_errors(rec)) == []
                n += 1
    assert n == 10 + 90 + 10


def test_route_record_contents(release):
    out, _, region = release
    recs = [r for s in ("train", "val", "test") for r in _io.read_jsonl(out / "routes" / f"{s}.jsonl")]
    raw = {d["description_id"]: d for d in _io.read_jsonl(region / "crowd" / "descriptions.jsonl")}
    r = recs[0]
    assert len(r["nodes"]) == len(r["pano_ids"]) == len(r["coordinates"]) == len(r["actions"])
    assert r["actions"][-1] == 8 and all(0 <= a < 8 for a in r["actions"][:-1])
    assert r["landmarks"][-1]["position"] == len(r["nodes"]) - 1 and len(r["landmarks"]) == 4
    assert r["descriptions"]["raw"]["landmarks"] == raw[r["id"]]["landmarks"]
    assert r["worker_id"].startswith("w-") and r["worker_id"] != raw[r["id"]]["worker_id"]
    assert r["provenance"] == "simulated" and r["timings"]["time_s"] == raw[r["id"]]["time_s"]
    for sp in r["instruction"]["spans"]:
        seg = r["segments"][sp["index"] - 1][sp["kind"]]
        assert r["instruction"]["text"][sp["start"]:sp["end"]] == seg
    # Pseudonyms are stable per worker and differ between workers.
    by_worker = {}
    for rec in recs:
        by_worker.setdefault(raw[rec["id"]]["worker_id"], set()).add(rec["worker_id"])
    assert all(len(v) == 1 for v in by_worker.values())
    assert len({next(iter(v)) for v in by_worker.values()}) == len(by_worker)


def test_memory_images_are_written_with_their_scale(release):
    from navigation import memory

    out, _, _ = release
    r = _io.read_jsonl(out / "routes" / "train.jsonl")[0]
    assert [m["segment"] for m in r["memory"]] == [1, 2, 3, 4]
    for m, (a, b) in zip(r["memory"], r["sub_routes"]):
        rgb = memory.load_memory_rgb(out / m["path"])
        assert rgb.shape == (200, 200, 3)
        c = r["coordinates"][a : b + 1]
        xy = memory.xy_from_latlon([x[0] for x in c], [x[1] for x in c])
        assert m["scale_m_per_px"] == memory.scale_for_extent(memory.path_extent_m(xy))
        assert tuple(rgb[100, 100]) == memory.MARKER_BLUE


def test_export_is_deterministic_apart_from_the_manifest_timestamp(release, tmp_path):
    out, _, region = release
    again = tmp_path / "v1"
    export.export_release(region, again, region="synth", version="v1", progress=False)
    a = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    b = sorted(p.relative_to(again).as_posix() for p in again.rglob("*") if p.is_file())
    assert a == b
    assert "map.gpkg" in a  # a GeoPackage stamps its layers with the time unless told not to (pipeline/_gis.py)
    differ = [p for p in a if (out / p).read_bytes() != (again / p).read_bytes()]
    # checksums.sha256 lists manifest.json, so it differs too, in the manifest's line only.
    assert differ == ["checksums.sha256", "manifest.json"]
    c1, c2 = ((d / "checksums.sha256").read_text().splitlines() for d in (out, again))
    assert [x.split("  ", 1)[1] for x, y in zip(c1, c2, strict=True) if x != y] == ["manifest.json"]
    m1, m2 = (json.loads((d / "manifest.json").read_text()) for d in (out, again))
    assert {k for k in m1 if m1[k] != m2[k]} == {"created_at"}


def test_checksums_cover_every_file_but_themselves(release):
    out, _, _ = release
    lines = (out / "checksums.sha256").read_text().splitlines()
    listed = {}
    for line in lines:
        digest, rel = line.split("  ", 1)
        listed[rel] = digest
    files = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert set(listed) == files - {"checksums.sha256"}
    assert {"manifest.json", "map.gpkg", "graph/trees.parquet"} <= set(listed)
    for rel, digest in listed.items():
        assert hashlib.sha256((out / rel).read_bytes()).hexdigest() == digest
    # Not circular: the manifest (listed here) holds no hash of checksums.sha256 and names no checksum file.
    manifest = (out / "manifest.json").read_text()
    assert hashlib.sha256((out / "checksums.sha256").read_bytes()).hexdigest() not in manifest
    assert "checksums.sha256" not in manifest


def test_touchdown_files_match_the_touchdown_graph(release):
    out, _, _ = release
    # Touchdown's format: no header row, integer yaw and heading (tests/test_touchdown_compat.py reads them as it does).
    nodes = pd.read_csv(out / "graph" / "nodes.txt", header=None, names=["panoid", "yaw", "lat", "lng"])
    links = pd.read_csv(out / "graph" / "links.txt", header=None, names=["start", "heading", "end"])
    assert nodes["yaw"].dtype.kind == "i" and links["heading"].dtype.kind == "i" and nodes["panoid"].iloc[0] != "panoid"
    ids = set(nodes["panoid"])
    edges = set(zip(links["start"], links["end"]))
    for split in ("train", "dev", "test"):
        for t in _io.read_jsonl(out / "touchdown" / f"{split}.jsonl"):
            assert set(t) >= {"route_panoids", "navigation_text", "start_heading", "end_heading", "route_id"}
            assert set(t["route_panoids"]) <= ids
            assert all(e in edges for e in zip(t["route_panoids"], t["route_panoids"][1:]))


def test_pois_are_linked_to_the_edge_they_face(release):
    out, _, region = release
    pois = pd.read_parquet(out / "graph" / "pois.parquet")
    assert {"edge_u", "edge_v", "distance_m", "side"} <= set(pois.columns)
    # The generator puts every POI 6 m north of a west-east street, 8 m east of a node (grid 14 x 14, 20 m).
    assert (pois["distance_m"] - 6.0).abs().max() < 0.05
    assert (pois["edge_v"] - pois["edge_u"] == 1).all() and (pois["side"] == "left").all()
    assert {"Starbucks", "Kiasma"} <= set(pois["name"])


def test_stats_reproduce_table1(release):
    out, _, _ = release
    stats = json.loads((out / "stats.json").read_text())
    keys = [r["key"] for r in stats["table1"]]
    assert len(keys) == 12 and keys[0] == "routes" and keys[-1] == "sub_unit_correspondence"
    v = stats["values"]
    assert v["routes"] == 10 and v["descriptions"] == 10 and v["landmark_descriptions"] == 40
    assert v["directional_descriptions"] == 40 and v["descriptions_per_path"] == 1.0
    row = stats["table1"][0]
    assert (row["r2r"], row["touchdown"], row["talk2nav_paper"]) == (7189, 9326, 10714)
    md = (out / "STATS.md").read_text()
    assert "| # of navigational routes | 7,189 | 9,326 | 10,714 | 10 |" in md


def test_datasheet_sections_and_simulated_share(release):
    out, _, _ = release
    ds = (out / "DATASHEET.md").read_text()
    for section in ("## Motivation", "## Composition", "## Collection process", "## Uses",
                    "## Distribution and licences"):
        assert section in ds
    assert "Share of simulated records: 10 of 10 (100.0 %)" in ds
    assert "Open Database License (ODbL)" in ds and "**Pay.**" in ds and "Median time per route description" in ds


def test_release_without_a_follow_task_says_so(release):
    out, _, _ = release
    assert json.loads((out / "stats.json").read_text())["human_follow"] is None
    assert "No follow task was run for this release" in (out / "DATASHEET.md").read_text()


def test_follow_task_human_row_reaches_stats_and_datasheet(tmp_path):
    region = make_region(tmp_path / "f", n_routes=3, write_images=False)
    rows = [{"source": "human", "level": "4", "n": 6, "spl": 0.5, "ne_m": 140.25, "success": 0.6667, "ndtw": 0.41,
             "sdtw": 0.3, "tc": 0.5, "spd_m": 150.0, "sed": 0.2, "steps": 48.5}]
    summary = {"rows": rows, "walks": 6, "rejected_left_out": 0,
               "paper_human_row": {"spl": 0.611, "ne_m": 124.5, "steps": 35.5}, "note": "n"}
    _io.write_json(region / "crowd" / "follows_summary.json", summary)
    out = region / "release" / "v1"
    export.export_release(region, out, region="f", version="v1", progress=False)
    stats = json.loads((out / "stats.json").read_text())
    assert stats["human_follow"]["rows"] == rows and stats["human_follow"]["walks"] == 6
    ds = (out / "DATASHEET.md").read_text()
    assert "| human | 4 | 6 | 50.0 | 140.2 | 66.7 | 0.410 | 48.5 |" in ds
    assert "| paper (Table 3, people) | 4 | - | 61.1 | 124.5 | - | - | 35.5 |" in ds
    assert "stand-in follower" not in ds  # no simulated rows here
    manifest = json.loads((out / "manifest.json").read_text())
    assert "crowd/follows_summary.json" in manifest["inputs"]
    (region / "crowd" / "follows_summary.json").write_text("{not json")
    with pytest.raises(InputFileError,
                       match=r"follows_summary.json' is not readable JSON .*; export the crowd data again"):
        export.export_release(region, region / "release" / "v2", region="f", version="v2", progress=False)
    assert not (region / "release" / "v2").exists()


def test_croissant_validates_and_lists_the_parquet_files(release):
    out, _, _ = release
    export.validate_croissant(out / "croissant.json")
    cr = json.loads((out / "croissant.json").read_text())
    urls = {d["contentUrl"]: d["sha256"] for d in cr["distribution"]}
    assert hashlib.sha256((out / "parquet" / "train.parquet").read_bytes()).hexdigest() == urls["parquet/train.parquet"]


def test_parquet_view_loads_with_datasets(release, tmp_path):
    import datasets

    out, summary, _ = release
    files = {s: str(out / "parquet" / f"{s}.parquet") for s in ("train", "val", "test")}
    ds = datasets.load_dataset("parquet", data_files=files, cache_dir=str(tmp_path / "hf"))
    assert {s: ds[s].num_rows for s in files} == summary["splits"]
    row = ds["train"][0]
    assert row["actions"][-1] == 8 and len(row["landmarks"]) == 4 and row["text"]


def test_images_are_copied_for_the_renderer(release):
    out, summary, _ = release
    idx = pd.read_parquet(out / "panos" / "index.parquet")
    assert idx["included"].all() and summary["panoramas"]["included"] == len(idx)
    assert all((out / p).is_file() for p in idx["path"])


def test_google_imagery_is_not_redistributed_but_can_be_fetched(tmp_path):
    region = make_region(tmp_path / "g", n_routes=4, provider="google")
    out = tmp_path / "g" / "release" / "v1"
    summary = export.export_release(region, out, region="g", progress=False)
    assert summary["panoramas"]["included"] == 0
    assert not (out / "panos" / "images").exists()
    csv = pd.read_csv(out / "panos" / "google_panos.csv")
    assert {"pano_id", "source_pano_id", "lat", "lon", "capture_date"} <= set(csv.columns)
    assert "GOOGLE_MAPS_API_KEY" in (out / "panos" / "fetch_google_panos.py").read_text()
    compile((out / "panos" / "fetch_google_panos.py").read_text(), "fetch_google_panos.py", "exec")


def test_mapillary_imagery_ships_with_attribution(tmp_path):
    region = make_region(tmp_path / "m", n_routes=4, provider="mapillary")
    out = tmp_path / "m" / "release" / "v1"
    summary = export.export_release(region, out, region="m", progress=False)
    assert summary["panoramas"]["included"] == summary["panoramas"]["panoramas"] > 0
    att = (out / "panos" / "ATTRIBUTION.md").read_text()
    assert "CC-BY-SA" in att and "Mapillary contributors" in att


def test_unreviewed_and_rejected_are_refused_and_counted(tmp_path):
    region = make_region(tmp_path / "u", n_routes=6, write_images=False)
    p = region / "curated" / "descriptions.jsonl"
    recs = _io.read_jsonl(p)
    recs[0]["review"] = "rejected"
    recs[1]["review"] = recs[2]["review"] = "pending"
    _io.write_jsonl(p, recs)
    s = export.export_release(region, region / "release" / "a", region="u", progress=False)
    assert s["records"] == 3
    assert s["left_out"] == {"rejected in review": 1, "not reviewed (pending; use --allow-unreviewed)": 2}
    s2 = export.export_release(region, region / "release" / "b", region="u", allow_unreviewed=True, progress=False)
    assert s2["records"] == 5 and s2["left_out"] == {"rejected in review": 1}
    m = json.loads((region / "release" / "b" / "manifest.json").read_text())
    assert m["allow_unreviewed"] is True
    assert "UNREVIEWED" in (region / "release" / "b" / "DATASHEET.md").read_text()


def test_nothing_to_release_is_one_clear_error(tmp_path):
    region = make_region(tmp_path / "n", n_routes=3, review="pending", write_images=False)
    with pytest.raises(EmptyRegionError,
                       match=r"all 3 descriptions were left out "
                             r"\(not reviewed \(pending; use --allow-unreviewed\): 3\)"):
        export.export_release(region, region / "release" / "v1", region="n", progress=False)


def test_unseen_split_release_is_node_disjoint(tmp_path):
    region = make_region(tmp_path / "x", n_routes=40, write_images=False)
    cfg = export.ExportConfig(split="unseen", unseen_by="grid", unseen_cell_m=80.0)
    s = export.export_release(region, region / "release" / "v1", region="x", config=cfg, progress=False)
    out = region / "release" / "v1"
    recs = {sp: _io.read_jsonl(out / "routes" / f"{sp}.jsonl") for sp in ("train", "val", "test")}
    train_nodes = {n for r in recs["train"] for n in r["nodes"]}
    assert all(not train_nodes.intersection(r["nodes"]) for sp in ("val", "test") for r in recs[sp])
    m = json.loads((out / "manifest.json").read_text())
    assert m["split"]["mode"] == "unseen" and s["records"] + sum(
        v for k, v in s["left_out"].items() if k.startswith("unseen")) == 40


def test_export_stage_cli(tmp_path, monkeypatch, caplog, capsys):
    from pipeline.__main__ import main

    monkeypatch.setattr(config, "DATA_DIR", tmp_path)
    monkeypatch.setattr(config, "REGIONS_DIR", tmp_path / "regions")
    write_region_config(tmp_path / "regions", "cli", '[export]\nversion = "v2"\n')
    caplog.set_level("INFO")
    assert main(["-q", "export", "--region", "cli"]) == 2
    assert "lacks 'graph/nodes.parquet' (run `python -m pipeline graph`)" in capsys.readouterr().err
    make_region(tmp_path / "cli", n_routes=5, write_images=False)
    assert main(["-q", "export", "--region", "cli", "--no-images"]) == 0
    assert (tmp_path / "cli" / "release" / "v2" / "checksums.sha256").is_file()
    assert "Released 5 descriptions of 5 routes" in caplog.text
    assert main(["-q", "export", "--region", "cli", "--version", "../evil"]) == 2
    assert "--version must be letters" in capsys.readouterr().err


def test_per_step_memory_images_are_optional(tmp_path):
    region = make_region(tmp_path / "s", n_routes=3, write_images=False)
    cfg = export.ExportConfig(memory_steps=True)
    s = export.export_release(region, region / "release" / "v1", region="s", config=cfg, progress=False)
    out = region / "release" / "v1"
    recs = [r for sp in ("train", "val", "test") for r in _io.read_jsonl(out / "routes" / f"{sp}.jsonl")]
    n_steps = 0
    for r in recs:
        for m, (a, b) in zip(r["memory"], r["sub_routes"]):
            assert len(m["steps"]) == b - a + 1
            scales = [x["scale_m_per_px"] for x in m["steps"]]
            assert scales == sorted(scales) and scales[-1] == m["scale_m_per_px"]
            assert all((out / x["path"]).is_file() for x in m["steps"])
            assert (out / m["steps"][-1]["path"]).read_bytes() == (out / m["path"]).read_bytes()
            n_steps += len(m["steps"])
    assert s["memory_images"] == 4 * len(recs) + n_steps


def test_memory_images_from_the_pool_equal_the_serial_ones(release, tmp_path):
    import copy

    out, _, _ = release
    recs = [r for sp in ("train", "val", "test") for r in _io.read_jsonl(out / "routes" / f"{sp}.jsonl")]
    a, b = copy.deepcopy(recs), copy.deepcopy(recs)
    da, db = {}, {}
    na = export.write_memory_images(a, tmp_path / "serial", steps=False, workers=1, digests=da)
    nb = export.write_memory_images(b, tmp_path / "pool", steps=False, workers=2, digests=db, pool_min_routes=0)
    assert na == nb == 4 * len(recs) and da == db
    assert [r["memory"] for r in a] == [r["memory"] for r in b] == [r["memory"] for r in recs]


def test_memory_images_are_rendered_a_chunk_of_routes_at_a_time(release, tmp_path, monkeypatch):
    import copy

    from pipeline import _export_records

    out, _, _ = release
    recs = [r for sp in ("train", "val", "test") for r in _io.read_jsonl(out / "routes" / f"{sp}.jsonl")]
    jobs = [(r["route_id"], r["coordinates"], r["sub_routes"], False) for r in recs[:3]]
    rendered = _export_records.render_memory_chunk(jobs)  # bytes only: nothing is written
    assert [[e for e, _ in route] for route in rendered] == [r["memory"] for r in recs[:3]]
    for route, r in zip(rendered, recs[:3]):
        for (_, files), m in zip(route, r["memory"]):
            assert [rel for rel, _ in files] == [m["path"]]
            assert files[0][1] == (out / m["path"]).read_bytes()
    seen = []
    monkeypatch.setattr(_export_records, "MEMORY_CHUNK_ROUTES", 2)
    monkeypatch.setattr(_export_records, "render_memory_chunk",
                        lambda batch: seen.append(len(batch)) or [_export_records._route_memory(j) for j in batch])
    a = copy.deepcopy(recs)
    export.write_memory_images(a, tmp_path / "small", steps=False, workers=1)
    assert seen and max(seen) == 2 and sum(seen) == len({r["route_id"] for r in recs})
    assert [r["memory"] for r in a] == [r["memory"] for r in recs]


def test_checksums_list_the_files_in_the_order_of_their_paths(release, tmp_path):
    for rel in ("a-b/x", "a/b", "a.b", "a/b-c/d", "b", "a/a", "A/z", "a/b c"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(rel)
    want = [p.relative_to(tmp_path).as_posix() for p in sorted(tmp_path.rglob("*")) if p.is_file()]
    assert export.release_files(tmp_path) == want and want[:2] == ["A/z", "a/a"]
    out, _, _ = release
    listed = [ln.split("  ", 1)[1] for ln in (out / "checksums.sha256").read_text().splitlines()]
    assert listed == [p.relative_to(out).as_posix() for p in sorted(out.rglob("*"))
                      if p.is_file() and p.name != "checksums.sha256"]


# --------------------------------------------------------------------------- Hugging Face, Croissant, osmnx


def _card_front_matter(out):
    import yaml

    text = (out / "README.md").read_text()
    assert text.startswith("---\n")
    head, body = text[4:].split("\n---\n", 1)
    return yaml.safe_load(head), body


def test_release_loads_with_hugging_face_datasets_by_config(release, tmp_path):
    import datasets

    out, summary, _ = release
    meta, body = _card_front_matter(out)
    assert meta["license"] == "odbl"  # OSM-derived data and rendered imagery: ODbL 1.0 (the datasheet's licence)
    assert [c["config_name"] for c in meta["configs"]] == ["default", "levels", "touchdown"]
    assert "## Motivation" in body and "## Distribution and licences" in body  # the datasheet is the card body
    cache = str(tmp_path / "hf")
    routes = datasets.load_dataset(str(out), cache_dir=cache)
    assert {s: routes[s].num_rows for s in routes} == summary["splits"]
    first = _io.read_jsonl(out / "routes" / "train.jsonl")[0]
    row = routes["train"][0]
    assert (row["id"], row["text"], row["nodes"], row["actions"]) == (
        first["id"], first["instruction"]["text"], first["nodes"], first["actions"])
    levels = datasets.load_dataset(str(out), "levels", cache_dir=cache)
    for s in ("train", "val", "test"):
        recs = [r for k in (1, 2, 3) for r in _io.read_jsonl(out / "levels" / str(k) / f"{s}.jsonl")]
        assert levels[s].num_rows == len(recs) > 0
        assert levels[s]["id"] == [r["id"] for r in recs] and levels[s]["level"] == [r["level"] for r in recs]
    sub = _io.read_jsonl(out / "levels" / "2" / "train.jsonl")[0]
    row = next(r for r in levels["train"] if r["id"] == sub["id"])
    assert (row["parent_id"], row["nodes"], row["text"], row["lat"]) == (
        sub["parent_id"], sub["nodes"], sub["instruction"]["text"], [c[0] for c in sub["coordinates"]])
    touchdown = datasets.load_dataset(str(out), "touchdown", cache_dir=cache)
    td_file = {s: next(p for p in (out / "touchdown" / f"{s}.jsonl", out / "touchdown" / f"{s}.json") if p.exists())
               for s in ("train", "dev", "test")}
    for s, p in td_file.items():
        recs = _io.read_jsonl(p)
        assert touchdown[s].num_rows == len(recs)
        assert touchdown[s].to_list() == recs


def test_dataset_card_licence_follows_the_imagery():
    from pipeline import _hfcard

    assert export.release_licenses(["render", "google"]) == [export.ODBL]
    both = export.release_licenses(["mapillary", "render"])
    assert both == [export.ODBL, export.CC_BY_SA]
    assert [_hfcard.HF_LICENSE[u] for u in both] == ["odbl", "cc-by-sa-4.0"]


def _rows(path: Path, encoding: str) -> int:
    import pyarrow.parquet as pq

    if encoding == "application/x-parquet":
        return pq.ParquetFile(path).metadata.num_rows
    if encoding == "text/csv":
        return len(pd.read_csv(path))
    return len(_io.read_jsonl(path))


def test_croissant_1_1_describes_every_data_file_and_every_record_set_reads(release):
    import warnings

    import mlcroissant as mlc

    out, summary, _ = release
    cr = json.loads((out / "croissant.json").read_text())
    assert cr["conformsTo"] == "http://mlcommons.org/croissant/1.1"
    files = {d["@id"]: d for d in cr["distribution"]}
    urls = {d["contentUrl"] for d in files.values()}
    data = {p.relative_to(out).as_posix() for pattern in ("parquet/**/*.parquet", "routes/*.jsonl", "levels/*/*.jsonl",
                                                          "touchdown/*.json*", "graph/*.parquet", "graph/*.csv",
                                                          "panos/*.parquet") for p in out.glob(pattern)}
    assert data and data <= urls, sorted(data - urls)
    for d in files.values():
        assert d["sha256"] == hashlib.sha256((out / d["contentUrl"]).read_bytes()).hexdigest()
    used = {f["source"]["fileObject"]["@id"] for rs in cr["recordSet"] for f in rs["field"]}
    assert used == set(files)  # no FileObject without a RecordSet reading it
    assert sum(len(rs["field"]) for rs in cr["recordSet"] if rs["@id"] == "routes-train") > 10
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        ds = mlc.Dataset(jsonld=str(out / "croissant.json"))
        assert not ds.metadata.issues.errors and not ds.metadata.issues.warnings
        counts = {}
        for rs in cr["recordSet"]:
            src = {f["source"]["fileObject"]["@id"] for f in rs["field"]}
            assert len(src) == 1
            fo = files[src.pop()]
            recs = list(ds.records(rs["@id"]))
            assert len(recs) == _rows(out / fo["contentUrl"], fo["encodingFormat"]), rs["@id"]
            counts[rs["@id"]] = len(recs)
        route = next(iter(ds.records("routes-train")))
    assert {s: counts[s] for s in ("train", "val", "test")} == summary["splits"]
    assert sum(counts[f"levels-{k}-{s}"] for k in (1, 2, 3) for s in ("train", "val", "test")) == 90
    assert counts["graph-nodes"] == len(pd.read_parquet(out / "graph" / "nodes.parquet"))
    first = _io.read_jsonl(out / "routes" / "train.jsonl")[0]
    assert route["routes-train/instruction_text"].decode() == first["instruction"]["text"]
    assert route["routes-train/coordinates"] == first["coordinates"]


def test_release_graph_loads_with_osmnx(release, tmp_path):
    import networkx as nx
    import osmnx as ox

    out, _, _ = release
    nodes = pd.read_parquet(out / "graph" / "nodes.parquet")
    edges = pd.read_parquet(out / "graph" / "edges.parquet")
    G = ox.load_graphml(out / "graph" / "graph.graphml")
    ox.convert.validate_graph(G, strict=True)
    assert len(G) == len(nodes) and G.number_of_edges() == len(edges) and G.graph["name"] == "synth"
    assert {i: (d["y"], d["x"]) for i, d in G.nodes(data=True)} == {
        int(r.node_id): (r.lat, r.lon) for r in nodes.itertuples()}
    assert {(u, v): (d["length"], d["bearing"]) for u, v, d in G.edges(data=True)} == {
        (int(r.u), int(r.v)): (r.length_m, r.bearing_deg) for r in edges.itertuples()}
    stats = ox.stats.basic_stats(G)
    assert (stats["n"], stats["m"]) == (len(nodes), len(edges))
    assert nx.read_graphml(out / "graph" / "graph.graphml").number_of_edges() == len(edges)


def test_release_url_comes_from_the_flag_or_the_region_config(tmp_path, monkeypatch, capsys):
    from pipeline.__main__ import main

    monkeypatch.setattr(config, "DATA_DIR", tmp_path)
    monkeypatch.setattr(config, "REGIONS_DIR", tmp_path / "regions")
    write_region_config(tmp_path / "regions", "u", '[release]\nurl = "https://example.org/talk2nav/u"\n')
    make_region(tmp_path / "u", n_routes=3, write_images=False)
    assert main(["-q", "export", "--region", "u", "--no-images", "--url", "example.org/x"]) == 2
    assert "--url must be an absolute http(s) URL" in capsys.readouterr().err
    assert main(["-q", "export", "--region", "u", "--no-images"]) == 0
    out = tmp_path / "u" / "release" / "v1"
    assert json.loads((out / "croissant.json").read_text())["url"] == "https://example.org/talk2nav/u"
    assert "<https://example.org/talk2nav/u>" in (out / "README.md").read_text()
    write_region_config(tmp_path / "regions", "u", '[release]\nurl = "ftp://example.org/u"\n')
    assert main(["-q", "export", "--region", "u", "--no-images", "--version", "v2"]) == 2
    err = capsys.readouterr().err
    assert "[release] url must be an absolute http(s) URL" in err and "u.toml" in err
    assert not (tmp_path / "u" / "release" / "v2").exists()
