"""The separable RoIAlign of training (learn/roi_pool.py) against torchvision's: values, gradients, modes."""

import pytest

torch = pytest.importorskip("torch")  # installed by `make test`; skipping only outside the project's venv

from torchvision.ops import MultiScaleRoIAlign, roi_align  # noqa: E402

from pestloc.learn import roi_pool  # noqa: E402
from pestloc.learn.roi_pool import SeparableMultiScaleRoIAlign, roi_align_separable, set_separable  # noqa: E402


def _rois(g, n, n_img, w, h):
    """Boxes in image pixels, some partly or wholly outside the image, some tiny or inverted."""
    xy = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([w, h]) * 1.1 - 8
    wh = torch.rand(n, 2, generator=g, dtype=torch.float64) * 70 - 4
    wh[: n // 4] *= 0.05                                   # boxes under a feature pixel
    idx = torch.randint(0, n_img, (n, 1), generator=g).double()
    return torch.cat([idx, xy, xy + wh], 1)


@pytest.mark.parametrize("aligned", [False, True])
@pytest.mark.parametrize("sampling_ratio", [1, 2, 3])
def test_values_and_gradients_match_torchvision(aligned, sampling_ratio):
    g = torch.Generator().manual_seed(sampling_ratio + 10 * aligned)
    feat = torch.randn(3, 5, 19, 26, generator=g, dtype=torch.float64, requires_grad=True)
    rois = _rois(g, 60, 3, 26 * 4, 19 * 4)
    ref = roi_align(feat, rois, (7, 5), 0.25, sampling_ratio, aligned)
    got = roi_align_separable(feat, rois, (7, 5), 0.25, sampling_ratio, aligned)
    assert got.shape == ref.shape == (60, 5, 7, 5)
    assert torch.allclose(got, ref, rtol=0, atol=1e-12)
    grad_out = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    (g_ref,) = torch.autograd.grad(ref, feat, grad_out)
    (g_got,) = torch.autograd.grad(got, feat, grad_out)
    assert g_ref.abs().max() > 0.1                          # the comparison has something to compare
    assert torch.allclose(g_got, g_ref, rtol=0, atol=1e-12)


def test_float32_chunks_and_empty_inputs(monkeypatch):
    g = torch.Generator().manual_seed(3)
    feat = torch.randn(2, 4, 16, 16, generator=g)
    rois = _rois(g, 30, 2, 64, 64).float()
    ref = roi_align(feat, rois, (14, 14), 0.25, 2, False)
    monkeypatch.setattr(roi_pool, "_MAX_CHUNK_ELEMENTS", 14 * 4 * 16 * 3)   # 3 regions per chunk
    got = roi_align_separable(feat, rois, (14, 14), 0.25, 2, False)
    assert torch.allclose(got, ref, atol=1e-5)
    assert roi_align_separable(feat, rois[:0], (7, 7), 0.25, 2).shape == (0, 4, 7, 7)
    with pytest.raises(ValueError, match="sampling_ratio"):
        roi_align_separable(feat, rois, (7, 7), 0.25, 0)
    with pytest.raises(ValueError, match="rois"):
        roi_align_separable(feat, rois[:, :4], (7, 7), 0.25, 2)


def _pyramid(g, n_img=2):
    shapes = {"0": 64, "1": 32, "2": 16}                   # strides 8, 16, 32 of a 512 px input
    return {k: torch.randn(n_img, 6, s, s, generator=g, dtype=torch.float64, requires_grad=True)
            for k, s in shapes.items()}


def test_multiscale_pooler_matches_torchvisions_in_training():
    g = torch.Generator().manual_seed(5)
    x = _pyramid(g)
    x["pool"] = torch.zeros(2, 6, 8, 8, dtype=torch.float64)          # a map the poolers must ignore
    small = torch.tensor([[10.0, 10, 30, 24], [100, 50, 112, 170]], dtype=torch.float64)
    large = torch.tensor([[0.0, 0, 400, 380], [200, 220, 505, 500], [50, 60, 250, 90], [2, 4, 508, 500]],
                         dtype=torch.float64)
    boxes = [torch.cat([small, large]), large.flip(0)]                   # regions on every level
    shapes = [(512, 512), (512, 480)]
    ref_pool = MultiScaleRoIAlign(["0", "1", "2"], 7, 2)
    new_pool = SeparableMultiScaleRoIAlign(["0", "1", "2"], 7, 2).train()
    ref, got = ref_pool(x, boxes, shapes), new_pool(x, boxes, shapes)
    assert new_pool.scales == ref_pool.scales == [0.125, 0.0625, 0.03125]
    levels = ref_pool.map_levels(boxes)
    assert set(levels.tolist()) == {0, 1, 2}
    assert torch.allclose(got, ref, rtol=0, atol=1e-12)
    grad_out = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    feats = [x[k] for k in ("0", "1", "2")]
    g_ref = torch.autograd.grad(ref, feats, grad_out)
    g_got = torch.autograd.grad(got, feats, grad_out)
    for a, b in zip(g_ref, g_got):
        assert torch.allclose(a, b, rtol=0, atol=1e-12)


def test_pooler_is_torchvisions_in_eval_when_switched_off_and_in_the_model(monkeypatch):
    from pestloc.learn.model import ModelConfig, build_model

    def boom(*a, **k):
        raise AssertionError("the separable pooling ran")

    g = torch.Generator().manual_seed(7)
    x = _pyramid(g)
    boxes = [torch.tensor([[10.0, 10, 90, 40]], dtype=torch.float64)] * 2
    pool = SeparableMultiScaleRoIAlign(["0", "1", "2"], 7, 2)
    monkeypatch.setattr(roi_pool, "roi_align_separable", boom)
    pool.eval()(x, boxes, [(512, 512)] * 2)                 # evaluation: torchvision's
    pool.train()
    pool.separable = False
    pool(x, boxes, [(512, 512)] * 2)                        # switched off: torchvision's
    pool.separable = True
    with pytest.raises(AssertionError, match="separable"):
        pool(x, boxes, [(512, 512)] * 2)
    model = build_model(ModelConfig())
    assert set_separable(model, False) == 2                 # the box head's and the mask head's
    assert not model.roi_heads.box_roi_pool.separable and not model.roi_heads.mask_roi_pool.separable
