"""HEV-CVT's grounding: no pose reaches a model that estimates its own, the pose's frames, the
attention's geometry, the agent splat, the pose loss and errors, the ray centres, training."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from hevbook.data import open_dataset, record_dataset
from hevbook.data.augment import flip_east_west
from hevbook.perception import (HEVCVT, HEVCVTConfig, PerceptionTrainConfig, collate,
                                load_model, model_probabilities, ray_directions,
                                train_perception)
from hevbook.perception.grounding import (agent_splat, attention_geometry, floor_sampling_grid,
                                          pose_errors, pose_loss, to_map_frame)
from hevbook.perception.model import SmallCNN
from hevbook.perception.train import dataset_geometry

#: a model small enough to train in a test (as tests/test_perception.py's)
TINY = dict(cnn_width=8, dim=32, heads=2, head_dim=16, camera_hidden=16,
            decoder_channels=(16, 16, 8))

#: every test of this module runs with one torch thread (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def grounded_dataset(tmp_path_factory):
    """Two short push_block episodes (3 decisions each) with their visibility masks."""
    out = tmp_path_factory.mktemp("data") / "push_block"
    record_dataset("push_block", 2, str(out), seed=5, image_size=(48, 24), episode_steps=3,
                   visibility=True, env_options={"rotate_arena": False}, progress=False)
    return str(out)


def _model(dataset, grounding: str, **kwargs) -> HEVCVT:
    torch.manual_seed(0)
    geometry = dataset_geometry(dataset.manifest, dataset.target)
    kwargs.setdefault("geometry", ("bearing", "range", "ipm"))  # what the grid trains
    return HEVCVT(HEVCVTConfig(**TINY, **geometry, grounding=grounding, **kwargs)).eval()


def _random_poses(items: list[dict], seed: int) -> list[dict]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for item in items:
        item = dict(item)
        for key in ("agent_poses", "world_poses"):
            item[key] = (torch.rand(item[key].shape, generator=gen) - 0.5) * 20.0
        out.append(item)
    return out


# -- no pose reaches a model that estimates its own -------------------------------------------

@pytest.mark.parametrize("grounding", ["none", "estimated", "true"])
@pytest.mark.parametrize("geometry", [("bearing", "range", "ipm"), ("cvt",)])
def test_only_the_true_pose_ceiling_sees_the_recorded_poses(grounded_dataset, grounding,
                                                            geometry):
    dataset = open_dataset(grounded_dataset, include_poses=True)
    items = [dataset[i] for i in range(4)]
    predict = model_probabilities(_model(dataset, grounding, geometry=geometry))
    with torch.no_grad():
        recorded = predict(collate(items))
        scrambled = predict(collate(_random_poses(items, seed=1)))
    if grounding == "true":
        assert not torch.allclose(recorded, scrambled)
    else:  # bit for bit: the poses never enter the computation
        assert torch.equal(recorded, scrambled)


def test_true_poses_only_for_the_true_pose_ceiling(grounded_dataset):
    dataset = open_dataset(grounded_dataset, include_poses=True)
    batch = collate([dataset[0], dataset[1]])
    inputs = (batch["images"], batch["intrinsics"], batch["rotations"], batch["camera_valid"])
    for grounding in ("none", "estimated"):
        with pytest.raises(ValueError, match=f"grounding='{grounding}'"):
            _model(dataset, grounding)(*inputs, batch["world_poses"])
    ceiling = _model(dataset, "true")
    with pytest.raises(ValueError, match="grounding='true' needs true_poses"):
        ceiling(*inputs)
    with pytest.raises(ValueError, match="grounding='true' needs true_poses"):
        ceiling(*inputs, batch["world_poses"][:, :1])
    with torch.no_grad():
        out = ceiling.predict(*inputs, batch["world_poses"])
    assert torch.equal(out["world_poses"], batch["world_poses"])
    assert out["logits"].shape == batch["target"].shape


# -- the config --------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(grounding="gps"), "unknown grounding 'gps'"),
    (dict(geometry=("bearing", "slope")), r"\['bearing', 'slope'\]"),
    (dict(geometry=("range", "range")), r"\['range', 'range'\]"),
    (dict(map_frame="north_up"), "unknown map_frame 'north_up'"),
    (dict(n_cameras=5, cameras_per_agent=2), r"n_cameras \(5\).*cameras_per_agent \(2\)"),
])
def test_config_refuses_bad_grounding_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HEVCVTConfig(**kwargs)


def test_configs_saved_before_the_ray_centres_mean_cell_centres():
    values = HEVCVTConfig(**TINY).to_dict()
    assert values.pop("ray_centres") == "receptive_field"  # the default of a new model
    assert HEVCVTConfig.from_dict(values).ray_centres == "cell"
    for name in ("push_block_world", "push_block_ego"):  # shipped before the grounding
        shipped = load_model(f"book/checkpoints/perception/{name}")
        assert shipped.config.ray_centres == "cell" and shipped.config.grounding == "none"


# -- the frames ---------------------------------------------------------------------------------

def test_to_map_frame_centres_ego_maps_on_the_reference_agent():
    h = 0.7
    ref = torch.tensor([2.0, -1.0, h])
    ahead = torch.tensor([2.0 + 3.0 * math.cos(h), -1.0 + 3.0 * math.sin(h), -2.0])
    left = torch.tensor([2.0 - 1.5 * math.sin(h), -1.0 + 1.5 * math.cos(h), 0.0])
    poses = torch.stack([ahead, ref, left]).unsqueeze(0)  # (1, 3, 3)
    reference = torch.tensor([1])
    assert torch.equal(to_map_frame(poses, reference, "world"), poses)
    ego = to_map_frame(poses, reference, "ego")[0]
    assert torch.allclose(ego[1], torch.tensor([0.0, 0.0, math.pi / 2]), atol=1e-6)
    assert ego[0, 1] == pytest.approx(3.0, abs=1e-5) and ego[0, 0] == pytest.approx(0, abs=1e-5)
    assert ego[0, 2] == pytest.approx(-2.0 - h + math.pi / 2, abs=1e-5)
    assert ego[2, 0] == pytest.approx(-1.5, abs=1e-5)  # on the left: right < 0
    forward = to_map_frame(poses, reference, "ego_forward", forward_offset=2.5)[0]
    assert torch.allclose(forward[:, 1], ego[:, 1] - 2.5, atol=1e-5)
    assert torch.allclose(forward[:, [0, 2]], ego[:, [0, 2]], atol=1e-5)
    with pytest.raises(ValueError, match="unknown map frame 'north'"):
        to_map_frame(poses, reference, "north")


# -- the attention's geometry -------------------------------------------------------------------

def test_bearing_is_zero_along_the_ray_and_negative_behind():
    queries = torch.tensor([[3.0, 0.0], [-3.0, 0.0], [0.0, 3.0]])
    pose = torch.zeros(1, 1, 3)
    ray = torch.tensor([1.0, 0.0, -0.2])
    rays = (ray / ray.norm()).view(1, 1, 3, 1)
    bearing, _ = attention_geometry(queries, pose, rays, camera_height=1.35, range_sigma=1.6)
    assert bearing.shape == (1, 3, 1)
    assert bearing[0, 0, 0].item() == pytest.approx(0.0, abs=1e-5)
    assert bearing[0, 1, 0].item() == pytest.approx(-2.0, abs=1e-5)  # behind
    assert bearing[0, 2, 0].item() == pytest.approx(-1.0, abs=1e-5)  # to the side
    # a camera elsewhere, turned: the bearing follows the pose
    moved = torch.tensor([[[1.0, 1.0, math.pi / 2]]])
    turned = torch.tensor([0.0, 1.0, -0.2])  # the ray in the map's frame: straight "up"
    bearing, _ = attention_geometry(torch.tensor([[1.0, 4.0], [1.0, -2.0]]), moved,
                                    (turned / turned.norm()).view(1, 1, 3, 1), 1.35, 1.6)
    assert bearing[0, 0, 0].item() == pytest.approx(0.0, abs=1e-5)
    assert bearing[0, 1, 0].item() < 0


def test_range_peaks_where_a_ray_meets_the_floor():
    height, floor = 1.35, 3.0
    down = torch.tensor([floor, 0.0, -height])  # meets the floor 3 m ahead
    up = torch.tensor([1.0, 0.0, 0.3])  # above the horizon
    level = torch.tensor([1.0, 0.0, 0.0])  # at the horizon
    rays = torch.stack([down / down.norm(), up / up.norm(), level]).T.reshape(1, 1, 3, 3)
    queries = torch.tensor([[floor, 0.0], [1.5, 0.0], [6.0, 0.0], [12.0, 0.0]])
    _, rng = attention_geometry(queries, torch.zeros(1, 1, 3), rays, height, range_sigma=1.6)
    assert rng.shape == (1, 4, 3)
    assert rng[0, 0, 0].item() == pytest.approx(0.0, abs=1e-5)
    nearer, farther, far = rng[0, 1:, 0].tolist()
    assert nearer < 0 and farther < 0 and far < farther  # worse the farther off
    assert far >= -9.0  # bounded
    assert torch.equal(rng[0, :, 1:], torch.zeros(4, 2))  # no floor to meet: no range term


# -- the agent splat ----------------------------------------------------------------------------

def test_agent_splat_peaks_at_each_live_agent_and_ignores_the_dead():
    H, W, cell = 16, 12, 0.4
    row, col, heading = 4, 9, 0.6
    live = [(col + 0.5 - W / 2) * cell, (H / 2 - row - 0.5) * cell, heading]
    poses = torch.tensor([[live, [0.0, 0.0, 0.0]]])  # the second agent is dead
    splat = agent_splat(poses, torch.tensor([[True, False]]), (H, W), cell)
    assert splat.shape == (1, 3, H, W)
    peak = splat[0, 0]
    assert divmod(int(peak.argmax()), W) == (row, col)
    assert peak[row, col].item() == pytest.approx(1.0, abs=1e-6)
    assert splat[0, 1, row, col].item() == pytest.approx(math.cos(heading), abs=1e-6)
    assert splat[0, 2, row, col].item() == pytest.approx(math.sin(heading), abs=1e-6)
    assert peak[H // 2, W // 2].item() < 1e-3  # nothing where the dead agent stands
    alone = agent_splat(poses[:, :1], torch.tensor([[True]]), (H, W), cell)
    assert torch.equal(splat, alone)
    nobody = agent_splat(poses, torch.tensor([[False, False]]), (H, W), cell)
    assert torch.equal(nobody, torch.zeros_like(nobody))


# -- the pose loss and errors -------------------------------------------------------------------

def test_pose_loss_is_zero_at_the_truth_and_grows_with_the_error():
    true = torch.tensor([[[1.0, -2.0, 0.5], [0.0, 0.0, 0.0]]])
    alive = torch.tensor([[True, False]])
    assert pose_loss(true, true, alive).item() == 0.0
    losses = []
    for metres in (0.1, 0.5, 2.0):
        off = true.clone()
        off[0, 0, 0] += metres
        losses.append(pose_loss(off, true, alive).item())
    assert 0 < losses[0] < losses[1] < losses[2]
    turned = true.clone()
    turned[0, 0, 2] += 0.3
    turned_more = true.clone()
    turned_more[0, 0, 2] += 1.2
    assert 0 < pose_loss(turned, true, alive) < pose_loss(turned_more, true, alive)
    dead_wrong = true.clone()
    dead_wrong[0, 1] += 5.0
    assert pose_loss(dead_wrong, true, alive).item() == 0.0  # only live agents count


def test_pose_errors_in_metres_and_degrees():
    true = torch.tensor([[[1.0, 1.0, math.radians(179.0)], [0.0, 0.0, 0.0],
                          [2.0, 2.0, 0.0]]])
    estimated = true.clone()
    estimated[0, 0, :2] += torch.tensor([3.0, 4.0])
    estimated[0, 0, 2] = math.radians(-179.0)  # 2 degrees off, across the wrap
    estimated[0, 1, 2] = math.radians(30.0)
    estimated[0, 2] += 9.0  # dead: left out
    metres, degrees = pose_errors(estimated, true, torch.tensor([[True, True, False]]))
    assert metres.tolist() == pytest.approx([5.0, 0.0], abs=1e-5)
    assert degrees.tolist() == pytest.approx([2.0, 30.0], abs=1e-3)


# -- the ray centres ----------------------------------------------------------------------------

@pytest.mark.parametrize("tap, stride, pixel", [(0, 8, (7, 9)), (1, 16, (5, 4))])
def test_small_cnn_features_are_centred_on_stride_times_their_index(tap, stride, pixel):
    """The receptive field of feature pixel (i, j) is centred on image pixel (stride i,
    stride j), as :attr:`SmallCNN.centre_offsets` says. Its weights are set to one positive
    value so that the gradient's spread is the architecture's (random weights tilt the
    gradient-weighted centre by up to 2 pixels either way: measured with seeds 0 to 2)."""
    net = SmallCNN(width=8).eval()
    assert (net.strides[tap], net.centre_offsets[tap]) == (stride, 0.0)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.fill_(1.0 / m.weight[0].numel())
    image = torch.ones(1, 3, 160, 192, requires_grad=True)
    i, j = pixel
    net(image)[tap][0, :, i, j].sum().backward()
    weight = image.grad[0].abs().sum(0)
    assert weight[0].sum() == 0 and weight[:, 0].sum() == 0  # interior: clear of the borders
    rows = torch.arange(160, dtype=torch.float64).view(-1, 1)
    cols = torch.arange(192, dtype=torch.float64).view(1, -1)
    weight = weight.double()
    centre = ((weight * rows).sum() / weight.sum(), (weight * cols).sum() / weight.sum())
    assert centre[0].item() == pytest.approx(stride * i, abs=0.5)
    assert centre[1].item() == pytest.approx(stride * j, abs=0.5)
    # ...and both halves of the window weigh the same: symmetric about that pixel
    r, c = stride * i, stride * j
    window = weight[r - 50:r + 51, c - 50:c + 51]  # the whole receptive field, 87 pixels wide
    outside = weight.clone()
    outside[r - 50:r + 51, c - 50:c + 51] = 0
    assert not outside.any()
    assert torch.allclose(window, window.flip(0)) and torch.allclose(window, window.flip(1))


@pytest.mark.parametrize("size", [(384, 384), (376, 392)])
def test_efficientnet_features_are_centred_on_stride_times_their_index_plus_offset(size):
    """EfficientNet's receptive fields sit :attr:`EfficientNetBackbone.centre_offsets` past
    ``stride * j``, also for an input whose stride-8 map has an odd size: the
    ``from_name`` network pads with the padding computed for its own image size (224 for
    b0), so its centres do not move with the input's parity. Measured as the middle of the
    gradient's support, with the squeeze-and-excitation gates (which pool the whole image)
    switched off."""
    from hevbook.perception.model import EfficientNetBackbone

    torch.manual_seed(0)
    net = EfficientNetBackbone("efficientnet-b0").eval()
    for block in net.blocks:
        block.has_se = False
    image = torch.ones(1, 3, *size, requires_grad=True)
    features = net(image)
    for tap, (stride, offset) in enumerate(zip(net.strides, net.centre_offsets)):
        image.grad = None
        h, w = features[tap].shape[-2:]
        i, j = h // 2, w // 2
        features[tap][0, :, i, j].sum().backward(retain_graph=True)
        seen = image.grad[0].abs().sum(0) > 0
        rows = torch.nonzero(seen.any(1)).flatten()
        cols = torch.nonzero(seen.any(0)).flatten()
        assert rows.min() > 0 and cols.min() > 0  # interior: clear of the borders
        assert rows.max() < size[0] - 1 and cols.max() < size[1] - 1
        assert (rows.min() + rows.max()).item() / 2 == stride * i + offset
        assert (cols.min() + cols.max()).item() / 2 == stride * j + offset


def test_receptive_field_rays_pass_through_stride_times_the_index():
    K = torch.tensor([[20.0, 0, 24.0], [0, 20.0, 12.0], [0, 0, 1]])
    rays = ray_directions(K, torch.eye(3), (24, 48), (3, 6), receptive_field=(8, 0.0))
    cells = ray_directions(K, torch.eye(3), (24, 48), (3, 6))
    # feature pixel (1, 3) looks through image pixel (8, 24): x = 0, y = (8 - 12) / 20
    want = torch.tensor([0.0, -0.2, 1.0]) / math.sqrt(1.04)
    assert torch.allclose(rays[:, 1, 3], want, atol=1e-6)
    # the cell centre is (stride - 1) / 2 = 3.5 pixels further on: (27.5, 11.5)
    want = torch.tensor([3.5 / 20, -0.5 / 20, 1.0])
    assert torch.allclose(cells[:, 1, 3], want / want.norm(), atol=1e-6)


# -- the data -----------------------------------------------------------------------------------

def test_flip_east_west_mirrors_the_world_poses(grounded_dataset):
    dataset = open_dataset(grounded_dataset, include_poses=True)
    item = dataset[2]
    assert torch.allclose(item["world_poses"][:, :2],
                          item["agent_poses"][:, :2] - torch.from_numpy(dataset.world_map_centre))
    once = flip_east_west(item, dataset.manifest)
    twice = flip_east_west(once, dataset.manifest)
    assert torch.equal(once["world_poses"][:, 0], -item["world_poses"][:, 0])
    assert torch.equal(once["world_poses"][:, 1], item["world_poses"][:, 1])
    assert torch.allclose(torch.cos(once["world_poses"][:, 2]),
                          -torch.cos(item["world_poses"][:, 2]), atol=1e-6)
    assert torch.equal(twice["world_poses"][:, :2], item["world_poses"][:, :2])
    turn = twice["world_poses"][:, 2] - item["world_poses"][:, 2]
    assert torch.allclose(torch.atan2(torch.sin(turn), torch.cos(turn)),
                          torch.zeros_like(turn), atol=1e-6)


def test_training_a_pose_estimating_model_reports_its_pose_error(grounded_dataset, tmp_path):
    config = PerceptionTrainConfig(data=grounded_dataset, out=str(tmp_path / "run"), steps=3,
                                   batch_size=2, val_fraction=0.5, val_batch_size=4,
                                   checkpoint_every=3, threads=1,
                                   model=HEVCVTConfig(**TINY, grounding="estimated"))
    result = train_perception(config, progress=False, log=lambda *a: None)
    assert result["complete"] and result["step"] == 3
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())["validation"]
    for key in ("pose/metres", "pose/degrees", "pose/metres_mean", "pose/within_cell"):
        assert math.isfinite(metrics[key]), key
    assert 0.0 <= metrics["pose/within_cell"] <= 1.0
    model = load_model(str(tmp_path / "run"))
    assert model.pose_head is not None
    assert dataclasses.asdict(model.config)["grounding"] == "estimated"


def test_floor_projection_agrees_with_the_renderers_cameras():
    """Every map cell's floor point, projected by floor_sampling_grid, lands on the pixel the
    renderer's own camera model (CameraRig.world_to_camera, PinholeCamera.project) gives."""
    import numpy as np

    from hevbook.render.camera import CameraRig, PinholeCamera

    rig = CameraRig(PinholeCamera(120, 56, 66.0), (30.0, -30.0), 1.35)
    pose = (1.3, -2.1, 0.7)  # world map frame = world frame (centred at 0, 0)
    K = torch.tensor(rig.camera.K, dtype=torch.float32).expand(1, 2, 3, 3)
    R = torch.tensor(rig.rotations(), dtype=torch.float32).unsqueeze(0)
    poses = torch.tensor([pose, pose], dtype=torch.float32).unsqueeze(0)
    grid, seen = floor_sampling_grid((64, 64), 0.4, poses, K, R, 1.35, (56, 120), (1, 0.0),
                                     (56, 120))
    u = ((grid[..., 0] + 1) / 2 * 120 - 0.5).view(2, 64, 64).numpy()
    v = ((grid[..., 1] + 1) / 2 * 56 - 0.5).view(2, 64, 64).numpy()
    x = (np.arange(64) + 0.5 - 32) * 0.4
    y = (32 - np.arange(64) - 0.5) * 0.4
    points = np.stack([*np.meshgrid(x, y), np.zeros((64, 64))], axis=-1)  # (rows, cols, 3)
    R_wc, t_wc = rig.world_to_camera(pose)
    checked = 0
    for k in range(2):
        uv = rig.camera.project(points @ R_wc[k].T + t_wc[k])
        inside = (np.isfinite(uv).all(-1) & (uv[..., 0] >= 0) & (uv[..., 0] <= 119)
                  & (uv[..., 1] >= 0) & (uv[..., 1] <= 55))
        assert inside.sum() > 50
        assert seen[0, k].numpy()[inside].all()
        np.testing.assert_allclose(u[k][inside], uv[..., 0][inside], atol=1e-2)
        np.testing.assert_allclose(v[k][inside], uv[..., 1][inside], atol=1e-2)
        checked += int(inside.sum())
    assert checked > 100


