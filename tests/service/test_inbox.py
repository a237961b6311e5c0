"""The worker's inbox: bounded per robot, in bytes, in robots, and in the time a frame would wait to be fused."""

import time

from parkingtwin.service.inbox import FairInbox, Refusal


def test_robots_are_served_in_turn_and_bounded_per_robot():
    box = FairInbox(frames_per_robot=2, max_bytes=10_000, max_robots=2)
    assert box.put("a", 10, lambda: "a1") is None and box.put("a", 10, lambda: "a2") is None
    assert box.put("a", 10, lambda: "a3") is Refusal.QUEUE_FULL
    assert box.put("b", 10, lambda: "b1") is None
    assert box.put("c", 10, lambda: "c1") is Refusal.TOO_MANY_ROBOTS
    assert [box.get_nowait() for _ in range(4)] == ["a1", "b1", "a2", None]


def test_a_frame_that_would_wait_past_queue_s_is_refused_on_arrival():
    box = FairInbox(frames_per_robot=100, max_bytes=10**9, max_robots=8, max_wait_s=0.9)
    assert box.put("a", 1, lambda: 0) is None  # no time measured yet: let in
    for _ in range(7):
        box.took(0.2)  # the fuse thread takes 0.2 s a frame
    assert box.put("a", 1, lambda: 0) is None and box.qsize() == 2  # 7 frames measured: the bound not held yet
    box.get_nowait()
    box.took(0.2)
    for k in range(1, 4):
        assert box.put("a", 1, lambda k=k: k) is None  # the 4th frame waits 0.8 s
    assert box.put("a", 1, lambda: 9) is Refusal.QUEUE_LATE  # the 5th would wait 1.0 s
    # served in turn: a second robot's first frame waits behind one of a's, but two robots' frames share the time
    assert box.put("b", 1, lambda: "b") is None and box.put("b", 1, lambda: "b2") is None
    assert box.put("b", 1, lambda: "b3") is Refusal.QUEUE_LATE  # its 3rd: 3 frames x 2 robots x 0.2 s
    box.took(5.0)  # one slow frame (a tile loaded) does not move the median ...
    assert box.frame_s == 0.2
    for _ in range(9):
        box.took(1.0)  # ... a machine that slows down for long does
    assert box.frame_s == 1.0
    assert box.qsize() == 6


def test_a_frame_let_in_that_waits_past_queue_s_is_refused_when_taken():
    """A frame let in on the pace then is refused when the fuse thread comes to it too late (the machine slowed
    after it came), and its robot is told; before the 8th frame timed nothing is bounded in time."""
    late = []
    box = FairInbox(frames_per_robot=100, max_bytes=10**9, max_robots=8, max_wait_s=0.2, on_late=late.append)
    box.put("a", 1, lambda: "early")
    time.sleep(0.3)
    assert box.get_nowait() == "early" and late == []  # warming up: no bound yet
    for _ in range(8):
        box.took(0.001)
    for k in range(2):
        assert box.put("a", 1, lambda k=k: f"a{k}") is None  # let in: at this pace they would wait 2 ms
    time.sleep(0.3)
    assert box.put("b", 1, lambda: "b0") is None
    assert box.get_nowait() == "b0" and late == ["a"]  # a's first waited 0.3 s: gone, counted; then b's turn
    assert box.get_nowait() is None and late == ["a", "a"]
    assert box.qsize() == 0 and box.total == 0
