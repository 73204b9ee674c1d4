"""Tests of unitedvln.FutureNodes and unitedvln.torch (plain unittest; pytest runs them too).

The synthetic datasets follow schemas/future_nodes.json. With UNITEDVLN_FUTURE_NODES_ROOT
set, RealOutputTest also checks every record of that pipeline output.
With UNITEDVLN_REQUIRE_TORCH=1, a missing torch fails the torch tests instead of skipping them.
"""

import json
import math
import os
import pickle
import shutil
import tempfile
import unittest

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import unitedvln
from unitedvln import FutureNodes, FutureNodesError

try:
    import torch  # noqa: F401

    HAVE_TORCH = True
except ImportError:
    HAVE_TORCH = False
if not HAVE_TORCH and os.environ.get("UNITEDVLN_REQUIRE_TORCH") == "1":
    raise ImportError("UNITEDVLN_REQUIRE_TORCH=1 but this python has no torch")

F = 6  # future width
E = 4  # candidate_feature width
VIEWS = 12


def schema(view_type=None, position_size=3, future_width=F):
    t = pa.float32()
    return pa.schema(
        [
            pa.field("episode_id", pa.utf8(), nullable=False),
            pa.field("scene_id", pa.utf8(), nullable=False),
            pa.field("split", pa.utf8(), nullable=False),
            pa.field("step", pa.uint32(), nullable=False),
            pa.field("candidate", pa.uint32(), nullable=False),
            pa.field("num_candidates", pa.uint32(), nullable=False),
            pa.field("angle", t, nullable=False),
            pa.field("distance", t, nullable=False),
            pa.field("position", pa.list_(t, position_size), nullable=False),
            pa.field("future_heading", t, nullable=False),
            pa.field("future", pa.list_(t, future_width), nullable=False),
            pa.field("candidate_feature", pa.list_(t, E), nullable=False),
            pa.field("view_embeddings", view_type or pa.list_(t), nullable=True),
            pa.field("visited", pa.bool_(), nullable=False),
            pa.field("goal_distance", t, nullable=True),
            pa.field("teacher", pa.bool_(), nullable=False),
        ]
    )


# (episode_id, split, [num_candidates per step]); parts: episodes 0-1 in part 0, 2-3 in part 1.
EPISODES = [
    ("ep-a", "train", [1, 5, 3]),
    ("ep-b", "train", [2, 4]),
    ("ep-c", "val_seen", [5, 2]),  # step 0: no path to the goal, no teacher
    ("ep-d", "train", [3]),
]
PARTS = [[0, 1], [2, 3]]
NO_TEACHER = ("ep-c", 0)


def value(e, s, c, k):
    """A value that tells episode, step, candidate and element apart."""
    return np.float32(e * 1000 + s * 100 + c * 10 + k * 0.5 + 0.25)


def episode_rows(e, keep_views):
    """The rows of episode e, and per step the expected record contents."""
    eid, split, counts = EPISODES[e]
    rows, steps = [], []
    for s, n in enumerate(counts):
        none = (eid, s) == NO_TEACHER
        goal = [None if none else float(10 + ((c * 7 + s * 3 + e) % 5)) for c in range(n)]
        teacher = -100 if none else int(np.argmin(goal))
        for c in range(n):
            rows.append(
                {
                    "episode_id": eid,
                    "scene_id": f"scene-{e % 2}",
                    "split": split,
                    "step": s,
                    "candidate": c,
                    "num_candidates": n,
                    "angle": 0.1 * c - 0.2,
                    "distance": 1.0 + c,
                    "position": [float(e), float(s), float(c)],
                    "future_heading": 0.5,
                    "future": [value(e, s, c, k) for k in range(F)],
                    "candidate_feature": [-value(e, s, c, k) for k in range(E)],
                    "view_embeddings": [value(e, s, c, k) + v for v in range(VIEWS) for k in range(F)]
                    if keep_views
                    else None,
                    "visited": c % 2 == 1,
                    "goal_distance": goal[c],
                    "teacher": c == teacher,
                }
            )
        steps.append({"episode_id": eid, "step": s, "n": n, "target": teacher, "e": e, "split": split, "goal": goal})
    return rows, steps


