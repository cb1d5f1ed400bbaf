"""Ground-plane tracker: identities, birth / death / bridging rules, gating, metrics."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.tracking import Tracker, TrackerConfig, assign, track_sequence


def _walkers(frames: int, dt: float = 0.5) -> list[np.ndarray]:
    """Two people crossing diagonally (they pass 0.8 m apart at frame ~10)."""
    t = np.arange(frames) * dt
    a = np.stack([0.0 + 1.2 * t, 0.0 + 1.2 * t], 1)
    b = np.stack([12.0 - 1.2 * t, 0.8 + 1.2 * t], 1)
    return [np.stack([a[i], b[i]]) for i in range(frames)]


def test_identities_persist_through_a_crossing_with_noise():
    rng = np.random.default_rng(0)
    frames = [p + rng.normal(0, 0.05, p.shape) for p in _walkers(20)]
    # Shuffle the detection order each frame: ids must follow people, not indices.
    order = [rng.permutation(2) for _ in frames]
    ups = track_sequence([f[o] for f, o in zip(frames, order, strict=True)],
                         times=[0.5 * i for i in range(20)])
    ids = np.array([u.ids[np.argsort(o)] for u, o in zip(ups, order, strict=True)])
    assert (ids[0] == -1).all()  # min_hits = 2: not born yet
    assert ids[1, 0] != ids[1, 1] and (ids[1] > 0).all()
    assert (ids[1:] == ids[1]).all()  # the same id for each person throughout


def test_birth_needs_min_hits_in_a_row():
    tr = Tracker(TrackerConfig(min_hits=3))
    p = np.array([[1.0, 1.0]])
    got = [tr.update(p + [[0.1 * i, 0]]).ids[0] for i in range(4)]
    assert got[:2] == [-1, -1] and got[2] > 0 and got[3] == got[2]
    # A lone detection that is never seen again is never reported.
    tr2 = Tracker(TrackerConfig(min_hits=2))
    assert tr2.update(np.array([[5.0, 5.0]])).tracks == []
    assert tr2.update(np.zeros((0, 2))).tracks == [] and tr2.tracks == []


def test_death_after_max_missed_and_new_id_after():
    cfg = TrackerConfig(min_hits=1, max_missed=3, bridge=0)
    tr = Tracker(cfg)
    first = tr.update(np.array([[2.0, 2.0]])).ids[0]
    for _ in range(2):
        assert tr.update(np.zeros((0, 2))).tracks == []  # missed, not bridged
    assert len(tr.tracks) == 1
    tr.update(np.zeros((0, 2)))  # third miss: dropped
    assert tr.tracks == []
    again = tr.update(np.array([[2.0, 2.0]])).ids[0]
    assert again > 0 and again != first


def test_bridging_reports_the_predicted_position_and_keeps_the_id():
    cfg = TrackerConfig(min_hits=1, bridge=2, max_missed=4)
    tr = Tracker(cfg)
    v = np.array([1.0, 0.0])  # 1 m/s along x, frames 0.5 s apart
    ids = []
    for i in range(6):
        ids.append(tr.update(np.array([[0.5 * i, 3.0]]), t=0.5 * i).ids[0])
    miss = tr.update(np.zeros((0, 2)), t=3.0)
    assert len(miss.tracks) == 1 and miss.tracks[0].bridged
    assert miss.tracks[0].detection == -1 and miss.tracks[0].id == ids[0]
    assert miss.tracks[0].x == pytest.approx(3.0, abs=0.15)  # where the person must be
    assert miss.tracks[0].vx == pytest.approx(v[0], abs=0.15)
    back = tr.update(np.array([[3.5, 3.0]]), t=3.5)
    assert back.ids[0] == ids[0] and not back.tracks[0].bridged
    # Beyond `bridge` misses the track is kept (until max_missed) but no longer reported.
    for k in range(3):
        out = tr.update(np.zeros((0, 2)), t=4.0 + 0.5 * k)
        assert (len(out.tracks) == 1) == (k < 2)


def test_gate_in_metres_refuses_far_detections():
    tr = Tracker(TrackerConfig(min_hits=1, gate_m=0.5, gate_speed=0.0))
    a = tr.update(np.array([[0.0, 0.0]]), t=0.0).ids[0]
    b = tr.update(np.array([[0.0, 0.8]]), t=0.5).ids[0]  # 0.8 m away: a new person
    assert a > 0 and b > 0 and a != b


def test_the_gate_widens_for_frame_sets_far_apart():
    for speed, same in ((3.0, True), (0.0, False)):
        tr = Tracker(TrackerConfig(min_hits=1, gate_speed=speed))
        assert tr.gate(0.4) == 1.5  # frames close together: gate_m
        a = tr.update(np.array([[0.0, 0.0]]), t=0.0).ids[0]
        b = tr.update(np.array([[0.0, 2.0]]), t=1.0).ids[0]  # 2 m in 1 s: a walk at 1 fps
        assert (a == b) == same
    assert Tracker(TrackerConfig(gate_speed=3.0)).gate(1.0) == 3.0


def test_assign_never_lets_an_over_gate_pair_displace_a_gated_one():
    cost = np.array([[0.1, 5.0], [0.2, 9.0]])
    r, c = assign(cost, gate=1.0)
    assert list(zip(r.tolist(), c.tolist(), strict=True)) == [(0, 0)]
    r, c = assign(np.zeros((0, 3)), gate=1.0)
    assert r.size == 0 and c.size == 0


def test_time_going_backwards_resets():
    tr = Tracker(TrackerConfig(min_hits=1))
    tr.update(np.array([[1.0, 1.0]]), t=10.0)
    out = tr.update(np.array([[1.0, 1.0]]), t=0.0)
    assert len(tr.tracks) == 1 and out.ids[0] == 2


def test_config_names_bad_fields():
    with pytest.raises(ValueError, match="gate_m"):
        TrackerConfig(gate_m=0)
    with pytest.raises(ValueError, match="min_hits"):
        TrackerConfig(min_hits=0)
    with pytest.raises(ValueError, match="unknown TrackerConfig fields"):
        TrackerConfig.from_dict({"gate": 1.0})
    assert TrackerConfig.from_dict({"bridge": 0}).bridge == 0


def test_motmetrics_scores_a_clean_sequence_perfectly():
    mm = pytest.importorskip("motmetrics", reason="motmetrics not installed (dev extra)")
    frames = _walkers(12)
    ups = track_sequence(frames, config=TrackerConfig(min_hits=1))
    acc = mm.MOTAccumulator(auto_id=True)
    for p, u in zip(frames, ups, strict=True):
        hyp = np.array([[t.x, t.y] for t in u.tracks]).reshape(-1, 2)
        d = mm.distances.norm2squared_matrix(p, hyp, max_d2=1.0)
        acc.update([1, 2], [t.id for t in u.tracks], d)
    s = mm.metrics.create().compute(acc, metrics=["mota", "idf1", "num_switches"])
    assert s["mota"].iloc[0] == pytest.approx(1.0)
    assert s["idf1"].iloc[0] == pytest.approx(1.0)
    assert s["num_switches"].iloc[0] == 0


# -- appearance and re-identification ------------------------------------------------------

D = 3 * 64  # descriptors of 3 bands x 8 x 8 hue/saturation cells


def _colour(cell: int, rng: np.random.Generator, n: int = 1) -> np.ndarray:
    """(n, D) descriptors of one colour (``cell`` in every band) with a little noise."""
    d = np.zeros((n, 3, 64), np.float32)
    d[:, :, cell] = 1.0
    d += rng.uniform(0, 0.05, d.shape).astype(np.float32) * (rng.random(d.shape) < 0.05)
    return (d / d.sum(axis=2, keepdims=True)).reshape(n, D)


def _meet_and_pause(seed: int) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Two people (red and blue) walk towards each other at 1.2 m/s, pause 2 s side by side
    0.3 m apart, then walk on through each other; 0.1 m noise, shuffled order. Returns the
    frames, the descriptors and each frame's order (detection k is person order[k])."""
    rng = np.random.default_rng(seed)
    pa, pb, frames, descs, orders = -5.0, 5.0, [], [], []
    for i in range(20):
        v = 0.0 if 8 <= i < 12 else 1.2
        pa, pb = pa + 0.5 * v, pb - 0.5 * v
        p = np.array([[pa, 0.0], [pb, 0.3]]) + rng.normal(0, 0.1, (2, 2))
        d = np.concatenate([_colour(0, rng), _colour(5, rng)])
        o = rng.permutation(2)
        frames.append(p[o])
        descs.append(d[o])
        orders.append(o)
    return frames, descs, orders


