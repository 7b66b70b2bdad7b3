"""Pieces of recon run's frame stream, alone."""

from __future__ import annotations

import threading
import time

import pytest

from pipelines.run_stream import read_ahead


def test_read_ahead_keeps_order_and_bounds_the_lead():
    produced = []

    def items():
        for i in range(20):
            produced.append(i)
            yield i

    out = []
    for x in read_ahead(items(), 2):
        time.sleep(0.002)
        # the reader is never more than depth + 1 items ahead (queue of 2, one in its hands)
        assert len(produced) - len(out) <= 4
        out.append(x)
    assert out == list(range(20))
    assert list(read_ahead(iter(range(5)), 0)) == list(range(5))


def test_read_ahead_reraises_the_readers_error_in_the_consumer():
    def items():
        yield 1
        raise ValueError("frame 2: cannot decode")

    got = []
    with pytest.raises(ValueError, match="frame 2"):
        for x in read_ahead(items(), 2):
            got.append(x)
    assert got == [1]


def test_read_ahead_stops_its_thread_when_the_consumer_stops():
    def items():
        i = 0
        while True:
            yield i
            i += 1

    gen = read_ahead(items(), 1)
    assert next(gen) == 0
    gen.close()
    time.sleep(0.3)
    assert not any(t.name == "recon-read-ahead" and t.is_alive() for t in threading.enumerate())
