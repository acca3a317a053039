"""Networks: output shapes and ranges per part and ablation switch, weights files."""
from __future__ import annotations

import pytest
import torch

from patchflow.pipeline.camera import nearest_network_scale, scaled_size
from patchflow.pipeline.networks import (
    FEATURE_CHANNELS,
    NETWORK_SCALES,
    WEIGHTS_DIR,
    PatchflowModel,
    attention_support_weights,
    load_pretrained,
    model_from_file,
    normalize_groups,
    save_weights,
)


def test_nearest_network_scale():
    assert NETWORK_SCALES == (0.125, 0.25, 0.5)
    assert [nearest_network_scale(s) for s in NETWORK_SCALES] == [0, 1, 2]
    # nearest in log scale: 0.3 is 1.2x of 1/4 and 1.67x short of 1/2; 0.36 is nearer 1/2
    assert [nearest_network_scale(s) for s in (0.05, 0.17, 0.3, 0.36, 1.0)] == [0, 0, 1, 2, 2]


@pytest.mark.parametrize("backbone", ["unet", "vgg"])
@pytest.mark.parametrize("support", ["coplanarity", "attention"])
@pytest.mark.parametrize("batch,hw", [(1, (48, 64)), (2, (37, 53))])
def test_extract_shapes_and_ranges(backbone, support, batch, hw, device):
    torch.manual_seed(0)
    model = PatchflowModel(backbone=backbone, support=support).to(device)
    images = torch.rand(batch, 3, *hw, device=device)
    feats, cops = model.extract(images)
    assert len(feats) == len(cops) == 3
    for s, (f, c) in enumerate(zip(feats, cops)):
        h, w = scaled_size(*hw, NETWORK_SCALES[s])
        assert f.shape == (batch, FEATURE_CHANNELS[s], h, w)
        assert c.shape == (batch, 9, h, w)
        assert torch.isfinite(f).all()
        assert c.min() >= 0 and c.max() <= 1
        # each channel group has norm sqrt(C/G): group-wise correlation of a feature with itself is 1
        g = f.view(batch, model.num_groups, -1, h, w)
        corr_self = (g * g).mean(2)
        assert corr_self.max() <= 1 + 1e-5 and corr_self.min() > 0.95
        assert corr_self.median() > 0.999
    if support == "coplanarity":
        assert torch.all(cops[0][:, 4] == 1.0)  # a pixel is coplanar with itself


def test_batch_invariance():
    """A view's features must not depend on the other images in the batch (no batch norm)."""
    torch.manual_seed(0)
    model = PatchflowModel()
    x = torch.rand(3, 3, 32, 48)
    f_all, c_all = model.extract(x)
    f_one, c_one = model.extract(x[1:2])
    for a, b in zip(f_all, f_one):
        assert torch.allclose(a[1:2], b, atol=1e-3)
    for a, b in zip(c_all, c_one):
        assert torch.allclose(a[1:2], b, atol=1e-4)


def test_scorers_shapes_ranges_and_errors():
    torch.manual_seed(0)
    model = PatchflowModel(score_max=4.0)
    corr = torch.randn(5, 7, 3, 4) * 5
    s = model.photometric_score(corr)
    assert s.shape == (5, 7, 3)
    assert s.min() >= 0 and s.max() <= 4.0
    # untrained head: more correlation = lower disbelief
    hi = model.photometric_score(torch.full((4,), 3.0))
    lo = model.photometric_score(torch.full((4,), -3.0))
    assert hi < lo
    priors = torch.randn(5, 7, 3, 3)
    lg = model.view_logits(corr, priors)
    assert lg.shape == (5, 7, 3)
    assert lg.shape == model.view_logits(corr, priors[:1].expand(5, 7, 3, 3)).shape
    with pytest.raises(ValueError, match="G=4"):
        model.photometric_score(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="P=3"):
        model.view_logits(corr, torch.zeros(5, 7, 3, 2))
    with pytest.raises(ValueError):
        model.extract(torch.zeros(3, 32, 32))
    with pytest.raises(ValueError):
        PatchflowModel(num_groups=3)


def test_attention_weights_known_values():
    # constant features: every support equals the centre inside the image -> all weights 1 there
    f = torch.ones(1, 8, 12, 12)
    w = attention_support_weights(f, dilation=3)
    assert w.shape == (1, 9, 12, 12)
    assert torch.allclose(w[:, :, 5, 5], torch.ones(9))
    # at the corner, out-of-image supports (zero features) get less weight than inside ones
    assert w[0, 0, 0, 0] < w[0, 8, 0, 0]
    assert w.max() <= 1.0 and w.min() >= 0.0


def test_normalize_groups():
    x = torch.randn(2, 8, 3, 3)
    y = normalize_groups(x, 4)
    g = y.view(2, 4, 2, 3, 3)
    assert torch.allclose(g.norm(dim=2), torch.full((2, 4, 3, 3), 2**0.5), atol=1e-5)


def test_weights_roundtrip_and_missing(tmp_path):
    torch.manual_seed(1)
    model = PatchflowModel(backbone="vgg", support="attention")
    path = tmp_path / "w.pt"
    save_weights(model, path, meta={"steps": 3})
    loaded = model_from_file(path)
    assert loaded.config == model.config
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    assert not loaded.training
    with pytest.raises(FileNotFoundError, match="no_such_weights.pt"):
        load_pretrained(name="no_such_weights.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"x": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match="not a patchflow weights file"):
        model_from_file(bad)


def test_shipped_weights_load(device):
    """The package ships trained weights; they load without network access and run."""
    assert any(WEIGHTS_DIR.glob("*.pt")), f"no weights in {WEIGHTS_DIR}"
    model = load_pretrained(device=device)
    assert isinstance(model, PatchflowModel)
    size = sum(p.stat().st_size for p in WEIGHTS_DIR.glob("*.pt"))
    assert size < 8 * 2**20
    feats, cops = model.extract(torch.rand(1, 3, 32, 48, device=device))
    assert feats[2].shape == (1, 16, 16, 24)
