"""Split protocols and load_dataset argument errors."""

from __future__ import annotations

import numpy as np
import pytest

from transcamp.datasets import FORMATS, Frame, load_dataset
from transcamp.datasets.splits import every_kth, read_sequence_list
from transcamp.errors import TransCampError


def frames(n, seq=""):
    return [Frame(f"{seq}{i}", None, np.array([1.0, 0, 0, 0]), np.zeros(3), seq, i, "") for i in range(n)]


def test_every_kth_per_sequence():
    fs = every_kth(frames(8, "a") + frames(5, "b"), 4)
    assert [f.index for f in fs if f.split == "test"] == [3, 7, 3]
    fox = every_kth(frames(67), 4)
    assert sum(f.split == "test" for f in fox) == 16 and sum(f.split == "train" for f in fox) == 51
    with pytest.raises(TransCampError, match="--split-every must be an integer >= 2"):
        every_kth(frames(3), 1)


def test_sequence_list_and_load_errors(tmp_path):
    (tmp_path / "s.txt").write_text("# comment\na\n\nb  # trailing\n")
    assert read_sequence_list(tmp_path / "s.txt") == ["a", "b"]
    (tmp_path / "e.txt").write_text("# only comments\n")
    with pytest.raises(TransCampError, match="lists no sequences"):
        read_sequence_list(tmp_path / "e.txt")
    with pytest.raises(TransCampError, match="unknown --format 'foo'"):
        load_dataset("foo", tmp_path)
    with pytest.raises(TransCampError, match="--root .*nope is not a folder"):
        load_dataset("nerf", tmp_path / "nope")
    assert set(FORMATS) == {"7scenes", "cambridge", "robotcar", "scannet", "colmap", "nerf", "llff", "kitti"}


def test_holdout_sequences_validate_on_whole_training_walks(synth_scene):
    """``data.holdout_sequences``: the test walk is dropped, the named training walk is "test"."""
    ds = load_dataset("7scenes", synth_scene, holdout_sequences=["seq-02"])
    assert ds.validation
    assert {f.sequence for f in ds.split("train")} == {"seq-01"}
    assert {f.sequence for f in ds.split("test")} == {"seq-02"}
    assert "seq-03" not in {f.sequence for f in ds.frames}
    with pytest.raises(TransCampError, match="seq-03.*not training sequences"):
        load_dataset("7scenes", synth_scene, holdout_sequences=["seq-03"])
    with pytest.raises(TransCampError, match="every training sequence"):
        load_dataset("7scenes", synth_scene, holdout_sequences=["seq-01", "seq-02"])
    with pytest.raises(TransCampError, match="set one of them"):
        load_dataset("7scenes", synth_scene, holdout_sequences=["seq-02"], holdout_every=3)
