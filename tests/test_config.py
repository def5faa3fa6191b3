"""Configs: presets, validation, checkpoint dict round trip."""

import json

import pytest

from scflow.config import PRESETS, ModelConfig, TrainConfig, config_from_dict, config_to_dict, get_preset
from scflow.errors import CheckpointError, InputError


def test_presets_exist_and_are_fresh_objects():
    assert set(PRESETS) >= {"paper", "cpu", "tiny"}
    m, t = get_preset("paper")
    assert (m.crop_size, m.feat_dim, m.enc_widths, m.hidden_dim, m.context_dim) == (256, 256, (64, 96, 128), 128, 128)
    assert (m.corr_levels, m.corr_radius, m.iters, m.lookup, m.pose) == (4, 4, 8, "shape", "regressor")
    assert (t.lr, t.weight_decay, t.gamma, t.w_pose, t.w_flow, t.w_mask) == (4e-4, 1e-4, 0.8, 10.0, 0.1, 10.0)
    assert (t.rot_std_deg, t.xy_std, t.z_std, t.max_angle, t.max_t) == (15.0, 15.0, 50.0, 45.0, 200.0)
    assert get_preset("cpu")[0].crop_size == 128 and get_preset("tiny")[0].crop_size == 64
    m.iters = 3
    assert get_preset("paper")[0].iters == 8
    assert get_preset("tiny", lookup="free")[0].lookup == "free"


def test_round_trip_through_json():
    m, t = get_preset("cpu", class_agnostic=False, object_ids=(1, 5, 9))
    d = json.loads(json.dumps(config_to_dict(m, t)))
    m2, t2 = config_from_dict(d)
    assert m2 == m and t2 == t and isinstance(m2.enc_widths, tuple) and m2.object_index(9) == 2
    assert config_from_dict({"model": d["model"]})[1] is None


def test_bad_values_raise_typed_errors():
    with pytest.raises(InputError, match="config.lookup"):
        ModelConfig(lookup="nearest")
    with pytest.raises(InputError, match="object_ids"):
        ModelConfig(class_agnostic=False)
    with pytest.raises(InputError, match="preset"):
        get_preset("huge")
    with pytest.raises(InputError, match="pose_loss"):
        TrainConfig(pose_loss="add")
    with pytest.raises(InputError, match="obj_id 4"):
        ModelConfig(class_agnostic=False, object_ids=(1, 2)).object_index(4)
    d = config_to_dict(*get_preset("tiny"))
    d["model"]["wings"] = 2
    with pytest.raises(CheckpointError, match="wings"):
        config_from_dict(d)
    d["model"].pop("wings")
    d["model"]["pose"] = "magic"
    with pytest.raises(CheckpointError, match="config.pose"):
        config_from_dict(d)
    with pytest.raises(CheckpointError):
        config_from_dict({"train": {}})
