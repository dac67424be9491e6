"""``python -m benchmarks.weight_storage`` as a smoke test: one preset on 20 test images."""

import re

from benchmarks import weight_storage


def test_weight_storage_scores_both_storages(capsys):
    assert weight_storage.main(["--presets", "baseline", "--max-images", "20"]) == 0
    out = capsys.readouterr().out
    row = re.search(
        r"^\| baseline \| ([0-9.]+) / [0-9.]+ / [0-9.]+ \| ([0-9.]+) / [0-9.]+ / [0-9.]+ \| (\d+) \| (\d+) \|$",
        out,
        re.M,
    )
    assert row, out
    half_bytes, int8_bytes = int(row.group(3)), int(row.group(4))
    assert 0.45 < int8_bytes / half_bytes < 0.6  # int8 matrices: about half the float16 file
    assert (
        abs(float(row.group(1)) - float(row.group(2))) < 5
    )  # the same weights to the quantisation (1.2 measured on these 20 images)
