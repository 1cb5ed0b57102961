"""Each subcommand of ``python -m cap_torch.nav run|learn|report`` reads every setting it accepts.

The subcommands share one config (:class:`~cap_torch.nav.config.NavConfig`) and one preset, but
each reads only part of it: ``report`` builds every experiment's worlds with its own layout and size,
``learn`` never drives, ``run`` learns no preferability. What a subcommand never reads is written
down in :data:`cap_torch.nav.__main__.UNREAD`, and a command-line override of one of those keys is
refused in one line naming the subcommands that do read it (a preset's values are not: the preset
serves all three). These tests keep that table true with the read tracer of tests/test_settings.py:

* slow: a tiny real run of each subcommand (``run --record=true`` on a small mulch world, ``learn``
  on that recording, ``report`` of the mulch experiment over one world) reads every key outside its
  table, and no key inside it; a key read only on a branch these runs do not take is listed in
  :data:`ON_BRANCH` with that branch (``report``: the online learner's keys, which only the
  traverse experiment reads, 20 s more on 2 cores). A key outside the table that no run reads fails,
  and so does a key inside it that the run reads.
* unit: every refused key of every subcommand set on the command line is one ``error:`` line naming
  the key, its value and who reads it, before the preset is even loaded.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from test_settings import Entry, ReadTrace, accepted_keys, assert_refused_in_one_line, branch_problems, check_entry, traced_runs

import cap_torch.nav.__main__ as nav_main
import cap_torch.nav.config as nav_config
from cap_torch.errors import run_cli
from cap_torch.nav.config import NavConfig

_TRAVERSE = ("experiments", "traverse", "only the traverse experiment runs the online learner, and its report prints these costs "
             "(cap_torch.nav.experiments.run_traverse, cap_torch.nav.report.write_report)")

#: Per subcommand, keys its runs here do not read, with the branch of the subcommand that does.
ON_BRANCH: dict[str, dict[str, tuple[str, object, str]]] = {
    "run": {},
    "learn": {},
    "report": {k: _TRAVERSE for k in (*(f"learner.{k}" for k in ("patch", "height_edges", "weights", "new_cluster", "match_radius",
                                                                    "count_cap", "votes", "min_valid")),
                                         "planner.unknown_tall", "planner.predicted_obstacle")},
}

NAV = {cmd: Entry(NavConfig, (nav_config, "load_nav_config"), nav_main.main, [cmd, "--config", "smoke", "--out={tmp}/nav"],
                  refused={k: "UNREAD" for k in nav_main.unread_keys(cmd)}, on_branch=ON_BRANCH[cmd])
       for cmd in nav_main.UNREAD}
REFUSED = [(cmd, key) for cmd in NAV for key in NAV[cmd].refused]


def check_nav(cmd: str, trace: ReadTrace) -> None:
    """``cmd``'s runs read every key outside its UNREAD table (or ON_BRANCH), and none inside it."""
    stale = {k: trace.read[k][0] for k in NAV[cmd].refused if k in trace.read}
    assert not stale, f"`nav {cmd}` reads {stale}, which UNREAD[{cmd!r}] in cap_torch/nav/__main__.py refuses: remove them there"
    check_entry(f"nav {cmd}", NAV[cmd], trace)


# --- unit tier ------------------------------------------------------------------------------------


def test_nav_unread_tables_name_settings_and_every_setting_has_a_reader():
    keys = list(accepted_keys(NavConfig))
    assert nav_main.nav_keys() == keys
    for cmd, entries in nav_main.UNREAD.items():
        assert set(ON_BRANCH[cmd]).isdisjoint(nav_main.unread_keys(cmd)), f"{cmd}: a key both refused and on a branch"
        for e in entries:
            assert any(k == e or k.startswith(e + ".") for k in keys), f"UNREAD[{cmd!r}] names {e!r}, not a [nav] setting"
    nobody = [k for k in keys if all(k in nav_main.unread_keys(c) for c in nav_main.UNREAD)]
    assert not nobody, f"no nav subcommand reads {nobody}: remove the dead fields"


