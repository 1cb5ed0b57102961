"""cap_torch.nav entry point: smoke run, recording, and bad input."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from cap_torch.errors import CapError
from cap_torch.nav.config import load_nav_config
from cap_torch.nav.terrain import T
from cap_torch.nav.world import check_goal, make_world


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "cap_torch.nav", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_smoke_run_records_a_lerobot_dataset(tmp_path):
    out = tmp_path / "run"
    res = _cli("run", "--config", "smoke", f"--out={out}", "--record=true")
    assert res.returncode == 0, res.stderr
    row = json.loads(res.stdout.strip().splitlines()[-1])
    assert row["reason"] in ("goal", "timeout") and row["path_m"] > 0
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("cap_torch/run", root=out)  # plain lerobot reads it
    assert len(ds) > 10
    item = ds[0]
    assert tuple(item["observation.depth"].shape) == (36, 48)
    assert set(ds.features) >= {"observation.image", "observation.state", "action", "label", "signals"}


@pytest.mark.slow
def test_demonstration_then_learn(tmp_path):
    out = tmp_path / "demo"
    args = ["--config", "smoke", "--world.layout=trail_demo", "--world.size_x=10", "--world.size_y=14"]
    res = _cli("run", *args, f"--out={out}", "--record=true")
    assert res.returncode == 0, res.stderr
    res = _cli("learn", *args, f"--out={out}")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert info["positive_cells"] > 0 and info["negative_cells"] > 0


@pytest.mark.parametrize("args, words", [
    (["run", "--config", "smoke", "--world.layuot=grass"], "unknown config key"),
    (["run", "--config", "smoke", "--preference.d_far=1.0"], "d_far"),
    (["fly"], "subcommand"),
    (["learn", "--config", "smoke", "--out=/nonexistent/demo"], "not a recorded nav dataset"),
])
def test_bad_input_is_one_error_line(args, words, capsys):
    from cap_torch.errors import run_cli
    from cap_torch.nav.__main__ import main

    assert run_cli(main, args) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and words in lines[0]


def test_goal_inside_an_obstacle_is_rejected():
    cfg = load_nav_config("smoke")
    world = make_world(cfg.world, 0)
    iy, ix = np.argwhere(world.terrain == T["pile"])[0]
    with pytest.raises(CapError, match="inside an obstacle"):
        check_goal(world, ((ix + 0.5) * 0.1, (iy + 0.5) * 0.1))


def test_world_without_a_path_is_a_reported_failure_not_a_hang():
    from cap_torch.nav.loop import run_world

    cfg = load_nav_config("smoke", ["--world.layout=walled", "--time_factor=3", "--no_path_limit=5"])
    world = make_world(cfg.world, 0)
    t0 = time.perf_counter()
    r = run_world(world, cfg, "height")
    assert not r.success and r.reason in ("no path", "timeout")
    assert time.perf_counter() - t0 < 30


def test_seeded_worlds_are_the_same_in_every_interpreter():
    code = ("from cap_torch.nav.config import WorldConfig; from cap_torch.nav.world import make_world; "
            "w = make_world(WorldConfig(layout='grass'), 3); print(int(w.terrain.astype(int).sum()), w.goal)")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONHASHSEED": h}) for h in ("1", "2")]  # both at once
    outs = {p.communicate(timeout=60)[0] for p in procs}
    assert len(outs) == 1 and outs.pop().strip()


def test_a_grass_field_too_short_to_draw_is_one_line_and_the_shortest_one_draws():
    """The grass layout's obstacles lie between the start area and its band, a third of the way
    along: a shorter field was a NumPy traceback (``high - low < 0``) from the drawing."""
    from cap_torch.errors import ConfigError
    from cap_torch.nav.config import GRASS_MIN_Y, WorldConfig
    from cap_torch.nav.world import make_world

    with pytest.raises(ConfigError, match=r"world.size_y=10.0 is too short for layout 'grass'.*at least 12.5 m"):
        WorldConfig(layout="grass", size_x=8.0, size_y=10.0)
    for seed in range(6):
        make_world(WorldConfig(layout="grass", size_x=8.0, size_y=GRASS_MIN_Y), seed)
