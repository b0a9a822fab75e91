from recorder.gaps import EpisodeGaps

def test_in_order_no_gap():
    g = EpisodeGaps(wait=5, ask_every=20, max_asks=2)
    for e in range(10):
        g.seen("a", 1, e, now=e)
    assert g.gaps() == {} and g.check(100) == []

def test_gap_closes_by_itself_before_wait():
    g = EpisodeGaps(wait=5, ask_every=20, max_asks=2)
    g.seen("a", 1, 0, 0); g.seen("a", 1, 3, 1)
    assert g.gaps() == {("a", 1): (1, 2)}
    assert g.check(3) == []  # not overdue yet
    g.seen("a", 1, 2, 4); g.seen("a", 1, 1, 4)
    assert g.gaps() == {} and g.check(10) == [] and g.asks == 0

def test_overdue_gap_is_asked_for_rate_limited_then_given_up():
    g = EpisodeGaps(wait=5, ask_every=20, max_asks=2)
    g.seen("a", 1, 0, 0); g.seen("a", 1, 5, 0)
    lines = g.check(5)
    assert len(lines) == 1 and "episodes 1-4" in lines[0] and g.asks == 1
    assert g.check(10) == []  # rate limit
    assert len(g.check(25)) == 1 and g.asks == 2
    assert g.check(30) == [] and g.lost == 0  # the second answer not yet due
    g.check(45)
    assert g.lost == 4 and g.lost_ranges == [("a", 1, 1, 4)] and g.gaps() == {}
    g.seen("a", 1, 6, 46)
    assert g.gaps() == {} and g.sources[("a", 1)].next == 7

def test_first_episode_seen_late_is_a_gap_from_zero_but_known_ones_are_not():
    g = EpisodeGaps(wait=0, ask_every=1, max_asks=1)
    g.seen("new", 7, 40, 0)
    assert g.gaps() == {("new", 7): (0, 39)}
    g.known("old", 3, 500); g.known("old", 3, 501)
    g.seen("old", 3, 502, 0)
    assert ("old", 3) not in g.gaps()

def test_two_processes_of_one_source_are_apart():
    g = EpisodeGaps()
    g.seen("a", 1, 0, 0); g.seen("a", 2, 0, 0); g.seen("a", 2, 1, 0)
    assert g.gaps() == {}

def test_bad_arguments_named():
    import pytest
    with pytest.raises(ValueError, match="max_asks"):
        EpisodeGaps(max_asks=0)
