"""HEV-CVT: the focal loss, the IoU, the model's shapes and inputs, the map prior, training."""

import json
import math
import os

import pytest
import torch

from hevbook.cli import main
from hevbook.data import open_dataset, record_dataset
from hevbook.perception import (HEVCVT, HEVCVTConfig, IoUMeter, MapPrior, PerceptionTrainConfig,
                                empty_probabilities, evaluate, iou_counts, load_model,
                                ray_directions, sigmoid_focal_loss, train_perception)

#: a model small enough to train in a test
TINY = dict(cnn_width=8, dim=32, heads=2, head_dim=16, camera_hidden=16,
            decoder_channels=(16, 16, 8))


#: every test of this module runs with one torch thread (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "push_block"
    record_dataset("push_block", 4, str(out), seed=0, image_size=(60, 28),
                   env_options={"rotate_arena": False, "max_steps": 6}, progress=False)
    return str(out)


def _inputs(batch, cameras, size=(28, 60)):
    images = torch.rand(batch, cameras, 3, *size)
    K = torch.tensor([[30.0, 0, 29.5], [0, 30.0, 13.5], [0, 0, 1]]).expand(batch, cameras, 3, 3)
    R = torch.eye(3).expand(batch, cameras, 3, 3)
    return images, K, R


# -- the loss --------------------------------------------------------------------------------

def test_focal_loss_matches_a_hand_computed_value():
    logits, target = torch.tensor([0.0, 2.0]), torch.tensor([1.0, 0.0])
    # x = 0, y = 1: p_t = 0.5, BCE = ln 2, (1 - p_t)^2 = 0.25, alpha_t = 0.75
    first = math.log(2) * 0.25 * 0.75
    # x = 2, y = 0: p = sigmoid(2), p_t = 1 - p, BCE = ln(1 + e^2), alpha_t = 0.25
    p = 1 / (1 + math.exp(-2))
    second = math.log(1 + math.exp(2)) * p ** 2 * 0.25
    got = sigmoid_focal_loss(logits, target, gamma=2.0, alpha=0.75)
    assert got.item() == pytest.approx((first + second) / 2, rel=1e-6)
    assert got.item() == pytest.approx(0.2712416, rel=1e-5)
    off = sigmoid_focal_loss(logits, target, gamma=2.0, alpha=None, reduction="sum")
    assert off.item() == pytest.approx(math.log(2) * 0.25 + math.log(1 + math.exp(2)) * p ** 2,
                                       rel=1e-6)
    plain = sigmoid_focal_loss(logits, target, gamma=0.0, alpha=None)
    assert plain.item() == pytest.approx(
        torch.nn.functional.binary_cross_entropy_with_logits(logits, target).item())


@pytest.mark.parametrize("kwargs, match", [
    (dict(alpha=1.5), r"alpha must be a number in \[0, 1\] or None, got 1.5"),
    (dict(gamma=-1), "gamma must be a number >= 0, got -1"),
    (dict(reduction="max"), "unknown reduction 'max'"),
])
def test_focal_loss_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sigmoid_focal_loss(torch.zeros(3), torch.zeros(3), **kwargs)
    with pytest.raises(ValueError, match="same shape"):
        sigmoid_focal_loss(torch.zeros(3), torch.zeros(2))


# -- the metric ------------------------------------------------------------------------------

