"""``train --cache-images``: the in-memory training split gives the same items, batches and run."""

from __future__ import annotations

import re

import pytest
import torch
from train_cases import TINY_MODEL, tiny_config, tiny_dataset

from posehead.data import BOPDataset
from posehead.data.memory_cache import InMemoryDataset
from posehead.engine import train


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("cache"))


def assert_same_item(a, b):
    (img_a, K_a, t_a), (img_b, K_b, t_b) = a, b
    assert img_a.dtype == img_b.dtype == torch.float32 and torch.equal(img_a, img_b)
    assert torch.equal(K_a, K_b)
    assert list(t_a) == list(t_b)
    for k in t_a:
        assert t_a[k].dtype == t_b[k].dtype and torch.equal(t_a[k], t_b[k]), k


@pytest.mark.parametrize("workers", [0, 2])
def test_cached_items_equal_the_decoded_ones(data, workers):
    """Native-size PNGs are exactly k / 255: kept as uint8, given back bit for bit."""
    ds = BOPDataset(data, "train_synt", skip_empty=True)
    cached = InMemoryDataset(ds, workers=workers, progress=False)
    assert len(cached) == len(ds) == 8 and cached.images.dtype == torch.uint8
    assert cached.nbytes == 8 * 3 * 48 * 64
    assert float(cached.images.float().std()) > 10  # real pixels, not an untouched buffer
    for i in range(len(ds)):
        assert_same_item(cached[i], ds[i])


def test_resized_images_are_kept_as_floats_and_equal_too(data):
    ds = BOPDataset(data, "train_synt", skip_empty=True, image_size=(40, 56))
    cached = InMemoryDataset(ds, progress=False)
    assert cached.images.dtype == torch.float32
    for i in range(len(ds)):
        assert_same_item(cached[i], ds[i])


def test_an_item_can_be_changed_without_changing_the_cache(data):
    cached = InMemoryDataset(BOPDataset(data, "train_synt", skip_empty=True), progress=False)
    before = cached[3]
    image, K, target = cached[3]
    image.zero_(), K.zero_()
    target["labels"] = target["labels"][:0]
    assert_same_item(cached[3], before)


def test_a_cache_larger_than_the_memory_share_is_refused(data):
    with pytest.raises(ValueError, match=r"caching 8 images of \(3, 48, 64\) needs .* without --cache-images"):
        InMemoryDataset(BOPDataset(data, "train_synt", skip_empty=True), progress=False, max_fraction=1e-12)


def test_bad_input_is_refused_with_what_was_expected(data):
    with pytest.raises(ValueError, match="at least one item to cache, got an empty one"):
        InMemoryDataset([], progress=False)
    with pytest.raises(ValueError, match=r"image tensor \(3, H, W\), got \(48, 64\)"):
        InMemoryDataset([(torch.zeros(48, 64), torch.eye(3), {})], progress=False)
    with pytest.raises(ValueError, match=r"max_fraction must be in \(0, 1\], got 0"):
        InMemoryDataset(BOPDataset(data, "train_synt", skip_empty=True), progress=False, max_fraction=0)


def test_images_of_different_sizes_are_refused_with_the_fix(data):
    ds = BOPDataset(data, "train_synt", skip_empty=True)
    mixed = torch.utils.data.ConcatDataset([ds, BOPDataset(data, "train_synt", skip_empty=True, image_size=(40, 56))])
    with pytest.raises(ValueError, match="give the dataset an image_size"):
        InMemoryDataset(mixed, progress=False)


def test_training_from_the_cache_is_the_same_run(data, tmp_path, capsys):
    """Same losses at every step and the same final weights, with and without the cache; the
    cached run says how long the fill took (it is not part of the training clock)."""
    runs = {}
    for cache in (False, True):
        capsys.readouterr()
        losses: list[float] = []
        result = train(
            tiny_config(
                data,
                tmp_path / str(cache),
                max_steps=6,
                workers=1,
                cache_images=cache,
                model_overrides={**TINY_MODEL, "dropout": 0.0},
            ),
            on_step=lambda step, values, losses=losses: losses.append(values["loss"]),
        )
        runs[cache] = (losses, result.model.state_dict())
        said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("cached ")]
        assert len(said) == cache, said
        if cache:
            assert re.fullmatch(r"cached [1-9]\d* training images \(\d+ MiB of torch\.uint8\) in [\d.]+ s", said[0])
    assert len(runs[True][0]) == 6 and runs[True][0] == runs[False][0]
    for (k, a), b in zip(runs[False][1].items(), runs[True][1].values()):
        assert torch.equal(a, b), k
