"""The three fuzzers of the hardening issue, shared by tests/test_hardening.py and
benchmarks/bench_fuzz.py: the decoded-frame cache (:func:`fuzz_cache`), shards and their merge
(:func:`fuzz_shards`) and continuous labels (:func:`fuzz_labels`).

Each runs ``rounds`` random inputs and returns a :class:`Tally`: per input one outcome, a
correct result, one ``CapError`` line, or a failure (another exception, a wrong result
returned as a success, a hang past the deadline, a file changed or left where it must not be,
a sound input refused), counted per kind of damage."""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
import subprocess
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from hardening_inputs import CENSORED, MASK, VALUE, Deadline, Hang, corrupt_cache, label_columns, relabel
from shard_damage import HARMLESS, OUT_NAME, damage_round

from cap_torch.errors import CapError

REPO = Path(__file__).resolve().parent.parent
OUTCOMES = ("correct", "one line", "failure")


@dataclass
class Tally:
    """Outcomes of one fuzzer's inputs, in all and per kind of damage (an input with several
    damages counts in the row of each)."""

    name: str
    total: Counter = field(default_factory=Counter)
    kinds: dict[str, Counter] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    seconds: float = 0.0
    notes: Counter = field(default_factory=Counter)  # how the outcomes came about, said under the table

    @property
    def inputs(self) -> int:
        return sum(self.total.values())

    def add(self, kinds: Sequence[str], outcome: str, why: str = "") -> None:
        assert outcome in OUTCOMES, outcome
        self.total[outcome] += 1
        for k in dict.fromkeys(kinds):
            self.kinds.setdefault(k, Counter())[outcome] += 1
        if outcome == "failure":
            self.failures.append(why)

    def table(self) -> str:
        width = max([len("kind of damage"), *map(len, self.kinds)])
        head = f"| {'kind of damage':<{width}} | inputs | correct results | one-line errors | failures |"
        rows = [head, "|" + "-" * (width + 2) + "|-------:|----------------:|----------------:|---------:|"]
        for name, c in [*sorted(self.kinds.items()), ("all inputs", self.total)]:
            rows.append(f"| {name:<{width}} | {sum(c.values()):>6} | {c['correct']:>15} | {c['one line']:>15} | {c['failure']:>8} |")
        return "\n".join(rows)


def _failure(exc: BaseException) -> str:
    where = traceback.extract_tb(exc.__traceback__)[-1]
    return f"{type(exc).__name__}: {str(exc)[:300]} (at {Path(where.filename).name}:{where.lineno})"


def _one_line(msg: str, *names: str) -> str | None:
    """Why ``msg`` is not one line naming one of ``names``, or None."""
    if not msg or "\n" in msg:
        return f"not one line: {msg!r}"
    if names and not any(n in msg for n in names):
        return f"names none of {list(names)}: {msg!r}"
    return None


# -- 1. the decoded-frame cache -------------------------------------------------------------------

#: corrupt_cache's damages as the table names them.
CACHE_DAMAGES = {"flip": "a byte flipped", "truncate": "truncated", "extend": "bytes appended", "fill": "filled with one byte",
                 "link": "a link to a copy", "folder": "a folder in its place", "fifo": "a FIFO in its place",
                 "record gone": "record: removed", "record garbage": "record: garbage", "record edited": "record: a field changed",
                 "record link": "record: a link to a copy", "none": "none"}


def _cache_round(path: Path, frames: np.ndarray, rng: np.random.Generator, scratch: Path) -> tuple[str, str, str]:
    """Damage the cache file and open it: served equal, or refused and rebuilt equal; (kind, outcome, why or how)."""
    from cap_torch.data.mapped import decode_into_file, open_cached

    n, shape = len(frames), frames.shape[1:]
    blocks = lambda: iter([(0, frames[:3]), (3, frames[3:])])  # noqa: E731
    if open_cached(path, n, shape) is None:
        decode_into_file(path, n, shape, blocks())
    kind = CACHE_DAMAGES[corrupt_cache(path, rng, scratch)]
    target = path.resolve() if path.is_symlink() else None
    kept = target.read_bytes() if target is not None and target.is_file() else None
    try:
        got, how = open_cached(path, n, shape), "served from the cache after the damage"
        if got is None and kind == "none":
            return kind, "failure", "an undamaged cache was refused"
        if got is None:
            decode_into_file(path, n, shape, blocks())
            got, how = open_cached(path, n, shape), "refused and decoded again"
            if got is None:
                return kind, "failure", "the cache decoded again is refused"
        if not np.array_equal(np.asarray(got), frames):
            return kind, "failure", "served frames that differ"
        if kept is not None and target.read_bytes() != kept:
            return kind, "failure", f"the link's target {target} was written"
        return kind, "correct", how
    except CapError as exc:
        why = _one_line(str(exc))
        return kind, "failure" if why else "one line", why or "a one-line error"


