"""Precision and recall on real footage (../shared/footage, which CI has beside the checkout):
no ball reported where there is none (absent-ball sets made from the real pictures, with and
without a same-coloured distractor), and the ball found where it is.

The sets are built by :mod:`urbop.vision.footage_sets` from the footage itself (about 30-60 s
on a loaded 2-core machine: the clip is decoded and its median background computed). The HSV
files are the shipped ones, made by ``urbop calibrate hsv`` on the first labelled frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from urbop.vision import footage_sets as fs
from urbop.vision.calibration import load_hsv
from urbop.vision.detector import BallDetector, DetectorConfig

from conftest import in_ci

ROOT = Path(__file__).resolve().parents[1]
CAL = ROOT / "calibration"
FOOTAGE = next((p for p in (ROOT.parent / "shared" / "footage", ROOT.parents[1] / "shared" / "footage")
                if p.is_dir()), ROOT.parent / "shared" / "footage")
# In CI (CI=true) the footage is there: missing, these tests fail instead of skipping.
pytestmark = pytest.mark.skipif(not (FOOTAGE / fs.CLIP).exists() and not in_ci(),
                                reason=f"REAL FOOTAGE ABSENT at {FOOTAGE}: precision/recall on real pictures not tested")


def detector(name: str) -> BallDetector:
    h = load_hsv(CAL / f"footage_{name}_hsv.toml")
    return BallDetector(DetectorConfig(h.hsv, h.radius_px))


@pytest.fixture(scope="module")
def clip():
    pics = fs.clip_pictures(FOOTAGE)
    return pics, fs.clip_sets(FOOTAGE, pics)


def _false_positives(det: BallDetector, samples, track: bool) -> list:
    out = []
    for s in samples:
        d = det.track(s.image) if track else det.detect(s.image)
        if d.found:
            out.append((s.index, s.what, round(d.u_px), round(d.v_px), round(d.r_px, 1), round(d.confidence, 2)))
    return out


@pytest.mark.parametrize("name", ["clip_absent", "clip_absent_distractor"])
def test_no_ball_is_reported_on_real_pictures_with_the_ball_removed(clip, name):
    samples = clip[1][name]
    assert len(samples) > 200 and not any(s.ball for s in samples)
    fp = _false_positives(detector("green"), samples, track=True)
    assert len(fp) <= 0.01 * len(samples), fp


@pytest.mark.parametrize("target", ["green", "red", "yellow"])
def test_no_target_ball_is_reported_on_the_stills_with_it_removed(target):
    sets = fs.stills_sets(FOOTAGE, target)
    for name in ("stills_absent", "stills_absent_distractor"):
        # Each image on its own (no track to lean on), the two other balls in view.
        fp = _false_positives(detector(f"3balls_{target}"), sets[name], track=False)
        assert not fp, (name, fp)


def test_the_ball_is_found_in_every_real_picture_and_a_distractor_does_not_take_over(clip):
    pics, sets = clip
    det = detector("green")
    clean = [det.track(img) for _, img in pics]
    found = sum(d.found for d in clean)
    assert found >= 0.99 * len(pics), f"{found} of {len(pics)}"
    labels = fs.read_labels(FOOTAGE / "giusenso_green_test2.labels.csv")
    # A labelled frame may be a repeat: it shows the distinct picture decoded last before it.
    starts = [i for i, _ in pics]
    at = {f: max(k for k, i in enumerate(starts) if i <= f) for f in labels}
    errors = [math.hypot(clean[k].u_px - labels[f][0], clean[k].v_px - labels[f][1]) for f, k in at.items()
              if clean[k].found]
    assert len(errors) == len(labels) and sorted(errors)[len(errors) // 2] <= 2.5 and max(errors) < 6.0
    # The same pictures with a same-coloured sleeve, blob, sliver or hand composited well away
    # from the ball: still the ball, where it was without the distractor.
    det = detector("green")
    wrong, missed = [], 0
    for s, ref in zip(sets["clip_visible_distractor"], clean):
        d = det.track(s.image)
        if not d.found:
            missed += 1
        elif ref.found and math.hypot(d.u_px - ref.u_px, d.v_px - ref.v_px) > 0.5 * ref.r_px:
            wrong.append((s.index, s.what))
    assert not wrong and missed <= 0.01 * len(pics), (wrong, missed)


@pytest.mark.parametrize("target, at_least", [("green", 6), ("red", 7), ("yellow", 6)])
def test_each_ball_of_the_stills_is_found(target, at_least):
    labels = fs.read_labels(FOOTAGE / f"{fs.STILLS}.labels.csv", target)
    det = detector(f"3balls_{target}")
    right = 0
    for i, img in enumerate(fs.still_images(FOOTAGE)):
        d = det.detect(img)
        u, v, r = labels[i]
        assert not d.found or math.hypot(d.u_px - u, d.v_px - v) <= 0.5 * r, (i, d)   # never another ball
        right += d.found
    assert right >= at_least
