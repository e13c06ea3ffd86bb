import hashlib
import json
import re

import h5py
import hdf5plugin  # noqa: F401
import numpy as np
import pytest

from chid import pair_metadata
from chid.card import dataset_card, generate_command, to_yaml
from chid.cli import FAILURE, USAGE_ERROR, card_main
from chid.config import GenerateConfig
from chid.generate import generate


@pytest.fixture(scope="module")
def files(small_file, tmp_path_factory):
    """The session's 24 train pairs and 6 test pairs, side by side in one folder."""
    folder = tmp_path_factory.mktemp("card")
    (folder / "train.h5").write_bytes(small_file.read_bytes())
    generate(GenerateConfig.for_split("test", pairs=6, shard_size=6, seed=5), folder / "test.h5",
             workers=1, progress=False)
    return folder


def _section_table(card: str, heading: str) -> list[list[str]]:
    """Rows (cells as strings) of the first table after ``heading``."""
    rest = card[card.index(heading):]
    block = []
    for x in rest.splitlines()[1:]:
        if x.startswith("|"):
            block.append(x)
        elif block:
            break
    return [[c.strip() for c in x.strip("|").split("|")] for x in block[2:]]


def _count(cell: str) -> int:
    return int(cell.split()[0])


def test_every_number_of_the_card_comes_from_the_files(files, monkeypatch, run_cli):
    monkeypatch.chdir(files)
    card = run_cli(card_main, "train.h5", "test.h5", "--out", "card.md")
    assert card.returncode == 0 and card.stdout == "wrote card.md\n", card.stderr
    text = (files / "card.md").read_text()
    truth = {}
    for split in ("train", "test"):
        path = files / f"{split}.h5"
        with h5py.File(path) as f:
            truth[split] = {"meta": pair_metadata(path), "stats": json.loads(f.attrs["stats"]),
                            "kind": f["objects/kind"][...], "names": json.loads(f.attrs["kinds"]),
                            "bytes": path.stat().st_size,
                            "sha": hashlib.sha256(path.read_bytes()).hexdigest(),
                            "seed": json.loads(f.attrs["config"])["seed"]}
    # Front matter: split sizes.
    for split, t in truth.items():
        assert re.search(rf"- name: {split}\n    num_bytes: {t['bytes']}\n    num_examples: "
                         rf"{len(t['meta'])}\n", text)
    assert f"download_size: {sum(t['bytes'] for t in truth.values())}\n" in text
    assert "annotations_creators:\n- machine-generated" in text
    assert "  - split: train\n    path: train.h5\n  - split: test\n    path: test.h5" in text

    rows = {r[0]: r for r in _section_table(text, "### Pairs per split")}
    for split, t in truth.items():
        m, r = t["meta"], rows[split]
        assert _count(r[1]) == len(m) and _count(r[2]) == m["scene_id"].nunique()
        assert _count(r[3]) == int(m["label"].sum()) and _count(r[4]) == int((m["label"] == 0).sum())
        assert _count(r[5]) == int(m["separation_out_of_workspace"].sum())
        assert f"({m['label'].mean():.1%})" in r[3]
    for heading, column in (("### Pairs per number of objects", "scene_num_objects"),
                            ("### Pairs per difficulty", "difficulty"),
                            ("### Pairs per position in the push chain", "scene_push_index")):
        table = _section_table(text, heading)
        for j, (split, t) in enumerate(truth.items(), start=1):
            counts = t["meta"][column].astype(str).value_counts()
            assert {r[0]: _count(r[j]) for r in table if _count(r[j])} == counts.to_dict()
    kinds = _section_table(text, "### Object kinds")
    assert len(kinds) == sum(len(np.unique(t["kind"][t["kind"] >= 0])) for t in truth.values())
    for name, split, pairs, objects in kinds:
        t = truth[split]
        k = t["names"].index(name)
        assert _count(pairs) == int((t["kind"] == k).any(1).sum()) and int(objects) == int((t["kind"] == k).sum())
    stats = {r[0]: r for r in _section_table(text, "## Collection process")}
    for split, t in truth.items():
        s, r = t["stats"], stats[split]
        assert [int(x) for x in r[1:]] == [t["seed"], s["scenes"], s["rejected_scenes"],
                                            s["rejected_pushes"], s["blocked_starts"],
                                            s["physics_steps"], s["renders"]]
    sums = {r[0].strip("`"): r for r in _section_table(text, "## Checksums")}
    for split, t in truth.items():
        r = sums[f"{split}.h5"]
        assert int(r[1]) == t["bytes"] and r[2].strip("`") == t["sha"] and r[3] == "yes"
    assert "S_after - S_before > 0.02" in text and "capped at 0.02 m" in text
    assert "`chid-card train.h5 test.h5 --out card.md`" in text
    assert "`chid-generate --split test --out test.h5 --pairs 6 --seed 5 --shard-size 6`" in text