def fuzz_cache(scratch: Path, rounds: int, seed: int, step: Callable[[], None] | None = None) -> Tally:
    """``rounds`` damages to a cache file or its record, each opened (``open_cached``) and, when
    refused, decoded again (``decode_into_file``)."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (5, 4, 6, 3), dtype=np.uint8)
    path = scratch / "cache" / "frames.u8"
    tally, t0 = Tally("frame cache"), time.perf_counter()
    for r in range(rounds):
        try:
            with Deadline(20):
                kind, outcome, why = _cache_round(path, frames, rng, scratch)
        except Hang as exc:
            kind, outcome, why = "?", "failure", str(exc)
        except Exception as exc:  # noqa: BLE001 - any other exception is what the fuzz looks for
            kind, outcome, why = "?", "failure", _failure(exc)
        tally.add([kind], outcome, f"round {r} ({kind}): {why}")
        if outcome != "failure":
            tally.notes[why] += 1
        if step:
            step()
    tally.seconds = time.perf_counter() - t0
    return tally


# -- 2. shards and their merge --------------------------------------------------------------------

def record_shards(base: Path, parts: int = 2) -> list[Path]:
    """Parts 1..``parts`` of a 4-episode smoke recipe (seed 5, 16 px images), recorded as
    ``python -m cap_torch.sim record --shard I/N`` records them (about 20 s a part)."""
    out = []
    for i in range(1, parts + 1):
        path = base / f"part{i}"
        if not (path / "meta" / "info.json").is_file():
            cmd = [sys.executable, "-m", "cap_torch.sim", "record", "--config", "smoke", "--episodes=4", "--image_size=16",
                   "--fps=2", "--seed", "5", "--shard", f"{i}/{parts}", "--out", str(path), "--overwrite"]
            subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        out.append(path)
    return out


def tree(folder: Path) -> dict:
    """Every entry under ``folder`` (links not followed): a file's hash, a link's target, the kind of the rest."""
    out = {}
    for here, dirs, files in os.walk(folder):
        for name in [*dirs, *files]:
            p = Path(here) / name
            st = p.lstat()
            if stat.S_ISLNK(st.st_mode):
                out[p.relative_to(folder)] = ("link", os.readlink(p))
            elif stat.S_ISREG(st.st_mode):
                out[p.relative_to(folder)] = ("file", hashlib.blake2b(p.read_bytes(), digest_size=16).hexdigest())
            else:
                out[p.relative_to(folder)] = ("dir" if stat.S_ISDIR(st.st_mode) else "other",)
    return out


def _entry(path: Path) -> tuple:
    """What is at ``path`` (not followed): nothing, a link, or the tree of a folder or file."""
    if path.is_symlink():
        return ("link", os.readlink(path))
    if path.is_dir():
        return ("dir", tree(path))
    return ("file", path.read_bytes()) if path.exists() else ("nothing",)


def _merge_round(rd, want: dict, deadline: int) -> tuple[str, str]:
    """Merge the round's input and judge it: (outcome, why it failed)."""
    from cap_torch.sim.merge import merge_shards

    before, out_before = tree(rd.folder), _entry(rd.out)
    try:
        with Deadline(deadline):
            merge_shards(rd.out, rd.passed, overwrite=rd.overwrite)
        outcome, msg = "correct", ""
    except CapError as exc:
        outcome, msg = "one line", str(exc)
    except Hang as exc:
        return "failure", str(exc)
    except Exception as exc:  # noqa: BLE001 - any other exception is what the fuzz looks for
        return "failure", _failure(exc)
    after = tree(rd.folder)
    beside = (f".{OUT_NAME}.merging", f".{OUT_NAME}.lock")  # the merge's own, removed at the end
    new = sorted(str(k) for k in after if k not in before and k.parts[0] != OUT_NAME)
    changed = sorted(str(k) for k in before if k.parts[0] != OUT_NAME and after.get(k) != before[k]
                     and not (k.parts[0] in beside and k not in after))
    if new or changed:
        return "failure", f"{outcome}, but wrote {new[:3]} and changed {changed[:3]} outside OUT"
    if outcome == "one line":
        why = _one_line(msg, str(rd.folder))
        if why is None and _entry(rd.out) != out_before:
            why = f"refused ({msg!r}) but changed OUT"
        if why is None and set(rd.kinds) <= set(HARMLESS):
            why = f"refused a sound input: {msg!r}"
        return ("failure", why) if why else ("one line", "")
    got = tree(rd.out) if rd.out.is_dir() and not rd.out.is_symlink() else {}
    if got != want:
        wrong = sorted(str(k) for k in set(got) | set(want) if got.get(k) != want.get(k))
        return "failure", f"merged, but the result differs from the undamaged merge in {wrong[:4]}"
    if not rd.overwrite and out_before != ("nothing",):
        return "failure", "replaced an OUT that was there without --overwrite"
    return "correct", ""


