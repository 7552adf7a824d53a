"""One scoring rule for models and baselines: cell masks, per-class calibrated thresholds, the map
prior through the same threshold choice, reliability diagrams, and the masked loss."""

import math

import matplotlib
import numpy as np
import pytest
import torch

from hevbook.data import open_dataset, record_dataset
from hevbook.perception import MapPrior, evaluate, sigmoid_focal_loss
from hevbook.perception.baselines import PRIOR_THRESHOLDS
from hevbook.perception.calibration import (ReliabilityMeter, calibrate_thresholds,
                                            plot_reliability, reliability_curve, score_predictor,
                                            select_thresholds)
from hevbook.perception.metrics import IoUMeter, class_iou_counts, iou_counts

matplotlib.use("Agg")


#: every test of this module runs with one torch thread (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def seen_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("calibration") / "d"
    record_dataset("push_block", 6, str(out), seed=21, image_size=(32, 16), episode_steps=4,
                   env_options={"rotate_arena": False}, visibility=True, progress=False)
    return open_dataset(out)


def _random_batch(seed=0, shape=(3, 2, 6, 5)):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(shape, generator=g)
    y = (torch.rand(shape, generator=g) < 0.3).float()
    return p, y


# -- masks and per-class thresholds -------------------------------------------------------------

def test_iou_on_visible_cells_equals_iou_on_all_cells_when_the_mask_is_all_ones():
    p, y = _random_batch()
    ones = torch.ones(p.shape[0], *p.shape[2:], dtype=torch.bool)
    assert torch.equal(iou_counts(p, y, mask=ones), iou_counts(p, y))
    a, b = IoUMeter(["x", "y"]), IoUMeter(["x", "y"])
    a.update(p, y)
    b.update(p, y, ones)
    assert a.compute() == b.compute()


def test_a_mask_counts_only_its_cells():
    p = torch.tensor([[[[0.9, 0.9, 0.1, 0.1]]]])
    y = torch.tensor([[[[1.0, 0.0, 1.0, 0.0]]]])
    assert iou_counts(p, y, (0.4,))[0, 0].tolist() == [1, 1, 1]
    mask = torch.tensor([[[True, False, True, True]]])  # drop the false positive
    assert iou_counts(p, y, (0.4,), mask)[0, 0].tolist() == [1, 0, 1]
    per_class_mask = mask.unsqueeze(1)  # (B, classes, h, w) works too
    assert iou_counts(p, y, (0.4,), per_class_mask)[0, 0].tolist() == [1, 0, 1]
    with pytest.raises(ValueError, match="mask"):
        iou_counts(p, y, (0.4,), torch.ones(2, 2, dtype=torch.bool))


def test_per_class_thresholds_count_as_each_class_alone():
    p, y = _random_batch(1)
    got = class_iou_counts(p, y, [0.3, 0.7])
    assert torch.equal(got[0], iou_counts(p, y, (0.3,))[0, 0])
    assert torch.equal(got[1], iou_counts(p, y, (0.7,))[0, 1])
    meter = IoUMeter(["x", "y"], (0.4,), {"cal": [0.3, 0.7]})
    meter.update(p, y)
    out = meter.compute()
    tp, fp, fn = got[1].tolist()
    assert out["iou@cal/y"] == pytest.approx(tp / (tp + fp + fn))
    assert set(out) == {"iou@0.4", "iou@0.4/x", "iou@0.4/y", "iou@cal", "iou@cal/x", "iou@cal/y"}
    with pytest.raises(ValueError, match="one threshold per class"):
        IoUMeter(["x", "y"], (0.4,), {"cal": [0.3]})
    with pytest.raises(ValueError, match="thresholds"):
        IoUMeter(["x", "y"], (0.4,), {"cal": [0.3, 1.5]})


