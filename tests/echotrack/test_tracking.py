import itertools

import numpy as np
import pytest

from echotrack.config import TrackerConfig
from echotrack.tracking import (
    ReferFilter,
    TrackLifecycle,
    TrackObservation,
    box_cxcywh_to_xyxy_px,
    iou_matrix,
    replay,
    sigmoid,
)


def _boxes(n):
    return np.tile(np.array([[0.5, 0.5, 0.1, 0.1]], dtype=np.float32), (n, 1))


def test_birth_report_and_carry_order():
    lc = TrackLifecycle()
    # no tracks yet: 4 detect queries, two above the birth threshold
    step = lc.step(np.array([0.9, 0.2, 0.75, 0.71]), np.array([0.8, 0.9, 0.1, 0.6]), _boxes(4))
    assert step.born == [1, 2, 3]  # born by descending score: query 0, 2, 3
    assert step.keep_query_idx.tolist() == [0, 2, 3]
    assert [(r.track_id, round(r.refer_score, 2)) for r in step.referred] == [(1, 0.8), (3, 0.6)]
    # next frame: 3 track queries then 2 detect queries; IDs stay with their queries
    step = lc.step(np.array([0.95, 0.65, 0.8, 0.1, 0.9]), np.array([0.9, 0.9, 0.9, 0.9, 0.9]), _boxes(5))
    assert [t.track_id for t in lc.tracks] == [1, 2, 3, 4]
    assert step.keep_query_idx.tolist() == [0, 1, 2, 4]
    # track 2 scored 0.65: kept (>= 0.6) but not reported (<= 0.7)
    assert [r.track_id for r in step.referred] == [1, 3, 4]


def test_track_ends_after_miss_tolerance_and_recovers_before():
    lc = TrackLifecycle(miss_tolerance_frames=3)
    lc.step(np.array([0.9]), np.array([0.9]), _boxes(1))
    for _ in range(2):
        step = lc.step(np.array([0.1, 0.0]), np.array([0.9, 0.9]), _boxes(2))
        assert step.ended == [] and len(lc.tracks) == 1
    step = lc.step(np.array([0.61, 0.0]), np.array([0.9, 0.9]), _boxes(2))  # recovers: misses reset
    assert lc.tracks[0].misses == 0
    ended = []
    for _ in range(3):
        ended += lc.step(np.array([0.1, 0.0]), np.array([0.9, 0.9]), _boxes(2)).ended
    assert ended == [1] and lc.tracks == []


def test_injected_counter_max_tracks_and_errors():
    lc = TrackLifecycle(max_tracks=2, id_counter=itertools.count(100))
    step = lc.step(np.array([0.8, 0.9, 0.95]), np.zeros(3), _boxes(3))
    assert step.born == [100, 101] and step.keep_query_idx.tolist() == [2, 1]
    with pytest.raises(ValueError, match="one row per query"):
        lc.step(np.zeros(3), np.zeros(2), _boxes(3))
    with pytest.raises(ValueError, match="live tracks"):
        lc.step(np.zeros(1), np.zeros(1), _boxes(1))
    with pytest.raises(ValueError, match="keep_threshold"):
        TrackLifecycle(keep_threshold=0.8, det_threshold=0.7)
    lc.reset()
    assert lc.num_track_queries == 0


def test_helpers_against_closed_forms():
    x = np.array([-800.0, -1.0, 0.0, 2.0, 800.0])
    np.testing.assert_allclose(sigmoid(x), [0.0, 1 / (1 + np.e), 0.5, 1 / (1 + np.exp(-2)), 1.0])
    xyxy = box_cxcywh_to_xyxy_px(np.array([[0.5, 0.5, 0.2, 0.4]]), (100, 50))
    np.testing.assert_allclose(xyxy, [[40, 15, 60, 35]])


