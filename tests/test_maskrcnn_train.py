"""Mask R-CNN training, checkpoints and ONNX export (the ``torch`` extra, which `make test` installs)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")  # installed by `make test`; skipping only outside the project's venv

from pestloc.errors import InputError  # noqa: E402
from pestloc.learn.data import load_coco  # noqa: E402
from pestloc.learn.export import compare_torch_onnx, export_onnx  # noqa: E402
from pestloc.learn.model import ModelConfig, build_model, checkpoint_dict, load_checkpoint  # noqa: E402
from pestloc.learn.train import TrainConfig, train, validate  # noqa: E402
from pestloc.synthetic import PRESETS  # noqa: E402
from pestloc.synthetic.dataset import write_dataset  # noqa: E402


@pytest.fixture(scope="module")
def overfit(tmp_path_factory):
    """Two small generated images with one larva each, and a model trained on them without augmentation."""
    root = tmp_path_factory.mktemp("overfit")
    write_dataset(root / "data", n_scenes=2, seed=11, config=PRESETS["easy"], roi=(1200, 800, 512, 384),
                  n_larvae=1, progress=False, right=False)
    ds = load_coco(root / "data" / "coco_left.json")
    assert ds.n_instances >= 2
    cfg = TrainConfig(epochs=200, batch_size=2, optimizer="adamw", lr=2e-3, warmup_iters=10, max_iters=100,
                      augment=False, threads=2, seed=0)
    summary = train(ds, None, root / "run", model_cfg=ModelConfig(), train_cfg=cfg, progress=False, log=lambda s: None)
    return ds, root, summary


def test_overfits_two_images(overfit):
    ds, root, summary = overfit
    assert summary["iterations"] == 100 and (root / "run" / "train_log.jsonl").is_file()
    model, cfg, ck = load_checkpoint(root / "run" / "last.pt")
    assert ck["iteration"] == 100
    model.eval()
    m = validate(model, cfg, ds)
    assert m["recall"] == 1.0
    assert m["mean_iou"] >= 0.8, m


def test_export_matches_torch(overfit):
    ds, root, _ = overfit
    onnx_path = export_onnx(root / "run" / "last.pt", root / "m.onnx")
    assert onnx_path.stat().st_size < 30e6
    imgs = [s.load_image() for s in ds.samples]
    r = compare_torch_onnx(root / "run" / "last.pt", onnx_path, imgs)
    assert r["torch_detections"] == r["onnx_detections"] >= 2
    assert r["min_iou"] >= 0.99, r
    # the model file records the latest validation of its weights (threshold and metrics)
    import json

    import onnx
    ck = torch.load(root / "run" / "last.pt", weights_only=False)
    ck["history"] = [{"epoch": 1, "val": {"AP50": 0.25, "score_threshold": 0.6}}, {"epoch": 2}]
    torch.save(ck, root / "validated.pt")
    meta = {p.key: p.value for p in onnx.load(export_onnx(root / "validated.pt", root / "v.onnx")).metadata_props}
    info = json.loads(meta["pestloc_info"])
    assert info["val"] == {"AP50": 0.25, "score_threshold": 0.6} and info["score_threshold"] == 0.6


def test_resume_continues_from_the_checkpoint(overfit):
    ds, root, _ = overfit
    cfg = TrainConfig(epochs=200, batch_size=2, optimizer="adamw", lr=2e-3, warmup_iters=10, max_iters=104,
                      augment=False, threads=2)
    s = train(ds, None, root / "run", train_cfg=cfg, resume=root / "run" / "last.pt", progress=False,
              log=lambda s: None)
    assert s["iterations"] == 104
    assert load_checkpoint(root / "run" / "last.pt")[2]["iteration"] == 104
    import json
    starts = [json.loads(line) for line in (root / "run" / "train_log.jsonl").read_text().splitlines()
              if '"event": "start"' in line]
    assert [e["at_iteration"] for e in starts] == [0, 100]     # it went on from the checkpoint


def test_rescue_proposals_reach_the_crop_sampler(overfit, monkeypatch, tmp_path):
    import pestloc.learn.train as T

    ds, _, _ = overfit
    seen = []

    class Recording(T.CropSampler):
        def __init__(self, *a, proposals=None, **k):
            seen.append(proposals)
            super().__init__(*a, proposals=proposals, **k)

    monkeypatch.setattr(T, "CropSampler", Recording)
    for flag in (False, True):
        cfg = TrainConfig(batch_size=1, max_iters=1, augment=False, threads=2, rescue_proposals=flag)
        T.train(ds, None, tmp_path / str(flag), train_cfg=cfg, progress=False, log=lambda s: None)
    assert [p.rescue_cores for p in seen] == [False, True]


def test_the_sampler_proposes_without_the_core_rescue_unless_asked(tmp_path):
    # `hard` scenes with soil in view: the rescue adds proposal crops there; the default sampling is
    # the shipped model's (no rescue), so that its recipe still gives the same weights.
    from pestloc.learn.crops import ProposalConfig
    from pestloc.learn.train import CropSampler

    write_dataset(tmp_path, n_scenes=3, seed=6000, config=PRESETS["hard"], roi=(768, 512, 1536, 1024),
                  progress=False, right=False)
    ds = load_coco(tmp_path / "coco_left.json")
    n = {k: int((CropSampler(ds, ModelConfig(), proposals=p).kinds == 0).sum())
         for k, p in (("default", None), ("off", ProposalConfig(rescue_cores=False)),
                      ("on", ProposalConfig(rescue_cores=True)))}
    assert n["default"] == n["off"] < n["on"], n


def test_corrupt_and_mismatched_checkpoints(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(InputError, match="cannot read model file"):
        load_checkpoint(bad)
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a pestloc Mask R-CNN checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    small = ModelConfig(fpn_channels=32)
    ck = checkpoint_dict(build_model(small), ModelConfig())  # weights of one shape, config of another
    torch.save(ck, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="do not fit"):
        load_checkpoint(tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_reference_configuration_builds():
    cfg = ModelConfig.reference()
    m = build_model(cfg, trainable_backbone_layers=3)
    assert cfg.anchor_sizes == (32, 64, 128, 256, 512) and cfg.aspect_ratios == (0.5, 1.0, 2.0)
    frozen = [n for n, p in m.backbone.body.named_parameters() if not p.requires_grad]
    assert any(n.startswith("layer1") for n in frozen) and not any(n.startswith("layer4") for n in frozen)
    m.eval()
    with torch.no_grad():
        out = m([torch.rand(3, 128, 160)])
    assert set(out[0]) >= {"boxes", "scores", "masks"}


def test_cli_train_errors(tmp_path, capsys):
    from pestloc.cli import main

    assert main(["train", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "o"), "--backbone", "vgg"]) == 2
    assert "--backbone" in capsys.readouterr().err


def test_cli_train_rescue_proposals_flag(overfit, tmp_path):
    import json

    from pestloc.cli import main

    _, root, _ = overfit
    for flag, want in (("--rescue-proposals", True), ("--no-rescue-proposals", False)):
        out = tmp_path / flag
        assert main(["train", str(root / "data"), "--out", str(out), "--val", str(root / "data"), "--max-iters", "1",
                     "--batch-size", "1", "--threads", "2", "--no-progress", flag]) == 0
        start = json.loads((out / "train_log.jsonl").read_text().splitlines()[0])
        assert start["train"]["rescue_proposals"] is want


def test_lite_model_is_small():
    n = sum(p.numel() for p in build_model(ModelConfig()).parameters())
    assert n * 4 < 30e6
    assert np.isclose(ModelConfig.from_dict(ModelConfig().to_dict()).image_std, 0.25)


def test_initial_weights_from_an_imagenet_resnet50_state_dict(tmp_path):
    from torchvision.models import resnet50

    from pestloc.learn.train import load_initial_weights

    sd = resnet50(weights=None).state_dict()          # a local file in the ImageNet checkpoint's layout
    torch.save(sd, tmp_path / "resnet50.pth")
    model = build_model(ModelConfig.reference(), trainable_backbone_layers=3)
    info = load_initial_weights(model, tmp_path / "resnet50.pth")
    # every conv and norm tensor; skipped: fc.* and the BN step counters (frozen BN has none)
    n_counters = sum(k.endswith("num_batches_tracked") for k in sd)
    assert info["loaded"] == len(sd) - n_counters - 2 and info["loaded"] > 250
    assert torch.equal(model.backbone.body.conv1.weight, sd["conv1.weight"])
    with pytest.raises(InputError, match="fits"):
        torch.save({"nothing.like.this": torch.zeros(3)}, tmp_path / "foreign.pth")
        load_initial_weights(model, tmp_path / "foreign.pth")


def test_one_reference_training_step_runs():
    """The reference configuration (ResNet50-FPN, SGD 0.001 / 0.9, batch 1) takes a training step."""
    cfg = ModelConfig.reference()
    model = build_model(cfg)
    model.transform.min_size, model.transform.max_size = (256,), 256   # a small image: a fast test
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.001, momentum=0.9)
    mask = torch.zeros(1, 256, 256, dtype=torch.uint8)
    mask[0, 100:120, 40:200] = 1
    target = {"boxes": torch.tensor([[40.0, 100.0, 200.0, 120.0]]), "labels": torch.tensor([1]), "masks": mask}
    losses = model([torch.rand(3, 256, 256)], [target])
    loss = sum(losses.values())
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert torch.isfinite(loss) and {"loss_mask", "loss_classifier", "loss_objectness"} <= set(losses)


SHIPPED_CKPT = __import__("pathlib").Path(__file__).parent / "data" / "maskrcnn" / "maskrcnn_lite.pt"


@pytest.fixture(scope="module")
def default_scenes():
    from pestloc.synthetic import make_scene
    return [make_scene(PRESETS["default"], roi=(768, 512, 1536, 1024), rng=s, n_larvae=4, right=False)
            for s in range(7000, 7008)]


def test_shipped_model_torch_and_onnx_agree(default_scenes):
    """The shipped ONNX model gives the torch checkpoint's masks (IoU >= 0.99 each, >= 20 detections)."""
    from pestloc.segmentation.maskrcnn import DEFAULT_MODEL

    r = compare_torch_onnx(SHIPPED_CKPT, DEFAULT_MODEL, [s.left for s in default_scenes])
    assert r["torch_detections"] >= 20 and r["torch_detections"] == r["onnx_detections"], r
    assert r["min_iou"] >= 0.99, r