def _swapped(cfg: TrackerConfig, seed: int) -> bool:
    frames, descs, orders = _meet_and_pause(seed)
    ups = track_sequence(frames, [0.5 * i for i in range(20)], cfg, descs)
    ids = np.array([u.ids[np.argsort(o)] for u, o in zip(ups, orders, strict=True)])
    return not (ids[1:] == ids[1]).all()


def test_appearance_keeps_people_who_meet_and_pause_apart():
    seeds = range(10)
    # position alone: the pause kills the velocity, the tracks bounce back (they swap)
    assert sum(_swapped(TrackerConfig.position_only(), s) for s in seeds) >= 8
    assert not any(_swapped(TrackerConfig(), s) for s in seeds)  # the defaults use colour
    assert not any(_swapped(TrackerConfig(appearance_weight=2.0), s) for s in seeds)


def test_position_only_ignores_descriptors_and_equals_the_defaults_given_none():
    rng = np.random.default_rng(3)
    frames, descs = [], []
    for _ in range(40):  # people coming and going, clutter, misses
        n = int(rng.integers(0, 9))
        frames.append(rng.uniform(0, 6, (n, 2)))
        descs.append(rng.random((n, D)).astype(np.float32))
    times = [0.5 * i for i in range(40)]
    base = track_sequence(frames, times)
    for cfg, d in ((TrackerConfig.position_only(), descs),
                   (TrackerConfig(appearance_weight=0.0, reid_s=0.0, recover_speed=0.0), descs),
                   (TrackerConfig(appearance_weight=2.0), None)):  # no descriptors given
        got = track_sequence(frames, times, cfg, d)
        for a, b in zip(base, got, strict=True):
            assert np.array_equal(a.ids, b.ids) and a.tracks == b.tracks


