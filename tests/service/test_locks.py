"""The airspace's readers-writer lock."""

from __future__ import annotations

import threading
import time

from skylanes.service._locks import SharedLock

WAIT = 5.0


def test_readers_share_and_a_writer_waits_for_them():
    lock = SharedLock()
    inside = threading.Barrier(3)
    release = threading.Event()
    wrote = threading.Event()

    def reader():
        with lock.shared():
            inside.wait(WAIT)  # both readers are in at once
            release.wait(WAIT)

    def writer():
        with lock:
            assert lock.readers == 0
            wrote.set()

    readers = [threading.Thread(target=reader) for _ in range(2)]
    for t in readers:
        t.start()
    inside.wait(WAIT)
    w = threading.Thread(target=writer)
    w.start()
    time.sleep(0.05)
    assert not wrote.is_set()  # the writer waits while they read
    release.set()
    w.join(WAIT)
    assert wrote.is_set()
    for t in readers:
        t.join(WAIT)


def test_a_waiting_writer_goes_before_new_readers():
    lock = SharedLock()
    order: list[str] = []
    first_in = threading.Event()
    release = threading.Event()

    def first_reader():
        with lock.shared():
            first_in.set()
            release.wait(WAIT)

    def writer():
        with lock:
            order.append("writer")

    def late_reader():
        with lock.shared():
            order.append("reader")

    r1 = threading.Thread(target=first_reader)
    r1.start()
    first_in.wait(WAIT)
    w = threading.Thread(target=writer)
    w.start()
    time.sleep(0.05)  # the writer is waiting now
    r2 = threading.Thread(target=late_reader)
    r2.start()
    time.sleep(0.05)
    assert order == []  # the late reader waits behind the writer
    release.set()
    for t in (r1, w, r2):
        t.join(WAIT)
    assert order == ["writer", "reader"]


def test_writers_exclude_each_other():
    lock = SharedLock()
    active = []
    peak = []

    def writer():
        for _ in range(50):
            with lock:
                active.append(1)
                time.sleep(0.0001)  # let the others run: they must wait
                peak.append(len(active))
                active.pop()

    threads = [threading.Thread(target=writer) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT)
    assert max(peak) == 1


def test_exclusive_if_free_never_waits_and_excludes_while_held():
    lock = SharedLock()
    reading = threading.Event()
    release = threading.Event()

    def reader():
        with lock.shared():
            reading.set()
            release.wait(WAIT)

    r = threading.Thread(target=reader)
    r.start()
    reading.wait(WAIT)
    start = time.monotonic()
    with lock.exclusive_if_free() as got:
        assert not got  # a reader holds it: no wait, no lock
    assert time.monotonic() - start < 1.0
    w = threading.Thread(target=lambda: lock.__enter__() and lock.__exit__(None, None, None))
    w.start()
    time.sleep(0.05)
    release.set()  # the reader leaves, the waiting writer gets in and out
    r.join(WAIT)
    w.join(WAIT)
    entered = threading.Event()

    def late_reader():
        with lock.shared():
            entered.set()

    with lock.exclusive_if_free() as got:
        assert got
        t = threading.Thread(target=late_reader)
        t.start()
        time.sleep(0.05)
        assert not entered.is_set()  # held alone: a reader waits
    t.join(WAIT)
    assert entered.is_set()


def test_exclusive_if_free_gives_way_to_a_waiting_writer():
    lock = SharedLock()
    reading = threading.Event()
    release = threading.Event()
    wrote = threading.Event()

    def reader():
        with lock.shared():
            reading.set()
            release.wait(WAIT)

    def writer():
        with lock:
            wrote.set()

    r = threading.Thread(target=reader)
    r.start()
    reading.wait(WAIT)
    w = threading.Thread(target=writer)
    w.start()
    time.sleep(0.05)  # the writer waits for the reader
    with lock.exclusive_if_free() as got:
        assert not got
    release.set()
    r.join(WAIT)
    w.join(WAIT)
    assert wrote.is_set()
