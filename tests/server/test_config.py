"""Settings: one source of defaults, every setting documented, ``myohand config`` says where
each value came from (and never prints the token)."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest

from controller.runtime.console import ConsoleConfig
from controller.runtime.process import ProcessOptions
from server.cli import main
from server.config_doc import render_markdown
from server.consoles import console_config, process_options
from server.settings import ESSENTIAL, GROUPS, SERVER_OVERRIDES, Settings

ROOT = Path(__file__).resolve().parents[2]


def test_docs_configuration_md_is_current() -> None:
    # Regenerate with: myohand config --markdown > docs/configuration.md
    assert (ROOT / "docs" / "configuration.md").read_text() == render_markdown()


def test_every_setting_is_in_one_group_and_documented() -> None:
    grouped = [name for names in GROUPS.values() for name in names]
    assert sorted(grouped) == sorted(Settings.model_fields)
    assert len(grouped) == len(set(grouped))
    assert len(ESSENTIAL) == 10 and set(ESSENTIAL) <= set(Settings.model_fields)
    for name, info in Settings.model_fields.items():
        assert info.description, f"{name} has no description"


def test_the_readme_table_lists_the_essential_settings() -> None:
    readme = (ROOT / "README.md").read_text()
    section = readme.split("### Configuration", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `MYOHAND_(\w+)`", section, flags=re.M)
    assert [r.lower() for r in rows] == list(ESSENTIAL)
    assert "docs/configuration.md" in section


def test_the_console_defaults_are_the_controllers_own() -> None:
    ours = console_config(Settings())
    theirs = ConsoleConfig()
    overridden = {field.split(".")[1] for field, _, _ in SERVER_OVERRIDES.values()}
    for f in dataclasses.fields(ConsoleConfig):
        if f.name in overridden:
            continue
        assert getattr(ours, f.name) == getattr(theirs, f.name), f.name
    assert ours.rt_priority == SERVER_OVERRIDES["loop_rt_priority"][2]
    assert theirs.rt_priority == SERVER_OVERRIDES["loop_rt_priority"][1]
    options = process_options(Settings(loop_cpu="off"))
    library = ProcessOptions()
    assert (options.nice, options.switch_interval_s) == (library.nice, library.switch_interval_s)
    assert Settings().object_stiffness_nmm_per_rad is None  # the kind's own (rigid: 1e5)


def test_config_prints_values_and_sources_and_hides_the_token(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    secret = "s3cret-token-of-the-lab-1234"
    monkeypatch.setenv("MYOHAND_GRIP_LIMIT_NMM", "250")
    assert main(["config", "--port", "9123", "--token", secret]) == 0
    text = capsys.readouterr().out
    assert secret not in text
    assert re.search(r"^port +\= 9123  \(option\)$", text, flags=re.M)
    assert re.search(r"^grip_limit_nmm += 250\.0  \(MYOHAND_GRIP_LIMIT_NMM\)$", text, flags=re.M)
    assert re.search(r"^rate_hz += 1000\.0  \(default\)$", text, flags=re.M)
    assert "# loop placement (advanced)" in text
    assert main(["config", "--json", "--token", secret]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["token"]["value"] == f"(set, {len(secret)} characters)"
    assert rows["grip_limit_nmm"]["source"] == "environment"
    assert set(rows) == set(Settings.model_fields)


def test_config_refuses_a_bad_value_naming_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("MYOHAND_WATCHDOG_S", "-1")
    assert main(["config"]) == 2
    assert "watchdog_s" in capsys.readouterr().err