@pytest.mark.parametrize("cmd, key", REFUSED, ids=[f"nav-{c}-{k}" for c, k in REFUSED])
def test_nav_unread_key_is_one_error_line_naming_its_readers(cmd, key, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(nav_config, "load_nav_config", lambda *a, **k: pytest.fail("loaded the preset before refusing"))
    err = assert_refused_in_one_line(f"nav {cmd}", NAV[cmd], key, tmp_path, capsys)
    readers = [c for c in NAV if key not in NAV[c].refused]
    assert f"`nav {cmd}`" in err and all(f"`nav {c}`" in err for c in readers), err


@pytest.mark.parametrize("argv, line", [
    (["report", "--world.layout=mulch"], "error: world.layout='mulch' has no effect on `nav report`, which never reads it (each experiment "
     "builds its own worlds (layout and size: cap_torch.nav.experiments.SIZES), runs its own methods and records nothing); it is read by "
     "`nav run` or `nav learn`"),
    (["learn", "--planner.radius", "0.5"], "error: planner.radius='0.5' has no effect on `nav learn`, which never reads it (it labels "
     "the cells of a recorded drive and counts their colours; eta, alpha, weight and unseen apply where the preferability is used); "
     "it is read by `nav run` or `nav report`"),
    (["run", "--worlds=3"], "error: worlds='3' has no effect on `nav run`, which never reads it (it drives one world with the loop's "
     "settings); it is read by `nav report`"),
    (["run", "--preference.d-far=5"], "error: preference.d_far='5' has no effect on `nav run`, which never reads it (it drives one "
     "world with the loop's settings); it is read by `nav learn` or `nav report`"),
])
def test_nav_one_unread_key_per_subcommand(argv, line, tmp_path, capsys, monkeypatch):
    """``report --world.layout=mulch`` changed nothing (each experiment builds its own world): one line, before any work."""
    monkeypatch.setattr(nav_config, "load_nav_config", lambda *a, **k: pytest.fail("loaded the preset before refusing"))
    assert run_cli(nav_main.main, [argv[0], "--config", "smoke", f"--out={tmp_path / 'out'}", *argv[1:]]) == 2
    assert capsys.readouterr().err == line + "\n"
    assert list(tmp_path.iterdir()) == []


def test_nav_preset_values_and_read_keys_pass(monkeypatch):
    """The smoke preset sets world.layout and size, which ``report`` never reads: only overrides are refused."""
    import cap_torch.nav.report as report

    seen = []
    monkeypatch.setattr(report, "write_report", lambda cfg, out: seen.append(cfg) or out)
    assert run_cli(nav_main.main, ["report", "--config", "smoke", "--worlds=1", "--experiments", "mulch", "--world.cell=0.2"]) == 0
    assert seen[0].world.layout == "open" and seen[0].worlds == 1 and seen[0].world.cell == 0.2


def test_nav_branch_entries_are_checked(monkeypatch):
    trace = ReadTrace(NavConfig)
    trace.adopt(NavConfig())
    trace.read["experiments"] = ("here", ("mulch",))
    assert branch_problems(NAV["report"], trace) == []
    trace.read["learner.patch"] = ("here", 12)
    assert "remove it from on_branch" in branch_problems(NAV["report"], trace)[0]
    del trace.read["learner.patch"]
    trace.read["experiments"] = ("here", ("mulch", "traverse"))
    assert "took its branch" in branch_problems(NAV["report"], trace)[0]
    monkeypatch.setattr(NAV["report"], "on_branch", {"learner.patch": ("experiment", "traverse", "a typo")})
    assert "experiment is not an accepted key" in branch_problems(NAV["report"], trace)[0]
    trace.read["experiments"] = ("here", ("mulch",))
    trace.read["method"] = ("here", "learned")
    monkeypatch.setitem(NAV["report"].refused, "method", "UNREAD")
    with pytest.raises(AssertionError, match="reads .*method.*remove them there"):
        check_nav("report", trace)


# --- slow tier: a tiny real run of each subcommand ---------------------------------------------------


@pytest.fixture(scope="module")
def nav_recording(tmp_path_factory) -> tuple[Path, ReadTrace]:
    """``run --record=true`` on a small mulch world (traced), the recording ``learn`` reads."""
    out = tmp_path_factory.mktemp("nav") / "run"
    with pytest.MonkeyPatch.context() as mp:
        trace = traced_runs(NAV["run"], [["run", "--config", "smoke", "--world.layout=mulch", "--record=true", f"--out={out}"]], mp)
    return out, trace


@pytest.mark.slow
def test_nav_run_reads_every_setting(nav_recording):
    check_nav("run", nav_recording[1])


@pytest.mark.slow
def test_nav_learn_reads_every_setting(nav_recording, monkeypatch):
    out = nav_recording[0]
    check_nav("learn", traced_runs(NAV["learn"], [["learn", "--config", "smoke", "--world.layout=mulch", f"--out={out}"]], monkeypatch))


@pytest.mark.slow
def test_nav_report_reads_every_setting(tmp_path, monkeypatch):
    runs = [["report", "--config", "smoke", "--experiments=mulch", f"--out={tmp_path / 'report'}"]]
    check_nav("report", traced_runs(NAV["report"], runs, monkeypatch))
