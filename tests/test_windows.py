"""Windows: train sampling, test tiling and unordered neighbour windows."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
import pytest

from transcamp.errors import TransCampError
from transcamp.windows import frame_spacing, matching_skip, neighbour_windows, sequence_groups, train_windows
from transcamp.windows import test_windows as tile_windows  # not collected as a test


@dataclass
class F:
    sequence: str
    index: int


def split(lengths: dict[str, int]) -> list[F]:
    return [F(seq, i) for seq, n in lengths.items() for i in range(n)]


FRAMES = split({"seq-01": 23, "seq-02": 10, "seq-03": 3})


def seq_of(frames, window):
    return {frames[i].sequence for i in window}


@pytest.mark.parametrize("size", [1, 2, 5, 8, 30])
@pytest.mark.parametrize("skip", [1, 2, 3])
def test_test_windows_cover_every_frame_once(size, skip):
    windows = tile_windows(FRAMES, size, skip)
    counts = Counter(i for w in windows for i in w)
    assert sorted(counts) == list(range(len(FRAMES)))
    assert set(counts.values()) == {1}
    for w in windows:
        assert 1 <= len(w) <= size
        assert len(seq_of(FRAMES, w)) == 1
        steps = np.diff([FRAMES[i].index for i in w])
        assert np.all(steps == skip)


def test_test_windows_skip_interleaves_and_last_is_shorter():
    frames = split({"a": 10})
    assert tile_windows(frames, 4) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    assert tile_windows(frames, 3, skip=2) == [[0, 2, 4], [6, 8], [1, 3, 5], [7, 9]]
    assert tile_windows(frames, 1) == [[i] for i in range(10)]
    assert tile_windows(frames, 50) == [list(range(10))]


def test_windows_follow_frame_index_not_list_order():
    frames = [F("b", 2), F("a", 1), F("b", 0), F("a", 0), F("b", 1)]
    assert sequence_groups(frames) == [[2, 4, 0], [3, 1]]
    assert tile_windows(frames, 2) == [[2, 4], [0], [3, 1]]


def test_plain_sequence_ids_are_accepted():
    ids = ["s1"] * 5 + ["s2"] * 4
    assert tile_windows(ids, 3) == [[0, 1, 2], [3, 4], [5, 6, 7], [8]]
    for w in train_windows(ids, 3, num=20, rng=0):
        assert len({ids[i] for i in w}) == 1


@pytest.mark.parametrize("skip", [1, 2, 4])
def test_train_windows_shape_and_sequences(skip):
    size = 4
    windows = train_windows(FRAMES, size, skip=skip, num=200, rng=np.random.default_rng(1))
    assert len(windows) == 200
    span = (size - 1) * skip + 1
    for w in windows:
        seq = seq_of(FRAMES, w)
        assert len(seq) == 1
        n = sum(f.sequence in seq for f in FRAMES)
        assert np.all(np.diff([FRAMES[i].index for i in w]) == skip)
        if n >= span:
            assert len(w) == size
        else:
            assert 1 <= len(w) < size
            assert FRAMES[w[0]].index < skip
    used = Counter(FRAMES[w[0]].sequence for w in windows)
    assert used["seq-01"] > used["seq-02"] > used["seq-03"] > 0


def test_train_windows_reach_every_frame_and_are_deterministic():
    a = train_windows(FRAMES, 5, num=300, rng=7)
    b = train_windows(FRAMES, 5, num=300, rng=np.random.default_rng(7))
    c = train_windows(FRAMES, 5, num=300, rng=8)
    assert a == b
    assert a != c
    assert {i for w in a for i in w} == set(range(len(FRAMES)))


def test_train_windows_default_number_and_big_size():
    assert len(train_windows(FRAMES, 4, rng=0)) == int(np.ceil(len(FRAMES) / 4))
    assert len(train_windows(FRAMES, 4, rng=0, coverage=3)) == int(np.ceil(3 * len(FRAMES) / 4))
    for w in train_windows(FRAMES, 100, num=20, rng=0):
        assert w == [i for i, f in enumerate(FRAMES) if f.sequence == FRAMES[w[0]].sequence]
    assert all(len(w) == 1 for w in train_windows(FRAMES, 1, num=10, rng=0))
    assert train_windows(FRAMES, 3, num=0, rng=0) == []


@pytest.mark.parametrize("call", [
    lambda: train_windows([], 4, rng=0),
    lambda: tile_windows([], 4),
    lambda: neighbour_windows(np.zeros((0, 8)), 3),
    lambda: tile_windows(FRAMES, 0),
    lambda: tile_windows(FRAMES, 2, skip=0),
    lambda: train_windows(FRAMES, 2.5, rng=0),
    lambda: train_windows(FRAMES, 2, num=-1, rng=0),
    lambda: neighbour_windows(np.zeros(8), 3),
    lambda: neighbour_windows(np.full((3, 2), np.nan), 2),
    lambda: tile_windows([object()], 2),
])
def test_bad_input_raises_transcamp_error(call):
    with pytest.raises(TransCampError):
        call()


def _clustered_descriptors():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, 16))
    labels = np.array([0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 0])
    return centres[labels] + 0.05 * rng.normal(size=(len(labels), 16)), labels


def test_neighbour_windows_pick_most_similar():
    desc, labels = _clustered_descriptors()
    windows = neighbour_windows(desc, 3)
    assert [w[0] for w in windows] == list(range(len(desc)))
    for w in windows:
        assert len(w) == 3 and len(set(w)) == 3
        assert set(labels[w]) == {labels[w[0]]}
    sim = desc @ desc[0] / np.linalg.norm(desc, axis=1) / np.linalg.norm(desc[0])
    assert windows[0][1:] == [int(j) for j in np.argsort(-sim)[1:3]]
    assert neighbour_windows(desc, 100)[0] == [0] + [int(j) for j in np.argsort(-sim)[1:]]
    assert neighbour_windows(desc, 1) == [[i] for i in range(len(desc))]


def test_neighbour_windows_cover_is_a_partition():
    desc, labels = _clustered_descriptors()
    for size in (1, 2, 3, 4, 5, 20):
        windows = neighbour_windows(desc, size, cover=True)
        flat = [i for w in windows for i in w]
        assert sorted(flat) == list(range(len(desc)))
        assert all(1 <= len(w) <= size for w in windows)
        assert [w[0] for w in windows] == sorted(w[0] for w in windows)
    windows = neighbour_windows(desc, 4, cover=True)
    assert windows[0][0] == 0 and sorted(windows[0]) == [0, 3, 6, 9]
    assert sorted(windows[1]) == [1, 4, 7, 10]
    assert sorted(windows[2]) == [2, 5, 8, 11]  # the leftover of cluster 0 joins the last window


def test_neighbour_windows_accept_torch_tensors():
    torch = pytest.importorskip("torch")
    desc, _ = _clustered_descriptors()
    assert neighbour_windows(torch.from_numpy(desc).float(), 3) == neighbour_windows(desc, 3)


def every_kth(frames: list[F], k: int) -> tuple[list[F], list[F]]:
    """(training, test) of an every-k-th split by position, as the readers' ``split_every``."""
    return ([f for i, f in enumerate(frames) if i % k != k - 1], [f for i, f in enumerate(frames) if i % k == k - 1])


@pytest.mark.parametrize("k", [2, 4, 5, 8])
def test_matching_skip_spaces_training_windows_as_consecutive_test_frames(k):
    train, test = every_kth(split({"a": 10 * k + 3}), k)
    assert frame_spacing(test) == k
    assert matching_skip(train, test) == k - 1
    assert frame_spacing(train, k - 1) == k
    # the validation split inside the training frames (every k-th training frame held out) gives k - 1 too
    val_train, val = every_kth(train, k)
    assert matching_skip(val_train, val) == k - 1


def test_matching_skip_is_one_for_whole_test_sequences_and_without_pairs():
    frames = split({"seq-01": 30, "seq-02": 30, "seq-03": 20})
    train, test = frames[:60], frames[60:]       # the last sequence is test, its frames consecutive
    assert matching_skip(train, test) == 1
    assert matching_skip(train, [frames[0]]) == 1          # one test frame: no spacing to match
    assert matching_skip(train, []) == 1
    assert frame_spacing([F("a", 0), F("b", 0)]) is None   # no two frames of one sequence
    # test frames of one sequence, training frames of another, both every 3rd capture frame
    assert matching_skip([F("a", i) for i in range(0, 60, 3)], [F("b", i) for i in range(0, 30, 6)]) == 2
