import pickle

import pytest
import torch

from prnet.checkpoint import CheckpointError, load_model, read_checkpoint, save_checkpoint
from prnet.model import PRNet, PRNetConfig

CFG = PRNetConfig(backbone="compact", input_size=128, head_channels=32, fc=(64, 32))


def test_round_trip_rebuilds_the_model(tmp_path):
    net = PRNet(CFG).eval()
    save_checkpoint(tmp_path / "a.pt", net, epoch=3, history=[{"epoch": 1, "val_acc": 0.5}])
    back = load_model(tmp_path / "a.pt")
    assert back.config == CFG
    x = torch.randn(2, 3, 128, 128)
    with torch.no_grad():
        assert torch.equal(net(x, x), back(x, x))
    assert read_checkpoint(tmp_path / "a.pt")["epoch"] == 3


class _Evil:
    def __reduce__(self):
        return (print, ("this pickle ran code",))


def test_a_malicious_pickle_is_refused(tmp_path, capsys):
    path = tmp_path / "evil.pt"
    torch.save({"format": "prnet-checkpoint", "version": 1, "payload": _Evil()}, path)
    with pytest.raises(CheckpointError, match="refused"):
        read_checkpoint(path)
    assert "ran code" not in capsys.readouterr().out
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(CheckpointError):
        read_checkpoint(raw)
    assert "ran code" not in capsys.readouterr().out


def test_foreign_damaged_and_missing_files(tmp_path):
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a PR-Net checkpoint"):
        read_checkpoint(tmp_path / "foreign.pt")
    save_checkpoint(tmp_path / "ok.pt", PRNet(CFG))
    data = (tmp_path / "ok.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match="not a readable"):
        read_checkpoint(tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        read_checkpoint(tmp_path / "none.pt")
    state = torch.load(tmp_path / "ok.pt", weights_only=True)
    state["model_config"]["head_channels"] = 64
    torch.save(state, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="damaged"):
        load_model(tmp_path / "mismatch.pt")
    state["version"] = 7
    torch.save(state, tmp_path / "v7.pt")
    with pytest.raises(CheckpointError, match="version 7"):
        read_checkpoint(tmp_path / "v7.pt")