def test_select_thresholds_takes_the_best_and_the_first_on_a_tie():
    counts = torch.tensor([[[1, 3, 0], [0, 0, 0]],     # t=0.2: x 0.25
                           [[2, 1, 1], [0, 0, 0]],     # t=0.4: x 0.5
                           [[2, 1, 1], [0, 0, 0]]])    # t=0.6: x 0.5 (tie: 0.4 kept)
    assert select_thresholds(counts, [0.2, 0.4, 0.6]) == [0.4, 0.2]  # y never seen: the first
    with pytest.raises(ValueError, match="counts"):
        select_thresholds(counts, [0.2, 0.4])


# -- the map prior goes through the same choice ---------------------------------------------------

def _old_prior_thresholds(dataset):
    """MapPrior.fit's thresholds as an earlier version of the code computed them (the reference)."""
    total = sum(dataset[i]["target"].double() for i in range(len(dataset)))
    n = len(dataset)
    mean = total / n
    candidates = sorted(set(PRIOR_THRESHOLDS) | {0.4})
    best = []
    for c in range(mean.shape[0]):
        m, scores = mean[c], []
        for t in candidates:
            inside = m >= t
            tp, fp, fn = (float(m[inside].sum()) * n, float((1 - m[inside]).sum()) * n,
                          float(m[~inside].sum()) * n)
            scores.append(tp / (tp + fp + fn) if tp + fp + fn else -math.inf)
        best.append(candidates[int(np.argmax(scores))])
    return best


def test_the_prior_fit_keeps_its_thresholds_and_matches_the_shared_calibration(seen_dataset):
    prior = MapPrior.fit(seen_dataset)
    assert prior.thresholds == _old_prior_thresholds(seen_dataset)
    candidates = sorted(set(PRIOR_THRESHOLDS) | {0.4})
    again = calibrate_thresholds(prior.occupancy_probabilities, seen_dataset,
                                 range(len(seen_dataset)), candidates)
    assert again == prior.thresholds
    soft = evaluate(prior.occupancy_probabilities, seen_dataset, range(len(seen_dataset)),
                    class_thresholds={"fit": prior.thresholds})
    hard = evaluate(prior, seen_dataset, range(len(seen_dataset)))
    for c in seen_dataset.manifest["classes"]:
        assert soft[f"iou@fit/{c}"] == pytest.approx(hard[f"iou@0.4/{c}"])
    recalibrated = prior.calibrate(seen_dataset, range(8))
    assert torch.equal(recalibrated.occupancy, prior.occupancy)
    chosen = calibrate_thresholds(prior.occupancy_probabilities, seen_dataset, range(8))
    assert list(recalibrated.thresholds) == pytest.approx(list(chosen))


def test_score_predictor_calibrates_apart_and_reports_all_and_visible_cells(seen_dataset):
    eps = seen_dataset.episode_of_sample
    calib = [i for i in range(len(seen_dataset)) if eps[i] < 3]
    report = [i for i in range(len(seen_dataset)) if eps[i] >= 3]
    prior = MapPrior.fit(seen_dataset, calib)
    out = score_predictor(prior.occupancy_probabilities, seen_dataset, calib, report,
                          cells=("all", "visible"))
    assert out["calibration_samples"] == len(calib)
    for cells in ("all", "visible"):
        row = out[cells]
        assert row["samples"] == len(report) and set(row["thresholds"]) == {"agent", "goal",
                                                                            "block"}
        assert {"iou@0.4/block", "iou@cal/block", "iou@0.5"} <= set(row)
    # the calibrated thresholds are the best on the calibration split: at least 0.4's IoU there
    chosen = calibrate_thresholds(prior.occupancy_probabilities, seen_dataset, calib)
    on_calib = evaluate(prior.occupancy_probabilities, seen_dataset, calib,
                        class_thresholds={"cal": chosen})
    for c in seen_dataset.manifest["classes"]:
        assert on_calib[f"iou@cal/{c}"] >= on_calib[f"iou@0.4/{c}"] - 1e-12
    assert list(out["all"]["thresholds"].values()) == chosen
    with pytest.raises(ValueError, match="keep them apart"):
        score_predictor(prior, seen_dataset, calib, calib[:2] + report)
    with pytest.raises(ValueError, match="unknown cell sets"):
        score_predictor(prior, seen_dataset, calib, report, cells=("seen",))
    # evaluate's visible cells: keys beside the usual ones
    both = evaluate(prior, seen_dataset, report, visible_cells=True)
    assert "visible/iou@0.4/block" in both and "iou@0.4/block" in both