def write_dataset(root, keep_views=False, schema_version=1, parts=PARTS, compression="snappy", sch=None, rows_hook=None):
    """Writes ROOT/future_nodes/ as the pipeline does; returns the expected steps in order."""
    d = os.path.join(root, "future_nodes")
    os.makedirs(d, exist_ok=True)
    expected, entries = [], {}
    for k, eps in enumerate(parts):
        rows = []
        for e in eps:
            r, s = episode_rows(e, keep_views)
            rows += r
            expected += s
        if rows_hook:
            rows = rows_hook(k, rows)
        sc = sch(k) if sch else schema()
        table = pa.Table.from_pylist(rows, schema=sc)
        name = f"part-{k:05d}-of-{len(parts):05d}.parquet"
        pq.write_table(table, os.path.join(d, name), compression=compression)
        entries[name] = {"shard": k, "shards": len(parts), "config_hash": "x", "input_fingerprint": "y",
                         "rows": len(rows), "bytes": 0, "sha256": "0" * 64, "stats": {}}
    manifest = {
        "dataset": "future_nodes",
        "stage": "fuse",
        "schema_version": schema_version,
        "tool_version": "0.0.0-test",
        "shards": len(parts),
        "config": {"fusion": {"output": F}, "keep_views": keep_views, "heading_jitter": 0.0},
        "inputs": ["trajectories", "splat_views"],
        "parts": entries,
    }
    with open(os.path.join(d, "_manifest.json"), "w") as f:
        json.dump(manifest, f)
    # A stale temporary the reader must ignore.
    with open(os.path.join(d, ".part-00000-of-00002.parquet.tmp"), "wb") as f:
        f.write(b"not parquet")
    return expected


