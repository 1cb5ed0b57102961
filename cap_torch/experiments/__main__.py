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

from cap_torch.config import load_config, parse_overrides
from cap_torch.datasets import record_if_missing
from cap_torch.errors import CapError, ConfigError, run_cli
from cap_torch.experiments.config import PROTOCOLS, ExperimentsConfig


def parse_protocols(values: Sequence[str]) -> list[str]:
    names = [p.strip() for v in values for p in v.split(",") if p.strip()]
    if not names or "all" in names:
        return list(PROTOCOLS)
    bad = [p for p in names if p not in PROTOCOLS]
    if bad:
        raise CapError(f"unknown protocol(s) {bad}; choose from all, {', '.join(PROTOCOLS)}")
    return [p for p in PROTOCOLS if p in names]


#: Keys of [experiments] that would load and change nothing: the runs keep no checkpoints and
#: have no validation split (each protocol fits on its training frames alone), and every fit
#: derives ``second_view`` from the frames, and what growing records is no setting (tests/test_settings.py finds such keys).
REFUSED = {
    "fit.checkpoint_every": "the experiments keep no checkpoints; remove the key",
    "fit.calibrate": "the experiments' fits have no validation split to calibrate on; remove the key",
    "model.second_view": "every fit derives it from the dataset's cameras (record the dataset with or without sim.bumper); remove the key",
    **{f"model.{k}": "growing writes it (python -m cap_torch.extend), the experiments' fits start from none; remove the key"
       for k in ("grown_affordances", "conditions", "condition_gaussians")},
}


def build_config(preset: str, overrides: Sequence[str], quick: bool, dataset: str | None) -> ExperimentsConfig:
    """Preset table, then ``--quick``'s scaling, then the command-line overrides."""
    extra = parse_overrides(overrides)
    if dataset is not None:
        extra["dataset"] = dataset  # as given: not parsed as a value
    cfg = load_config(ExperimentsConfig, "experiments", preset, extra, refused=REFUSED,
                      adjust=ExperimentsConfig.quickened if quick else None)
    if cfg.fit.select_by == "val":
        raise ConfigError("experiments.fit.select_by='val': the experiments' fits have no validation split, so it would "
                          "keep the best model on the training frames; set it to 'train' (that, said) or 'last'")
    return cfg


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
