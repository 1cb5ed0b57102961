"""The hardening fuzz, counted: the decoded-frame cache, shards and their merge, and continuous
labels, each fed ``--inputs`` random damaged inputs (500 by default).

    .venv/bin/python benchmarks/bench_fuzz.py [--inputs 500] [--seed 0] [--shards DIR]

Every input must end in a correct result or one ``CapError`` line; anything else (another
exception, a wrong result returned as a success, a hang past the deadline, a file written or
changed outside OUT and the merge's hidden work folder and lock, a sound input refused) is a
failure, and the script exits with status 1 when there is one. The fuzzers are the tests' own
(``tests/fuzzers.py``, damages from ``tests/hardening_inputs.py`` and ``tests/shard_damage.py``):

- **frame cache**: a cache file of decoded frames or its record damaged (bytes flipped, cut,
  extended, a link, a folder, a FIFO, the record gone, garbage or edited), then opened with
  ``open_cached``: served only when it is the frames, otherwise refused and rebuilt;
- **shards and merge**: copies of two real shards (``python -m cap_torch.sim record --shard I/2``
  on the smoke preset, 4 episodes of 16 px images, recorded into ``--shards`` on first use), one
  to three damages each, then ``merge_shards``; a success must be byte for byte the merge of the
  undamaged shards (every file of OUT). Most damages are refused by the shard checks before
  lerobot's aggregation runs (said under the table);
- **continuous labels**: random push-force and rest-height labels with zero to two entries
  damaged (NaN, inf, out of range, a flag neither 0 nor 1), read with ``check_dataset``: exactly
  the damaged ones refused, in one line that names a damaged value.

The tables count each outcome per kind of damage; an input with several damages counts in the
row of each, and once in "all inputs".
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from _timing import machine  # noqa: E402
from fuzzers import Tally, fuzz_cache, fuzz_labels, fuzz_shards, record_shards  # noqa: E402
from hardening_inputs import continuous_dataset  # noqa: E402

#: Failures listed under a table (the rest are counted).
SHOWN = 10




def report(tally: Tally, seed: int) -> str:
    """One fuzzer's table and its failures, as printed."""
    lines = [f"## {tally.name}: {tally.inputs} inputs, seed {seed}, {tally.seconds:.1f} s", "", tally.table(), ""]
    if tally.notes:
        lines += ["; ".join(f"{n} {how}" for how, n in sorted(tally.notes.items(), key=lambda kv: -kv[1])), ""]
    if tally.failures:
        lines += [f"failures ({len(tally.failures)}):", *(f"- {f}" for f in tally.failures[:SHOWN])]
        if len(tally.failures) > SHOWN:
            lines.append(f"- ... and {len(tally.failures) - SHOWN} more")
    else:
        lines.append("failures: none")
    return "\n".join(lines)


def run(which: str, scratch: Path, inputs: int, seed: int, shards_dir: Path | None) -> Tally:
    """One fuzzer's ``inputs`` rounds under a progress bar."""
    with tqdm(total=inputs, desc=which, unit="input", file=sys.stderr) as bar:
        if which == "frame cache":
            return fuzz_cache(scratch / "cache", inputs, seed, step=bar.update)
        if which == "continuous labels":
            measured = continuous_dataset(scratch / "measured", "none")
            return fuzz_labels(measured, scratch / "labels", inputs, seed, step=bar.update)
        bar.set_postfix_str("recording the shards")
        shards = record_shards(shards_dir or scratch / "shards")
        bar.set_postfix_str("")
        return fuzz_shards(shards, scratch / "merge", inputs, seed, step=bar.update)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--inputs", type=int, default=500, help="inputs per fuzzer (default 500)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the damages (default 0)")
    ap.add_argument("--shards", type=Path, default=None,
                    help="folder of the recorded shards, recorded there on first use (default: a temporary folder)")
    args = ap.parse_args(argv)
    if args.inputs < 1:
        ap.error("--inputs must be at least 1")
    t0 = time.perf_counter()
    tallies = []
    with tempfile.TemporaryDirectory(prefix="cap_torch-fuzz-") as tmp:
        for i, which in enumerate(("frame cache", "shards and merge", "continuous labels")):
            scratch = Path(tmp) / str(i)
            scratch.mkdir()
            tallies.append(run(which, scratch, args.inputs, args.seed, args.shards))
    print(f"# hardening fuzz: {args.inputs} inputs per fuzzer, seed {args.seed}")
    print(f"machine: {machine()}; python {platform.python_version()}")
    for t in tallies:
        print()
        print(report(t, args.seed))
    failed = sum(len(t.failures) for t in tallies)
    print()
    print("| fuzzer | inputs | correct results | one-line errors | failures | wall time |")
    print("|---|---:|---:|---:|---:|---:|")
    for t in tallies:
        print(f"| {t.name} | {t.inputs} | {t.total['correct']} | {t.total['one line']} | {t.total['failure']} | {t.seconds:.1f} s |")
    print(f"\nwall time {time.perf_counter() - t0:.1f} s in all (the shards' recording included); "
          f"{'no failures' if not failed else f'{failed} failure(s)'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
