"""Detectors: ground-truth boxes match the segmentation masks; the noisy wrapper is seeded."""

from __future__ import annotations

import numpy as np
import pytest

from tsgm.env.detectors import DetectorNoise, GroundTruthDetector, NoisyDetector, make_detector


@pytest.fixture(scope="module")
def frames(simulator, test_house):
    simulator.load_house(test_house.seed)
    rng = np.random.default_rng(0)
    free = test_house.navgrid.sample_navigable(rng, component=test_house.free_space, size=12)
    return [simulator.render_at(x, y, rng.uniform(-np.pi, np.pi)) for x, y in free]


def test_boxes_match_segmentation_masks(frames, test_house):
    det = GroundTruthDetector(max_detections=64, min_pixels=12)
    det.set_house(test_house)
    coco = {o.instance_id: o.coco_id for o in test_house.objects}
    checked = 0
    for pano in frames:
        d = det(pano.instance)
        ids, counts = np.unique(pano.instance, return_counts=True)
        expected = {
            int(i)
            for i, c in zip(ids, counts, strict=True)
            if i > 0 and c >= 12 and coco[int(i)] > 0
        }
        got = set(d.instance_ids[d.mask == 1].tolist())
        assert got == expected  # every visible detectable instance, nothing else
        for k in np.flatnonzero(d.mask):
            iid = d.instance_ids[k]
            rows, cols = np.nonzero(pano.instance == iid)
            assert d.categories[k] == coco[int(iid)] and d.scores[k] == 1.0
            x0, y0, x1, y1 = d.boxes[k]
            if cols.min() == 0 and cols.max() == pano.instance.shape[1] - 1:
                continue  # seam-split object: covered by the dedicated test below
            assert (x0, y0, x1, y1) == (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
            checked += 1
    assert checked > 20


def test_structural_furniture_is_not_detected(frames, test_house):
    det = GroundTruthDetector(max_detections=64)
    det.set_house(test_house)
    structural = {o.instance_id for o in test_house.objects if o.coco_id == 0}
    assert structural
    for pano in frames:
        d = det(pano.instance)
        assert not structural & set(d.instance_ids.tolist())


def test_seam_split_object_keeps_its_larger_part(test_house):
    det = GroundTruthDetector(min_pixels=1)
    det.set_house(test_house)
    iid = next(o.instance_id for o in test_house.objects if o.coco_id > 0)
    inst = np.zeros((64, 252), np.int32)
    inst[10:20, 0:5] = iid  # 5 columns at the left edge
    inst[12:30, 240:252] = iid  # 12 columns at the right edge: the larger part
    d = det(inst)
    assert d.count == 1
    np.testing.assert_array_equal(d.boxes[0], [240, 12, 252, 30])


def test_max_detections_and_padding(frames, test_house):
    full_det = GroundTruthDetector(max_detections=64, min_pixels=1)
    full_det.set_house(test_house)
    fulls = [full_det(p.instance) for p in frames]
    k = int(np.argmax([f.count for f in fulls]))
    pano, full = frames[k], fulls[k]
    assert 2 < full.count < 64  # truncation below has something to drop, and full is complete
    det = GroundTruthDetector(max_detections=2, min_pixels=1)
    det.set_house(test_house)
    d = det(pano.instance)
    assert d.boxes.shape == (2, 4) and d.count == min(2, full.count)
    # truncation keeps the head of the full detector's order (largest first) ...
    for field in ("boxes", "categories", "scores", "instance_ids", "mask"):
        np.testing.assert_array_equal(getattr(d, field), getattr(full, field)[:2], err_msg=field)
    pixels = {int(i): int((pano.instance == i).sum()) for i in full.instance_ids[: full.count]}
    kept = [pixels[int(i)] for i in d.instance_ids]
    assert min(kept) >= max(pixels[int(i)] for i in full.instance_ids[2: full.count])
    # ... and spare slots are padding: no box, category 0, score 0, id -1
    roomy = GroundTruthDetector(max_detections=full.count + 3, min_pixels=1)
    roomy.set_house(test_house)
    r = roomy(pano.instance)
    n = full.count
    assert r.count == n and (r.mask[:n] == 1).all() and (r.mask[n:] == 0).all()
    np.testing.assert_array_equal(r.instance_ids[:n], full.instance_ids[:n])
    assert (r.boxes[n:] == 0).all() and (r.categories[n:] == 0).all()
    assert (r.scores[n:] == 0).all() and (r.instance_ids[n:] == -1).all()


def test_noisy_detector_is_seeded_and_noisy(frames, test_house):
    noisy = make_detector(
        "noisy", max_detections=64, noise={"miss_rate": 0.3, "false_positives": 1.0}
    )
    noisy.set_house(test_house)
    a = [noisy(p.instance, rng=np.random.default_rng(5)) for p in frames]
    b = [noisy(p.instance, rng=np.random.default_rng(5)) for p in frames]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.boxes, y.boxes)
        np.testing.assert_array_equal(x.scores, y.scores)
    gt = GroundTruthDetector(max_detections=64)
    gt.set_house(test_house)
    n_gt = sum(gt(p.instance).count for p in frames)
    rng = np.random.default_rng(0)
    runs = [noisy(p.instance, rng=rng) for p in frames for _ in range(10)]
    n_noisy = sum(r.count for r in runs) / 10
    # expected: 70 % of true detections kept + 1 false positive per frame
    assert n_noisy == pytest.approx(0.7 * n_gt + len(frames), rel=0.2)
    assert all((r.instance_ids == -1).all() for r in runs)  # ids are ground-truth only
    scores = np.concatenate([r.scores[r.mask == 1] for r in runs])
    assert scores.min() >= 0.05 and scores.max() <= 1.0 and scores.std() > 0.05
    with pytest.raises(ValueError, match="explicit rng"):
        noisy(frames[0].instance)


def test_bad_detector_config():
    with pytest.raises(ValueError, match="unknown detector 'yolo'"):
        make_detector("yolo")
    with pytest.raises(ValueError, match="miss_rate"):
        DetectorNoise(miss_rate=1.5)
    assert isinstance(make_detector("noisy"), NoisyDetector)
