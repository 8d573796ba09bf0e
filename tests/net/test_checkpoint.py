"""Loading DROID-format and STVO checkpoints; readable errors for anything else."""
from __future__ import annotations

from collections import OrderedDict

import pytest
import torch

from stvo.errors import InputError
from stvo.net.checkpoint import SLICED_KEYS, load_checkpoint, read_checkpoint, save_checkpoint
from stvo.net.stvonet import STVOConfig, STVONet
from stvo.net.tpm import TPMConfig

EXTRA_HEAD_OUTPUTS = 1  # the release file's heads have more than 2 outputs; DROID keeps [:2]


def _droid_release_file(tmp_path, model: STVONet):
    """A file laid out like DROID-SLAM's droid.pth: DataParallel prefix, wider heads."""
    sd = OrderedDict()
    for k, v in model.state_dict().items():
        if k in SLICED_KEYS:
            v = torch.cat([v, torch.randn(EXTRA_HEAD_OUTPUTS, *v.shape[1:])])
        sd["module." + k] = v.clone()
    path = tmp_path / "droid.pth"
    torch.save(sd, path)
    return path


def test_loads_droid_release_layout(tmp_path):
    torch.manual_seed(0)
    droid = STVONet(STVOConfig.droid_vo())
    path = _droid_release_file(tmp_path, droid)
    model, report = load_checkpoint(path, config=STVOConfig())
    assert report.kind == "droid"
    assert sorted(report.sliced) == sorted(SLICED_KEYS)
    assert report.unexpected == []
    assert report.missing and all(k.startswith(("update.tpm.", "sam.")) for k in report.missing)
    assert "fresh STVO parameters" in report.summary() and "4 sliced" in report.summary()
    mine = model.state_dict()
    for k, v in droid.state_dict().items():
        assert torch.equal(mine[k], v), k  # incl. the first 2 head outputs of the sliced tensors


def test_loads_shared_droid_reference_weights(shared_reference):
    model, report = load_checkpoint(shared_reference / "droidnet_seed0_state_dict.pt", config=STVOConfig.droid_vo())
    assert report.kind == "droid" and report.missing == [] and report.unexpected == [] and len(report.loaded) == 102


def test_stvo_checkpoint_roundtrip(tmp_path):
    torch.manual_seed(1)
    cfg = STVOConfig(tpm=True, sam=True, tpm_config=TPMConfig(state_dim=48, hidden_dim=64), sam_depth="external")
    model = STVONet(cfg)
    with torch.no_grad():
        model.sam.alpha_c.fill_(0.25)
    path = tmp_path / "ckpt" / "stvo.pth"
    save_checkpoint(path, model, extra={"step": 7})
    assert list(path.parent.iterdir()) == [path]  # atomic write leaves no temporary file
    loaded, report = load_checkpoint(path)
    assert report.kind == "stvo" and report.missing == [] and report.unexpected == []
    assert loaded.config == cfg
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)
    # a DROID-VO model can take the base of an STVO checkpoint: the STVO tensors are reported unexpected
    base, report = load_checkpoint(path, model=STVONet(STVOConfig.droid_vo()))
    assert report.missing == [] and report.unexpected and all(k.startswith(("update.tpm.", "sam.")) for k in report.unexpected)


def test_not_a_checkpoint_is_a_readable_error(tmp_path):
    text = tmp_path / "notes.pth"
    text.write_text("hello")
    with pytest.raises(InputError, match="not a DROID-SLAM or STVO network checkpoint"):
        read_checkpoint(text)
    lst = tmp_path / "list.pth"
    torch.save([torch.zeros(2)], lst)
    with pytest.raises(InputError, match="holds a list"):
        read_checkpoint(lst)
    other = tmp_path / "resnet.pth"
    torch.save({"layer1.weight": torch.zeros(2)}, other)
    with pytest.raises(InputError, match="no fnet./cnet./update. parameters"):
        load_checkpoint(other)
    with pytest.raises(InputError, match="not found"):
        load_checkpoint(tmp_path / "missing.pth")


def test_incomplete_or_mismatched_checkpoint(tmp_path):
    torch.manual_seed(2)
    sd = STVONet(STVOConfig.droid_vo()).state_dict()
    partial = tmp_path / "partial.pth"
    torch.save({k: v for k, v in sd.items() if not k.startswith("update.gru.")}, partial)
    with pytest.raises(InputError, match="DROID parameters missing: update.gru"):
        load_checkpoint(partial)
    _, report = load_checkpoint(partial, config=STVOConfig.droid_vo(), allow_missing_base=True)
    assert any(k.startswith("update.gru.") for k in report.missing)
    small = tmp_path / "small.pth"
    save_checkpoint(small, STVONet(STVOConfig(tpm_config=TPMConfig(state_dim=16))))
    with pytest.raises(InputError, match="shapes do not match.*update.tpm"):
        load_checkpoint(small, model=STVONet(STVOConfig()))