def test_iou_on_a_hand_computed_example():
    probs = torch.tensor([[[[0.4, 0.39], [0.9, 0.1]],
                           [[0.6, 0.6], [0.6, 0.6]]]])
    target = torch.tensor([[[[1.0, 1.0], [0.0, 0.0]],
                            [[1.0, 1.0], [1.0, 0.0]]]])
    counts = iou_counts(probs, target, thresholds=(0.4, 0.5))
    # class 0 at 0.4: 0.4 counts (>=): TP 1, FP 1 (the 0.9 cell), FN 1 (the 0.39 cell)
    assert counts[0, 0].tolist() == [1, 1, 1]
    assert counts[1, 0].tolist() == [0, 1, 2]
    assert counts[0, 1].tolist() == [3, 1, 0] == counts[1, 1].tolist()
    meter = IoUMeter(["a", "b"])
    meter.update(probs[:, :, :1], target[:, :, :1])  # two batches sum like one
    meter.update(probs[:, :, 1:], target[:, :, 1:])
    m = meter.compute()
    assert m["iou@0.4/a"] == pytest.approx(1 / 3)
    assert m["iou@0.4/b"] == pytest.approx(3 / 4)
    assert m["iou@0.4"] == pytest.approx(4 / 7)  # pooled: TP 4, FP 2, FN 1
    assert m["iou@0.5/a"] == 0.0
    assert m["iou@0.5"] == pytest.approx(3 / 7)
    empty = IoUMeter(["a"])
    empty.update(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 2, 2))
    assert math.isnan(empty.compute()["iou@0.4/a"])  # never present nor predicted
    with pytest.raises(ValueError, match=r"thresholds must be numbers in \(0, 1\]"):
        IoUMeter(["a"], thresholds=(0.0,))
    with pytest.raises(ValueError, match="the meter counts 2 classes"):
        meter.update(torch.zeros(1, 3, 2, 2), torch.zeros(1, 3, 2, 2))


# -- the model -------------------------------------------------------------------------------

@pytest.mark.parametrize("map_size, cameras, classes", [((64, 64), 6, 3),    # Push Block
                                                        ((64, 128), 6, 2)])  # Planar
def test_model_output_shapes(map_size, cameras, classes):
    config = HEVCVTConfig(classes=classes, map_size=map_size, n_cameras=cameras, **TINY)
    assert config.query_size == (map_size[0] // 8, map_size[1] // 8)
    model = HEVCVT(config)
    images, K, R = _inputs(2, cameras)
    valid = torch.tensor([[True] * cameras, [True] * (cameras - 2) + [False] * 2])
    logits = model(images, K, R, valid)
    assert logits.shape == (2, classes, *map_size)
    assert torch.isfinite(logits).all()
    assert model.parameter_count() > 0


def test_model_defaults_at_cpu_scale():
    model = HEVCVT(HEVCVTConfig())
    assert 0.5e6 < model.parameter_count() < 3e6, model.parameter_count()
    assert model.backbone.channels == (64, 128)


def test_dead_cameras_do_not_change_the_prediction():
    model = HEVCVT(HEVCVTConfig(**TINY)).eval()
    images, K, R = _inputs(1, 6)
    valid = torch.tensor([[True, True, True, True, False, False]])
    other = images.clone()
    other[:, 4:] = torch.rand_like(other[:, 4:])  # what a masked camera shows is ignored
    with torch.no_grad():
        assert torch.allclose(model(images, K, R, valid), model(other, K, R, valid), atol=1e-6)
        assert not torch.allclose(model(images, K, R), model(other, K, R), atol=1e-6)


def test_ray_directions_point_through_the_pixels():
    K = torch.tensor([[10.0, 0, 4.5], [0, 10.0, 1.5], [0, 0, 1]])
    rays = ray_directions(K, torch.eye(3), (4, 10), (2, 5))
    assert rays.shape == (3, 2, 5)
    assert torch.allclose(rays.norm(dim=0), torch.ones(2, 5))
    # feature cell (0, 2) covers pixels x 4..5, y 0..1: its centre (4.5, 0.5) -> (0, -0.1, 1)
    want = torch.tensor([0.0, -0.1, 1.0]) / math.sqrt(1.01)
    assert torch.allclose(rays[:, 0, 2], want, atol=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    (dict(backbone="resnet18"), "unknown backbone 'resnet18'"),
    (dict(map_size=(60, 64)), "map_size must be .* multiples of 8, got \\(60, 64\\)"),
    (dict(dim=0), "dim must be a positive integer, got 0"),
    (dict(rig_embedding="yes"), "rig_embedding must be True or False"),
])
def test_model_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HEVCVTConfig(**kwargs)


def test_model_rejects_bad_inputs():
    model = HEVCVT(HEVCVTConfig(**TINY))
    images, K, R = _inputs(1, 4)
    with pytest.raises(ValueError, match="rig embedding knows 6 cameras, the input has 4"):
        model(images, K, R)
    with pytest.raises(ValueError, match=r"intrinsics must be \(1, 4, 3, 3\)"):
        model(images, K[:, :2], R)
    with pytest.raises(ValueError, match="config must be an HEVCVTConfig"):
        HEVCVT({"dim": 32})


