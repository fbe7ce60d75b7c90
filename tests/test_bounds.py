"""Resource bounds checked before work, for every stage that scales: the flat field (evaluated on a bounded grid),
the mosaic's tiles x bands, the simulator, tuning. Each refusal is one line before anything is written."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import gapmap_here

from gapmap.io._mosaic import _illumination as il
from gapmap.simulate import simulate_survey


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    d = tmp_path_factory.mktemp("bounds_survey")
    simulate_survey(d, "tiny", seed=1, n_frames=4, image_size=(128, 96))
    return d


@pytest.mark.parametrize("model", ["affine", "multiplicative"])
def test_a_flat_field_on_a_coarse_grid_corrects_as_the_full_one(model, monkeypatch):
    """Frames above FIELD_MAX_PX get their light fields on a grid of FIELD_GRID_PX, upsampled in row bands (two
    12000x9000 frames took 24 GB at full size): the corrected frame agrees within a grey level."""
    rng = np.random.default_rng(0)
    thumbs = np.clip(rng.normal(120, 30, (30, 48, 64, 3)) * np.linspace(0.6, 1.2, 64)[None, None, :, None], 0,
                     255).astype(np.uint8)
    fit = il.fit_light(thumbs, model)
    size = (900, 700)
    img = rng.integers(0, 256, (size[1], size[0], 3), np.uint8)
    scale, offset, flat = il.flat_field(fit, size, model)
    full = il.Illumination(model, scale, offset, None, flat).apply(img, 0)
    monkeypatch.setattr(il, "FIELD_MAX_PX", 100_000)
    monkeypatch.setattr(il, "FIELD_GRID_PX", 20_000)
    monkeypatch.setattr(il, "_BAND_BYTES", 1 << 20)  # several bands
    small = il.field_size(size)
    assert small[0] * small[1] <= 21_000 and small[0] < size[0]
    scale, offset, flat = il.flat_field(fit, small, model)
    coarse = il.Illumination(model, scale, offset, None, flat).apply(img, 0)
    assert coarse.shape == full.shape and coarse.dtype == np.uint8
    diff = np.abs(coarse.astype(int) - full.astype(int))
    assert diff.max() <= 2 and diff.mean() < 0.3


def test_small_frames_keep_their_full_size_fields():
    assert il.field_size((1920, 1080)) == (1920, 1080)
    w, h = il.field_size((12000, 9000))
    assert w * h <= 1.01 * il.FIELD_GRID_PX and abs(w / h - 12000 / 9000) < 0.01


def test_tiles_times_bands_beyond_reason_are_refused_before_mapping(survey, tmp_path, capsys):
    """``mosaic.tile_px = 16`` with ``mosaic.bands = 10`` rendered for 279 s and ignored SIGTERM."""
    out = tmp_path / "run"
    rc, _, err = gapmap_here(capsys, "run", survey / "images", "--out", out, "--set", "mosaic.tile_px=16",
                             "--set", "mosaic.bands=10")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "mosaic.tile_px >= 1024" in err and not out.exists()


def test_the_render_refuses_a_tiling_too_costly_for_its_canvas():
    from gapmap._errors import ConfigError
    from gapmap.io._mosaic._tiles import check_tile_work, tile_work

    assert tile_work((4000, 3000), 1024, 4, "multiband") < 2  # the defaults
    check_tile_work((4000, 3000), 1024, 4, "multiband", 4)
    with pytest.raises(ConfigError, match="use mosaic.tile_px >= "):
        check_tile_work((600, 400), 16, 6, "multiband", 6)


def test_a_simulated_survey_too_big_for_the_disk_is_refused_before_work(tmp_path, capsys):
    """``--frames 1000000000 --size 32x32`` grew 75 MB/s with no output."""
    out = tmp_path / "sim"
    rc, _, err = gapmap_here(capsys, "simulate", out, "--frames", "1000000000", "--size", "32x32")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "GiB" in err and "frames fit" in err and not out.exists()


def test_tuning_that_cannot_fit_is_refused_before_mapping(survey, tmp_path, capsys, monkeypatch):
    """What cannot fit is refused before mapping: the replay's gradient grows as F^3 (a 5000-frame online target);
    the final target's sparse Hessian fits 5000 frames (it ran in 2.19 GiB) but not 4 GiB at 10^6 frames."""
    from gapmap.tuning._session import check_tune_memory

    from gapmap._errors import ConfigError

    with pytest.raises(ConfigError, match=r"at most \d+ frames"):
        check_tune_memory(5000, implicit=False, memory=24 << 30)
    with pytest.raises(ConfigError, match=r"sparse Hessian.*at most \d+ frames"):
        check_tune_memory(1_000_000, implicit=True, memory=4 << 30)
    check_tune_memory(10_000, implicit=True, memory=24 << 30)
    check_tune_memory(300, implicit=False, memory=24 << 30)
    import gapmap.tuning._session as session

    for name in ("_implicit_bytes", "_replay_bytes"):  # a gradient of 1 TiB a frame: 4 frames do not fit
        monkeypatch.setattr(session, name, lambda f: f << 40)
    out = tmp_path / "tune"
    rc, _, err = gapmap_here(capsys, "tune", survey / "images", "--out", out, "--steps", "1")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "tune on a cut of at most" in err and not out.exists()
