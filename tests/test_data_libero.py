"""The LIBERO RLDS datasets (`libero_*_no_noops`) in the OXE registry: a real TFDS build in their
schema through `make_trajectory_dataset`, checked against OpenVLA's `libero_dataset_transform`
stated in numpy (gripper -1 open / +1 close -> clip to [0, 1] -> 1 - x; state = EEF 6 + fingers 2)."""

from __future__ import annotations

import numpy as np
import pytest

from ecot_jax.data.oxe.specs import CAMERA_VIEWS, get_dataset_spec
from ecot_jax.data.rlds import make_trajectory_dataset
from ecot_jax.testing import rlds_fixtures as rf

LIBERO = ["libero_spatial_no_noops", "libero_object_no_noops", "libero_goal_no_noops", "libero_10_no_noops"]
UNIT_STATISTICS = {
    part: {"mean": [0.0] * 7, "std": [1.0] * 7, "min": [-1.0] * 7, "max": [1.0] * 7, "q01": [-1.0] * 7, "q99": [1.0] * 7}
    for part in ("action", "proprio")
} | {"num_transitions": 1, "num_trajectories": 1}


@pytest.mark.parametrize("name", LIBERO)
def test_libero_specs_are_registered(name):
    spec = get_dataset_spec(name)
    assert dict(spec.image_keys) == {"primary": "image", "secondary": None, "wrist": "wrist_image"}
    assert spec.state_keys == ("EEF_state", "gripper_state") and spec.state_encoding.name == "POS_EULER"


def test_libero_standardisation_on_real_tfds_fixture(tmp_path):
    name = "libero_spatial_no_noops"
    written = rf.write_fixture(name, str(tmp_path))
    dataset, _ = make_trajectory_dataset(
        name, str(tmp_path), train=True, normalization="none", skip_unlabeled=False, shuffle_files=False,
        camera_views=CAMERA_VIEWS, statistics=UNIT_STATISTICS,
    )
    by_instruction = {ep["steps"][0]["language_instruction"]: ep for ep in written}
    trajectories = list(dataset.as_numpy_iterator())
    assert len(trajectories) == len(written)
    for traj in trajectories:
        episode = by_instruction[traj["task"]["language_instruction"][0].decode()]
        raw_action, state = rf.stack(episode, "action"), rf.stack(episode, "observation/state")
        expected_gripper = 1.0 - np.clip(raw_action[:, -1:], 0.0, 1.0)
        np.testing.assert_allclose(traj["action"][:, 0], np.concatenate([raw_action[:, :6], expected_gripper], 1),
                                   atol=1e-6)
        np.testing.assert_allclose(traj["observation"]["proprio"], np.concatenate([state[:, :6], state[:, -2:]], 1),
                                   atol=1e-6)
        assert set(traj["file_path"]) == {episode["episode_metadata"]["file_path"].encode()}
        assert set(traj["observation"]["image_secondary"]) == {b""}
        assert all(len(image) > 0 for image in traj["observation"]["image_wrist"])
    # the fixture's raw gripper covers open, closed and in-between commands, so the clip is exercised
    all_raw = np.concatenate([rf.stack(ep, "action")[:, -1] for ep in written])
    assert all_raw.min() < 0.0 < all_raw.max() and np.any((all_raw > 0) & (all_raw < 1))
