"""The label noise floor (chid/label_noise.py): the summary's numbers on a measurement with known
answers, its JSON file read back as chid-card reads it, and the replay of a file's pushes."""
import json
import subprocess
import sys

import numpy as np
import pytest

from chid import schema
from chid.card import label_noise_section
from chid.label_noise import (MARGIN_BINS, SUMMARY_KEYS, bin_names, measure, read_summary,
                              summarize, write_summary)

# four measured pairs: stored label, |dS - margin| and the labels of their perturbed repeats
MEASURED = {"label": [1, 0, 0, 1], "distance": [0.005, 0.01, 0.03, 0.5],
            "repeats": [np.array([1, 0, 0, 1]), np.array([1]), np.array([0, 0, 0]),
                        np.array([1, 1, 0, 1, 1])],
            "drawn": 5, "file_pairs": 40, "not_reproduced": 1, "label_differs": 0,
            "void_repeats": 2}


def test_bins_are_half_open_and_the_last_is_closed():
    assert bin_names(MARGIN_BINS) == ["[0.00, 0.01)", "[0.01, 0.02)", "[0.02, 0.05)",
                                      "[0.05, 0.10)", "[0.10, 0.20)", "[0.20, 1.00]"]
    assert bin_names((0.0, 0.5, 2.0)) == ["[0.00, 0.50)", "[0.50, 2.00]"]


def test_summary_counts_flips_per_margin_bin_and_the_implied_ceiling():
    s = summarize(MEASURED)
    # flips: 2 of 4, 1 of 1, 0 of 3, 1 of 5; only the third pair never flips
    assert (s["pairs"], s["repeats"], s["flips"], s["never_flip"]) == (4, 13, 4, 1)
    # minority shares 2/4, 0/1, 0/3, 1/5 (the lone repeat is its own majority)
    assert s["ceiling"] == pytest.approx(1 - (0.5 + 0 + 0 + 0.2) / 4)
    # 0.01 lies on an edge and goes to the bin above it
    assert s["bins"] == [{"bin": "[0.00, 0.01)", "pairs": 1, "repeats": 4, "flips": 2},
                         {"bin": "[0.01, 0.02)", "pairs": 1, "repeats": 1, "flips": 1},
                         {"bin": "[0.02, 0.05)", "pairs": 1, "repeats": 3, "flips": 0},
                         {"bin": "[0.05, 0.10)", "pairs": 0, "repeats": 0, "flips": 0},
                         {"bin": "[0.10, 0.20)", "pairs": 0, "repeats": 0, "flips": 0},
                         {"bin": "[0.20, 1.00]", "pairs": 1, "repeats": 5, "flips": 1}]


def test_the_summary_file_is_read_back_as_chid_card_reads_it(tmp_path):
    command = "python bench/label_noise.py --file train.h5 --json noise.json"
    written = write_summary(tmp_path / "noise.json", MEASURED, command, "train.h5",
                            str(tmp_path / "figs" / "noise.png"))
    summary = read_summary(tmp_path / "noise.json")
    assert summary == written == json.loads((tmp_path / "noise.json").read_text())
    assert set(SUMMARY_KEYS) <= set(summary) and summary["drawn"] == 5
    assert (summary["command"], summary["file"]) == (command, "train.h5")
    assert summary["shift_m"] == 0.0005 and summary["turn_deg"] == pytest.approx(0.5)
    assert {k: summary[k] for k in ("pairs", "repeats", "flips")} == {"pairs": 4, "repeats": 13,
                                                                       "flips": 4}
    section = "\n".join(label_noise_section(summary, tmp_path / "cards"))
    assert "flips 30.8% of the labels (4 of 13 repeats); 1 of 4 pairs (25.0%) never flip" in section
    assert "](../figs/noise.png)" in section and f"Measured by `{command}`." in section


def test_a_file_that_is_not_a_summary_is_refused(tmp_path):
    (tmp_path / "bad.json").write_text("{oops")
    (tmp_path / "short.json").write_text(json.dumps({"command": "x", "pairs": 3}))
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(FileNotFoundError):
        read_summary(tmp_path / "none.json")
    with pytest.raises(ValueError, match="Expecting"):
        read_summary(tmp_path / "bad.json")
    with pytest.raises(ValueError, match=r"missing file, shift_m, turn_deg, repeats, flips, "
                                         r"never_flip, ceiling, bins\)"):
        read_summary(tmp_path / "short.json")
    with pytest.raises(ValueError, match="not a label-noise summary"):
        read_summary(tmp_path / "list.json")


@pytest.mark.slow
def test_the_replay_reproduces_the_stored_pushes_and_their_labels(small_file):
    m = measure(small_file, pairs=3, repeats=2, seed=0)
    # every drawn pair's before state is rebuilt bit for bit and its stored push relabelled alike
    assert (m["drawn"], m["file_pairs"], m["not_reproduced"], m["label_differs"]) == (3, 24, 0, 0)
    rows = np.sort(np.random.default_rng(0).choice(24, 3, replace=False))   # measure's draw
    with schema.open_pairs(small_file) as f:
        labels, before, after = (f[k][...][rows] for k in ("label", "separation/before",
                                                            "separation/after"))
        margin = json.loads(f.attrs["config"])["label"]["margin"]
    assert m["label"] == labels.tolist()
    np.testing.assert_allclose(m["distance"], np.abs(after - before - margin))
    assert sum(map(len, m["repeats"])) + m["void_repeats"] == 3 * 2
    assert all(set(np.unique(r)) <= {0, 1} for r in m["repeats"])


@pytest.mark.slow
def test_reading_a_summary_loads_no_pybullet(tmp_path):
    write_summary(tmp_path / "noise.json", MEASURED, "x", "train.h5")
    code = ("import sys\nfrom chid.label_noise import read_summary\n"
            "assert read_summary(sys.argv[1])['pairs'] == 4\nprint('pybullet' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "noise.json")],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False"]