def test_efficientnet_backbone_taps_strides_8_and_16():
    from hevbook.perception.model import EfficientNetBackbone

    net = EfficientNetBackbone("efficientnet-b0")
    f8, f16 = net(torch.rand(1, 3, 64, 128))
    assert f8.shape == (1, net.channels[0], 8, 16) and f16.shape == (1, net.channels[1], 4, 8)


# -- the map prior ---------------------------------------------------------------------------

class _Targets:
    """The least of a dataset MapPrior.fit reads: items with a target, and the classes."""

    def __init__(self, targets):
        self.targets = targets
        self.manifest = {"classes": ["thing"]}

    def __len__(self):
        return len(self.targets)

    def __getitem__(self, i):
        return {"target": self.targets[i]}


def test_map_prior_thresholds_the_mean_occupancy_where_iou_is_best():
    # cell A occupied in 3 of 4 samples, cell B in 1 of 4, C never: predicting {A} gives
    # TP 3, FP 1, FN 1 (IoU 0.6); {A, B} gives TP 4, FP 4 (IoU 0.5)
    t = torch.zeros(4, 1, 1, 3)
    t[:3, 0, 0, 0] = 1
    t[0, 0, 0, 1] = 1
    prior = MapPrior.fit(_Targets(t))
    assert torch.allclose(prior.occupancy, torch.tensor([[[0.75, 0.25, 0.0]]]))
    assert 0.25 < prior.thresholds[0] <= 0.75
    assert prior.mask.tolist() == [[[True, False, False]]]
    probs = prior.probabilities({"target": t})
    assert probs.shape == t.shape
    meter = IoUMeter(["thing"])
    meter.update(probs, t)
    assert meter.compute()["iou@0.4"] == pytest.approx(0.6)
    assert empty_probabilities({"target": t}).sum() == 0
    with pytest.raises(ValueError, match="at least one training sample"):
        MapPrior.fit(_Targets(t), indices=[])


# -- training --------------------------------------------------------------------------------

def _config(data, out, **kwargs):
    base = dict(data=data, out=str(out), target="world", steps=6, batch_size=4,
                checkpoint_every=2, val_fraction=0.25, val_batch_size=8, threads=1,
                model=HEVCVTConfig(**TINY))
    base.update(kwargs)
    return PerceptionTrainConfig(**base)


def test_training_resumes_to_the_same_weights(tiny_dataset, tmp_path):
    quiet = lambda *a: None  # noqa: E731
    straight = train_perception(_config(tiny_dataset, tmp_path / "a"), progress=False, log=quiet)
    assert straight["complete"] and straight["step"] == 6
    cut = train_perception(_config(tiny_dataset, tmp_path / "b"), progress=False, stop_after=3,
                           log=quiet)
    assert not cut["complete"] and cut["step"] == 3
    resumed = train_perception(_config(tiny_dataset, tmp_path / "b"), resume=True,
                               progress=False, log=quiet)
    assert resumed["complete"] and resumed["step"] == 6
    assert [s for s, _ in resumed["history"]["loss"]] == list(range(1, 7))
    assert [v for _, v in resumed["history"]["loss"]] == pytest.approx(
        [v for _, v in straight["history"]["loss"]])
    a = torch.load(tmp_path / "a" / "model.pt", weights_only=True)
    b = torch.load(tmp_path / "b" / "model.pt", weights_only=True)
    assert a.keys() == b.keys() and all(torch.allclose(a[k].float(), b[k].float()) for k in a)
    assert resumed["metrics"]["iou@0.4"] == pytest.approx(straight["metrics"]["iou@0.4"])


