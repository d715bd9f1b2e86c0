"""The shore's codec (picket_fed/codec.py), without Flower running: every
encoding decodes back within its bound, and what the ServerApp must refuse
(wrong shape, another architecture, an unknown encoding, NaN, a stale
round, no examples) is refused with a reason that says what was wrong.

    cd trainer/federated && python -m unittest tests/test_codec.py"""

import unittest

import numpy as np

from picket_fed import codec

LIKE = {"b.weight": np.zeros((4, 3), np.float32), "a.bias": np.zeros(5, np.float32)}
N = 17


def update(seed=0):
    return np.random.default_rng(seed).normal(size=N).astype(np.float32)


class Codec(unittest.TestCase):
    def test_layout_is_by_name(self):
        self.assertEqual([n for n, _ in codec.layout(LIKE)], ["a.bias", "b.weight"])
        w = codec.unflatten(np.arange(N, dtype=np.float32), LIKE)
        self.assertEqual(w["a.bias"].tolist(), [0, 1, 2, 3, 4])
        np.testing.assert_array_equal(codec.flatten(w), np.arange(N))

    def test_each_encoding_decodes_within_its_bound(self):
        v = update(1)
        np.testing.assert_array_equal(codec.decode(codec.encode("none", v, LIKE), LIKE), v)
        e = codec.encode("int8", v, LIKE)
        self.assertEqual((e["q"].dtype, e["scale"].shape), (np.uint8, (2,)))
        d = codec.decode(e, LIKE)
        step = np.repeat(e["scale"], [5, 12])
        self.assertTrue(np.all(np.abs(d - v) <= step / 2 + 1e-7))
        e = codec.encode("topk:0.2", v, LIKE)
        self.assertEqual(e["idx"].size, 4)
        kept = np.abs(v[e["idx"].astype(int)]).min()
        others = np.delete(np.abs(v), e["idx"].astype(int))
        self.assertTrue(np.all(others <= kept))

    def test_what_cannot_be_applied_is_refused_with_the_reason(self):
        good = {"round": 3, "num-examples": 10}
        n, u = codec.judge(good, {"delta": update()}, 3, LIKE)
        self.assertEqual(n, 10)
        cases = [
            (good, {"delta": np.zeros(N + 1, np.float32)}, "the layout needs float32[17]"),
            (good, {"delta": np.zeros(N, np.float64)}, "float32[17]"),
            (good, {"q": np.zeros(N, np.uint8), "scale": np.ones(1, np.float32)}, "float32[2]"),
            (good, {"idx": np.array([17], np.uint32), "val": np.ones(1, np.float32)}, "past the layout"),
            (good, {"weights": np.zeros(N, np.float32)}, "no known encoding"),
            (good, {"delta": np.full(N, np.nan, np.float32)}, "not finite"),
            ({"round": 2, "num-examples": 10}, {"delta": update()}, "stale: an update of round 2 in round 3"),
            ({"round": 3, "num-examples": 0}, {"delta": update()}, "not a positive count"),
            ({"num-examples": 4}, {"delta": update()}, "lack round"),
        ]
        for metrics, arrays, reason in cases:
            with self.assertRaises(codec.Refused) as e:
                codec.judge(metrics, arrays, 3, LIKE)
            self.assertIn(reason, str(e.exception))


if __name__ == "__main__":
    unittest.main()