def test_refer_momentum_smooths_the_deciding_score():
    """m = 0.5: birth takes the frame's score, then s_t = 0.5 s_(t-1) + 0.5 r_t decides and is reported."""
    lc = TrackLifecycle(refer_momentum=0.5)
    step = lc.step(np.array([0.9]), np.array([0.9]), _boxes(1))
    assert [round(r.refer_score, 3) for r in step.referred] == [0.9]
    # one doubtful frame (0.2): the average 0.55 keeps the track referred; the paper's rule would drop it
    step = lc.step(np.array([0.9, 0.0]), np.array([0.2, 0.0]), _boxes(2))
    assert [round(r.refer_score, 3) for r in step.referred] == [0.55]
    # a change that lasts takes the track out: 0.375, then 0.2875
    step = lc.step(np.array([0.9, 0.0]), np.array([0.2, 0.0]), _boxes(2))
    assert step.referred == [] and round(lc.tracks[0].refer_score, 4) == 0.375
    paper = TrackLifecycle()
    paper.step(np.array([0.9]), np.array([0.9]), _boxes(1))
    assert paper.step(np.array([0.9, 0.0]), np.array([0.2, 0.0]), _boxes(2)).referred == []
    with pytest.raises(ValueError, match="refer_momentum"):
        TrackLifecycle(refer_momentum=1.0)


def test_report_threshold_is_a_hysteresis_below_the_birth_threshold():
    born_then_weaker = [(np.array([0.9]), np.array([0.8])), (np.array([0.7, 0.0]), np.array([0.8, 0.0]))]
    for report, expected in ((None, [[1], []]), (0.65, [[1], [1]])):
        lc = TrackLifecycle(det_threshold=0.75, keep_threshold=0.65, report_threshold=report)
        assert [[r.track_id for r in lc.step(s, r, _boxes(len(s))).referred] for s, r in born_then_weaker] == expected
    assert TrackLifecycle(report_threshold=None).report_threshold == 0.7  # MOTR's rule: det_threshold
    with pytest.raises(ValueError, match="report_threshold"):
        TrackLifecycle(keep_threshold=0.6, report_threshold=0.5)
    with pytest.raises(ValueError, match="tracker.report_threshold"):
        TrackerConfig(keep_threshold=0.6, report_threshold=0.5).validate()
    assert TrackLifecycle.from_config(TrackerConfig(report_threshold=0.62)).report_threshold == 0.62


def _random_stream(lifecycle, rng, frames=60):
    """Run ``lifecycle`` on random decoder outputs (births, misses and deaths all happen); returns the
    scores fed and the steps. The query count follows the live tracks, as the decoder's does."""
    fed, steps = [], []
    for _ in range(frames):
        q = len(lifecycle.tracks) + 6
        scores, refer, boxes = rng.uniform(0.4, 1.0, q), rng.uniform(0, 1, q), rng.uniform(0, 1, (q, 4))
        fed.append((scores, refer, boxes))
        steps.append(lifecycle.step(scores, refer, boxes))
    return fed, steps


def _ids_and_scores(frames):
    return [[(r.track_id, round(r.score, 9), round(r.refer_score, 9), r.box_cxcywh.tolist()) for r in f]
            for f in frames]


def test_replayed_observations_equal_an_online_run_with_other_reporting_settings():
    """What tune_thresholds relies on: births and deaths do not depend on the reporting rule, so the
    observations of one run replayed through any ReferFilter equal a run made with its settings."""
    lc = TrackLifecycle(det_threshold=0.8, keep_threshold=0.7, miss_tolerance_frames=2, refer_momentum=0.5)
    fed, steps = _random_stream(lc, np.random.default_rng(3))
    observations = [s.observations for s in steps]
    assert sum(len(s.born) for s in steps) > 10 and sum(len(s.ended) for s in steps) > 5
    assert _ids_and_scores(replay(observations, ReferFilter(0.8, 0.5, 0.5))) == _ids_and_scores(
        [s.referred for s in steps])
    for report, refer, momentum, overlap in ((0.7, 0.3, 0.0, 1.0), (0.75, 0.6, 0.8, 1.0), (0.9, 0.1, 0.3, 1.0),
                                             (0.7, 0.1, 0.5, 0.05)):
        online = TrackLifecycle(det_threshold=0.8, keep_threshold=0.7, miss_tolerance_frames=2,
                                refer_momentum=momentum, refer_threshold=refer, report_threshold=report,
                                report_overlap_iou=overlap)
        expected = [online.step(*inputs).referred for inputs in fed]
        replayed = replay(observations, ReferFilter(report, refer, momentum, overlap))
        assert _ids_and_scores(replayed) == _ids_and_scores(expected)
        assert sum(map(len, replayed)) > 0