def _lost_and_back(gap: int, back_colour: int, reid_s: float = 2.0):
    """One red person walking at 1 m/s, missed for ``gap`` frame sets (0.5 s apart), then a
    person of ``back_colour`` where they must be. Returns (first id, id when back, tracker)."""
    rng = np.random.default_rng(1)
    tr = Tracker(TrackerConfig(min_hits=1, max_missed=2, bridge=0, reid_s=reid_s,
                               reid_max_distance=0.3))
    first = None
    for i in range(6):
        first = tr.update(np.array([[0.5 * i, 1.0]]), 0.5 * i, _colour(0, rng)).ids[0]
    for i in range(6, 6 + gap):
        tr.update(np.zeros((0, 2)), 0.5 * i, np.zeros((0, D)))
    i = 6 + gap
    back = tr.update(np.array([[0.5 * i, 1.0]]), 0.5 * i, _colour(back_colour, rng)).ids[0]
    return first, back, tr


def test_a_lost_track_comes_back_with_its_id_within_reid_s_and_not_after():
    # dropped at its 2nd miss (t = 3.5 s); back at t = 3.0 + 0.5 * gap
    first, back, tr = _lost_and_back(gap=4, back_colour=0)  # 1.5 s after the drop
    assert back == first and tr.lost == []
    assert [p.id for p in tr.update(np.array([[5.5, 1.0]]), 5.5).tracks] == [first]
    first, back, _ = _lost_and_back(gap=7, back_colour=0)  # 3.0 s after: too late
    assert back > first
    first, back, _ = _lost_and_back(gap=4, back_colour=5)  # someone else
    assert back > first
    first, back, _ = _lost_and_back(gap=4, back_colour=0, reid_s=0.0)  # re-id off
    assert back > first


def test_reid_refuses_a_comeback_faster_than_max_speed():
    rng = np.random.default_rng(2)
    tr = Tracker(TrackerConfig(min_hits=1, max_missed=1, bridge=0, reid_s=5.0, max_speed=2.0))
    a = tr.update(np.array([[0.0, 0.0]]), 0.0, _colour(0, rng)).ids[0]
    tr.update(np.zeros((0, 2)), 0.5, np.zeros((0, D)))  # dropped
    far = tr.update(np.array([[9.0, 0.0]]), 1.0, _colour(0, rng)).ids[0]  # 9 m in 1 s
    assert far != a


def test_appearance_gate_refuses_a_pair_that_looks_too_different():
    rng = np.random.default_rng(4)
    cfg = TrackerConfig(min_hits=1, appearance_weight=1.0, appearance_gate=0.5)
    tr = Tracker(cfg)
    a = tr.update(np.array([[0.0, 0.0]]), 0.0, _colour(0, rng)).ids[0]
    other = tr.update(np.array([[0.2, 0.0]]), 0.5, _colour(5, rng)).ids[0]  # near, blue
    assert other != a
    loose = Tracker(replace_gate(cfg, 1.0))
    a = loose.update(np.array([[0.0, 0.0]]), 0.0, _colour(0, rng)).ids[0]
    assert loose.update(np.array([[0.2, 0.0]]), 0.5, _colour(5, rng)).ids[0] == a


def replace_gate(cfg: TrackerConfig, gate: float) -> TrackerConfig:
    return TrackerConfig.from_dict({**cfg.to_dict(), "appearance_gate": gate})


