"""BOP detections: COCO RLE decoded exactly (vectors made with pycocotools), bad files one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from posereg.bop.detections import (
    detection_mask,
    read_detections,
    rle_counts_from_string,
    rle_decode,
    rle_encode,
    rle_string_from_counts,
)
from posereg.errors import PoseregError


def _mask_a() -> np.ndarray:
    m = np.zeros((7, 9), bool)
    m[1:5, 2:6] = True
    m[6, 8] = m[0, 0] = True
    return m


def _mask_b() -> np.ndarray:
    m = np.zeros((12, 10), bool)
    m[2:9, 3:8] = True
    m[0, 0] = m[11, 9] = True
    m[5, 5] = False
    return m


# pycocotools.mask.encode(np.asfortranarray(mask))["counts"] of the two masks above
COCO = [(_mask_a, "01>3E00000c0M"), (_mask_b, "01U16PO00LL04400e0J")]


@pytest.mark.parametrize(("make", "counts"), COCO)
def test_decodes_and_encodes_coco_strings(make, counts):
    m = make()
    np.testing.assert_array_equal(rle_decode(counts, m.shape), m)
    assert rle_encode(m) == {"size": list(m.shape), "counts": counts}


def test_uncompressed_runs_and_round_trip_of_large_counts():
    m = np.zeros((3, 4), bool)
    m[:, 1] = True  # column-major: 3 background, 3 foreground, 6 background
    np.testing.assert_array_equal(rle_decode([3, 3, 6], (3, 4)), m)
    runs = [0, 70000, 5, 123456, 1, 2]  # negative differences and multi-character counts
    assert rle_counts_from_string(rle_string_from_counts(runs)) == runs


def test_bad_rle_is_refused():
    with pytest.raises(PoseregError, match="covers 12 pixels"):
        rle_decode([3, 3, 6], (4, 4))
    with pytest.raises(PoseregError, match="not a COCO RLE character"):
        rle_decode("01 3", (7, 9))


def test_read_detections_and_one_line_errors(tmp_path):
    p = tmp_path / "dets.json"
    m = _mask_b()
    entry = {"scene_id": 2, "image_id": 3, "category_id": 5, "score": 0.9, "bbox": [3, 2, 5, 7], "time": 0.1}
    p.write_text(json.dumps([{**entry, "segmentation": rle_encode(m)}]))
    (d,) = read_detections(p)
    assert (d.scene_id, d.im_id, d.obj_id, d.score) == (2, 3, 5, 0.9)
    np.testing.assert_array_equal(detection_mask(d, (12, 10), "x"), m)
    with pytest.raises(PoseregError, match="mask is 10x12, depth is 10x11"):
        detection_mask(d, (11, 10), "x")
    p.write_text(json.dumps([entry]))
    with pytest.raises(PoseregError, match="detection 0: missing or malformed field"):
        read_detections(p)
    p.write_text("{")
    with pytest.raises(PoseregError, match="not a JSON detections file"):
        read_detections(p)
    with pytest.raises(PoseregError, match="not found"):
        read_detections(tmp_path / "none.json")


@pytest.mark.parametrize("score", [-0.5, float("nan"), float("inf")])
def test_a_negative_or_non_finite_score_is_refused(tmp_path, score):
    p = tmp_path / "dets.json"
    entry = {"scene_id": 2, "image_id": 3, "category_id": 5, "score": score, "bbox": [3, 2, 5, 7]}
    p.write_text(json.dumps([{**entry, "segmentation": rle_encode(_mask_b())}]))  # NaN / Infinity literals
    with pytest.raises(PoseregError, match="detection 0: score .* is not a finite number ≥ 0"):
        read_detections(p)