class Synthetic(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.mkdtemp(prefix="unitedvln-test-")
        self.addCleanup(shutil.rmtree, self.tmp)

    def root(self, name="out", **kw):
        r = os.path.join(self.tmp, name)
        return r, write_dataset(r, **kw)


class ReadTest(Synthetic):
    def check_record(self, rec, exp, c, keep_views):
        n, e, s = exp["n"], exp["e"], exp["step"]
        self.assertEqual(rec["episode_id"], exp["episode_id"])
        self.assertEqual(rec["step"], s)
        self.assertIsInstance(rec["step"], int)
        shapes = {
            "future": ((c, F), np.float32),
            "candidate_feature": ((c, E), np.float32),
            "angle": ((c,), np.float32),
            "distance": ((c,), np.float32),
            "position": ((c, 3), np.float32),
            "visited": ((c,), np.bool_),
            "goal_distance": ((c,), np.float32),
            "teacher": ((c,), np.bool_),
            "mask": ((c,), np.bool_),
        }
        for k, (shape, dt) in shapes.items():
            self.assertEqual(rec[k].shape, shape, k)
            self.assertEqual(rec[k].dtype, dt, k)
        self.assertEqual(rec["target"].dtype, np.int64)
        self.assertEqual(rec["target"].shape, ())
        self.assertEqual(int(rec["target"]), exp["target"])
        # Mask and padding.
        self.assertEqual(rec["mask"].tolist(), [True] * n + [False] * (c - n))
        for k in ("future", "candidate_feature", "angle", "distance", "position", "goal_distance"):
            self.assertTrue((rec[k][n:] == 0).all(), k)
        self.assertFalse(rec["visited"][n:].any())
        self.assertFalse(rec["teacher"][n:].any())
        # Values of the real candidates.
        want = np.array([[value(e, s, j, k) for k in range(F)] for j in range(n)], np.float32)
        np.testing.assert_array_equal(rec["future"][:n], want)
        np.testing.assert_array_equal(rec["candidate_feature"][:n], -want[:, :E])
        np.testing.assert_array_equal(rec["position"][:n], [[e, s, j] for j in range(n)])
        np.testing.assert_allclose(rec["angle"][:n], [0.1 * j - 0.2 for j in range(n)], rtol=1e-6)
        self.assertEqual(rec["visited"][:n].tolist(), [j % 2 == 1 for j in range(n)])
        for j, g in enumerate(exp["goal"]):
            if g is None:
                self.assertTrue(math.isnan(rec["goal_distance"][j]))
            else:
                self.assertEqual(rec["goal_distance"][j], g)
        if exp["target"] >= 0:
            self.assertEqual(np.flatnonzero(rec["teacher"]).tolist(), [exp["target"]])
        else:
            self.assertFalse(rec["teacher"].any())
        if keep_views:
            ve = rec["view_embeddings"]
            self.assertEqual(ve.shape, (c, VIEWS, F))
            self.assertEqual(ve.dtype, np.float32)
            np.testing.assert_array_equal(ve[:n], want[:, None, :] + np.arange(VIEWS, dtype=np.float32)[None, :, None])
            self.assertTrue((ve[n:] == 0).all())
        else:
            self.assertNotIn("view_embeddings", rec)

    def test_records_without_views(self):
        root, expected = self.root()
        ds = FutureNodes(root)
        self.assertEqual(len(ds), len(expected))
        self.assertEqual(len(ds), 8)
        self.assertEqual(ds.max_candidates, 5)
        self.assertEqual((ds.future_width, ds.feature_width), (F, E))
        recs = list(ds)
        self.assertEqual(len(recs), len(expected))
        for rec, exp in zip(recs, expected):
            self.check_record(rec, exp, 5, keep_views=False)

    def test_records_with_views_zstd(self):
        root, expected = self.root(keep_views=True, compression="zstd")
        ds = FutureNodes(root)
        self.assertEqual(ds.view_width, None)  # not known before a part is read
        for i, exp in enumerate(expected):
            self.check_record(ds[i], exp, 5, keep_views=True)
        self.assertEqual(ds.view_width, F)

    def test_no_teacher_step(self):
        root, expected = self.root()
        ds = FutureNodes(root)
        i = [j for j, x in enumerate(expected) if (x["episode_id"], x["step"]) == NO_TEACHER][0]
        rec = ds[i]
        self.assertEqual(int(rec["target"]), -100)
        self.assertEqual(int(rec["target"]), unitedvln.IGNORE_INDEX)
        self.assertTrue(np.isnan(rec["goal_distance"][: expected[i]["n"]]).all())
        self.assertFalse(np.isnan(rec["goal_distance"][expected[i]["n"]:]).any())  # padding is 0, not NaN

    def test_dataset_folder_itself_and_random_access(self):
        root, expected = self.root()
        ds = FutureNodes(os.path.join(root, "future_nodes"))
        self.assertEqual(len(ds), len(expected))
        for i in [7, 0, 5, 2, -1, -8]:
            exp = expected[i]
            self.check_record(ds[i], exp, 5, keep_views=False)
        self.assertEqual(ds.step_info(1), ("ep-a", 1, 5))
        with self.assertRaises(IndexError):
            ds[8]
        with self.assertRaises(IndexError):
            ds[-9]

    def test_larger_max_candidates_pads(self):
        root, expected = self.root(keep_views=True)
        ds = FutureNodes(root, max_candidates=8)
        for rec, exp in zip(ds, expected):
            self.check_record(rec, exp, 8, keep_views=True)

    def test_too_small_max_candidates_is_an_error(self):
        root, _ = self.root()
        with self.assertRaises(FutureNodesError) as cm:
            FutureNodes(root, max_candidates=4)
        msg = str(cm.exception)
        self.assertIn("'ep-a' step 1", msg)
        self.assertIn("5 candidates", msg)
        self.assertIn("max_candidates = 4", msg)
        with self.assertRaises(ValueError):
            FutureNodes(root, max_candidates=0)

    def test_split(self):
        root, expected = self.root()
        ds = FutureNodes(root, split="val_seen")
        self.assertEqual([ds.step_info(i)[:2] for i in range(len(ds))], [("ep-c", 0), ("ep-c", 1)])
        self.assertEqual(ds[1]["episode_id"], "ep-c")
        train = FutureNodes(root, split="train")
        self.assertEqual(len(train), 6)
        self.assertEqual(train.max_candidates, 5)
        with self.assertRaises(FutureNodesError) as cm:
            FutureNodes(root, split="test")
        self.assertIn("train, val_seen", str(cm.exception))

    def test_dictionary_encoded_strings(self):
        def sch(k):
            s = schema()
            for name in ("episode_id", "split"):
                s = s.set(s.get_field_index(name), pa.field(name, pa.dictionary(pa.int32(), pa.utf8()), nullable=False))
            return s

        root, expected = self.root(sch=sch)
        ds = FutureNodes(root, split="train")
        self.assertEqual(len(ds), 6)
        self.check_record(ds[0], expected[0], 5, keep_views=False)

    def test_pickles_without_the_cached_part(self):
        root, expected = self.root()
        ds = FutureNodes(root)
        ds[0]
        self.assertEqual(ds._cached, 0)
        copy = pickle.loads(pickle.dumps(ds))
        self.assertIsNone(copy._cached)
        self.check_record(copy[3], expected[3], 5, keep_views=False)

    def test_one_part_cached(self):
        root, _ = self.root()
        ds = FutureNodes(root)
        ds[0]
        self.assertEqual(ds._cached, 0)
        ds[len(ds) - 1]
        self.assertEqual(ds._cached, 1)


class ErrorTest(Synthetic):
    def assertError(self, root, *parts, exc=FutureNodesError):
        with self.assertRaises(exc) as cm:
            FutureNodes(root)
        for p in parts:
            self.assertIn(p, str(cm.exception))
        return str(cm.exception)

    def part(self, root, k=0):
        return os.path.join(root, "future_nodes", f"part-{k:05d}-of-00002.parquet")

    def test_missing_folder(self):
        missing = os.path.join(self.tmp, "nowhere")
        self.assertError(missing, missing, exc=FileNotFoundError)
        os.makedirs(os.path.join(self.tmp, "empty_root"))
        self.assertError(os.path.join(self.tmp, "empty_root"), os.path.join(self.tmp, "empty_root", "future_nodes"),
                         exc=FileNotFoundError)

    def test_missing_manifest(self):
        root, _ = self.root()
        os.remove(os.path.join(root, "future_nodes", "_manifest.json"))
        self.assertError(root, "_manifest.json", "missing")

    def test_unknown_schema_version(self):
        root, _ = self.root(schema_version=2)
        self.assertError(root, "_manifest.json", "schema_version 2")

    def test_no_parts(self):
        root, _ = self.root()
        d = os.path.join(root, "future_nodes")
        for n in os.listdir(d):
            if n.startswith("part-"):
                os.remove(os.path.join(d, n))
        self.assertError(root, d, "no parts")

    def test_missing_column(self):
        def sch(k):
            s = schema()
            return s.remove(s.get_field_index("teacher")) if k == 1 else s

        root, _ = self.root(sch=sch)
        self.assertError(root, self.part(root, 1), "missing column teacher")

    def test_wrong_type(self):
        def sch(k):
            s = schema()
            i = s.get_field_index("future")
            return s.set(i, pa.field("future", pa.list_(pa.float32()), nullable=False))

        root, _ = self.root(sch=sch)
        self.assertError(root, self.part(root, 0), "column future", "fixed_size_list")

    def test_wrong_position_width(self):
        def hook(k, rows):
            for r in rows:
                r["position"] = r["position"][:2]
            return rows

        root, _ = self.root(sch=lambda k: schema(position_size=2), rows_hook=hook)
        self.assertError(root, self.part(root, 0), "column position has width 2, expected 3")

    def test_future_width_differs_between_parts(self):
        def hook(k, rows):
            if k == 1:
                for r in rows:
                    r["future"] = r["future"] + [0.0]
            return rows

        root, _ = self.root(sch=lambda k: schema(future_width=F + 1 if k == 1 else F), rows_hook=hook)
        self.assertError(root, self.part(root, 1), "column future has width 7", "has 6")

    def test_future_width_differs_from_manifest(self):
        root, _ = self.root()
        p = os.path.join(root, "future_nodes", "_manifest.json")
        with open(p) as f:
            m = json.load(f)
        m["config"] = {"fuse": {"fusion": {"output": 512}}}
        with open(p, "w") as f:
            json.dump(m, f)
        self.assertError(root, "column future has width 6", "fusion.output = 512")

    def test_wrong_view_embeddings_width(self):
        def hook(k, rows):
            if k == 1:
                rows[3]["view_embeddings"] = rows[3]["view_embeddings"][:-1]
            return rows

        root, _ = self.root(keep_views=True, rows_hook=hook)
        ds = FutureNodes(root)
        ds[0]
        with self.assertRaises(FutureNodesError) as cm:
            ds[len(ds) - 1]
        self.assertIn(self.part(root, 1), str(cm.exception))
        self.assertIn("column view_embeddings has width 71 at row 3", str(cm.exception))

    def test_missing_candidate_row(self):
        def hook(k, rows):
            return [r for r in rows if not (r["episode_id"] == "ep-b" and r["step"] == 1 and r["candidate"] == 2)]

        root, _ = self.root(rows_hook=hook)
        self.assertError(root, self.part(root, 0), "episode 'ep-b' step 1 has 3 rows")

    def test_unsorted(self):
        root, _ = self.root(rows_hook=lambda k, rows: rows[::-1] if k == 0 else rows)
        self.assertError(root, self.part(root, 0), "out of (episode_id, step, candidate) order")

    def test_episode_in_two_parts(self):
        root, _ = self.root(parts=[[0, 1], [1, 2]])
        self.assertError(root, "episode 'ep-b' is also in")

    def test_two_teachers(self):
        def hook(k, rows):
            for r in rows:
                if r["episode_id"] == "ep-a" and r["step"] == 1:
                    r["teacher"] = r["candidate"] in (1, 3)
            return rows

        root, _ = self.root(rows_hook=hook)
        ds = FutureNodes(root)
        with self.assertRaises(FutureNodesError) as cm:
            ds[1]
        self.assertIn("episode 'ep-a' step 1 has 2 teacher candidates", str(cm.exception))

    def test_rows_differ_from_manifest(self):
        root, _ = self.root()
        p = os.path.join(root, "future_nodes", "_manifest.json")
        with open(p) as f:
            m = json.load(f)
        m["parts"]["part-00001-of-00002.parquet"]["rows"] += 1
        with open(p, "w") as f:
            json.dump(m, f)
        self.assertError(root, self.part(root, 1), "but the manifest records")


TORCH_SKIP = "torch is not installed (pip install torch to run the torch tests)"


@unittest.skipUnless(HAVE_TORCH, TORCH_SKIP)
class TorchTest(Synthetic):
    def test_dataset_and_collate(self):
        import torch

        from unitedvln.torch import FutureNodesDataset, collate

        root, expected = self.root(keep_views=True)
        ds = FutureNodesDataset(root)
        self.assertIsInstance(ds, torch.utils.data.Dataset)
        self.assertEqual(len(ds), len(expected))
        rec = ds[1]
        self.assertEqual(rec["future"].dtype, torch.float32)
        self.assertEqual(tuple(rec["future"].shape), (5, F))
        self.assertEqual(rec["mask"].dtype, torch.bool)
        self.assertEqual(rec["target"].dtype, torch.int64)
        self.assertEqual(rec["target"].dim(), 0)
        self.assertEqual(rec["episode_id"], "ep-a")

        loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=collate)
        seen = 0
        for batch in loader:
            b = len(batch["episode_id"])
            self.assertEqual(tuple(batch["future"].shape), (b, 5, F))
            self.assertEqual(tuple(batch["view_embeddings"].shape), (b, 5, VIEWS, F))
            self.assertEqual(tuple(batch["mask"].shape), (b, 5))
            self.assertEqual(batch["target"].dtype, torch.int64)
            self.assertEqual(tuple(batch["target"].shape), (b,))
            self.assertEqual(batch["step"].tolist(), [x["step"] for x in expected[seen:seen + b]])
            self.assertEqual(batch["mask"].sum(1).tolist(), [x["n"] for x in expected[seen:seen + b]])
            self.assertEqual(batch["target"].tolist(), [x["target"] for x in expected[seen:seen + b]])
            self.assertEqual(batch["episode_id"], [x["episode_id"] for x in expected[seen:seen + b]])
            # The target indexes the teacher; -100 is ignored by cross_entropy.
            logits = torch.zeros(b, 5).masked_fill(~batch["mask"], float("-inf"))
            torch.nn.functional.cross_entropy(logits, batch["target"])
            seen += b
        self.assertEqual(seen, len(expected))

    def test_workers_and_shuffle(self):
        import torch

        from unitedvln.torch import FutureNodesDataset, collate

        root, expected = self.root()
        loader = torch.utils.data.DataLoader(
            FutureNodesDataset(root, max_candidates=6), batch_size=4, shuffle=True, num_workers=2, collate_fn=collate
        )
        got = sorted((e, int(s)) for batch in loader for e, s in zip(batch["episode_id"], batch["step"]))
        self.assertEqual(got, sorted((x["episode_id"], x["step"]) for x in expected))

    def test_collate_refuses_mixed_records(self):
        from unitedvln.torch import FutureNodesDataset, collate

        r1, _ = self.root("a")
        r2, _ = self.root("b", keep_views=True)
        with self.assertRaises(ValueError) as cm:
            collate([FutureNodesDataset(r1)[0], FutureNodesDataset(r2)[0]])
        self.assertIn("view_embeddings", str(cm.exception))
        with self.assertRaises(ValueError) as cm:
            collate([FutureNodesDataset(r1)[0], FutureNodesDataset(r1, max_candidates=7)[0]])
        self.assertIn("max_candidates", str(cm.exception))


