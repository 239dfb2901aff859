# The benches' shared --state-dir option and the taught state they prepare with the demo when it is missing.
from __future__ import annotations

import argparse
from pathlib import Path

from firmware_io.sim.bench import common
from firmware_io.sim.trial import demo_run


def test_state_dir_argument_is_an_optional_path():
    p = argparse.ArgumentParser()
    common.add_state_dir_argument(p)
    assert p.parse_args([]).state_dir is None
    assert p.parse_args(["--state-dir", "/tmp/s"]).state_dir == Path("/tmp/s")


def test_an_empty_state_is_taught_by_the_demo_with_its_output_on_stderr(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_demo(prep: argparse.Namespace) -> int:
        calls.append(prep)
        print("demo says")
        return 1 if len(calls) > 1 else 0

    monkeypatch.setattr(demo_run, "run", fake_demo)
    assert not common.is_taught(tmp_path)
    assert common.ensure_taught_state(tmp_path, 7)
    assert (calls[0].state_dir, calls[0].seed, calls[0].products) == (tmp_path, 7, 1)
    out, err = capsys.readouterr()
    assert out == "" and "demo says" in err and f"preparing {tmp_path}" in err
    assert not common.ensure_taught_state(tmp_path, 7)  # the demo failed (the fake left nothing taught)


def test_a_taught_state_is_used_as_it_is(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "is_taught", lambda state_dir: state_dir == tmp_path)
    monkeypatch.setattr(demo_run, "run", lambda prep: (_ for _ in ()).throw(AssertionError("demo ran")))
    assert common.ensure_taught_state(tmp_path, 1)