def test_run_directory_loads_with_weights_only(tiny_dataset, tmp_path):
    config = _config(tiny_dataset, tmp_path / "run", steps=2)
    result = train_perception(config, progress=False, log=lambda *a: None)
    run = tmp_path / "run"
    for name in ("config.json", "checkpoint.pt", "model.pt", "history.json", "metrics.json"):
        assert (run / name).is_file(), name
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 2 and set(ckpt) >= {"model", "optimizer", "scheduler"}
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["steps"] == 2 and saved["model"]["map_size"] == [64, 64]
    assert saved["parameters"] == result["parameters"]
    model = load_model(str(run))
    dataset = open_dataset(tiny_dataset)
    again = evaluate(model, dataset, range(len(dataset)), batch_size=8)
    assert 0.0 <= again["iou@0.4"] <= 1.0 and again["samples"] == len(dataset)
    # no temporary files left behind by the atomic writes
    assert not [n for n in os.listdir(run) if n.startswith(".tmp-")]


def test_training_refuses_to_overwrite_or_to_resume_a_changed_run(tiny_dataset, tmp_path):
    quiet = lambda *a: None  # noqa: E731
    with pytest.raises(ValueError, match="nothing to resume"):
        train_perception(_config(tiny_dataset, tmp_path / "r"), resume=True, log=quiet)
    train_perception(_config(tiny_dataset, tmp_path / "r"), progress=False, stop_after=1,
                     log=quiet)
    with pytest.raises(ValueError, match="already holds a run"):
        train_perception(_config(tiny_dataset, tmp_path / "r"), log=quiet)
    with pytest.raises(ValueError, match=r"different config \(lr: saved 0.003, now 0.01\)"):
        train_perception(_config(tiny_dataset, tmp_path / "r", lr=0.01), resume=True, log=quiet)


@pytest.mark.parametrize("kwargs, match", [
    (dict(target="bev"), "unknown target frame 'bev'"),
    (dict(steps=0), "steps must be a positive integer, got 0"),
    (dict(focal_alpha=2.0), r"alpha must be a number in \[0, 1\] or None"),
    (dict(lr=-1.0), "lr must be a positive number, got -1.0"),
    (dict(device="gpu"), r"unknown device 'gpu'; allowed: 'auto', 'cpu', 'cuda', 'cuda:N'"),
    (dict(device="cuda:7"), r"device 'cuda:7' asked for, but this machine has \d+ CUDA"),
])
def test_train_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _config("data", "out", **kwargs)


def test_a_run_resumes_on_another_device_and_records_where_it_trained(tiny_dataset, tmp_path):
    from hevbook.perception.train import resolve_device

    quiet = lambda *a: None  # noqa: E731
    here = resolve_device("auto")
    assert here.type == ("cuda" if torch.cuda.is_available() else "cpu")
    train_perception(_config(tiny_dataset, tmp_path / "d", device="cpu"), progress=False,
                     stop_after=2, log=quiet)
    done = train_perception(_config(tiny_dataset, tmp_path / "d", device="auto"), resume=True,
                            progress=False, log=quiet)
    assert done["complete"]
    metrics = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert metrics["device"] == str(here)
    weights = torch.load(tmp_path / "d" / "model.pt", weights_only=True)
    assert all(v.device.type == "cpu" for v in weights.values())  # loads anywhere


def test_cli_train_perception(tiny_dataset, tmp_path, capsys):
    out = str(tmp_path / "cli")
    args = ["train-perception", "--data", tiny_dataset, "--target", "ego", "--out", out,
            "--steps", "2", "--width", "8", "--dim", "32", "--no-progress", "--val-fraction",
            "0.25"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert '"target": "ego"' in printed and "weights in" in printed  # the config, the summary
    assert main(args) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(args + ["--resume"]) == 0
    assert main(["train-perception", "--data", tiny_dataset, "--out", str(tmp_path / "x"),
                 "--focal-alpha", "3"]) == 2
    assert "alpha must be a number in [0, 1]" in capsys.readouterr().err


def test_bench_perception_measures_the_cpu_scale():
    from hevbook.perception.benchmark import bench_perception

    result = bench_perception(steps=1, repeats=1, threads=1, scales=("cpu",), progress=False)
    (row,) = result["rows"]
    assert row["scale"] == "cpu" and row["parameters"] > 0 and row["threads"] == 1
    assert row["train_step_ms_batch4"] > 0 and row["inference_samples_per_s_batch1"] > 0
    assert "meets_targets" in row and len(result["load_average_before"]) == 3
    with pytest.raises(ValueError, match="unknown scale 'laptop'"):
        bench_perception(scales=("laptop",))
