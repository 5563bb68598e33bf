"""The segment cache, the assembly pool and the chunked stream (issue 13): real tlogs, real files."""

from __future__ import annotations

import dataclasses

import mavgen
import numpy as np
import pytest

from mdk_mav.config import Config
from mdk_mav.state import pool
from mdk_mav.state.cache import SegmentCache, content_hash, entry_key
from mdk_mav.state.logs import assemble_log
from mdk_mav.training import dataset


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    return [mavgen.sample_flight(d / f"f{i}.tlog", duration_s=12, rate_hz=20, seed=i) for i in range(3)]


def test_key_follows_content_and_state_config_not_the_name(flights, tmp_path):
    scfg = Config().state
    copy = tmp_path / "renamed.tlog"
    copy.write_bytes(flights[0].read_bytes())
    assert content_hash(copy) == content_hash(flights[0])
    assert content_hash(flights[1]) != content_hash(flights[0])
    k = entry_key(content_hash(flights[0]), scfg)
    assert k == entry_key(content_hash(copy), scfg)
    assert k != entry_key(content_hash(flights[0]), dataclasses.replace(scfg, gap_s=2.0))
    assert k != entry_key(content_hash(flights[0]), dataclasses.replace(scfg, rate_hz=10.0))


def test_cached_series_is_the_parsed_series(flights, tmp_path):
    scfg = Config().state
    cache = SegmentCache(tmp_path)
    s = assemble_log(flights[0], scfg)
    key = entry_key(content_hash(flights[0]), scfg)
    e = cache.put(key, s)
    back = cache.load(key)
    assert back.rate_hz == s.rate_hz and back.position_source == s.position_source
    assert len(back.segments) == len(s.segments) == len(e.lengths)
    for a, b in zip(back.segments, s.segments, strict=True):
        assert np.array_equal(a.t, b.t) and np.array_equal(a.X, b.X)
    assert np.array_equal(e.load_X(0), s.segments[0].X)
    assert not list(tmp_path.rglob("*.tmp"))  # atomic write left no temporary behind


def test_second_run_skips_parsing_and_a_corrupt_entry_is_reparsed(flights, tmp_path, capsys):
    scfg = Config().state
    cache = SegmentCache(tmp_path)
    first = pool.assemble_many(flights, scfg, cache, jobs=1, progress=False)
    assert (first.parsed, first.hits) == (3, 0)
    again = pool.assemble_many(flights, scfg, cache, jobs=1, progress=False)
    assert (again.parsed, again.hits) == (0, 3)
    assert [e.key for e in again.entries] == [e.key for e in first.entries]
    victim = first.entries[1].path
    victim.write_bytes(victim.read_bytes()[:100])  # torn by a crash of something else, say
    third = pool.assemble_many(flights, scfg, cache, jobs=1, progress=False)
    assert (third.parsed, third.hits) == (1, 2)
    assert "cache_entry_corrupt" in capsys.readouterr().err
    assert np.array_equal(third.entries[1].load_X(0), first.entries[1].load_X(0))


def test_a_bad_log_is_skipped_with_a_warning_naming_it(flights, tmp_path, capsys):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(b"\x00" * 5000)
    got = pool.assemble_many([junk, *flights[:2]], Config().state, SegmentCache(tmp_path / "c"), jobs=1,
                             progress=False)
    assert len(got.entries) == 2 and [p for p, _ in got.skipped] == [str(junk)]
    err = capsys.readouterr().err
    assert "log_skipped" in err and "junk.tlog" in err


def test_the_pool_gives_what_one_process_gives(flights, tmp_path):
    """Spawned workers, all logs on the first log's grid rate, in input order."""
    scfg = dataclasses.replace(Config().state, rate_hz="auto")
    one = pool.assemble_many(flights, scfg, SegmentCache(tmp_path / "a"), jobs=1, progress=False)
    many = pool.assemble_many(flights, scfg, SegmentCache(tmp_path / "b"), jobs=2, progress=False)
    assert [e.key for e in many.entries] == [e.key for e in one.entries]
    assert {e.rate_hz for e in many.entries} == {one.rate_hz}
    for a, b in zip(one.entries, many.entries, strict=True):
        assert np.array_equal(a.load_X(0), b.load_X(0))


def test_pieces_cover_every_window_once_across_cuts():
    from mdk_mav.state.cache import Entry

    e = Entry("k", None, "s", 20.0, "local", (25, 7), 10)
    ps = dataset.pieces(dataset.whole([e]), max_len=10, overlap=3)
    assert [(p.seg, p.start, p.stop) for p in ps] == [(0, 0, 10), (0, 7, 17), (0, 14, 24), (0, 21, 25),
                                                      (1, 0, 7)]
    tr, va = dataset.split_by_time([dataset.Piece(0, 0, 10, 30)], 0.15)
    assert (tr[0].start, tr[0].stop, va[0].start, va[0].stop) == (10, 27, 27, 30)  # round(20*0.85)=17


def test_chunks_are_bounded_mixed_across_flights_and_reshuffled_per_epoch():
    ps = [dataset.Piece(e, 0, 0, 100) for e in range(10)]
    assert dataset.chunks(ps, 5000, seed=0, epoch=3) == [ps]  # fits: one chunk, input order
    c0 = dataset.chunks(ps, 300, seed=0, epoch=0)
    c1 = dataset.chunks(ps, 300, seed=0, epoch=1)
    assert all(sum(p.n for p in c) <= 300 for c in c0)
    assert sorted(p for c in c0 for p in c) == ps  # every piece once
    assert c0 != c1 and c0 == dataset.chunks(ps, 300, seed=0, epoch=0)
    assert all(c == sorted(c) for c in c0)
    for tag in (-1, -2):  # the sample and the validation order use epochs of their own
        assert sorted(p for c in dataset.chunks(ps, 300, seed=0, epoch=tag) for p in c) == ps


def test_rank_rows_are_disjoint_and_equal_in_number():
    perm = np.array([5, 3, 9, 1, 7, 2, 8])
    a, b = dataset.rank_rows(perm, 0, 2), dataset.rank_rows(perm, 1, 2)
    assert list(a) == [5, 9, 7] and list(b) == [3, 1, 2]
    assert list(dataset.rank_rows(perm, 0, 1)) == list(perm)
