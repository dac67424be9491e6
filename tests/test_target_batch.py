"""TargetBatch: collate's targets cross from DataLoader workers as one tensor a field."""

from __future__ import annotations

import pickle

import pytest
import torch
from torch.utils.data import DataLoader

from posehead.data import SynthConfig, collate, generate_dataset
from posehead.data.bop import BOPDataset
from posehead.data.target_batch import TargetBatch

TINY = SynthConfig(train_images=8, test_images=1, size=(48, 64), seed=5, images_per_scene=4)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> BOPDataset:
    root = generate_dataset(tmp_path_factory.mktemp("tb") / "ds", TINY, workers=1, progress=False)
    return BOPDataset(root, "train_synt")


def _assert_same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert list(x) == list(y)
        for k in x:
            assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape, k
            torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)


def _storages(batch: list[dict]) -> set[int]:
    return {v.untyped_storage().data_ptr() for d in batch for v in d.values() if v.numel()}


def test_workers_hand_over_one_tensor_a_field_with_the_same_targets(dataset):
    plain = [dataset[i][2] for i in range(len(dataset))]
    loader = DataLoader(dataset, batch_size=4, num_workers=2, collate_fn=collate)
    got = [t for _, _, targets in loader for t in targets]
    _assert_same(got, plain)
    _, _, batch = next(iter(loader))
    assert isinstance(batch, TargetBatch)
    # ten fields, four images: 40 tensors in at most ten storages (one each, but empty ones)
    assert len(_storages(batch)) <= len(batch[0]) < sum(len(d) for d in batch)


def test_pickle_round_trip_keeps_values_dtypes_shapes_and_empty_images(dataset):
    targets = [dataset[i][2] for i in range(4)]
    empty = {k: v[:0] if v.dim() and k not in ("size",) else v for k, v in targets[0].items()}
    batch = TargetBatch([*targets, empty])
    back = pickle.loads(pickle.dumps(batch))
    assert isinstance(back, TargetBatch)
    _assert_same(back, batch)
    assert back[-1]["boxes"].shape == (0, 4)


def test_packing_follows_later_edits_and_to_its_own_device_is_a_no_op(dataset):
    batch = pickle.loads(pickle.dumps(TargetBatch([dataset[i][2] for i in range(3)])))
    assert batch.to("cpu") is batch  # already there, as Tensor.to
    assert len(_storages(batch)) <= len(batch[0])
    batch[1] = {**batch[1], "boxes": batch[1]["boxes"] + 1.0}  # an entry replaced after unpickling
    _assert_same(pickle.loads(pickle.dumps(batch)), batch)  # packed afresh, not the stale tensors
    batch.append(batch[0])
    _assert_same(pickle.loads(pickle.dumps(batch)), batch)


def test_mixed_fields_are_refused(dataset):
    a, b = dataset[0][2], dict(dataset[1][2])
    del b["visib_fract"]
    with pytest.raises(ValueError, match="keys"):
        pickle.dumps(TargetBatch([a, b]))