def test_separable_roi_align_gives_torchvisions_step_and_deterministic_training(overfit, tmp_path):
    # One training step from the same weights and crops: the losses and the gradients of the separable
    # RoIAlign (the default in training) are torchvision's up to float rounding.
    from pestloc.learn.roi_pool import set_separable
    from pestloc.learn.train import CropSampler

    ds, _, _ = overfit
    sampler = CropSampler(ds, ModelConfig())
    rng = np.random.default_rng(0)
    batch = [sampler.crop(k % len(sampler), rng) for k in range(2)]
    torch.manual_seed(0)
    init = build_model(ModelConfig()).state_dict()
    out = {}
    for on in (False, True):
        torch.manual_seed(1)
        model = build_model(ModelConfig())
        model.load_state_dict(init)
        model.train()
        set_separable(model, on)
        losses = model([b[0] for b in batch], [b[1] for b in batch])
        sum(losses.values()).backward()
        out[on] = ({k: float(v.detach()) for k, v in losses.items()},
                   {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert out[True][0].keys() == out[False][0].keys()
    for k, v in out[False][0].items():
        assert out[True][0][k] == pytest.approx(v, rel=1e-4, abs=1e-6), k
    mask_head = [n for n in out[False][1] if n.startswith("roi_heads.mask_head")]
    backbone = [n for n in out[False][1] if n.startswith("backbone")]
    assert mask_head and backbone
    for n in mask_head + backbone:                    # gradients that flowed through the poolers
        a, b = out[False][1][n], out[True][1][n]
        assert float((a - b).norm()) <= 1e-3 * float(a.norm()) + 1e-9, n
    # Training stays deterministic with either kernel: the same seed and threads give the same weights.
    for separable in (True, False):
        weights = []
        for r in range(2):
            cfg = TrainConfig(batch_size=2, optimizer="adamw", lr=2e-3, max_iters=3, threads=2, seed=0,
                              separable_roi_align=separable)
            out_dir = tmp_path / f"{separable}-{r}"
            train(ds, None, out_dir, train_cfg=cfg, progress=False, log=lambda s: None)
            weights.append(load_checkpoint(out_dir / "last.pt")[2]["state_dict"])
        assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0]), separable


