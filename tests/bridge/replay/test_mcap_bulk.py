"""The batch MCAP writer against the mcap package's Writer: the same file, byte for byte, however
the messages are batched; and readable back (CRCs checked) with the package's reader."""

from __future__ import annotations

import io

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from bridge.replay.mcap_bulk import BulkMcapWriter

SCHEMAS = [("a.Thing", "jsonschema", b'{"type": "object"}'), ("b.Other", "jsonschema", b"{}")]
TOPICS = [("/one", 1), ("/two", 2), ("/three", 1)]


def reference_file(messages, chunk_size: int) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_size)
    w.start(profile="", library="mavatt")
    for name, enc, data in SCHEMAS:
        w.register_schema(name, enc, data)
    for topic, schema in TOPICS:
        w.register_channel(topic, "json", schema)
    for cid, t, pub, seq, data in messages:
        w.add_message(cid, log_time=t, data=data, publish_time=pub, sequence=seq & 0xFFFFFFFF)
    w.finish()
    return buf.getvalue()


def bulk_file(messages, chunk_size: int, cuts: list[int]) -> bytes:
    buf = io.BytesIO()
    w = BulkMcapWriter(buf, chunk_size=chunk_size)
    for name, enc, data in SCHEMAS:
        w.register_schema(name, enc, data)
    for topic, schema in TOPICS:
        w.register_channel(topic, "json", schema)
    bounds = [0, *sorted(c % (len(messages) + 1) for c in cuts), len(messages)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        part = messages[a:b]
        w.add_messages([m[0] for m in part], [m[1] for m in part], [m[2] for m in part], [m[3] for m in part],
                       [m[4] for m in part])
    w.finish()
    return buf.getvalue()


def random_messages(seed: int, n: int) -> list[tuple]:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.integers(-3_000, 1_000_000, n))  # mostly forward, sometimes back
    return [(int(rng.integers(1, 4)), max(int(t[k]), 0), int(rng.integers(0, 2**40)), int(rng.integers(0, 2**33)),
             rng.integers(32, 127, int(rng.choice([0, 5, 90, 700, 3000]))).astype(np.uint8).tobytes())
            for k in range(n)]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 300), chunk_size=st.sampled_from([1, 200, 4096, 1 << 20]),
       cuts=st.lists(st.integers(0, 10_000), max_size=5))
def test_the_same_bytes_as_the_packages_writer_however_batched(seed, n, chunk_size, cuts) -> None:
    messages = random_messages(seed, n)
    assert bulk_file(messages, chunk_size, cuts) == reference_file(messages, chunk_size)


def test_read_back_with_crcs_checked() -> None:
    messages = random_messages(7, 2000)
    data = bulk_file(messages, 8192, [500, 501, 1999])
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    got = [(c.id, m.log_time, m.publish_time, m.sequence, m.data)
           for _, c, m in reader.iter_messages(log_time_order=False)]
    assert got == [(cid, t, pub, seq & 0xFFFFFFFF, d) for cid, t, pub, seq, d in messages]
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary.statistics.message_count == 2000 and len(summary.chunk_indexes) > 10
    ordered = [m.log_time for _, _, m in make_reader(io.BytesIO(data)).iter_messages(log_time_order=True)]
    assert ordered == sorted(m[1] for m in messages)  # the indexes find every message
