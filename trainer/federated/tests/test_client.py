"""The ClientApp's exchange directory (picket_fed/client.py), without Flower
running: after a round only the newest `keep-rounds` rounds' files stay,
and nothing else in the directory is touched.

    cd trainer/federated && python -m unittest tests/test_client.py"""

import tempfile
import unittest
from pathlib import Path

from picket_fed.client import prune


class Prune(unittest.TestCase):
    def test_keeps_the_newest_rounds_only(self):
        with tempfile.TemporaryDirectory() as d:
            ex = Path(d)
            for r in range(1, 7):
                (ex / f"update-{r:04d}.npz").write_bytes(b"u")
                (ex / f"reply-{r:04d}.json").write_text("{}")
            (ex / "global-0006.npz").write_bytes(b"g")
            (ex / "notes-0001.txt").write_text("not the client's")
            (ex / "update-latest.npz").write_bytes(b"not a round")
            removed = prune(ex, 6, 2)
            self.assertEqual(len(removed), 8)
            left = sorted(p.name for p in ex.iterdir())
            self.assertEqual(
                left,
                ["global-0006.npz", "notes-0001.txt", "reply-0005.json", "reply-0006.json",
                 "update-0005.npz", "update-0006.npz", "update-latest.npz"],
            )
            self.assertEqual(prune(ex, 6, 2), [])


if __name__ == "__main__":
    unittest.main()