def test_cli_train_roi_align_flag(overfit, tmp_path):
    import json

    from pestloc.cli import main

    _, root, _ = overfit
    for flag, want in (("--torchvision-roi-align", False), ("--separable-roi-align", True)):
        out = tmp_path / flag
        assert main(["train", str(root / "data"), "--out", str(out), "--val", str(root / "data"), "--max-iters", "1",
                     "--batch-size", "1", "--threads", "2", "--no-progress", flag]) == 0
        start = json.loads((out / "train_log.jsonl").read_text().splitlines()[0])
        assert start["train"]["separable_roi_align"] is want


def test_val_every_validates_less_and_leaves_the_weights_alone(overfit, tmp_path):
    # validation reads the model only: the weights after 4 epochs do not depend on how often it ran
    ds, _, _ = overfit
    runs = {}
    for every in (1, 3):
        cfg = TrainConfig(epochs=4, batch_size=2, optimizer="adamw", lr=2e-3, threads=2, seed=0, val_every=every,
                          copy_paste=0.5)
        summary = train(ds, ds, tmp_path / str(every), train_cfg=cfg, progress=False, log=lambda s: None)
        runs[every] = ([h["epoch"] for h in summary["history"] if "val" in h],
                       load_checkpoint(tmp_path / str(every) / "last.pt")[2]["state_dict"])
    assert runs[1][0] == [1, 2, 3, 4]
    assert runs[3][0] == [3, 4]                      # every third epoch and the last
    assert all(torch.equal(runs[1][1][k], runs[3][1][k]) for k in runs[1][1])
    with pytest.raises(ValueError, match="val_every"):
        TrainConfig(val_every=0)