def _turn_and_back(recover_speed: float) -> tuple[int, int]:
    """A red person walks +x at 1.2 m/s, is missed for 3 frame sets while they turn back,
    and is detected again 1.2 m behind the coasting prediction (beyond the gate); a blue
    person stands 3 m away throughout. Returns (id before, id after)."""
    rng = np.random.default_rng(5)
    tr = Tracker(TrackerConfig(min_hits=1, recover_speed=recover_speed, reid_s=0.0))
    blue = np.array([[0.0, 3.0]])
    first = -1
    for i in range(6):
        out = tr.update(np.array([[0.6 * i, 0.0], *blue]), 0.5 * i,
                        np.concatenate([_colour(0, rng), _colour(5, rng)]))
        first = int(out.ids[0])
    for i in range(6, 9):  # missed while turning back; the prediction runs on to x = 4.8
        tr.update(blue, 0.5 * i, _colour(5, rng))
    out = tr.update(np.array([[2.4, 0.3], *blue]), 4.5,
                    np.concatenate([_colour(0, rng), _colour(5, rng)]))
    return first, int(out.ids[0])


def test_a_coasting_track_recovers_a_detection_that_looks_like_it():
    first, back = _turn_and_back(recover_speed=2.5)
    assert back == first
    first, back = _turn_and_back(recover_speed=0.0)  # no second chance: a new id
    assert back != first


def _mixed(w: float, a: int, b: int) -> np.ndarray:
    """(1, D) descriptor: share ``w`` of colour cell ``a`` and ``1 - w`` of ``b`` in every
    band (a person seen from a side whose colours are partly new)."""
    d = np.zeros((1, 3, 64), np.float32)
    d[:, :, a], d[:, :, b] = w, 1.0 - w
    return d.reshape(1, D)


def _turn_and_back_seen_anew(cfg: TrackerConfig, pink: bool) -> tuple[int, int, float, float]:
    """As :func:`_turn_and_back`, but red comes back 64 % red and 36 % pink (cell 1): about
    0.45 from their track, above ``recover_max_distance``. With ``pink``, a pink person
    stands 3 m the other side throughout. Returns (id before, id after, the comeback's
    appearance distance to red's track, and to the nearest other track)."""
    rng = np.random.default_rng(5)
    tr = Tracker(cfg)
    others = [np.array([0.0, 3.0])] + ([np.array([0.0, -3.0])] if pink else [])
    cols = [5] + ([1] if pink else [])

    def looks(n_red: int) -> np.ndarray:
        return np.concatenate([_colour(0, rng)] * n_red + [_colour(c, rng) for c in cols])

    first = -1
    for i in range(6):
        out = tr.update(np.array([[0.6 * i, 0.0], *others]), 0.5 * i, looks(1))
        first = int(out.ids[0])
    for i in range(6, 9):
        tr.update(np.array(others), 0.5 * i, looks(0))
    back = _mixed(0.64, 0, 1)
    red = next(t for t in tr.tracks if t.id == first)
    rest = [t for t in tr.tracks if t.id != first and t.confirmed]
    d_red = tr._appearance_cost([red], back)[0, 0]
    d_other = tr._appearance_cost(rest, back).min()
    out = tr.update(np.array([[2.4, 0.3], *others]), 4.5,
                    np.concatenate([back] + [_colour(c, rng) for c in cols]))
    return first, int(out.ids[0]), float(d_red), float(d_other)


def test_a_comeback_unlike_everyone_else_is_recovered_at_a_looser_distance():
    cfg = TrackerConfig(min_hits=1, reid_s=0.0)
    first, back, d_red, d_other = _turn_and_back_seen_anew(cfg, pink=False)
    assert cfg.recover_max_distance < d_red < cfg.recover_distinct_distance
    assert d_red <= cfg.recover_distinct_ratio * d_other
    assert back == first
    off = TrackerConfig(min_hits=1, reid_s=0.0, recover_distinct_ratio=0.0)
    first, back, *_ = _turn_and_back_seen_anew(off, pink=False)
    assert back != first  # only the strict distance: a new id


def test_a_comeback_that_also_looks_like_someone_else_needs_the_strict_distance():
    cfg = TrackerConfig(min_hits=1, reid_s=0.0)
    first, back, d_red, d_other = _turn_and_back_seen_anew(cfg, pink=True)
    assert d_red > cfg.recover_distinct_ratio * d_other  # pink is close enough to doubt
    assert back != first