def _obs(track_id, box, refer=0.9, score=0.9):
    return TrackObservation(track_id, np.asarray(box, dtype=np.float32), score, refer, born=False)


def test_iou_matrix_against_hand_computed_overlaps():
    a = np.array([[0.5, 0.5, 0.2, 0.2]])
    b = np.array([[0.5, 0.5, 0.2, 0.2], [0.6, 0.5, 0.2, 0.2], [0.9, 0.9, 0.1, 0.1], [0.5, 0.5, 0.1, 0.1]])
    # identical; shifted by half a width: overlap 0.1 x 0.2 of union 0.06; disjoint; nested: a quarter
    np.testing.assert_allclose(iou_matrix(a, b), [[1.0, 0.02 / 0.06, 0.0, 0.25]], atol=1e-6)


def test_report_overlap_drops_the_younger_of_two_reported_duplicates():
    frame = [_obs(7, [0.52, 0.5, 0.2, 0.2]), _obs(3, [0.5, 0.5, 0.2, 0.2]), _obs(9, [0.2, 0.2, 0.1, 0.1]),
             _obs(5, [0.5, 0.5, 0.2, 0.2], refer=0.1)]  # 5 overlaps 3 and 7 but is not referred
    # off (the paper's rule, the default): all three referred tracks are reported, in query order
    assert [r.track_id for r in ReferFilter(0.7, 0.5, 0.0)(frame)] == [7, 3, 9]
    # on: track 7 (IoU 0.82 with the older 3) is a duplicate; 9 overlaps nothing; 5 never counted
    assert [r.track_id for r in ReferFilter(0.7, 0.5, 0.0, 0.5)(frame)] == [3, 9]
    # a looser threshold keeps both: their IoU (0.82) is not above 0.9
    assert [r.track_id for r in ReferFilter(0.7, 0.5, 0.0, 0.9)(frame)] == [7, 3, 9]
    # a suppressed track keeps its moving average (it lives on and may be reported again)
    f = ReferFilter(0.7, 0.5, 0.5, 0.5)
    f(frame)
    assert f.smoothed(7) == pytest.approx(0.9)
    with pytest.raises(ValueError, match="report_overlap_iou"):
        ReferFilter(0.7, 0.5, 0.0, 0.0)


def test_report_overlap_from_config_and_validated():
    cfg = TrackerConfig(report_overlap_iou=0.4)
    lc = TrackLifecycle.from_config(cfg)
    assert lc.refer_filter.report_overlap_iou == 0.4
    lc.reset()
    assert lc.refer_filter.report_overlap_iou == 0.4
    assert TrackLifecycle.from_config(TrackerConfig()).refer_filter.report_overlap_iou == 1.0
    with pytest.raises(ValueError, match="report_overlap_iou"):
        TrackerConfig(report_overlap_iou=1.5).validate()


