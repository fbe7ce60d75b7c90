"""SimilarityIndex: exact counts on its shortlist, recall of the exhaustive candidates, determinism, growth."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from conftest import SEABED_PAIR, real_data_fixture

import gapmap
from gapmap._mapper import similar_frames
from gapmap.features import DescriptorBank, Features, SimilarityIndex, make_extractor, make_similarity_index
from gapmap.io import read_table
from gapmap.simulate import simulate_survey

SMALL = dict(n_words=128, train_frames=15, shortlist=20, expand_top=6, recent=4)  # sized for a 60-frame survey


@real_data_fixture(SEABED_PAIR[0], scope="module")
def real_survey(tmp_path_factory):
    """Features of a 60-frame lawnmower (~30 % side overlap) over a real seabed photograph, 256x192."""
    out = tmp_path_factory.mktemp("index_survey")
    simulate_survey(out, "sidelap_scene", seed=0, n_frames=60, image_size=(256, 192), source=SEABED_PAIR[0])
    ex = make_extractor(gapmap.load_config())
    t = read_table(out / "true_pairs.csv", ["i", "j"])
    return ([ex.extract(cv2.imread(str(f))) for f in sorted((out / "images").glob("frame_*.png"))],
            {(int(i), int(j)) for i, j in zip(t["i"], t["j"])})


def _random_frames(n, k=40, seed=0, width=32):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (n // 3 + 1, k, width), dtype=np.uint8)
    out = []
    for i in range(n):  # frames in threes share descriptors (with a flipped bit): something to find
        d = base[i // 3].copy()
        d[np.arange(k), rng.integers(0, width, k)] ^= np.uint8(1 << int(rng.integers(8)))
        out.append(Features(np.zeros((k, 2)), d, True, (64, 48), 1.0))
    return out


def _online(store, feats, ratio=0.7):
    sims = []
    for k, f in enumerate(feats):
        if k >= 2:
            sims.append(store.similarity(f, ratio))
        store.add(f)
    return sims


@pytest.mark.parametrize("expand_by", ["votes", "counts"])
def test_counts_on_the_shortlist_are_the_banks_and_recall_is_high(real_survey, expand_by):
    cfg = gapmap.load_config()["search"]
    ratio, mc, mm = cfg["similarity_ratio"], cfg["similarity_max_candidates"], cfg["similarity_min_matches"]
    feats, overlapping = real_survey
    bank, ix = DescriptorBank(8), SimilarityIndex(8, **SMALL, expand_by=expand_by)
    hit = tot = hit_true = tot_true = 0
    for k, f in enumerate(feats):
        if k >= 2:
            exact, got = bank.similarity(f, ratio), ix.similarity(f, ratio)
            assert got.dtype == np.int64 and got.shape == (k,)
            short = ix.shortlist(f, ratio)
            if ix.trained and expand_by == "counts":  # the neighbours of the voted frames' best by exact count too
                votes = ix._votes(f)
                voted = np.argsort(-votes, kind="stable")[: SMALL["shortlist"]]
                first = np.union1d(voted[votes[voted] >= ix.min_votes], np.arange(k - SMALL["recent"], k))
                best = first[np.argsort(-exact[first], kind="stable")[: SMALL["expand_top"]]]
                best = best[exact[best] > 0]
                near = (best[:, None] + np.arange(-2, 3)[None]).ravel()
                assert set(near[(near >= 0) & (near < k)].tolist()) <= set(short.tolist())
            np.testing.assert_array_equal(got[short], exact[short])   # exact counts where shortlisted ...
            assert not np.delete(got, short).any()                      # ... and 0 elsewhere
            if ix.trained:
                assert k < 40 or len(short) < k - 10                    # an actual shortlist
                want = similar_frames(exact, k, mc, mm)
                found = set(similar_frames(got, k, mc, mm))
                true = {c for c in want if (c, k) in overlapping}
                hit, tot = hit + len(found & set(want)), tot + len(want)
                hit_true, tot_true = hit_true + len(found & true), tot_true + len(true)
            else:
                np.testing.assert_array_equal(got, exact)               # before the vocabulary: exhaustive
        bank.add(f)
        ix.add(f)
    assert ix.trained and tot > 100
    # Measured here: 0.81 of all (139/171), 1.00 of the true (133/133); the full-size table is benchmarks/bench_index.py. "true": of the
    # exhaustive candidates that overlap the query (the others are look-alike counts of 4-7 an index cannot find).
    assert hit / tot >= 0.7 and hit_true / tot_true >= 0.85, (hit, tot, hit_true, tot_true)


def test_deterministic_and_capacity_growth():
    feats = _random_frames(60)
    a = SimilarityIndex(2, n_words=16, train_frames=10, shortlist=5, expand_top=2, recent=2)
    b = SimilarityIndex(50, n_words=16, train_frames=10, shortlist=5, expand_top=2, recent=2)
    sa, sb = _online(a, feats), _online(b, feats)
    assert len(a) == 60 and a.capacity >= 60 and a.trained
    for x, y in zip(sa, sb):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.centres, b.centres)
    # The lists grew (more entries than their first room) and nothing was lost: every descriptor is in one list.
    assert a._fill.sum() == 60 * 40
    # A frame's copies (same third) are found: its best count is on a frame of its own group.
    q = feats[59]
    s = a.similarity(q, 0.7)
    assert s[57] > 30 and s[58] > 30


def test_edge_cases():
    ix = SimilarityIndex(1, n_words=4, train_frames=2)
    f = _random_frames(3)
    assert len(ix) == 0 and ix.similarity(f[0], 0.7).shape == (0,)
    assert ix.add(f[0]) == 0
    ref = DescriptorBank()
    ref.add(f[0])
    np.testing.assert_array_equal(ix.similarity(f[1], 0.7), ref.similarity(f[1], 0.7))
    assert ix.similarity(f[1], 0.7).shape == (1,)
    empty = Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), True, (64, 48), 1.0)
    ix.add(f[1])
    assert ix.trained
    assert ix.similarity(empty, 0.7).tolist() == [0, 0]
    assert ix.add(empty) == 2 and len(ix) == 3
    assert ix.similarity(f[2], 0.7).shape == (3,)
    # Float descriptors (SIFT): the index stays the exhaustive bank.
    rng = np.random.default_rng(1)
    fl = [Features(np.zeros((20, 2)), rng.normal(size=(20, 8)).astype(np.float32), False, (64, 48), 1.0)
          for _ in range(5)]
    ix2, bank = SimilarityIndex(2, n_words=4, train_frames=2), DescriptorBank(2)
    for x, y in zip(_online(ix2, fl), _online(bank, fl)):
        np.testing.assert_array_equal(x, y)
    assert not ix2.trained


def test_factory_follows_the_settings():
    cfg = gapmap.load_config()
    assert isinstance(make_similarity_index(cfg, 16), SimilarityIndex)  # default "auto"
    assert make_similarity_index(cfg, 16).exhaustive_below == cfg["search"]["index_exhaustive_below"]
    ex = gapmap.load_config(sets=["search.similarity_index=exhaustive"])
    assert type(make_similarity_index(ex, 16)) is DescriptorBank
    ivf = make_similarity_index(gapmap.load_config(sets=["search.similarity_index=ivf"]), 16)
    assert isinstance(ivf, SimilarityIndex) and ivf.exhaustive_below == 0
    with pytest.raises(gapmap.ConfigError):
        gapmap.load_config(sets=["search.similarity_index=faiss"])
    # "auto" below its threshold: exhaustive counts even once the vocabulary exists.
    auto = SimilarityIndex(4, n_words=8, train_frames=5, exhaustive_below=1000)
    feats = _random_frames(20)
    for x, y in zip(_online(auto, feats), _online(DescriptorBank(4), feats)):
        np.testing.assert_array_equal(x, y)
    assert auto.trained


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 40), st.integers(1, 3), st.integers(1, 12), st.integers(0, 2**32 - 1), st.booleans())
def test_nearest_centres_is_a_stable_argsort(n_rows, n_words, k, seed, few_bits):
    """The k nearest centres, nearest first, ties to the lowest index: what a stable argsort of the distances gives
    (``few_bits`` makes ties common)."""
    from gapmap.features._ivf import nearest_centres

    rng = np.random.default_rng(seed)
    L = int(rng.integers(k, 3 * k + 2))
    hi = 4 if few_bits else 2**63
    x = rng.integers(0, hi, (n_rows, n_words), dtype=np.uint64)
    centres = rng.integers(0, hi, (L, n_words), dtype=np.uint64)
    d = np.array([[sum(bin(int(a) ^ int(b)).count("1") for a, b in zip(r, c)) for c in centres] for r in x])
    want = np.argsort(d, axis=1, kind="stable")[:, :k]
    np.testing.assert_array_equal(nearest_centres(x, centres, k), want)


def _brute_votes(ix, frames, query):
    """The shortlist votes from first principles: every stored descriptor in the lists the query probes."""
    from gapmap.features._hamming import to_words
    from gapmap.features._ivf import nearest_centres

    q = np.ascontiguousarray(to_words(query.descriptors))
    probes = nearest_centres(q, ix.centres, ix.probes)
    max_d = int(ix.max_distance_frac * 64 * q.shape[1])
    words = [np.ascontiguousarray(to_words(f.descriptors)) for f in frames]
    lists = [nearest_centres(w, ix.centres, 1)[:, 0] for w in words]
    votes = np.zeros(len(frames), np.int64)
    for a in range(len(q)):
        for f, (w, lst) in enumerate(zip(words, lists)):
            near = np.isin(lst, probes[a])
            d = np.array([sum(bin(int(x) ^ int(y)).count("1") for x, y in zip(r, q[a])) for r in w[near]])
            votes[f] += bool(len(d) and (d <= max_d).any())
    return votes


def test_inverted_file_votes_equal_brute_force_across_chunk_growth():
    """The chunked lists (grown: 120 frames x 40 descriptors into 2 words, ~10 chunks a list) hold every
    descriptor in its list: the votes are those of a brute-force scan."""
    from gapmap.features._hamming import to_words
    from gapmap.features._ivf import nearest_centres, vote, vote_parallel

    feats = _random_frames(120, k=40, seed=3)
    ix = SimilarityIndex(4, n_words=2, probes=1, train_frames=5, shortlist=5, expand_top=2, recent=2)
    for f in feats[:-1]:
        ix.add(f)
    assert ix._table.shape[1] > 8 and ix._n_pool > 16  # the chunk table and the pool grew
    q = feats[-1]
    qw = np.ascontiguousarray(to_words(q.descriptors))
    got = vote(qw, nearest_centres(qw, ix.centres, ix.probes), ix._pool_words, ix._pool_owner, ix._table,
               ix._fill, len(ix), int(ix.max_distance_frac * 64 * qw.shape[1]))
    np.testing.assert_array_equal(got, _brute_votes(ix, feats[:-1], q))
    for parts in (1, 2, 3, 7):  # the threaded vote: the rows cut by scan work, each part its own counts
        par = vote_parallel(qw, nearest_centres(qw, ix.centres, ix.probes), ix._pool_words, ix._pool_owner,
                            ix._table, ix._fill, len(ix), int(ix.max_distance_frac * 64 * qw.shape[1]), parts)
        np.testing.assert_array_equal(par, got)


def test_the_threaded_vote_is_the_serial_one_in_the_shortlist(monkeypatch):
    """Above the scan threshold `shortlist` votes on every thread: the same shortlist as one thread."""
    import gapmap.features._index as index_module

    feats = _random_frames(90, k=40, seed=5)
    ix = SimilarityIndex(8, n_words=4, probes=2, train_frames=10, shortlist=6, expand_top=2, recent=2)
    for f in feats[:-1]:
        ix.add(f)
    serial = ix.shortlist(feats[-1])
    monkeypatch.setattr(index_module, "PARALLEL_SCAN", 0)
    monkeypatch.setattr(index_module.numba, "get_num_threads", lambda: 2)
    np.testing.assert_array_equal(ix.shortlist(feats[-1]), serial)


def test_max_descriptors_indexes_and_votes_with_the_strongest_only():
    """``max_descriptors``: the lists hold each frame's first (strongest) M descriptors and a query votes with
    its first M; the exact rerank still counts every descriptor (the bank's counts on the shortlist)."""
    feats = _random_frames(60, k=40, seed=7)
    ix = SimilarityIndex(8, n_words=4, probes=2, train_frames=10, shortlist=60, expand_top=0, recent=0,
                         max_descriptors=15)
    bank = DescriptorBank(8)
    for f in feats[:-1]:
        ix.add(f)
        bank.add(f)
    assert int(ix._fill.sum()) == 59 * 15
    q = feats[-1]
    strongest = Features(q.keypoints[:15], q.descriptors[:15], True, q.image_size, q.scale)
    from gapmap.features._hamming import to_words
    from gapmap.features._ivf import nearest_centres, vote

    qw = np.ascontiguousarray(to_words(strongest.descriptors))
    votes = vote(qw, nearest_centres(qw, ix.centres, ix.probes), ix._pool_words, ix._pool_owner, ix._table,
                 ix._fill, len(ix), int(ix.max_distance_frac * 64 * qw.shape[1]))
    trimmed = [Features(f.keypoints[:15], f.descriptors[:15], True, f.image_size, f.scale) for f in feats[:-1]]
    np.testing.assert_array_equal(votes, _brute_votes(ix, trimmed, strongest))
    short = ix.shortlist(q)
    np.testing.assert_array_equal(short, np.flatnonzero(votes > 0))
    np.testing.assert_array_equal(ix.similarity(q, 0.7)[short], bank.similarity(q, 0.7)[short])


def test_memory_follows_the_entries_when_one_word_takes_everything():
    """A repetitive seabed: every descriptor of every frame nearly the same, so one list holds a fifth. The
    index's memory stays about the entries' (40 B each), not n_words times the longest list."""
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (1, 32), dtype=np.uint8)
    ix = SimilarityIndex(64, n_words=256, train_frames=20)
    for i in range(400):
        d = np.repeat(base, 100, axis=0)
        d[np.arange(100), rng.integers(0, 32, 100)] ^= np.uint8(1 << int(rng.integers(8)))
        ix.add(Features(np.zeros((100, 2)), d, True, (64, 48), 1.0))
    entries = int(ix._fill.sum())
    assert entries == 400 * 100 and ix._fill.max() > 0.2 * entries  # one word holds a fifth of everything
    assert ix.memory_bytes() < 4 * 40 * entries + 256 * 64 * 40  # 2x doubling slack, centres, tables


