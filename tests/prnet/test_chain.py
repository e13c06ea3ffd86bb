"""The chain of commands in a PR-Net model card, run end to end at tiny size: chid-generate's
train and test files, prnet-train --preset cpu, prnet-eval and prnet-export, each through the
function that pyproject.toml's [project.scripts] names for it, each reading what the one
before it wrote."""
import importlib
import shlex
import tomllib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]

# The shipped model's chain (data_cards/prnet-cpu.md) with tiny files and one short epoch: the
# preset stays cpu, with the options that shrink it.
CHAIN = [
    "chid-generate --split train --pairs 24 --out chid-train.h5",
    "chid-generate --split test --pairs 24 --out chid-test.h5",
    "prnet-train --train chid-train.h5 --out runs/tiny --preset cpu --epochs 1 --batch-size 8 "
    "--workers 0",
    "prnet-eval --checkpoint runs/tiny/best.pt --data chid-test.h5 --out runs/tiny/eval-test",
    "prnet-export --checkpoint runs/tiny/best.pt --metrics runs/tiny/eval-test/metrics.json "
    "--out prnet-tiny.pt --card prnet-tiny.md",
]


def entry_point(command: str):
    """The function that ``command`` runs, as pyproject.toml's [project.scripts] names it."""
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    module, function = scripts[command].split(":")
    return getattr(importlib.import_module(module), function)


def _code_block(lines: list[str]) -> str:
    return "```bash\n" + "\n".join(lines) + "\n```"


@pytest.mark.slow
def test_the_model_cards_chain_runs_end_to_end_at_tiny_size(tmp_path, monkeypatch, capsys):
    import chid
    from prnet.reward import PushReward
    from prnet.shipped import check_probabilities, recorded_check

    monkeypatch.chdir(tmp_path)                # the chain's paths are relative, as in the card
    for line in CHAIN:
        prog, *argv = shlex.split(line)
        assert entry_point(prog)(argv) == 0, f"{line}\n{capsys.readouterr().err[-2000:]}"

    reward = PushReward("prnet-tiny.pt", device="cpu")
    pairs = chid.PushPairs("chid-test.h5")
    before = np.stack([pairs[i]["before"][0].numpy() for i in range(len(pairs))])
    after = np.stack([pairs[i]["after"][0].numpy() for i in range(len(pairs))])
    r = reward(before, after)
    assert r.reward.shape == (24,) and set(np.unique(r.reward)) <= {-0.5, 0.5}
    _, recorded, _ = recorded_check("prnet-tiny.pt")   # its self-check, on the file it names
    assert recorded.shape == (24,)
    p, _ = check_probabilities(reward.model, "chid-test.h5")
    np.testing.assert_allclose(r.probability, p, atol=1e-3)

    card = Path("prnet-tiny.md").read_text()
    assert _code_block(CHAIN) in card                  # the whole chain, in order
    assert f"Written by `{CHAIN[-1]}`" in card
    # prnet-eval's card, written one step earlier, has the chain up to itself
    assert _code_block(CHAIN[:4]) in Path("runs/tiny/eval-test/MODEL_CARD.md").read_text()