def test_cli_train_copy_paste_and_val_every_flags(overfit, tmp_path, capsys):
    import json

    from pestloc.cli import main

    _, root, _ = overfit
    out = tmp_path / "cp"
    assert main(["train", str(root / "data"), "--out", str(out), "--val", str(root / "data"), "--max-iters", "1",
                 "--batch-size", "1", "--threads", "2", "--no-progress", "--copy-paste", "0.5",
                 "--val-every", "2", "--paste-larva-crops-only"]) == 0
    start = json.loads((out / "train_log.jsonl").read_text().splitlines()[0])
    assert start["train"]["copy_paste"] == 0.5 and start["train"]["val_every"] == 2
    assert start["train"]["paste_proposal_share"] == 0.0
    assert start["paste_donors"] >= 1
    capsys.readouterr()
    for flag, value in (("--copy-paste", "1.5"), ("--copy-paste", "-0.1"), ("--val-every", "0"),
                        ("--paste-proposal-share", "2")):
        assert main(["train", str(root / "data"), "--out", str(tmp_path / "x"), flag, value]) == 2
        assert flag in capsys.readouterr().err
    assert main(["train", str(root / "data"), "--out", str(tmp_path / "x"), "--paste-larva-crops-only",
                 "--paste-proposal-share", "0.3"]) == 2
    assert "--paste-larva-crops-only" in capsys.readouterr().err


def test_weight_average_follows_its_rule_and_leaves_training_alone(overfit, tmp_path):
    import json

    from pestloc.learn.ema import WeightAverage

    # The rule: d = min(decay, (1 + n) / (10 + n)); integer buffers are copied.
    net = torch.nn.Sequential(torch.nn.Linear(2, 1), torch.nn.BatchNorm1d(1))
    avg = WeightAverage(net, 0.5)
    start = net[0].weight.detach().clone()
    with torch.no_grad():
        net[0].weight.add_(1.0)
    net[1].num_batches_tracked += 7
    avg.update(net)                                    # d = min(0.5, 1 / 10) = 0.1
    assert torch.allclose(avg.average[0].weight, 0.1 * start + 0.9 * (start + 1.0))
    assert int(avg.average[1].num_batches_tracked) == 7
    assert avg.rate() == pytest.approx(2 / 11)
    avg.steps = 10_000
    assert avg.rate() == 0.5
    assert not any(p.requires_grad for p in avg.average.parameters())
    for bad in (1.0, -0.1, True, "0.9"):
        with pytest.raises(ValueError, match="ema"):
            TrainConfig(ema=bad)
    assert TrainConfig(ema=np.float32(0.5)).ema == 0.5

    # In training: the weights, and so last.pt, do not depend on the average; the average differs from
    # them, is validated beside them and loads like any checkpoint.
    ds, _, _ = overfit
    weights = {}
    for decay in (0.0, 0.9):
        cfg = TrainConfig(epochs=2, batch_size=2, optimizer="adamw", lr=2e-3, threads=2, seed=0, ema=decay)
        summary = train(ds, ds, tmp_path / str(decay), train_cfg=cfg, progress=False, log=lambda s: None)
        weights[decay] = load_checkpoint(tmp_path / str(decay) / "last.pt")[2]["state_dict"]
    assert all(torch.equal(weights[0.0][k], weights[0.9][k]) for k in weights[0.0])
    assert not (tmp_path / "0.0" / "last_ema.pt").exists()
    model, _, ck = load_checkpoint(tmp_path / "0.9" / "last_ema.pt")
    steps = summary["iterations"]
    assert ck["ema_steps"] == steps and ck["ema_decay"] == 0.9
    floats = [k for k, v in weights[0.9].items() if v.is_floating_point()]
    assert any(not torch.equal(ck["state_dict"][k], weights[0.9][k]) for k in floats)
    last = summary["history"][-1]
    assert {"AP50", "F1"} <= last["val_ema"].keys() and {"AP50", "F1"} <= last["val"].keys()
    # last_ema.pt carries the average's validation as `val`, where export reads the operating threshold
    assert [h.get("val") for h in ck["history"]] == [h.get("val_ema") for h in summary["history"]]
    log = [json.loads(line) for line in (tmp_path / "0.9" / "train_log.jsonl").read_text().splitlines()]
    assert all("val_ema" in r for r in log if r.get("event") == "epoch")


