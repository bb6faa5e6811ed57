"""The per-location binary index (docs/htmap_reference.md §1.5) and Location, against literal ports."""

from __future__ import annotations

import math

import numpy as np
import pytest

from odoviz_server.errors import ConfError
from odoviz_server.htmap.binary_index import BinaryIndex, knn2_hamming, ratio_matches
from odoviz_server.htmap.location import Location


def rand_desc(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.integers(0, 256, (n, 32), dtype=np.uint8)


def hamming_all(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.unpackbits(q[:, None, :] ^ t[None, :, :], axis=2).sum(axis=2)


def test_knn2_is_exact_with_first_index_on_ties() -> None:
    rng = np.random.default_rng(0)
    q, t = rand_desc(rng, 50), rand_desc(rng, 300)
    t[7] = t[3]  # a tie: both at the same distance from every query
    q[0] = t[3]
    idx, dist = knn2_hamming(q, t)
    full = hamming_all(q, t)
    order = np.argsort(full, axis=1, kind="stable")[:, :2]
    np.testing.assert_array_equal(idx, order)
    np.testing.assert_array_equal(dist, np.take_along_axis(full, order, axis=1))
    assert idx[0].tolist() == [3, 7] and dist[0].tolist() == [0, 0]
    one_idx, _ = knn2_hamming(q, t[:1])  # one train row: no second neighbour
    assert (one_idx[:, 0] == 0).all() and (one_idx[:, 1] == -1).all()
    with pytest.raises(ConfError):
        knn2_hamming(q[:, :16], t)


def test_ratio_test_is_strict() -> None:
    t = np.zeros((2, 32), np.uint8)
    t[1, :5] = 0xFF  # 40 bits away from word 0
    q = np.zeros((1, 32), np.uint8)
    q[0, 0] = 0xFF  # d1 = 8 (word 0), d2 = 32 (word 1): 8 < 0.25·32 is false, < 0.26·32 true
    assert len(ratio_matches(q, t, 0.25, knn2_hamming)[0]) == 0
    assert ratio_matches(q, t, 0.26, knn2_hamming)[1].tolist() == [0]
    assert len(ratio_matches(q, t[:1], 0.8, knn2_hamming)[0]) == 0  # no second neighbour


def test_insertion_and_merges_new_words_and_freezes() -> None:
    rng = np.random.default_rng(1)
    first = rand_desc(rng, 20)
    idx = BinaryIndex()
    idx.add_image(first)
    assert idx.n_words == 20 and idx.total_images == 1
    second = np.concatenate([first[:5], rand_desc(rng, 3)])  # 5 close matches (8 bits off), 3 new
    second[:5, 0] ^= 0xFF
    idx.add_image(second)
    assert idx.n_words == 23 and idx.total_images == 2
    np.testing.assert_array_equal(idx.words[:5], first[:5] & second[:5])
    np.testing.assert_array_equal(idx.words[20:], second[5:])
    w, img, d = idx.entries()
    assert len(w) == 28 and img.tolist() == [0] * 20 + [1] * 8
    assert d[20:25].tolist() == [8] * 5 and d[25:].tolist() == [0] * 3
    assert idx.n_distinct.tolist() == [2] * 5 + [1] * 18
    words_before = idx.words.copy()
    idx.add_image(np.concatenate([first[5:8], rand_desc(rng, 4)]), update_words=False)
    np.testing.assert_array_equal(idx.words, words_before)  # frozen: entries only
    assert idx.total_images == 3 and len(idx.entries()[0]) == 31


def literal_scores(idx: BinaryIndex, matched_words: list[int], n_query: int) -> list[float]:
    """``getSimilarImages`` loop by loop: every match adds tf·idf to every entry of its word."""
    t = idx.total_images
    e_word, e_img, _ = idx.entries()
    inverted: dict[int, list[int]] = {}
    for w, i in zip(e_word.tolist(), e_img.tolist(), strict=True):
        inverted.setdefault(w, []).append(i)
    nwi: dict[int, int] = {}
    for w in matched_words:
        nwi[w] = nwi.get(w, 0) + 1
    score = [0.0] * t
    for w in matched_words:
        tfidf = nwi[w] / n_query * math.log(t / len(set(inverted[w])))
        for i in inverted[w]:
            score[i] += tfidf
    return score


def test_tfidf_closed_form_equals_the_loop_port() -> None:
    rng = np.random.default_rng(2)
    pool = rand_desc(rng, 60)
    idx = BinaryIndex()
    for _ in range(12):
        pick = pool[rng.choice(60, 25, replace=True)] ^ (rand_desc(rng, 25) & rand_desc(rng, 25) & 3)
        idx.add_image(pick)
    query = pool[rng.choice(60, 40)]
    _, words, _ = ratio_matches(query, idx.words, 0.8, knn2_hamming)
    assert len(words) > 10
    np.testing.assert_allclose(idx.search(query, 0.8), literal_scores(idx, words.tolist(), 40), atol=1e-12)
    np.testing.assert_array_equal(idx.search(np.zeros((0, 32), np.uint8), 0.8), np.zeros(12))


def test_injected_knn2_is_used() -> None:
    calls = []

    def knn2(q: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        calls.append(len(t))
        return knn2_hamming(q, t)

    idx = BinaryIndex(knn2=knn2)
    rng = np.random.default_rng(3)
    idx.add_image(rand_desc(rng, 10))
    idx.add_image(rand_desc(rng, 10))
    idx.search(rand_desc(rng, 3), 0.8)
    assert calls == [10, 20]


def test_location_running_mean_and_cap() -> None:
    rng = np.random.default_rng(4)
    g = rng.random((6, 3))
    loc = Location(0, 3, loc_max_images=4)
    changed = [loc.add(i, g[i], rand_desc(rng, 5)) for i in range(6)]
    assert changed == [True, True, True, False, False, False]  # at most loc_max_images − 1 in the mean
    np.testing.assert_allclose(loc.mean, g[:3].mean(axis=0))
    assert loc.frozen and loc.size == 6 and loc.index is not None and loc.index.total_images == 6
    assert loc.members_below(4).tolist() == [0, 1, 2, 3]
    assert loc.search(rand_desc(rng, 4), 0.8).shape == (6,)
    one = Location(1, 3, loc_max_images=1, with_index=False)
    assert one.add(9, g[0]) and not one.add(10, g[1])
    np.testing.assert_array_equal(one.mean, g[0])
    np.testing.assert_array_equal(one.search(rand_desc(rng, 4), 0.8), [0.0, 0.0])
