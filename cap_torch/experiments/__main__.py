"""``python -m cap_torch.experiments run --protocol all --out DIR``: regenerate ``DIR/report.md``.

Options: ``--protocol all|large|small|new_affordance|unbalanced|utility`` (repeatable or
comma-separated), ``--out DIR``, ``--quick`` (every protocol at CI scale), ``--config NAME``
(preset, default ``default``), ``--dataset DIR``; any other ``--key=value`` overrides the
``[experiments]`` table (e.g. ``--seeds=0,1`` or ``--classic.max_iter=20``). Results are cached
under ``DIR/cache``; a second run only recomputes what changed.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from cap_torch.config import from_dict, load_preset, parse_overrides, to_dict
from cap_torch.datasets import record_if_missing
from cap_torch.errors import CapError, run_cli
from cap_torch.experiments.config import PROTOCOLS, ExperimentsConfig


def parse_protocols(values: Sequence[str]) -> list[str]:
    names = [p.strip() for v in values for p in v.split(",") if p.strip()]
    if not names or "all" in names:
        return list(PROTOCOLS)
    bad = [p for p in names if p not in PROTOCOLS]
    if bad:
        raise CapError(f"unknown protocol(s) {bad}; choose from all, {', '.join(PROTOCOLS)}")
    return [p for p in PROTOCOLS if p in names]


def build_config(preset: str, overrides: Sequence[str], quick: bool, dataset: str | None) -> ExperimentsConfig:
    """Preset table, then ``--quick``'s scaling, then the command-line overrides."""
    cfg = from_dict(ExperimentsConfig, load_preset(preset, "experiments"))
    if quick:
        cfg = cfg.quickened()
    extra = parse_overrides(overrides)
    if dataset is not None:
        extra["dataset"] = dataset
    if extra:
        cfg = from_dict(ExperimentsConfig, _merge(to_dict(cfg), extra))
    return cfg


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        k = k.replace("-", "_")
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m cap_torch.experiments", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run protocols and write DIR/report.md")
    run.add_argument("--protocol", action="append", default=[], help="all (default) or names, comma-separated")
    run.add_argument("--out", required=True, help="output folder (report.md, figures/, cache/)")
    run.add_argument("--quick", action="store_true", help="every protocol at small scale (CI)")
    run.add_argument("--config", default="default", help="preset name in configs/ or a .toml path")
    run.add_argument("--dataset", default=None, help="recorded dataset folder (overrides the preset)")
    args, overrides = parser.parse_known_args(argv)
    protocols = parse_protocols(args.protocol)
    cfg = build_config(args.config, overrides, args.quick, args.dataset)

    from cap_torch.data import load_frames
    from cap_torch.experiments.report import write_report
    from cap_torch.experiments.runner import run as run_protocols

    root = record_if_missing(cfg.dataset, args.config, cfg.record_episodes)
    frames = load_frames(root)
    results = run_protocols(cfg, frames, Path(args.out), protocols)
    path = write_report(results, Path(args.out), frames.category_names, str(root))
    print(f"wrote {path} ({results.computed} units computed, {results.cached} from cache, "
          f"{results.timing['total_s']:.0f} s)")


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