REAL = os.environ.get("UNITEDVLN_FUTURE_NODES_ROOT")


@unittest.skipUnless(REAL, "UNITEDVLN_FUTURE_NODES_ROOT is not set (a pipeline output root to check)")
class RealOutputTest(unittest.TestCase):
    """Every record of a real pipeline output, against its parts read independently."""

    def test_every_record(self):
        ds = FutureNodes(REAL)
        m = ds.manifest
        width = unitedvln.future_nodes.manifest_future_width(m)
        keep = unitedvln.future_nodes.manifest_keep_views(m)
        if width is not None:
            self.assertEqual(ds.future_width, width)
        # num_candidates per (episode, step), straight from the parts.
        counts = {}
        for p in ds.parts:
            t = pq.read_table(p, columns=["episode_id", "step", "num_candidates"])
            for e, s, n in zip(*(t.column(c).to_pylist() for c in ("episode_id", "step", "num_candidates"))):
                counts[(e, s)] = n
        self.assertEqual(len(ds), len(counts))
        self.assertGreater(len(ds), 0)
        c = ds.max_candidates
        self.assertEqual(c, max(counts.values()))
        rows = sum(counts.values())
        self.assertEqual(rows, sum(pq.ParquetFile(p).metadata.num_rows for p in ds.parts))
        seen = set()
        for rec in ds:
            key = (rec["episode_id"], rec["step"])
            where = f"episode {key[0]!r} step {key[1]}"
            self.assertNotIn(key, seen, where)
            seen.add(key)
            n = counts[key]
            self.assertEqual(int(rec["mask"].sum()), n, where)
            self.assertEqual(rec["mask"].tolist(), [True] * n + [False] * (c - n), where)
            self.assertEqual(rec["future"].shape, (c, ds.future_width), where)
            self.assertEqual(rec["candidate_feature"].shape, (c, ds.feature_width), where)
            self.assertEqual(rec["position"].shape, (c, 3), where)
            for k in ("future", "candidate_feature", "angle", "distance", "position"):
                self.assertTrue(np.isfinite(rec[k][:n]).all(), f"{where}: {k} not finite")
            g = rec["goal_distance"][:n]
            finite = np.isfinite(g)
            teachers = np.flatnonzero(rec["teacher"])
            if finite.any():
                self.assertEqual(len(teachers), 1, f"{where}: {len(teachers)} teachers, goal_distance {g.tolist()}")
                self.assertEqual(int(rec["target"]), int(teachers[0]), where)
                # The smallest goal distance, ties to the lowest index.
                self.assertEqual(int(teachers[0]), int(np.flatnonzero(g == g[finite].min())[0]), where)
            else:
                self.assertEqual(len(teachers), 0, where)
                self.assertEqual(int(rec["target"]), -100, where)
            if keep is not None:
                self.assertEqual("view_embeddings" in rec, keep, where)
            if "view_embeddings" in rec:
                self.assertEqual(rec["view_embeddings"].shape, (c, VIEWS, ds.view_width), where)
        self.assertEqual(seen, set(counts))


if __name__ == "__main__":
    unittest.main()
