"""FlightGc: the heap alive at offboard is frozen for the flight and handed back after."""

from __future__ import annotations

import gc

from onboard.gcpause import FlightGc


def _in_oldest_generation(obj: object) -> bool:
    return any(o is obj for o in gc.get_objects(generation=2))


def test_begin_freezes_the_live_heap_and_end_hands_it_back() -> None:
    kept = [[1], [2]]
    gc.collect()
    assert _in_oldest_generation(kept)
    g = FlightGc()
    g.begin()
    try:
        assert gc.get_freeze_count() >= g.frozen_objects > 0
        assert not _in_oldest_generation(kept)  # frozen: no collection scans it
        made_in_flight = [[3]]
        gc.collect()
        assert _in_oldest_generation(made_in_flight)  # new objects are collected as usual
        assert g.collections[2] >= 1 and g.max_pause_ms > 0.0
    finally:
        g.end()
    assert gc.get_freeze_count() == 0
    assert _in_oldest_generation(kept)
    counted = list(g.collections)
    gc.collect()
    assert g.collections == counted  # the callback is gone


def test_a_host_that_froze_its_own_heap_keeps_it_frozen() -> None:
    gc.collect()
    gc.freeze()
    try:
        before = gc.get_freeze_count()
        g = FlightGc()
        g.begin()
        g.end()
        assert gc.get_freeze_count() >= before  # not unfrozen: those were the host's
        assert not g.froze
    finally:
        gc.unfreeze()


def test_begin_and_end_are_idempotent() -> None:
    g = FlightGc()
    g.end()  # before begin: nothing to undo
    g.begin()
    g.begin()
    assert gc.callbacks.count(g._on_gc) == 1
    g.end()
    g.end()
    assert gc.get_freeze_count() == 0 and g._on_gc not in gc.callbacks