def test_visible_cells_on_a_dataset_without_masks_are_refused(tmp_path):
    out = tmp_path / "plain"
    record_dataset("push_block", 2, str(out), seed=2, image_size=(32, 16), episode_steps=2,
                   progress=False)
    data = open_dataset(out)
    with pytest.raises(ValueError, match="without visibility masks"):
        score_predictor(MapPrior.fit(data, [0, 1]), data, [0, 1], [2, 3], cells=("visible",))
    with pytest.raises(ValueError, match="without visibility masks"):
        evaluate(MapPrior.fit(data), data, [0], visible_cells=True)


# -- reliability ------------------------------------------------------------------------------

def test_reliability_bins_on_a_hand_made_example():
    p = torch.tensor([0.05] * 10 + [0.95] * 4 + [1.0]).view(1, 1, 1, 15)
    y = torch.tensor([1.0] + [0.0] * 9 + [1.0] * 3 + [0.0] + [1.0]).view(1, 1, 1, 15)
    meter = ReliabilityMeter(["x"], bins=10)
    meter.update(p, y)
    curve = meter.compute()["x"]
    assert curve["count"].tolist() == [10, 0, 0, 0, 0, 0, 0, 0, 0, 5]
    assert curve["observed"][0] == pytest.approx(0.1) and curve["observed"][9] == pytest.approx(0.8)
    assert curve["mean_predicted"][9] == pytest.approx((4 * 0.95 + 1.0) / 5)
    assert math.isnan(curve["observed"][3])
    assert curve["ece"] == pytest.approx((10 * 0.05 + 5 * abs(0.8 - 0.96)) / 15)
    masked = ReliabilityMeter(["x"], bins=10)
    masked.update(p, y, torch.tensor([[[True] * 10 + [False] * 5]]))
    assert masked.compute()["x"]["count"].tolist() == [10] + [0] * 9
    with pytest.raises(ValueError, match="bins"):
        ReliabilityMeter(["x"], bins=0)


def test_reliability_curve_and_its_plot(seen_dataset):
    prior = MapPrior.fit(seen_dataset)
    curves = reliability_curve(prior.occupancy_probabilities, seen_dataset,
                               range(len(seen_dataset)), bins=5, cells="visible")
    assert set(curves) == {"agent", "goal", "block"}
    assert sum(int(c) for c in curves["block"]["count"]) > 0
    ax = plot_reliability(curves, title="prior")
    assert len(ax.lines) == 4 and ax.get_title() == "prior"
    with pytest.raises(ValueError, match="unknown classes"):
        plot_reliability(curves, classes=["dragon"])


# -- the loss on visible cells -------------------------------------------------------------------

def test_the_masked_loss_averages_over_the_cells_it_counts():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 3, 4, 4, generator=g)
    target = (torch.rand(2, 3, 4, 4, generator=g) < 0.3).float()
    mask = torch.rand(2, 1, 4, 4, generator=g) < 0.5
    each = sigmoid_focal_loss(logits, target, reduction="none")
    full = mask.expand_as(each)
    assert torch.allclose(sigmoid_focal_loss(logits, target, mask=mask), each[full].mean())
    assert torch.allclose(sigmoid_focal_loss(logits, target, mask=mask, reduction="sum"),
                          each[full].sum())
    assert torch.allclose(sigmoid_focal_loss(logits, target, mask=torch.ones_like(mask)),
                          sigmoid_focal_loss(logits, target))
    assert float(sigmoid_focal_loss(logits, target, mask=torch.zeros_like(mask))) == 0.0
    with pytest.raises(ValueError, match="does not broadcast"):
        sigmoid_focal_loss(logits, target, mask=torch.ones(3, 3, dtype=torch.bool))
