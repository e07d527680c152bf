"""The panos stage's fast view cutter and its write check (pipeline/panoramas/_kernels.py, stage.write_image)."""

from __future__ import annotations

import numpy as np
import pytest

from navigation.projection import four_views, roll_to_heading
from pipeline.panoramas import stage
from pipeline.panoramas._kernels import cut_views
from pipeline.panoramas.base import OutputWriteError, PanosConfig


def _reference(equi, frm, to, fov, size):
    return four_views(roll_to_heading(equi, from_centre_deg=frm, to_centre_deg=to), fov_deg=fov, size=size)


@pytest.mark.parametrize(("shape", "fov", "size"), [((512, 1024), 90.0, 256), ((256, 512), 60.0, 64),
                                                    ((64, 128), 120.0, 33)])
def test_cut_views_are_the_rolled_four_views_pixel_for_pixel(shape, fov, size):
    rng = np.random.default_rng(7)
    equi = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    W = shape[1]
    # Whole and fractional column shifts, half a column (rounded to even), wrapping either way.
    pairs = [(0.0, 0.0), (12.0, 200.0), (37.3, 91.7), (359.0, 0.4), (350.0, 10.0), (0.0, 180.0 / W),
             (0.0, 540.0 / W), (271.5, 3.25)]
    pairs += [tuple(x) for x in rng.uniform(0.0, 360.0, (6, 2))]
    for frm, to in pairs:
        ref = _reference(equi, frm, to, fov, size)
        got = cut_views(equi, frm, to, fov_deg=fov, size=size)
        assert list(got) == ["left", "front", "right", "rear"]
        for name in ref:
            assert got[name].dtype == np.uint8 and got[name].shape == (size, size, 3)
            assert np.array_equal(got[name], ref[name]), (frm, to, name)


def test_cut_views_of_other_images_match_the_reference_too():
    rng = np.random.default_rng(3)
    grey = rng.integers(0, 256, (64, 128), dtype=np.uint8)
    rgba = rng.integers(0, 256, (64, 128, 4), dtype=np.uint8)
    flt = rng.random((64, 128, 3)).astype(np.float32)
    view = rng.integers(0, 256, (64, 256, 3), dtype=np.uint8)[:, ::2]  # not contiguous (copied, then cut)
    for img in (grey, rgba, flt, view):
        ref = _reference(img, 10.0, 100.0, 90.0, 32)
        got = cut_views(img, 10.0, 100.0, fov_deg=90.0, size=32)
        for name in ref:
            assert got[name].dtype == ref[name].dtype and np.array_equal(got[name], ref[name])


def test_a_file_that_reads_back_different_is_never_placed(tmp_path, monkeypatch):
    cfg = PanosConfig(width=64, height=32, view_size=16)
    img = np.random.default_rng(1).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    sha, size = stage.write_image(tmp_path, "images/000/ok.jpg", img, cfg)
    assert (tmp_path / "images/000/ok.jpg").stat().st_size == size and len(sha) == 64

    def flipped(fh, data):  # the disk hands back one wrong byte
        fh.write(data[:100] + bytes([data[100] ^ 0xFF]) + data[101:])

    monkeypatch.setattr(stage, "_write_bytes", flipped)
    with pytest.raises(OutputWriteError, match="did not read back as a whole image"):
        stage.write_image(tmp_path, "images/000/bad.jpg", img, cfg)
    assert not (tmp_path / "images/000/bad.jpg").exists()
    assert list((tmp_path / ".tmp").iterdir()) == []

    def short(fh, data):
        fh.write(data[: len(data) // 2])

    monkeypatch.setattr(stage, "_write_bytes", short)
    with pytest.raises(OutputWriteError, match="did not read back"):
        stage.write_image(tmp_path, "images/000/short.jpg", img, cfg)
    assert not (tmp_path / "images/000/short.jpg").exists()
