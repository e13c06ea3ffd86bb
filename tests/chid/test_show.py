import matplotlib.image
import numpy as np
import pytest

from chid.cli import FAILURE, USAGE_ERROR, show_main
from chid.show import DPI, choose_pairs, figure_size, push_arrow_px, show_pairs
from chid.workspace import Workspace


@pytest.mark.slow
def test_grid_png_has_the_expected_size(small_file, tmp_path):
    out = tmp_path / "pairs.png"
    chosen = show_pairs(small_file, out, n=6, seed=1)
    image = matplotlib.image.imread(out)
    width, height = figure_size(6)
    assert image.shape[:2] == (round(height * DPI), round(width * DPI))
    assert len(chosen) == 6 and np.all(np.diff(chosen) > 0)
    color = show_pairs(small_file, tmp_path / "color.png", n=6, seed=1, color=True)
    assert np.array_equal(color, chosen)
    assert matplotlib.image.imread(tmp_path / "color.png").shape[0] > image.shape[0]


def test_label_filter_and_seed():
    labels = np.array([0, 1, 1, 0, 1, 0, 0, 1])
    picked = choose_pairs(labels, 3, label=1, seed=5)
    assert np.all(labels[picked] == 1) and len(picked) == 3
    assert np.array_equal(picked, choose_pairs(labels, 3, label=1, seed=5))
    assert len(choose_pairs(labels, 50)) == 8
    with pytest.raises(ValueError, match="no pairs with label 1"):
        choose_pairs(np.zeros(4, int), 2, label=1)


def test_push_arrow_in_pixels():
    ws = Workspace()
    start = ws.pixel_to_world(100, 50)
    (c, r), (dc, dr) = push_arrow_px(start, 4, 0.035, ws)  # 4 * 22.5 deg = +y = down the rows
    assert (c, r) == (50, 100)
    assert dc == pytest.approx(0, abs=1e-9) and dr == pytest.approx(10)
    (_, _), (dc, dr) = push_arrow_px(start, 0, 0.035, ws)  # +x = along the columns
    assert dc == pytest.approx(10) and dr == pytest.approx(0, abs=1e-9)


def test_cli_writes_the_png_and_refuses_bad_input(small_file, tmp_path, monkeypatch, run_cli):
    monkeypatch.chdir(tmp_path)
    r = run_cli(show_main, small_file, "--out", "s.png", "--n", "4", "--label", "1")
    assert r.returncode == 0 and (tmp_path / "s.png").stat().st_size > 10_000, r.stderr
    assert r.stdout == f"wrote s.png: 4 pairs of {small_file}\n"
    for args, message, status in (([small_file, "--out", "x.jpg"], "must end in .png", USAGE_ERROR),
                                  ([small_file, "--out", "y.png", "--n", "0"], "--n must lie",
                                   USAGE_ERROR),
                                  ([small_file, "--out", "y.png", "--n", "99"], "--n must lie",
                                   USAGE_ERROR),
                                  ([small_file, "--out", "y.png", "--label", "2"],
                                   "invalid choice", USAGE_ERROR),
                                  (["missing.h5", "--out", "y.png"], "no such file", FAILURE),
                                  ([small_file, "--out", "no/such/y.png"], "does not exist",
                                   FAILURE)):
        r = run_cli(show_main, *args)
        assert r.returncode == status and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert message in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.png"]
