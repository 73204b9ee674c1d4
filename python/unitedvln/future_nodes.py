"""Reader of the `future_nodes` dataset (schemas/future_nodes.json, version 1).

On disk the dataset is a folder `ROOT/future_nodes/` of Parquet parts named
`part-SSSSS-of-NNNNN.parquet` plus `_manifest.json`. There is one row per candidate
waypoint of every step, sorted by (episode_id, step, candidate) within a part, and an
episode lies in exactly one part. `FutureNodes` gives one record per step, with the
step's candidates padded to a fixed count.
"""

from __future__ import annotations

import json
import math
import os
import re
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

DATASET = "future_nodes"
MANIFEST = "_manifest.json"
#: The schema versions this reader knows.
SCHEMA_VERSIONS = (1,)
#: Views of a rendered future panorama (the rows of `view_embeddings`).
VIEWS = 12
#: PyTorch's `ignore_index`: the target of a step none of whose candidates is the teacher.
IGNORE_INDEX = -100

_PART = re.compile(r"^part-(\d{5,})-of-(\d{5,})\.parquet$")

# Column -> (kind, nullable). Kinds: "str", "uint" (any integer type is read), "f32" (any
# float type is read as float32), "bool", "vec3" (fixed-size list of 3 floats), "vec" (a
# fixed-size list of floats, one width per dataset), "list" (a variable list of floats).
COLUMNS: Dict[str, Tuple[str, bool]] = {
    "episode_id": ("str", False),
    "scene_id": ("str", False),
    "split": ("str", False),
    "step": ("uint", False),
    "candidate": ("uint", False),
    "num_candidates": ("uint", False),
    "angle": ("f32", False),
    "distance": ("f32", False),
    "position": ("vec3", False),
    "future_heading": ("f32", False),
    "future": ("vec", False),
    "candidate_feature": ("vec", False),
    "view_embeddings": ("list", True),
    "visited": ("bool", False),
    "goal_distance": ("f32", True),
    "teacher": ("bool", False),
}

# What a record reads from a part (scene_id, split and future_heading are checked, not kept).
_READ = [
    "episode_id", "step", "candidate", "angle", "distance", "position", "future",
    "candidate_feature", "view_embeddings", "visited", "goal_distance", "teacher",
]
_INDEX = ["episode_id", "step", "candidate", "num_candidates", "split"]


class FutureNodesError(ValueError):
    """A future_nodes dataset that this reader cannot use as it is (the message says where)."""


def _type_ok(kind: str, t: pa.DataType) -> Tuple[bool, str]:
    """Whether an Arrow type fits a column kind, and the expected type in words."""
    if kind == "str":
        if pa.types.is_dictionary(t):  # a dictionary-encoded string column reads the same
            t = t.value_type
        return pa.types.is_string(t) or pa.types.is_large_string(t), "utf8"
    if kind == "uint":
        return pa.types.is_integer(t), "uint32"
    if kind == "f32":
        return pa.types.is_floating(t), "float32"
    if kind == "bool":
        return pa.types.is_boolean(t), "bool"
    if kind in ("vec3", "vec"):
        ok = pa.types.is_fixed_size_list(t) and pa.types.is_floating(t.value_type)
        return ok, "fixed_size_list<float32>" + ("[3]" if kind == "vec3" else "")
    if kind == "list":
        ok = (pa.types.is_list(t) or pa.types.is_large_list(t)) and pa.types.is_floating(t.value_type)
        return ok, "list<float32>"
    raise AssertionError(kind)


def _find(config: Any, path: Tuple[str, ...]) -> Any:
    """`config[path[0]][path[1]]...`, looked for at the top level and one level down (the
    stage may record its table as `{"fuse": {...}}` or as the table itself); None if absent."""
    candidates = [config]
    if isinstance(config, dict):
        candidates += [v for v in config.values() if isinstance(v, dict)]
    for c in candidates:
        v = c
        for k in path:
            if not isinstance(v, dict) or k not in v:
                v = None
                break
            v = v[k]
        if v is not None:
            return v
    return None


