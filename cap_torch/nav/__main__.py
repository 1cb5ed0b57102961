"""``python -m cap_torch.nav run|learn|report [--config PRESET] [--key=value ...]``.

* ``run``: one run of the loop in world ``--seed`` of ``--world.layout`` (``--record=true`` writes
  a LeRobot dataset to ``--out``; a demonstration layout is driven along its route).
* ``learn``: learn preferability (eq. 3) from a recorded demonstration at ``--out``; writes
  ``preferability.json`` beside it.
* ``report``: all experiments over ``--worlds`` seeded worlds into ``--out`` (report.md + PNGs).

A setting given on the command line that the chosen subcommand never reads (:data:`UNREAD`) is
refused in one line naming the subcommands that do read it; a preset's values are not checked
(one preset serves all three).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

from cap_torch.config import parse_overrides
from cap_torch.errors import CapError, ConfigError, run_cli

USAGE = "usage: python -m cap_torch.nav run|learn|report [--config PRESET] [--key=value ...]"

#: Settings each subcommand never reads (a dotted key, or a table for all its keys), measured with
#: the read tracer of tests/test_settings.py on tiny real runs (tests/test_settings_nav.py keeps
#: the table true both ways). A key read on some branch of a subcommand is not listed
#: (``overwrite``: ``run --record=true``; the learner's keys: the traverse experiment of ``report``).
UNREAD: dict[str, tuple[str, ...]] = {
    "run": ("preference", "worlds", "experiments"),
    "learn": ("world.texels", "robot", "camera.max_range", "camera.noise", "learner", "preference.eta", "preference.alpha",
              "preference.weight", "preference.unseen", "planner", "method", "worlds", "experiments", "fps", "perceive_every",
              "physics_dt", "time_factor", "no_path_limit", "record", "overwrite"),
    "report": ("world.layout", "world.size_x", "world.size_y", "method", "record", "overwrite"),
}

#: Why a subcommand reads so little, for its refusals.
WHY = {
    "run": "it drives one world with the loop's settings",
    "learn": "it labels the cells of a recorded drive and counts their colours; eta, alpha, weight and unseen apply where the "
             "preferability is used",
    "report": "each experiment builds its own worlds (layout and size: cap_torch.nav.experiments.SIZES), runs its own methods "
              "and records nothing",
}


def nav_keys() -> list[str]:
    """Every dotted key of the [nav] settings (the fields of NavConfig and of its tables)."""
    import dataclasses
    import typing

    from cap_torch.nav.config import NavConfig

    def keys(cls: type, prefix: str) -> list[str]:
        hints = typing.get_type_hints(cls)
        return [k for f in dataclasses.fields(cls)
                for k in (keys(hints[f.name], f"{prefix}{f.name}.") if dataclasses.is_dataclass(hints[f.name]) else [prefix + f.name])]

    return keys(NavConfig, "")


def unread_keys(cmd: str) -> tuple[str, ...]:
    """The dotted keys ``cmd`` never reads: :data:`UNREAD` with each table spread into its keys."""
    return tuple(k for k in nav_keys() if any(k == e or k.startswith(e + ".") for e in UNREAD[cmd]))


def check_unread(cmd: str, overrides: Sequence[str]) -> None:
    """Refuse the first override (``--key=value``) that ``cmd`` never reads, naming who does."""
    flat: dict[str, object] = {}

    def walk(table: dict, prefix: str) -> None:
        for k, v in table.items():
            key = prefix + k.replace("-", "_")
            if isinstance(v, dict):
                walk(v, key + ".")
            else:
                flat[key] = v

    walk(parse_overrides(overrides), "")
    unread = unread_keys(cmd)
    for key, value in flat.items():
        if key in unread:
            readers = " or ".join(f"`nav {c}`" for c in UNREAD if key not in unread_keys(c)) or "no subcommand"
            raise ConfigError(f"{key}={value!r} has no effect on `nav {cmd}`, which never reads it ({WHY[cmd]}); "
                              f"it is read by {readers}")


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
    check_unread(cmd, rest)  # before the preset is loaded, so before any work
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
