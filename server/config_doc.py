"""Every setting, its value and where it came from: ``myohand config`` and
``docs/configuration.md`` (generated here; ``tests/server/test_config.py`` checks it is current).

The source of a value is ``option`` (a command-line option), ``environment`` (its
``MYOHAND_*`` variable) or ``default`` (:class:`server.settings.Settings`). The token is never
printed, only whether it is set and how long it is.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from pydantic.fields import FieldInfo

from server.settings import ESSENTIAL, GROUPS, SERVER_OVERRIDES, Settings

SECRETS = frozenset({"token"})
"""Settings whose value is never shown."""

ENV_PREFIX = str(Settings.model_config.get("env_prefix", ""))


@dataclass(frozen=True)
class SettingRow:
    name: str
    env: str
    group: str
    value: Any
    default: Any
    source: str
    description: str
    essential: bool


def env_name(name: str) -> str:
    return f"{ENV_PREFIX}{name}".upper()


def _shown(name: str, value: Any) -> Any:
    if name in SECRETS:
        return None if value is None else f"(set, {len(str(value))} characters)"
    if isinstance(value, tuple):
        return list(value)
    if hasattr(value, "__fspath__"):
        return os.fspath(value)
    return value


def _description(info: FieldInfo) -> str:
    return " ".join((info.description or "").split())


def _group_of() -> dict[str, str]:
    return {name: group for group, names in GROUPS.items() for name in names}


def setting_rows(settings: Settings, options: Iterable[str] = ()) -> list[SettingRow]:
    """One row per setting of ``settings``, in :data:`GROUPS` order; ``options`` are the names
    the command line set."""
    given = set(options)
    environ = {k.upper() for k in os.environ}
    group_of = _group_of()
    rows = []
    for names in GROUPS.values():
        for name in names:
            info = Settings.model_fields[name]
            env = env_name(name)
            if name in given:
                source = "option"
            elif env in environ:
                source = "environment"
            else:
                source = "default"
            rows.append(
                SettingRow(
                    name=name,
                    env=env,
                    group=group_of[name],
                    value=_shown(name, getattr(settings, name)),
                    default=_shown(name, info.get_default(call_default_factory=True)),
                    source=source,
                    description=_description(info),
                    essential=name in ESSENTIAL,
                )
            )
    return rows


def render_text(rows: list[SettingRow]) -> str:
    """``myohand config``'s table: per group, ``name = value  (source)``."""
    width = max(len(r.name) for r in rows)
    lines: list[str] = []
    group = None
    for r in rows:
        if r.group != group:
            group = r.group
            lines += [""] if lines else []
            lines.append(f"# {group}")
        where = r.env if r.source == "environment" else r.source
        lines.append(f"{r.name:<{width}} = {json.dumps(r.value)}  ({where})")
    return "\n".join(lines) + "\n"


def render_json(rows: list[SettingRow]) -> str:
    return json.dumps(
        [
            {
                "name": r.name,
                "env": r.env,
                "group": r.group,
                "value": r.value,
                "default": r.default,
                "source": r.source,
            }
            for r in rows
        ],
        indent=2,
    )


def _cell(value: Any) -> str:
    text = "" if value is None else json.dumps(value)
    return f"`{text}`" if text else "—"


def render_markdown() -> str:
    """``docs/configuration.md``: every setting with its variable, default and meaning."""
    rows = setting_rows(Settings.model_construct(), ())
    out = [
        "# Configuration",
        "",
        "<!-- Generated from server/settings.py by `myohand config --markdown`; do not edit. -->",
        "",
        "Every setting of `myohand serve` is an environment variable with the `MYOHAND_`",
        "prefix; the options of `myohand serve` (`--host`, `--port`, `--viser-port`, `--hand`,",
        "`--emg`, `--data-dir`, `--rate-hz`, `--token`, `--lsl-outlet`, `--log-format`) override",
        "them. `myohand config [options]` prints every setting with its value and where it came",
        "from (option, environment or default). Lists (`MYOHAND_ALLOWED_HOSTS`, ...) are",
        "comma-separated. Units are in the names. The ten a lab user needs are marked **★** and",
        "listed in the README.",
        "",
        "Where a setting configures a controller object its default is that object's own.",
        "Two defaults differ on purpose from the object's (a console a script builds runs at",
        "normal priority and leaves the CPU alone; the operator console does not):",
        "",
    ]
    for name, (field, library, server) in SERVER_OVERRIDES.items():
        out.append(f"- `{name}`: `{server}` (`{field}` defaults to `{library}`)")
    group = None
    for r in rows:
        if r.group != group:
            group = r.group
            out += ["", f"## {group}", ""]
            if group == "loop placement (advanced)":
                out += [
                    "Where and how the 1 kHz loop runs. The defaults suit a lab PC with two or",
                    'more CPUs (docs/architecture.md, "Process mode"); change them to measure.',
                    "",
                ]
            out += ["| setting | variable | default | meaning |", "|---|---|---|---|"]
        star = " **★**" if r.essential else ""
        out.append(
            f"| `{r.name}`{star} | `{r.env}` | {_cell(r.default)} | {r.description or '—'} |"
        )
    return "\n".join(out) + "\n"