def manifest_future_width(manifest: Dict[str, Any]) -> Optional[int]:
    """The future-node width the manifest's configuration records (fuse.fusion.output), if any."""
    v = _find(manifest.get("config"), ("fusion", "output"))
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def manifest_keep_views(manifest: Dict[str, Any]) -> Optional[bool]:
    """fuse.keep_views as the manifest's configuration records it, if it does."""
    v = _find(manifest.get("config"), ("keep_views",))
    return v if isinstance(v, bool) else None


def dataset_dir(root: str) -> str:
    """The `future_nodes` folder of a pipeline output root (or the folder itself)."""
    root = os.fspath(root)
    d = os.path.join(root, DATASET)
    if os.path.isdir(d):
        return d
    if os.path.basename(os.path.normpath(root)) == DATASET and os.path.isdir(root):
        return root
    if not os.path.isdir(root):
        raise FileNotFoundError(f"{root}: no such folder (expected a pipeline output root holding {DATASET}/)")
    raise FileNotFoundError(f"{d}: no such folder (has the fuse stage run into {root}?)")


class FutureNodes:
    """The steps of a `future_nodes` dataset, one record (a dict of numpy arrays) per step.

    `root` is the pipeline output root (the folder holding `future_nodes/`) or the
    `future_nodes` folder itself. Candidates are padded to `max_candidates` (default: the
    largest `num_candidates` of the selected steps); a step with more candidates is an
    error. `split`, when given, keeps only the steps of that split.

    Opening reads the parts' footers and their key columns (episode_id, step, candidate,
    num_candidates, split) one part at a time; a record reads its part's columns once and
    keeps that one part cached, so memory is bounded by one part. Access in order (as
    iteration does) reads each part once; random access may reread parts.
    """

    def __init__(self, root: str, max_candidates: Optional[int] = None, split: Optional[str] = None):
        self.dir = dataset_dir(root)
        self.manifest = self._read_manifest()
        self.parts: List[str] = self._find_parts()
        self.future_width: int = -1
        self.feature_width: int = -1
        self.view_width: Optional[int] = None
        for p in self.parts:
            self._check_schema(p)
        mw = manifest_future_width(self.manifest)
        if mw is not None and mw != self.future_width:
            raise FutureNodesError(
                f"{self.parts[0]}: column future has width {self.future_width}, but "
                f"{os.path.join(self.dir, MANIFEST)} records fusion.output = {mw}"
            )
        self._build_index(split)
        if len(self) == 0:
            if split is None:
                raise FutureNodesError(f"{self.dir}: the parts hold no rows")
            raise FutureNodesError(
                f"{self.dir}: no steps of split {split!r} (the splits present: {', '.join(sorted(self.splits)) or 'none'})"
            )
        largest = int(self._num.max())
        if max_candidates is None:
            max_candidates = largest
        if not isinstance(max_candidates, (int, np.integer)) or isinstance(max_candidates, bool) or max_candidates < 1:
            raise ValueError(f"max_candidates must be a positive integer, not {max_candidates!r}")
        self.max_candidates = int(max_candidates)
        if largest > self.max_candidates:
            i = int(np.argmax(self._num > self.max_candidates))
            raise FutureNodesError(
                f"{self.parts[self._part[i]]}: episode {self._episode[i]!r} step {int(self._step[i])} has "
                f"{int(self._num[i])} candidates, more than max_candidates = {self.max_candidates} "
                f"(the largest in the dataset is {largest}); pass a larger max_candidates or leave it out"
            )
        self._cached: Optional[int] = None
        self._cols: Dict[str, Any] = {}

    # -- opening -------------------------------------------------------------------------

    def _read_manifest(self) -> Dict[str, Any]:
        path = os.path.join(self.dir, MANIFEST)
        if not os.path.isfile(path):
            raise FutureNodesError(f"{path}: missing (not a pipeline output, or the fuse stage has not finished a part)")
        try:
            with open(path, encoding="utf-8") as f:
                m = json.load(f)
        except (OSError, ValueError) as e:
            raise FutureNodesError(f"{path}: not a valid manifest ({e})") from e
        if not isinstance(m, dict):
            raise FutureNodesError(f"{path}: not a valid manifest (not a JSON object)")
        if m.get("dataset", DATASET) != DATASET:
            raise FutureNodesError(f"{path}: the manifest of dataset {m.get('dataset')!r}, not {DATASET!r}")
        v = m.get("schema_version")
        if v not in SCHEMA_VERSIONS:
            raise FutureNodesError(
                f"{path}: schema_version {v!r}, but this reader knows only {', '.join(map(str, SCHEMA_VERSIONS))} "
                f"(written by unitedvln {m.get('tool_version', '?')}; update the Python package)"
            )
        return m

    def _find_parts(self) -> List[str]:
        names = []
        for n in sorted(os.listdir(self.dir)):
            if n.startswith("."):
                continue  # temporaries
            mt = _PART.match(n)
            if mt:
                names.append((int(mt.group(1)), int(mt.group(2)), n))
        if not names:
            raise FutureNodesError(f"{self.dir}: no parts (part-*-of-*.parquet)")
        counts = sorted({c for _, c, _ in names})
        if len(counts) > 1:
            raise FutureNodesError(
                f"{self.dir}: parts of {len(counts)} shard counts ({', '.join(map(str, counts))}) mixed in one dataset"
            )
        listed = self.manifest.get("parts")
        for _, _, n in names:
            e = listed.get(n) if isinstance(listed, dict) else None
            if isinstance(e, dict) and isinstance(e.get("rows"), int):
                rows = pq.ParquetFile(os.path.join(self.dir, n)).metadata.num_rows
                if rows != e["rows"]:
                    raise FutureNodesError(
                        f"{os.path.join(self.dir, n)}: {rows} rows, but the manifest records {e['rows']}"
                    )
        return [os.path.join(self.dir, n) for _, _, n in names]

    def _check_schema(self, path: str) -> None:
        try:
            schema = pq.read_schema(path)
        except Exception as e:  # pyarrow raises ArrowInvalid, OSError, ...
            raise FutureNodesError(f"{path}: not a readable Parquet file ({e})") from e
        for name, (kind, _) in COLUMNS.items():
            i = schema.get_field_index(name)
            if i < 0:
                raise FutureNodesError(f"{path}: missing column {name}")
            t = schema.field(i).type
            ok, want = _type_ok(kind, t)
            if not ok:
                raise FutureNodesError(f"{path}: column {name} has type {t}, expected {want}")
            if kind == "vec3" and t.list_size != 3:
                raise FutureNodesError(f"{path}: column {name} has width {t.list_size}, expected 3")
        for name, attr in (("future", "future_width"), ("candidate_feature", "feature_width")):
            w = schema.field(name).type.list_size
            if w < 1:
                raise FutureNodesError(f"{path}: column {name} has width {w}")
            prev = getattr(self, attr)
            if prev >= 0 and w != prev:
                raise FutureNodesError(f"{path}: column {name} has width {w}, but {self.parts[0]} has {prev}")
            setattr(self, attr, w)

    def _build_index(self, split: Optional[str]) -> None:
        part_ix, starts, nums, episodes, steps = [], [], [], [], []
        seen: Dict[str, str] = {}
        self.splits = set()
        for k, path in enumerate(self.parts):
            t = pq.read_table(path, columns=_INDEX)
            n = t.num_rows
            if n == 0:
                continue
            for name in _INDEX:
                if t.column(name).null_count:
                    raise FutureNodesError(f"{path}: column {name} has nulls")
            ep = np.asarray(t.column("episode_id").to_pylist(), dtype=object)
            st = t.column("step").to_numpy().astype(np.int64)
            ca = t.column("candidate").to_numpy().astype(np.int64)
            nc = t.column("num_candidates").to_numpy().astype(np.int64)
            sp = np.asarray(t.column("split").to_pylist(), dtype=object)
            new = np.ones(n, dtype=bool)
            if n > 1:
                same_ep = ep[1:] == ep[:-1]
                new[1:] = ~(same_ep & (st[1:] == st[:-1]))
                bad = (ep[1:] < ep[:-1]) | (same_ep & (st[1:] < st[:-1]))
                bad |= ~new[1:] & (ca[1:] <= ca[:-1])
                if bad.any():
                    r = int(np.argmax(bad)) + 1
                    raise FutureNodesError(
                        f"{path}: row {r} (episode {ep[r]!r} step {st[r]} candidate {ca[r]}) is out of "
                        f"(episode_id, step, candidate) order"
                    )
            first = np.flatnonzero(new)
            size = np.diff(np.append(first, n))
            # Every candidate 0..num_candidates-1 of a step has its row.
            expect = np.arange(n) - np.repeat(first, size)
            wrong = (ca != expect) | (nc != np.repeat(nc[first], size)) | (np.repeat(size, size) != nc)
            if wrong.any():
                r = int(np.argmax(wrong))
                s = int(np.searchsorted(first, r, side="right")) - 1
                raise FutureNodesError(
                    f"{path}: episode {ep[r]!r} step {st[r]} has {size[s]} rows, candidates "
                    f"{ca[first[s]:first[s] + size[s]].tolist()} and num_candidates {nc[first[s]]}; "
                    f"expected one row per candidate 0..num_candidates-1"
                )
            for e in np.unique(ep[first]) if len(first) else ():
                if e in seen:
                    raise FutureNodesError(f"{path}: episode {e!r} is also in {seen[e]} (an episode lies in one part)")
                seen[e] = path
            ssplit = sp[first]
            self.splits.update(np.unique(ssplit).tolist())
            keep = np.ones(len(first), dtype=bool) if split is None else (ssplit == split)
            part_ix.append(np.full(int(keep.sum()), k, dtype=np.int32))
            starts.append(first[keep])
            nums.append(nc[first][keep])
            episodes.append(ep[first][keep])
            steps.append(st[first][keep])
        cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dtype=dt)  # noqa: E731
        self._part = cat(part_ix, np.int32)
        self._start = cat(starts, np.int64)
        self._num = cat(nums, np.int64)
        self._episode = cat(episodes, object)
        self._step = cat(steps, np.int64)

    # -- reading ---------------------------------------------------------------------------

    def _load(self, k: int) -> Dict[str, Any]:
        if self._cached == k:
            return self._cols
        self._cols, self._cached = {}, None  # drop the previous part before reading the next
        path = self.parts[k]
        t = pq.read_table(path, columns=_READ)
        for name in _READ:
            if not COLUMNS[name][1] and t.column(name).null_count:
                raise FutureNodesError(f"{path}: column {name} has nulls (it is not nullable)")
        n = t.num_rows

        def flat(name: str, width: int) -> np.ndarray:
            a = t.column(name).combine_chunks()
            v = a.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
            return v.reshape(n, width)

        def vec(name: str) -> np.ndarray:
            return t.column(name).to_numpy().astype(np.float32, copy=False)

        cols: Dict[str, Any] = {
            "angle": vec("angle"),
            "distance": vec("distance"),
            "position": flat("position", 3),
            "future": flat("future", self.future_width),
            "candidate_feature": flat("candidate_feature", self.feature_width),
            "visited": t.column("visited").to_numpy().astype(bool, copy=False),
            "teacher": t.column("teacher").to_numpy().astype(bool, copy=False),
            "goal_distance": pc.fill_null(pc.cast(t.column("goal_distance"), pa.float32()), math.nan)
            .to_numpy()
            .astype(np.float32, copy=False),
        }
        cols["views"] = self._views(path, t)
        self._cols, self._cached = cols, k
        return cols

    def _views(self, path: str, t: pa.Table) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(valid, offsets, values) of view_embeddings, or None when the part has none."""
        col = t.column("view_embeddings")
        if col.null_count == t.num_rows:
            return None
        a = col.combine_chunks()
        valid = ~a.is_null().to_numpy(zero_copy_only=False)
        # offsets account for the array's own offset; values is the whole backing array.
        offsets = a.offsets.to_numpy().astype(np.int64)
        values = a.values.to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
        lens = np.diff(offsets)
        real = lens[valid]
        w = self.view_width
        if w is None:
            if real[0] % VIEWS or real[0] == 0:
                r = int(np.argmax(valid))
                raise FutureNodesError(
                    f"{path}: column view_embeddings has width {real[0]} at row {r}, expected {VIEWS} views x width"
                )
            w = int(real[0]) // VIEWS
        bad = valid & (lens != VIEWS * w)
        if bad.any():
            r = int(np.argmax(bad))
            raise FutureNodesError(
                f"{path}: column view_embeddings has width {lens[r]} at row {r}, expected {VIEWS} x {w} = {VIEWS * w}"
            )
        self.view_width = w
        return valid, offsets, values

    def __len__(self) -> int:
        return len(self._part)

    def step_info(self, i: int) -> Tuple[str, int, int]:
        """(episode_id, step, num_candidates) of record i, without reading its part."""
        i = self._check_index(i)
        return str(self._episode[i]), int(self._step[i]), int(self._num[i])

    def _check_index(self, i: int) -> int:
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"FutureNodes indices are integers, not {type(i).__name__}")
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"step index {i} out of range for {n} steps")
        return int(i)

    def __getitem__(self, i: int) -> Dict[str, Any]:
        i = self._check_index(i)
        k, a, n = int(self._part[i]), int(self._start[i]), int(self._num[i])
        episode, step = str(self._episode[i]), int(self._step[i])
        cols = self._load(k)
        b, c = a + n, self.max_candidates

        def pad(x: np.ndarray) -> np.ndarray:
            out = np.zeros((c,) + x.shape[1:], dtype=x.dtype)
            out[:n] = x[a:b]
            return out

        rec: Dict[str, Any] = {
            name: pad(cols[name])
            for name in ("future", "candidate_feature", "angle", "distance", "position", "visited", "goal_distance", "teacher")
        }
        mask = np.zeros(c, dtype=bool)
        mask[:n] = True
        rec["mask"] = mask
        teachers = np.flatnonzero(cols["teacher"][a:b])
        if len(teachers) > 1:
            raise FutureNodesError(
                f"{self.parts[k]}: episode {episode!r} step {step} has {len(teachers)} teacher candidates "
                f"({teachers.tolist()}); expected at most one"
            )
        rec["target"] = np.int64(teachers[0] if len(teachers) else IGNORE_INDEX)
        rec["episode_id"] = episode
        rec["step"] = step
        views = cols["views"]
        if views is not None:
            valid, offsets, values = views
            v = valid[a:b]
            if v.any():
                if not v.all():
                    raise FutureNodesError(
                        f"{self.parts[k]}: episode {episode!r} step {step}: view_embeddings is null for candidates "
                        f"{np.flatnonzero(~v).tolist()} but not for the others"
                    )
                w = self.view_width
                ve = np.zeros((c, VIEWS, w), dtype=np.float32)
                lo, hi = int(offsets[a]), int(offsets[b])
                if hi - lo == n * VIEWS * w:  # contiguous (always, for rows of one step)
                    ve[:n] = values[lo:hi].reshape(n, VIEWS, w)
                else:
                    for j in range(n):
                        o = int(offsets[a + j])
                        ve[j] = values[o:o + VIEWS * w].reshape(VIEWS, w)
                rec["view_embeddings"] = ve
        return rec

    def __iter__(self) -> Iterator[Dict[str, Any]]:
        for i in range(len(self)):
            yield self[i]

    # DataLoader workers get a copy without the cached part.
    def __getstate__(self) -> Dict[str, Any]:
        s = dict(self.__dict__)
        s["_cached"], s["_cols"] = None, {}
        return s

    def __repr__(self) -> str:
        return (
            f"FutureNodes({self.dir!r}: {len(self)} steps in {len(self.parts)} parts, "
            f"max_candidates={self.max_candidates}, future width {self.future_width}, "
            f"candidate_feature width {self.feature_width})"
        )