def test_average_history_puts_the_averages_validation_where_export_reads_it():
    from pestloc.learn.ema import average_history

    history = [{"epoch": 1, "loss": 0.5},                                           # not validated
               {"epoch": 2, "val": {"score_threshold": 0.9}},                        # validated before the average
               {"epoch": 3, "val": {"score_threshold": 0.9}, "val_ema": {"score_threshold": 0.7}}]
    assert average_history(history) == [{"epoch": 1, "loss": 0.5}, {"epoch": 2},
                                         {"epoch": 3, "val": {"score_threshold": 0.7}}]
    assert history[2]["val"] == {"score_threshold": 0.9}                            # the run's own is left alone


def test_weight_average_resumes_from_the_checkpoint(overfit, tmp_path, monkeypatch):
    # Two iterations, then two more from last.pt: the average goes on from the checkpoint's, step count and all.
    from dataclasses import replace

    from pestloc.learn.ema import WeightAverage

    ds, _, _ = overfit
    cfg = TrainConfig(epochs=200, batch_size=2, optimizer="adamw", lr=2e-3, threads=2, seed=0, ema=0.9,
                      augment=False, max_iters=2)
    train(ds, None, tmp_path / "a", train_cfg=cfg, progress=False, log=lambda s: None)
    saved = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["ema"]
    assert saved["steps"] == 2
    weights = load_checkpoint(tmp_path / "a" / "last.pt")[2]["state_dict"]
    assert any(not torch.equal(saved["state_dict"][k], weights[k]) for k in weights if weights[k].is_floating_point())
    seen = []
    update = WeightAverage.update

    def spy(self, model):
        if not seen:                                   # the average the resumed run starts from
            seen.append(({k: v.clone() for k, v in self.average.state_dict().items()}, self.steps))
        update(self, model)

    monkeypatch.setattr(WeightAverage, "update", spy)
    train(ds, None, tmp_path / "a", train_cfg=replace(cfg, max_iters=4), resume=tmp_path / "a" / "last.pt",
          progress=False, log=lambda s: None)
    start, steps = seen[0]
    assert steps == 2 and all(torch.equal(start[k], saved["state_dict"][k]) for k in start)
    assert load_checkpoint(tmp_path / "a" / "last_ema.pt")[2]["ema_steps"] == 4
    # the average's own checkpoint is for export: resuming from it is refused
    with pytest.raises(InputError, match="last.pt"):
        train(ds, None, tmp_path / "b", train_cfg=replace(cfg, max_iters=6), resume=tmp_path / "a" / "last_ema.pt",
              progress=False, log=lambda s: None)


def test_cli_train_ema_flag(overfit, tmp_path, capsys):
    import json

    from pestloc.cli import main

    _, root, _ = overfit
    out = tmp_path / "ema"
    assert main(["train", str(root / "data"), "--out", str(out), "--val", str(root / "data"), "--max-iters", "1",
                 "--batch-size", "1", "--threads", "2", "--no-progress", "--ema", "0.99"]) == 0
    start = json.loads((out / "train_log.jsonl").read_text().splitlines()[0])
    assert start["train"]["ema"] == 0.99 and (out / "last_ema.pt").is_file()
    assert "last_val_ema" in capsys.readouterr().out
    for value in ("1", "1.5", "-0.5"):
        assert main(["train", str(root / "data"), "--out", str(tmp_path / "x"), "--ema", value]) == 2
        assert "--ema must be in [0, 1)" in capsys.readouterr().err