def test_lifecycle_and_filter_settings_are_validated_as_the_tracker_config_is():
    """TrackLifecycle and ReferFilter check their settings with TrackerConfig.validate: an error names the class
    and the setting; a filter, which has no keep threshold, accepts a report threshold below the config's."""
    for kwargs, name in [(dict(max_tracks=0), "max_tracks"), (dict(det_threshold=1.2), "det_threshold"),
                         (dict(refer_threshold=-0.1), "refer_threshold"), (dict(miss_tolerance_frames=0),
                                                                            "miss_tolerance_frames")]:
        with pytest.raises(ValueError, match=f"TrackLifecycle.{name}"):
            TrackLifecycle(**kwargs)
        with pytest.raises(ValueError, match=f"tracker.{name}"):
            TrackerConfig(**kwargs).validate()
    with pytest.raises(ValueError, match="TrackLifecycle.keep_threshold: must be <= det_threshold"):
        TrackLifecycle(keep_threshold=0.8, det_threshold=0.7)
    with pytest.raises(ValueError, match="ReferFilter.refer_threshold"):
        ReferFilter(0.7, 1.5)
    with pytest.raises(ValueError, match="ReferFilter.report_threshold"):
        ReferFilter(-0.2)
    assert ReferFilter(0.3, 0.2).report_threshold == 0.3 < TrackerConfig().keep_threshold


def test_referred_birth_threshold():
    """A detect query under det_threshold is born when its refer score reaches referred_det_refer and its
    class score the lower referred_det_threshold; without the option, MOTR's single threshold."""
    scores = np.array([0.9, 0.55, 0.55, 0.45, 0.3])
    refer = np.array([0.1, 0.6, 0.39, 0.9, 0.9])
    assert TrackLifecycle(det_threshold=0.75, keep_threshold=0.65).step(scores, refer, _boxes(5)).born == [1]
    lc = TrackLifecycle(det_threshold=0.75, keep_threshold=0.65, report_threshold=0.65,
                        referred_det_threshold=0.4, referred_det_refer=0.4)
    step = lc.step(scores, refer, _boxes(5))
    # query 0 by class; 1 (class 0.55, refer 0.6) and 3 (0.45, 0.9) by the referred rule; 2's refer (0.39)
    # and 4's class (0.3) are short of it
    assert step.keep_query_idx.tolist() == [0, 1, 3] and step.born == [1, 2, 3]
    # born is not reported: a track is reported only above report_threshold, like any other
    assert [r.track_id for r in step.referred] == []
    # once tracked it lives by keep_threshold: here it counts a miss (0.55 < 0.65) but stays for now
    step = lc.step(np.array([0.9, 0.7, 0.55, 0.0]), np.array([0.1, 0.6, 0.9, 0.0]), _boxes(4))
    assert [t.track_id for t in lc.tracks] == [1, 2, 3] and lc.tracks[2].misses == 1
    assert [r.track_id for r in step.referred] == [2]
    # the rule on its own (what research/int8_sensitivity.py counts): before the max_tracks cap
    assert lc.births(scores, refer).tolist() == [True, True, False, True, False]
    assert TrackLifecycle(det_threshold=0.75).births(scores, refer).tolist() == [True, False, False, False, False]
    cfg = TrackerConfig(det_threshold=0.75, keep_threshold=0.65, referred_det_threshold=0.5, referred_det_refer=0.45)
    cfg.validate()
    from_cfg = TrackLifecycle.from_config(cfg)
    assert (from_cfg.referred_det_threshold, from_cfg.referred_det_refer) == (0.5, 0.45)
    assert TrackLifecycle.from_config(TrackerConfig()).referred_det_threshold is None
    with pytest.raises(ValueError, match="referred_det_threshold"):
        TrackerConfig(det_threshold=0.7, referred_det_threshold=0.8).validate()
    with pytest.raises(ValueError, match="referred_det_refer"):
        TrackerConfig(referred_det_refer=1.5).validate()
    with pytest.raises(ValueError, match="referred_det_threshold"):
        TrackLifecycle(det_threshold=0.7, referred_det_threshold=0.8)
    with pytest.raises(ValueError, match="referred_det_refer"):
        TrackLifecycle(referred_det_refer=-0.1)
