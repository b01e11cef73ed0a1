"""Class-balanced grouping and sampling against the mmdet3d CBGSDataset rule written out here."""

from __future__ import annotations

import numpy as np
import pytest

from detr3d.datasets.cbgs import CBGSDataset, cbgs_indices


def _expected_counts(labels_per_sample: list[list[int]], num_classes: int) -> dict[int, int]:
    """mmdet3d: per class the samples containing it; draw int(n_c * (1/K) / (n_c / D)) of them."""
    lists = {c: [i for i, labels in enumerate(labels_per_sample) if c in labels] for c in range(num_classes)}
    total = sum(len(v) for v in lists.values())
    return {c: int(len(v) * (1.0 / num_classes) / (len(v) / total)) for c, v in lists.items() if v}


def test_each_class_gets_an_equal_share_of_draws_from_its_own_samples():
    # Class 0 in 8 samples, class 1 in 2, class 2 in 1 (sample 9 holds classes 1 and 2).
    labels = [[0]] * 6 + [[0, 0]] + [[0, 1]] + [[1, 2]]
    num_classes = 3
    indices = cbgs_indices([np.array(x) for x in labels], num_classes, seed=0)
    expected = _expected_counts(labels, num_classes)
    assert len(indices) == sum(expected.values()) == 3 * 3  # D = 8 + 2 + 1 = 11; int(11 / 3) = 3 each
    # The draws come class by class, each from the samples containing that class.
    start = 0
    for c in range(num_classes):
        block = indices[start : start + expected[c]]
        assert all(c in labels[i] for i in block)
        start += expected[c]
    assert np.array_equal(indices, cbgs_indices([np.array(x) for x in labels], num_classes, seed=0))
    assert not np.array_equal(indices, cbgs_indices([np.array(x) for x in labels], num_classes, seed=1))


def test_classes_without_samples_are_skipped_and_bad_labels_are_named():
    # Class 1 has no sample: classes 0 and 2 share D = 4 as 2 + 2 draws (int(n_c / 3 / (n_c / 4)) = 1 each).
    indices = cbgs_indices([np.array([0]), np.array([0]), np.array([2]), np.array([2, 0])], 3)
    assert len(indices) == 2 and set(indices.tolist()) <= {0, 1, 2, 3}
    with pytest.raises(ValueError, match="drew none"):  # int(2 * 0.1 / 1) = 0: the rule rounds down
        cbgs_indices([np.array([0]), np.array([0])], 10)
    with pytest.raises(ValueError, match="sample 1"):
        cbgs_indices([np.array([0]), np.array([12])], 10)
    with pytest.raises(ValueError, match="no sample has a box"):
        cbgs_indices([np.array([], dtype=np.int64)], 10)


class _Labelled:
    def __init__(self, labels: list[list[int]]) -> None:
        self.labels, self.split = labels, "train"

    def __len__(self) -> int:
        return len(self.labels)

    def annotations(self, i: int) -> dict:
        return {"gt_labels": np.array(self.labels[i], dtype=np.int64)}

    def __getitem__(self, i: int) -> dict:
        return {"index": i}


def test_the_wrapper_serves_the_resampled_samples_and_the_wrapped_attributes():
    base = _Labelled([[c] for c in range(10)] + [[0]] * 10)  # class 0 in 11 samples, the others in 1
    wrapped = CBGSDataset(base, seed=0)
    assert len(wrapped) == len(wrapped.indices) and wrapped.split == "train"
    assert [wrapped[i]["index"] for i in range(len(wrapped))] == wrapped.indices.tolist()
    expected = _expected_counts(base.labels, 10)  # D = 20: 2 draws per class
    assert expected == dict.fromkeys(range(10), 2) and len(wrapped) == 20
    for c in range(1, 10):  # the rare classes' single samples are drawn twice each
        assert (wrapped.indices == c).sum() == 2
    with pytest.raises(ValueError, match="annotations"):
        CBGSDataset([1, 2, 3])
