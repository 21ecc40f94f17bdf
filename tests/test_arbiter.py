"""The arbiter: highest fresh priority wins, stale proposals lose their say, nothing fresh is a stop."""

from behaviors.proposals import Priority, Proposal
from racetree.arbiter import STOP_REASON, Arbiter
from racetree.clock import SimClock


def make(timeout=0.25):
    clock = SimClock()
    clock.set(10.0)
    return clock, Arbiter(clock, timeout=timeout, max_speed=4.0, max_steering=0.34)


def p(speed, steer, prio, source, reason="r"):
    return Proposal(speed, steer, int(prio), reason, source)


def test_nothing_proposed_means_stop():
    _, arb = make()
    d = arb.decide()
    assert (d.speed, d.steering_angle, d.reason, d.source) == (0.0, 0.0, STOP_REASON, "arbiter")


def test_highest_priority_wins_regardless_of_order():
    _, arb = make()
    arb.propose(p(0.0, 0.0, Priority.SAFETY, "safety", "obstacle"))
    arb.propose(p(2.0, 0.1, Priority.MISSION, "follow"))
    d = arb.decide()
    assert (d.source, d.speed, d.reason, d.is_safety) == ("safety", 0.0, "obstacle", True)


def test_stale_proposal_loses_to_fresh_lower_one_and_then_to_stop():
    clock, arb = make(timeout=0.25)
    arb.propose(p(0.0, 0.0, Priority.SAFETY, "safety"))
    clock.set(10.2)
    arb.propose(p(1.5, -0.2, Priority.MISSION, "follow"))
    assert arb.decide().source == "safety"  # 0.2 s old: still fresh
    clock.set(10.3)
    assert arb.decide().source == "follow"  # safety is 0.3 s old now: stale
    clock.set(10.5)
    d = arb.decide()
    assert (d.source, d.speed) == ("arbiter", 0.0)  # follow is stale too: stop


def test_one_live_proposal_per_source_latest_wins_ties():
    clock, arb = make()
    arb.propose(p(1.0, 0.0, Priority.MISSION, "a"))
    clock.set(10.01)
    arb.propose(p(2.0, 0.0, Priority.MISSION, "b"))
    assert arb.decide().source == "b"
    clock.set(10.02)
    arb.propose(p(3.0, 0.0, Priority.MISSION, "a"))
    d = arb.decide()
    assert (d.source, d.speed) == ("a", 3.0)


def test_limits_are_enforced():
    _, arb = make()
    arb.propose(p(9.0, -1.0, Priority.MISSION, "wild"))
    d = arb.decide()
    assert (d.speed, d.steering_angle) == (4.0, -0.34)


def test_withdraw_and_clear():
    _, arb = make()
    arb.propose(p(1.0, 0.0, Priority.MISSION, "a"))
    arb.withdraw("a")
    assert arb.decide().source == "arbiter"
    arb.propose(p(1.0, 0.0, Priority.MISSION, "a"))
    arb.clear()
    assert arb.decide().source == "arbiter"


def test_a_speed_limit_caps_forward_winners_at_or_below_its_priority_and_goes_stale():
    clock, arb = make(timeout=0.25)
    arb.propose(p(2.5, 0.2, Priority.MISSION, "follow", "following route"))
    arb.limit("corridor", 0.8, Priority.SAFETY, "slowing for obstacle")
    d = arb.decide()
    assert (d.speed, d.steering_angle, d.source) == (0.8, 0.2, "follow")  # the mission still steers
    assert d.reason == "following route, slowing for obstacle" and not d.is_safety
    arb.limit("other", 0.5, Priority.MISSION, "slower")
    assert arb.decide().speed == 0.5  # the lowest limit that applies
    arb.withdraw_limit("other")
    arb.propose(p(-0.4, 0.0, Priority.SAFETY, "backup", "backing up"))
    assert arb.decide().speed == -0.4  # reversing is not capped
    arb.propose(p(3.0, 0.0, Priority.SAFETY + 10, "above", "above the limit"))
    assert arb.decide().speed == 3.0  # a winner above the limit's priority is not capped
    arb.withdraw("above")
    arb.withdraw("backup")
    clock.set(10.3)
    arb.propose(p(2.5, 0.2, Priority.MISSION, "follow", "following route"))
    assert arb.decide().speed == 2.5  # the limit is stale


def test_a_limit_above_the_winner_speed_changes_nothing():
    _, arb = make()
    arb.propose(p(0.5, 0.0, Priority.MISSION, "follow", "following route"))
    arb.limit("corridor", 1.5, Priority.SAFETY, "slowing")
    d = arb.decide()
    assert (d.speed, d.reason) == (0.5, "following route")