# -- a model's maps computed once, read several ways --------------------------------------------

def test_predictions_read_as_the_model_does_and_refuse_samples_not_predicted(grounded_dataset):
    from hevbook.perception import Predictions, evaluate
    from hevbook.perception.calibration import reliability_curve, score_predictor

    dataset = open_dataset(grounded_dataset, include_poses=True)
    model = _model(dataset, "estimated")
    calibration, report = [0, 1, 2], [3, 4, 5]  # episode 0, episode 1
    stored = Predictions(model, dataset, [*calibration, *report], batch_size=2)
    assert len(stored) == 6 and stored.probabilities.shape[0] == 6 and stored.model is model
    # every reading gives what the model gives: the scores, the pose error, the reliability
    assert score_predictor(stored, dataset, calibration, report) == \
        score_predictor(model, dataset, calibration, report)
    direct, cached = evaluate(model, dataset, report), evaluate(stored, dataset, report)
    assert cached == direct and "pose/metres" in cached
    curves = [reliability_curve(p, dataset, report) for p in (stored, model)]
    assert curves[0].keys() == curves[1].keys()
    for c in curves[0]:  # the same cells in each bin; means up to the order of summation
        assert np.array_equal(curves[0][c]["count"], curves[1][c]["count"])
        for key in ("mean_predicted", "observed"):
            assert np.allclose(curves[0][c][key], curves[1][c][key], equal_nan=True)
    # a sample it did not predict, and bad input, are refused by name
    part = Predictions(model, dataset, calibration)
    with pytest.raises(ValueError, match="episode seed .* step 0 is not among the 3 predicted"):
        evaluate(part, dataset, report)
    with pytest.raises(ValueError, match="repeated"):
        Predictions(model, dataset, [0, 0])
    with pytest.raises(ValueError, match="at least one sample"):
        Predictions(model, dataset, [])
    with pytest.raises(ValueError, match="predictor must be"):
        Predictions("model", dataset, [0])