def test_min_votes_leaves_frames_with_fewer_votes_out_of_the_shortlist():
    """``min_votes``: a frame voted for by fewer query descriptors is reranked only as a neighbour or a recent
    frame; with ``expand_top = recent = 0`` the shortlist is exactly the frames with enough votes."""
    from gapmap.features._hamming import to_words
    from gapmap.features._ivf import nearest_centres, vote

    feats = _random_frames(60, k=40, seed=11)
    ix = SimilarityIndex(8, n_words=4, probes=2, train_frames=10, shortlist=60, expand_top=0, recent=0,
                         min_votes=3)
    for f in feats[:-1]:
        ix.add(f)
    # a query sharing 1 descriptor with frames 0-2, 2 with frames 9-11 and 5 with frames 18-20 (frames in threes
    # share theirs)
    d = np.concatenate([feats[0].descriptors[:1], feats[10].descriptors[:2], feats[20].descriptors[:5]])
    q = Features(np.zeros((len(d), 2)), d, True, (64, 48), 1.0)
    qw = np.ascontiguousarray(to_words(d))
    votes = vote(qw, nearest_centres(qw, ix.centres, ix.probes), ix._pool_words, ix._pool_owner, ix._table,
                 ix._fill, len(ix), int(ix.max_distance_frac * 64 * qw.shape[1]))
    np.testing.assert_array_equal(np.flatnonzero(votes), [0, 1, 2, 9, 10, 11, 18, 19, 20])
    np.testing.assert_array_equal(ix.shortlist(q), [18, 19, 20])
