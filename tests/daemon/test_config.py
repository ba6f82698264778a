"""Configuration: defaults, the example file, overrides, and every kind of bad input."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from focusd.daemon import cli
from focusd.daemon.config import (
    SECTIONS,
    ConfigError,
    ReducedPreset,
    check_output_dir,
    load_config,
    parse_override,
)

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "systemd" / "focusd.toml.example"


def test_default_is_the_simulated_camera(monkeypatch):
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    config = load_config()
    assert config.camera.driver == "sim"
    assert config.camera.options["scene"] == "layers"
    assert config.outputs.directory == "focusd-out"
    assert config.triggers.socket == str(Path("focusd-out") / "control.sock")
    assert config.triggers.queue_size == 1


def test_systemd_directories_give_the_defaults(monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/focusd")
    monkeypatch.setenv("RUNTIME_DIRECTORY", "/run/focusd")
    config = load_config()
    assert config.outputs.directory == "/var/lib/focusd"
    assert config.triggers.socket == "/run/focusd/control.sock"


def test_example_file_loads_and_documents_every_key():
    config = load_config(EXAMPLE)
    assert config.camera.driver == "picamera2"
    text = EXAMPLE.read_text()
    for section, cls in SECTIONS.items():
        assert re.search(rf"^\[{section}\]", text, re.M), section
        for f in dataclasses.fields(cls):
            if f.name == "reduced":
                assert "[[processing.reduced]]" in text
                continue
            assert re.search(rf"^#? ?{f.name} = ", text, re.M), f"{section}.{f.name} undocumented"
    for f in dataclasses.fields(ReducedPreset):
        assert re.search(rf"^# {f.name} = ", text, re.M), f"reduced.{f.name} undocumented"


def test_overrides_and_shorthands(tmp_path):
    config = load_config(
        EXAMPLE,
        ["sweep.slices=24", "camera.driver=sim", 'outputs.allfocus_formats=["exr"]',
         'processing.reduced=[{name="portrait", focus_dpt=2.0, f_number=1.0}]'],
        output_dir=tmp_path / "o", socket_path=tmp_path / "s.sock",
    )
    assert config.sweep.slices == 24
    assert config.camera.driver == "sim"
    assert config.outputs.allfocus_formats == ("exr",)
    assert config.processing.reduced[0] == ReducedPreset("portrait", 2.0, 1.0, None)
    assert config.outputs.directory == str(tmp_path / "o")
    assert config.triggers.socket == str(tmp_path / "s.sock")
    assert parse_override("camera.options={scene='tilted'}") == ("camera", "options",
                                                                  {"scene": "tilted"})


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (["sweep.slcies=3"], r"sweep\.slcies: unknown key; did you mean 'slices'"),
        (["swep.slices=3"], r"unknown section 'swep'.*did you mean 'sweep'"),
        (["camera.driver=picam"], r"did you mean 'picamera2'"),
        (["sweep.slices=1"], r"sweep\.slices: 1 is out of range; it must be >= 2"),
        (["sweep.slices=2.5"], r"sweep\.slices: expected an integer"),
        (["outputs.save_stack=1"], r"outputs\.save_stack: expected true or false"),
        (["sweep.near_dpt=1", "sweep.far_dpt=2"], r"not nearer than far_dpt"),
        (["triggers.socket_mode=\"rw\""], r"socket_mode.*not an octal mode"),
        (["outputs.allfocus_formats=[\"jpg\"]"], r"did you mean 'jpeg'"),
        (['processing.reduced=[{name="a b", k=1.0, focus_dpt=1.0}]'], r"not a usable file name"),
        (['processing.reduced=[{name="a", k=1.0}]'], r"needs a focus distance"),
        (['processing.reduced=[{name="a", f_number=1.0}]'], r"needs a focus distance"),
        (['processing.reduced=[{name="a", focus_dpt=1.0}]'], r"exactly one of f_number"),
        (["retention.max_gb=-1"], r"retention\.max_gb: -1\.0 is out of range"),
        (["triggers.button=\"fifo\""], r"button_fifo"),
        (["nodot=3"], r"expected section\.key=value"),
    ],
)
def test_bad_values_name_key_problem_and_fix(overrides, expected):
    with pytest.raises(ConfigError, match=expected):
        load_config(None, overrides)


def test_bad_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sweep]\nslices = = 3\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: TOML syntax error"):
        load_config(bad)
    with pytest.raises(ConfigError, match=r"cannot read config"):
        load_config(tmp_path / "missing.toml")
    typo = tmp_path / "typo.toml"
    typo.write_text("[outputs]\nsave_stak = true\n")
    with pytest.raises(ConfigError, match=r"typo\.toml: outputs\.save_stak: unknown key; did you "
                                          r"mean 'save_stack'"):
        load_config(typo)


def test_corrupt_config_exits_2(tmp_path, capsys):
    bad = tmp_path / "corrupt.toml"
    bad.write_bytes(b"\xff\xfe[camera\x00")
    assert cli.main(["run", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "corrupt.toml" in err and err.count("\n") == 1


def test_check_prints_the_validated_config(tmp_path, capsys):
    assert cli.main(["run", "--check", "--output", str(tmp_path), "--set", "sweep.slices=5"]) == 0
    assert '"slices": 5' in capsys.readouterr().out


def test_output_dir_must_be_writable_with_room(tmp_path):
    config = load_config(output_dir=tmp_path / "new")
    assert check_output_dir(config).is_dir()
    with pytest.raises(ConfigError, match=r"MB free, one stack needs"):
        check_output_dir(config, needed_bytes=1 << 62)
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match=r"outputs\.directory.*not writable"):
        check_output_dir(load_config(output_dir=blocker / "sub"))
