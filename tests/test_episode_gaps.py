from recorder.gaps import Ask, EpisodeGaps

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
    asks = g.check(5)
    assert asks == [Ask("a", 1, 1, 4)] and "episodes 1-4" in str(asks[0]) and g.asks == 1
    assert g.check(10) == []  # rate limit
    assert g.check(25) == [Ask("a", 1, 1, 4)] and g.asks == 2
    assert g.check(30) == [] and g.lost == 0  # the second answer not yet due
    assert g.check(45) == []
    assert g.lost == 4 and g.lost_ranges == [("a", 1, 1, 4)] and g.gaps() == {}
    g.seen("a", 1, 6, 46)
    assert g.gaps() == {} and g.sources[("a", 1)].next == 7

def test_an_answer_that_fills_part_of_a_gap_starts_the_count_of_asks_again():
    g = EpisodeGaps(wait=0, ask_every=10, max_asks=1)
    g.seen("a", 1, 100, 0)
    assert g.check(0) == [Ask("a", 1, 0, 99)]
    for e in range(40):  # the first answer brought 0-39 (the rest cut off)
        g.seen("a", 1, e, 5)
    assert g.check(10) == [Ask("a", 1, 40, 99)] and g.lost == 0
    assert g.check(15) == [] and g.lost == 0  # the second answer is not yet due
    assert g.check(20) == []  # due: nothing came
    assert g.lost == 60 and g.lost_ranges == [("a", 1, 40, 99)]


def test_asks_are_per_source_and_span_every_hole():
    g = EpisodeGaps(wait=1, ask_every=10, max_asks=3)
    g.seen("a", 1, 0, 0); g.seen("a", 1, 3, 0); g.seen("a", 1, 7, 0)  # holes 1-2 and 4-6
    assert g.check(1) == [Ask("a", 1, 1, 6)]
    g.seen("b", 2, 2, 2, "evaluator")  # another source's gap is not held back by a's rate limit
    assert g.check(3) == [Ask("b", 2, 0, 1, "evaluator")] and g.asks == 2  # its role names the key to ask on
    for e in (1, 2, 4, 5, 6):  # a's answer
        g.seen("a", 1, e, 4)
    assert ("a", 1) not in g.gaps() and g.sources[("a", 1)].asks == 0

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

def test_a_successors_claim_opens_a_gap_to_the_end_of_its_predecessors_episodes():
    g = EpisodeGaps(wait=0, ask_every=1, max_asks=1)
    g.known("a", 1, 4)  # written before: 0-4
    g.expect("a", 1, 0, 9, 0, "actor")  # the spool says 0-9 were sent
    assert g.check(0) == [Ask("a", 1, 5, 9, "actor")]
    for e in range(5, 10):
        g.seen("a", 1, e, 1)
    g.expect("a", 1, 0, 9, 2)  # the claim comes again with every later episode: nothing more to ask
    assert g.gaps() == {} and g.check(5) == [] and g.lost == 0
    g.expect("b", 7, 30, 39, 0)  # a process none of whose episodes arrived: from its spool's first
    assert g.check(0) == [Ask("b", 7, 30, 39)]
