"""Compact shipped checkpoints: int8 rows with float16 scales, loaded back by load_model."""

import io
import json
import os

import pytest
import torch

from hevbook.perception import HEVCVT, HEVCVTConfig, load_model
from hevbook.perception.checkpoints import (SCALE_SUFFIX, compact_state_dict, expand_state_dict,
                                            ship_model)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(batch=2, cameras=6):
    torch.manual_seed(1)
    K = torch.tensor([[92.4, 0.0, 60.0], [0.0, 92.4, 28.0], [0.0, 0.0, 1.0]])
    return (torch.rand(batch, cameras, 3, 56, 120), K.expand(batch, cameras, 3, 3),
            torch.eye(3).expand(batch, cameras, 3, 3))


def test_compact_rows_round_within_half_a_step():
    torch.manual_seed(0)
    state = {"w": torch.randn(64, 128), "b": torch.randn(64), "n": torch.tensor(3)}
    compact = compact_state_dict(state)
    assert compact["w"].dtype == torch.int8 and compact["b"].dtype == torch.float16
    assert compact["n"].dtype == torch.int64 and int(compact["n"]) == 3
    scale = compact["w" + SCALE_SUFFIX].float()
    back = expand_state_dict(compact)
    assert set(back) == set(state)
    # each row's error is at most half its step (plus the float16 rounding of the scale)
    err = (back["w"] - state["w"]).abs().amax(dim=1)
    assert (err <= 0.5 * scale * 1.01 + 1e-3 * state["w"].abs().amax(dim=1)).all()
    assert not torch.equal(back["w"], state["w"])  # it is a lossy copy, not the same tensor


def test_grounded_model_ships_under_2_mib_and_predicts_as_trained(tmp_path):
    torch.manual_seed(0)
    config = HEVCVTConfig(grounding="estimated", geometry=("bearing", "range", "ipm"))
    model = HEVCVT(config).eval()
    plain = io.BytesIO()
    torch.save({k: v.half() if v.is_floating_point() else v
                for k, v in model.state_dict().items()}, plain)
    assert len(plain.getvalue()) > 2 * 2 ** 20  # float16 alone would not fit
    run = tmp_path / "run"
    run.mkdir()
    torch.save(model.state_dict(), run / "model.pt")
    (run / "config.json").write_text(json.dumps({"model": config.to_dict()}))
    for name in ("metrics.json", "history.json"):
        (run / name).write_text("{}")
    summary = ship_model(str(run), str(tmp_path / "shipped"))
    assert summary["bytes"] == os.path.getsize(tmp_path / "shipped" / "model.pt") < 2 * 2 ** 20
    assert 0 < summary["max_relative_error"] < 0.01  # half an int8 step: 1 / 254
    shipped = load_model(str(tmp_path / "shipped"))
    images, K, R = _inputs()
    with torch.no_grad():
        a, b = torch.sigmoid(model(images, K, R)), torch.sigmoid(shipped(images, K, R))
    assert float((a - b).abs().max()) < 0.02