def test_crowded_detections_do_not_update_the_track_appearance():
    rng = np.random.default_rng(6)
    red, blue = _colour(0, rng), _colour(5, rng)
    for iso, changes in ((0.8, False), (0.0, True)):
        tr = Tracker(TrackerConfig(min_hits=1, appearance_isolation_m=iso))
        tr.update(np.array([[0.0, 0.0]]), 0.0, red)
        before = tr.tracks[0].appearance.copy()
        # a second person 0.5 m away: the first detection's mask may hold blue pixels
        tr.update(np.array([[0.0, 0.0], [0.5, 0.0]]), 0.5,
                  np.concatenate([0.5 * red + 0.5 * blue, blue]))
        assert (not np.allclose(tr.tracks[0].appearance, before)) == changes


def test_reported_tracks_say_age_hits_how_and_association():
    rng = np.random.default_rng(7)
    tr = Tracker(TrackerConfig(min_hits=1, bridge=1))
    out = tr.update(np.array([[0.0, 0.0]]), 0.0, _colour(0, rng))
    p = out.tracks[0]
    assert (p.age, p.hits, p.how, p.association) == (1, 1, "born", None)
    out = tr.update(np.array([[0.5, 0.0]]), 0.5, _colour(0, rng))
    p = out.tracks[0]
    assert (p.age, p.hits, p.how) == (2, 2, "matched") and 0.5 < p.association <= 1.0
    far = tr.update(np.array([[1.9, 0.0]]), 1.0, _colour(0, rng)).tracks[0]
    assert far.how == "matched" and far.association < p.association  # a worse fit
    gone = tr.update(np.zeros((0, 2)), 1.5, np.zeros((0, D))).tracks[0]
    assert (gone.how, gone.association, gone.bridged) == ("bridged", 0.0, True)
    js = gone.to_dict()
    assert {"age", "hits", "how", "association"} <= set(js) and js["age"] == 4


def test_a_split_detection_next_to_a_tracked_person_starts_no_track():
    for clearance, tracks in ((0.5, 1), (0.0, 2)):
        tr = Tracker(TrackerConfig(min_hits=1, birth_clearance_m=clearance))
        tr.update(np.array([[0.0, 0.0]]), 0.0)
        tr.update(np.array([[0.1, 0.0], [0.4, 0.0]]), 0.5)  # a second detection 0.3 m away
        assert len(tr.tracks) == tracks
    tr = Tracker(TrackerConfig(min_hits=1))
    tr.update(np.array([[0.0, 0.0]]), 0.0)
    tr.update(np.array([[0.1, 0.0], [1.5, 0.0]]), 0.5)  # someone else, farther
    assert len(tr.tracks) == 2


def test_the_lost_pool_is_bounded():
    rng = np.random.default_rng(8)
    tr = Tracker(TrackerConfig(min_hits=1, max_missed=1, reid_s=1e6, max_lost=5))
    for i in range(12):  # twelve people, each seen once and then never again
        tr.update(np.array([[20.0 * i, 0.0]]), 2.0 * i, _colour(5 * i, rng))
    tr.update(np.zeros((0, 2)), 30.0, np.zeros((0, D)))
    assert len(tr.lost) == 5 and [t.id for t in tr.lost] == list(range(8, 13))
    with pytest.raises(ValueError):
        TrackerConfig(max_lost=0)


def test_min_cost_matching_does_not_trade_one_near_pair_for_two_far_ones():
    from dchm.tracking import assign_min_cost

    # track A is 0.2 m from the person's detection and 1.3 m from a stray one; track B
    # (coasting) is 0.6 m from the person's detection and too far from the stray one
    cost = np.array([[0.2, 1.3], [0.6, np.inf]])
    r, k = assign(cost, 1.5)  # as many pairs as possible: A jumps to the stray detection
    assert sorted(zip(r.tolist(), k.tolist(), strict=True)) == [(0, 1), (1, 0)]
    r, k = assign_min_cost(cost, 1.5)  # 0.2 + 1.5 (two left alone) < 1.3 + 0.6
    assert list(zip(r.tolist(), k.tolist(), strict=True)) == [(0, 0)]
    # a pair is taken whenever it saves something, and never over the gate
    r, k = assign_min_cost(np.array([[1.4, 0.3], [0.2, 1.6]]), 1.5)
    assert sorted(zip(r.tolist(), k.tolist(), strict=True)) == [(0, 1), (1, 0)]
    assert assign_min_cost(np.array([[1.6]]), 1.5)[0].size == 0
    assert assign_min_cost(np.zeros((0, 3)), 1.5)[0].size == 0
    with pytest.raises(ValueError, match="matching"):
        TrackerConfig(matching="greedy")  # type: ignore[arg-type]