def fuzz_shards(shards: Sequence[Path], scratch: Path, rounds: int, seed: int, step: Callable[[], None] | None = None,
                deadline: int = 120) -> Tally:
    """``rounds`` inputs of damaged copies of ``shards`` (:func:`shard_damage.damage_round`), each
    merged (``merge_shards``): a success must be byte for byte the merge of the undamaged shards."""
    import cap_torch.sim.merge as merge
    from cap_torch.sim.merge import merge_shards

    reference = scratch / "reference" / OUT_NAME
    merge_shards(reference, list(shards))
    want = tree(reference)
    rng = np.random.default_rng(seed)
    tally, t0 = Tally("shards and merge"), time.perf_counter()
    aggregate, ran = merge.aggregate, []
    merge.aggregate = lambda *a, **k: (ran.append(1), aggregate(*a, **k))[1]  # counts the inputs lerobot's aggregation saw
    try:
        for r in range(rounds):
            folder, ran[:] = scratch / f"round-{r}", []
            try:
                rd = damage_round(list(shards), folder, rng)
                outcome, why = _merge_round(rd, want, deadline)
            finally:
                shutil.rmtree(folder, ignore_errors=True)
            tally.add(rd.kinds, outcome, f"round {r} {rd.kinds}: {why}")
            if outcome != "failure":
                tally.notes[f"{outcome}, {'after' if ran else 'before'} lerobot's aggregation ran"] += 1
            if step:
                step()
    finally:
        merge.aggregate = aggregate
    tally.seconds = time.perf_counter() - t0
    return tally


# -- 3. continuous labels -------------------------------------------------------------------------

_SHORT = {VALUE: "value", MASK: "mask", CENSORED: "censored"}


def _labels_round(root: Path, n: int, rng: np.random.Generator) -> tuple[list[str], list[float]]:
    """Write a random label set with zero to two entries damaged; return the damages' kinds and values."""
    cols = {VALUE: rng.uniform(0.0, 1.5, (n, 2)) * [40.0, 1.0], MASK: (rng.random((n, 2)) < 0.6).astype(float)}
    cols[CENSORED] = ((rng.random((n, 2)) < 0.3) & (cols[MASK] > 0)).astype(float)
    kinds, damaged = [], []
    for _ in range(int(rng.integers(0, 3))):
        key = [VALUE, MASK, CENSORED][int(rng.integers(3))]
        pool = [np.nan, np.inf, -np.inf, 3e38, -5.0] if key == VALUE else [0.25, 2.0, -1.0, np.nan, 0.999]
        v, i, c = float(pool[int(rng.integers(len(pool)))]), int(rng.integers(n)), int(rng.integers(2))
        cols[key][i, c] = v
        if key == VALUE and cols[MASK][i, c] == 0 and np.isfinite(v):
            cols[MASK][i, c] = 1.0  # out of range only matters where measured
        kinds.append(f"{_SHORT[key]} {v:g}")
        damaged.append(v)
    for key in (MASK, CENSORED):
        declared = ["bool", "float32"][int(rng.integers(2))]
        relabel(root, key, cols[key], pa.float32(), declared)
    relabel(root, VALUE, cols[VALUE], pa.float32(), "float32")
    return kinds or ["none"], damaged


def fuzz_labels(measured: Path, scratch: Path, rounds: int, seed: int, step: Callable[[], None] | None = None) -> Tally:
    """``rounds`` random label sets written into a copy of the continuous dataset ``measured``,
    a few entries damaged: the read (``check_dataset``) refuses exactly the damaged ones, in one
    line naming one damaged value."""
    from cap_torch.data import check_dataset

    root = scratch / "labels"
    shutil.copytree(measured, root)
    rng = np.random.default_rng(seed)
    n = len(label_columns(root)[VALUE])
    tally, t0 = Tally("continuous labels"), time.perf_counter()
    for r in range(rounds):
        kinds, damaged = _labels_round(root, n, rng)
        outcome, why = "correct", ""
        try:
            with Deadline(30):
                check_dataset(root)
            if damaged:
                outcome, why = "failure", f"accepted the damaged values {damaged}"
        except CapError as exc:
            names = [f"{np.float32(v):g}" for v in damaged]
            why = _one_line(str(exc), *names) if damaged else f"refused sound labels: {exc}"
            outcome = "failure" if why else "one line"
        except (Hang, Exception) as exc:  # noqa: BLE001 - any other exception is what the fuzz looks for
            outcome, why = "failure", _failure(exc)
        tally.add(kinds, outcome, f"round {r} {kinds}: {why}")
        if step:
            step()
    tally.seconds = time.perf_counter() - t0
    return tally
