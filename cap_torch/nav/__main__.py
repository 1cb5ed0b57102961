"""``python -m cap_torch.nav run|learn|report [--config PRESET] [--key=value ...]``.

* ``run``: one run of the loop in world ``--seed`` of ``--world.layout`` (``--record=true`` writes
  a LeRobot dataset to ``--out``; a demonstration layout is driven along its route).
* ``learn``: learn preferability (eq. 3) from a recorded demonstration at ``--out``; writes
  ``preferability.json`` beside it.
* ``report``: all experiments over ``--worlds`` seeded worlds into ``--out`` (report.md + PNGs).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

from cap_torch.errors import CapError, run_cli

USAGE = "usage: python -m cap_torch.nav run|learn|report [--config PRESET] [--key=value ...]"


def main(argv: Sequence[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in ("-h", "--help"):
        print(__doc__.strip() + "\n\n" + USAGE + "\nSettings: the [nav] table of configs/default.toml (nested keys with dots).")
        return
    if not args or args[0] not in ("run", "learn", "report"):
        raise CapError(f"expected a subcommand run, learn or report; {USAGE}")
    cmd, rest = args[0], args[1:]
    preset = "default"
    if "--config" in rest:
        i = rest.index("--config")
        if i + 1 >= len(rest):
            raise CapError("--config needs a preset name")
        preset = rest[i + 1]
        rest = rest[:i] + rest[i + 2 :]
    rest = [a for a in rest if not a.startswith("--config=") or not (preset := a.split("=", 1)[1])]
    from cap_torch.nav.config import load_nav_config

    cfg = load_nav_config(preset, rest)
    if cmd == "report":
        from cap_torch.nav.report import write_report

        print(write_report(cfg, cfg.out))
        return
    from cap_torch.nav.world import make_world

    if cmd == "learn":
        from cap_torch.nav.preferability import learn_from_demo
        from cap_torch.nav.record import read_episodes

        episodes = read_episodes(cfg.out)
        world = make_world(cfg.world, cfg.seed)
        model, _, labels = learn_from_demo(episodes, cfg.preference, world.shape, world.cfg.cell, cfg.camera)
        path = model.save(Path(cfg.out).with_name(Path(cfg.out).name + ".preferability.json"))
        print(json.dumps({"model": str(path), "positive_cells": int((labels == 1).sum()),
                          "negative_cells": int((labels == 0).sum())}))
        return
    from cap_torch.nav.record import check_out, write_dataset

    if cfg.record:
        check_out(Path(cfg.out), cfg.overwrite)  # before the run, not after it
        from cap_torch.locks import exclusive

        # one recording at a time into one --out: they would share the work folder
        with exclusive(cfg.out, "nav recording", "wait for it to finish or choose another --out"):
            check_out(Path(cfg.out), cfg.overwrite)
            results = _run(cfg, make_world)
            write_dataset(cfg.out, [r.frames for r in results], cfg.fps / cfg.perceive_every, overwrite=cfg.overwrite)
    else:
        results = _run(cfg, make_world)
    for r in results:
        print(json.dumps({"success": r.success, "reason": r.reason, "time_s": round(r.time, 2),
                          "path_m": round(r.path_length, 2), "collisions": r.collisions,
                          "loop_hz_wall": round(r.steps / max(r.wall, 1e-9), 1),
                          "stage_ms": {k: round(v, 2) for k, v in r.stage_ms.items()}}))


def _run(cfg, make_world) -> list:
    from cap_torch.nav.loop import demonstrate, run_world

    world = make_world(cfg.world, cfg.seed)
    if cfg.world.layout.endswith("_demo"):
        return demonstrate(world, cfg)
    return [run_world(world, cfg, cfg.method, record=cfg.record)]


if __name__ == "__main__":
    sys.exit(run_cli(main))