def test_the_card_says_which_files_record_their_software(files, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    old = tmp_path / "old.h5"
    old.write_bytes((files / "test.h5").read_bytes())
    with h5py.File(old, "r+") as f:
        del f.attrs["software"]  # as in files made before the attribute existed
    recorded = dataset_card([str(files / "train.h5")], "x")
    assert "are listed under *Checksums* (root attribute `software`)." in recorded
    assert "not recorded" not in recorded and "predate" not in recorded
    mixed = dataset_card([str(files / "train.h5"), "old.h5"], "x")
    assert "(root attribute `software`); `old.h5` predates that attribute and does not record them." in mixed
    assert "| `old.h5` | not recorded |" in mixed and mixed.count("not recorded") == 1


def test_the_same_command_writes_the_same_card(files, monkeypatch, run_cli):
    monkeypatch.chdir(files)
    for out in ("a.md", "b.md"):
        assert run_cli(card_main, "train.h5", "test.h5", "--out", "same.md").returncode == 0
        (files / out).write_bytes((files / "same.md").read_bytes())
    assert (files / "a.md").read_bytes() == (files / "b.md").read_bytes()
    assert dataset_card([str(files / "train.h5")], "x") == dataset_card([str(files / "train.h5")], "x")


def test_generate_command_round_trip():
    config = GenerateConfig.for_split("train")
    assert generate_command(config, "chid-train.h5") == (
        "chid-generate --split train --out chid-train.h5", True)
    odd = GenerateConfig.for_split("test", pairs=50, objects=(4, 5), difficulty="easy", seed=2)
    cmd, exact = generate_command(odd, "t.h5")
    assert exact and cmd == ("chid-generate --split test --out t.h5 --pairs 50 --seed 2 "
                             "--difficulty easy --objects 4 5")


def test_yaml_writer():
    text = to_yaml({"a": "x: y", "b": [1, 2], "c": [{"name": "n", "v": {"0": "z"}}], "d": []})
    assert text == 'a: "x: y"\nb: [1, 2]\nc:\n- name: n\n  v:\n    "0": z\nd: []'


def test_bad_inputs_fail_in_one_line_and_write_nothing(files, tmp_path, monkeypatch, run_cli):
    monkeypatch.chdir(tmp_path)
    train = files / "train.h5"
    for args, message, status in ((["missing.h5", "--out", "c.md"], "no such file", FAILURE),
                                  ([train, "--out", "c.txt"], "must end in .md", USAGE_ERROR),
                                  ([train, train, "--out", "c.md"], "one file per split", FAILURE),
                                  ([train, "--out", "no/such/c.md"], "does not exist", FAILURE)):
        r = run_cli(card_main, *args)
        assert r.returncode == status and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert message in r.stderr
    assert list(tmp_path.iterdir()) == []


NOISE = {"command": "python bench/label_noise.py --file train.h5 --pairs 4 --png figs/noise.png",
         "file": "train.h5", "shift_m": 0.0005, "turn_deg": 0.5, "drawn": 4, "png": "figs/noise.png",
         "pairs": 4, "repeats": 30, "flips": 3, "never_flip": 2, "ceiling": 0.9375,
         "bins": [{"bin": "[0.00, 0.01)", "pairs": 1, "repeats": 8, "flips": 3},
                  {"bin": "[0.01, 1.00]", "pairs": 3, "repeats": 22, "flips": 0},
                  {"bin": "[1.00, 2.00]", "pairs": 0, "repeats": 0, "flips": 0}]}


def test_the_label_noise_summary_goes_into_the_labelling_section(files, monkeypatch, run_cli):
    monkeypatch.chdir(files)
    (files / "noise.json").write_text(json.dumps(NOISE))
    (files / "cards").mkdir(exist_ok=True)
    r = run_cli(card_main, "train.h5", "--out", "cards/card.md", "--label-noise", "noise.json")
    assert r.returncode == 0, r.stderr
    text = (files / "cards" / "card.md").read_text()
    section = text[text.index("## Labelling"):text.index("## Preprocessing")]
    assert "### Label noise" in section
    assert "flips 10.0% of the labels (3 of 30 repeats); 2 of 4 pairs (50.0%) never flip" in section
    assert "at about 93.8%" in section and "moved 0.5 mm" in section and "turned 0.5 degrees" in section
    assert _section_table(section, "### Label noise") == [["[0.00, 0.01)", "1", "8", "37.5%"],
                                                          ["[0.01, 1.00]", "3", "22", "0.0%"],
                                                          ["[1.00, 2.00]", "0", "0", "-"]]
    # the figure is linked from the card's folder; the command that measured it is named
    assert "](../figs/noise.png)" in section and f"`{NOISE['command']}`" in section
    no_noise = run_cli(card_main, "train.h5", "--out", "plain.md")
    assert no_noise.returncode == 0 and "Label noise" not in (files / "plain.md").read_text()


def test_a_bad_label_noise_file_fails_in_one_line(files, tmp_path, monkeypatch, run_cli):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.json").write_text("{oops")
    (tmp_path / "other.json").write_text(json.dumps({"pairs": 3}))
    (tmp_path / "list.json").write_text("[1, 2]")
    for name, message in (("none.json", "No such file"), ("bad.json", "Expecting"),
                          ("other.json", "missing command"), ("list.json", "not a label-noise summary")):
        r = run_cli(card_main, files / "train.h5", "--out", "c.md", "--label-noise", name)
        assert r.returncode == FAILURE and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert message in r.stderr
    assert not (tmp_path / "c.md").exists()
