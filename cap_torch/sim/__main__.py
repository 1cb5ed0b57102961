"""``python -m cap_torch.sim record|merge|show``: record a LeRobot dataset (or one part of it on
each of several machines, joined by ``merge``), or look at one."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from cap_torch.config import load_config
from cap_torch.errors import CapError, run_cli


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cap_torch.sim", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record episodes into a LeRobot dataset")
    rec.add_argument("--out", required=True, help="dataset folder to create")
    rec.add_argument("--episodes", type=int, default=None, help="episodes to record (default: the preset's)")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--workers", type=int, default=1, help="simulation processes while this one writes (1: all in this one)")
    rec.add_argument("--image-size", type=int, default=None, help="image side in pixels, 16..128 (default 64)")
    rec.add_argument("--config", default="default", help="preset in configs/ (or a .toml path)")
    rec.add_argument("--overwrite", action="store_true", help="replace an existing --out (at the very end)")
    rec.add_argument("--resume", action="store_true", help="continue an interrupted recording into --out")
    rec.add_argument("--quiet", action="store_true", help="no progress bar")
    rec.add_argument(
        "--shard", default=None, metavar="I/N",
        help="record only part I of N of the episodes (e.g. 1/2 on one machine, 2/2 on another); join them with merge",
    )
    merge = sub.add_parser("merge", help="join the shards of one recipe (record --shard I/N) into one dataset")
    merge.add_argument("out", metavar="OUT", help="dataset folder to create")
    merge.add_argument("shards", metavar="SHARD", nargs="+", help="the shard folders, every part once, in any order")
    merge.add_argument("--overwrite", action="store_true", help="replace an existing OUT (at the very end)")
    show = sub.add_parser("show", help="write a PNG contact sheet of a dataset")
    show.add_argument("dataset", help="dataset folder")
    show.add_argument("--out", default=None, help="PNG to write (default: DATASET/contact_sheet.png)")
    show.add_argument("--frames", type=int, default=48, help="frames on the sheet")
    show.add_argument("--seed", type=int, default=0, help="which frames are picked")
    return p


def main(argv: Sequence[str] | None = None) -> None:
    args, rest = _parser().parse_known_args(argv)
    if args.command == "record":
        from cap_torch.sim.card import summary_lines
        from cap_torch.sim.config import SimConfig
        from cap_torch.sim.parts import Shard
        from cap_torch.sim.record import record

        shard = Shard.parse(args.shard) if args.shard is not None else None

        overrides = list(rest)
        if args.episodes is not None:
            overrides.append(f"--episodes={args.episodes}")
        if args.image_size is not None:
            overrides.append(f"--image_size={args.image_size}")
        cfg = load_config(SimConfig, "sim", args.config, overrides)
        if shard is not None:
            shard.episodes(cfg.episodes)  # before anything slow
        counts = record(
            cfg, args.out, seed=args.seed, workers=args.workers, overwrite=args.overwrite, resume=args.resume,
            progress=not args.quiet, shard=shard,
        )
        if shard is None:
            print(f"wrote {args.out}")
        else:
            r = shard.episodes(cfg.episodes)
            print(f"wrote {args.out}: part {shard}, episodes {r.start}..{r.stop - 1} of {cfg.episodes}; "
                  "join the parts with `python -m cap_torch.sim merge OUT SHARD...`")
        for line in summary_lines(counts):
            print(line)
        t = counts.timing
        print(f"{counts.labelled_frames / t['total']:.0f} labelled frames/s ({counts.frames / t['total']:.0f} frames/s) in {t['total']:.1f} s")
    elif args.command == "merge":
        if rest:
            raise CapError(f"merge takes no config overrides (the shards carry their recipe), got {rest}")
        from cap_torch.sim.card import summary_lines
        from cap_torch.sim.merge import merge_shards

        counts = merge_shards(args.out, args.shards, overwrite=args.overwrite)
        print(f"wrote {args.out} from {len(args.shards)} shards in {counts.timing['merging']:.1f} s")
        for line in summary_lines(counts):
            print(line)
    else:
        if rest:
            raise CapError(f"show takes no config overrides, got {rest}")
        from cap_torch.sim.show import contact_sheet

        path = contact_sheet(args.dataset, args.out, n=args.frames, seed=args.seed)
        print(f"wrote {path}")


if __name__ == "__main__":
    raise SystemExit(run_cli(main, sys.argv[1:]))
