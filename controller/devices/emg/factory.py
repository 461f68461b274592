"""``make_emg_source(url)``: an EMG source from a short URL (CLI ``--emg``, the page, the API).

=====================================  ===========================================================
URL                                    source
=====================================  ===========================================================
``slider``                             :class:`~controller.devices.emg.slider.SliderEmg`
``script:FILE.json``                   :class:`~controller.devices.emg.script.ScriptedEmg`
``lsl:NAME``, ``lsl-type:TYPE``        :class:`~controller.devices.emg.lsl.LslEmg` by name / type
``brainflow:BOARD``                    :class:`~controller.devices.emg.brainflow.BrainFlowEmg`
``serial://DEVICE``                    :class:`~controller.devices.emg.serial_emg.SerialEmg`
=====================================  ===========================================================

Query parameters (``?a=1&b=2``) set options. Every device source takes ``channel`` (an int,
or a comma list), the processing options ``band_low``, ``band_high``, ``band_order``
(Hz, int), ``notch`` (Hz, ``50``/``60``), ``notch_q``, ``envelope`` (``lowpass``/``rms``),
``envelope_hz``, ``rms_window_s``, ``cap``, and the calibration ``rest`` and ``max`` (the
envelope at rest and at maximum contraction, in the device's units). Besides:

- ``lsl``: ``mode`` (``auto``/``raw``/``level``), ``timeout`` (resolve timeout, s);
- ``brainflow``: BOARD is a name (``synthetic``, ``cyton``, ``playback_file``) or an int id;
  the ``BrainFlowInputParams`` fields (``serial_port``, ``mac_address``, ``ip_address``,
  ``ip_port``, ``ip_protocol``, ``other_info``, ``serial_number``, ``file``,
  ``master_board``, ``timeout``);
- ``serial``: ``baud``, ``rate`` (the device's sample rate, Hz), ``channels`` (values per
  line), ``mode`` (``raw``/``level``). DEVICE is a path (``serial:///dev/ttyACM0``) or a
  pyserial URL (``serial://loop://``).

A bad URL raises ``ValueError`` with the reason. pylsl and brainflow are imported only when
such a source is built or opened.

URLs from the API
-----------------
:func:`make_emg_source` trusts its caller: the command line (``myohand serve --emg``) is the
administrator and may name any file, device or pyserial URL. A URL that comes from a client
(``PUT /api/emg/source``) first passes :func:`check_api_url` (or :class:`ApiUrlPolicy`, built
from the server's settings), in the server's own process, so the rules hold whether the loop
runs as a thread or in its own process:

- only the kinds above (those ``GET /api/emg/sources`` lists and the page offers);
- ``script:NAME`` only names a regular file inside the script folder (``emg_script_dir``,
  default ``<data_dir>/scripts``): a relative NAME is taken in that folder; a NAME with a
  ``..`` component, an absolute path elsewhere, or a path whose symlinks resolve outside the
  folder is refused with one message (:data:`SCRIPT_OUTSIDE`) whether or not it exists; the
  URL handed on names the resolved file;
- ``serial://DEVICE`` only a serial device path: ``/dev/ttyXXX`` (not ``/dev/tty``, the
  server's own terminal, nor ``/dev/ttyN``, the virtual consoles), ``/dev/serial/by-id/*``,
  ``/dev/serial/by-path/*``, ``COMn``; never a pyserial URL handler (``socket://``,
  ``rfc2217://``, ``loop://``, ``spy://``, ``hwgrep://``, ``alt://``, ``cp2110://``), which
  open network connections or other ports — unless ``allow_url_handlers`` (the setting
  ``allow_serial_url_handlers``, for tests) lifts the serial rule;
- ``brainflow:`` without the parameters that reach files or the network (``file``,
  ``ip_address``, ``ip_port``, ``ip_protocol``, ``other_info``), its ``serial_port`` under the
  serial rule, its ``timeout`` at most :data:`API_MAX_TIMEOUT_S`: the playback and streaming
  boards, and network boards at a given address, are for the command line;
- ``lsl:``/``lsl-type:`` resolve streams by name or type, as the page offers (liblsl's own
  discovery; the URL chooses no address); ``timeout`` at most :data:`API_MAX_TIMEOUT_S`.

Error messages quote only the client's own URL, never a file's content (the script reader's
errors say where a file is wrong, not what it holds).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any
from urllib.parse import parse_qsl

from controller.core.emg import Calibration, EmgConfigError, EmgFilterParams
from controller.devices.base import EmgSource

KINDS: dict[str, str] = {
    "slider": "slider",
    "script": "script:FILE.json (a file in the server's EMG script folder)",
    "lsl": "lsl:NAME or lsl-type:TYPE",
    "brainflow": "brainflow:BOARD[?param=value...]",
    "serial": "serial://DEVICE[?baud=115200&rate=1000] (a port: /dev/ttyUSB0, COM3)",
}
"""Source kinds and the URL syntax of each."""

_PROCESSING_KEYS = {
    "band_low": ("band_low_hz", float),
    "band_high": ("band_high_hz", float),
    "band_order": ("band_order", int),
    "notch": ("notch_hz", float),
    "notch_q": ("notch_q", float),
    "envelope": ("envelope", str),
    "envelope_hz": ("envelope_cutoff_hz", float),
    "rms_window_s": ("rms_window_s", float),
    "cap": ("level_cap", float),
}
_COMMON_KEYS = {*_PROCESSING_KEYS, "channel", "rest", "max"}


def _number(key: str, text: str, kind: Callable[[str], float | int]) -> float | int:
    try:
        value = kind(text)
    except ValueError:
        raise ValueError(
            f"option {key}={text!r} must be a{'n int' if kind is int else ' number'}"
        ) from None
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"option {key} must be finite")
    return value


MAX_BAUD = 12_000_000
"""Fastest serial rate accepted (USB serial chips stop at 12 Mbaud)."""
MAX_RATE_HZ = 100_000.0
"""Highest EMG device sample rate accepted, Hz."""
MAX_CHANNELS = 256
"""Most values per serial line accepted."""


def _bounded(
    key: str, text: str, kind: Callable[[str], float | int], low: float, high: float
) -> float | int:
    value = _number(key, text, kind)
    if not low <= value <= high:
        raise ValueError(f"option {key}={text!r} must be in {low:g}..{high:g}")
    return value


def _split(url: str) -> tuple[str, dict[str, str]]:
    target, _, query = url.partition("?")
    options: dict[str, str] = {}
    for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)):
        if key in options:
            raise ValueError(f"option {key!r} given twice")
        options[key] = value
    return target, options


def _common(options: dict[str, str], extra: set[str]) -> dict[str, object]:
    """Options shared by the device sources -> keyword arguments."""
    unknown = set(options) - _COMMON_KEYS - extra
    if unknown:
        allowed = ", ".join(sorted(_COMMON_KEYS | extra))
        raise ValueError(f"unknown option(s) {', '.join(sorted(unknown))}; allowed: {allowed}")
    kwargs: dict[str, object] = {}
    if "channel" in options:
        parts = [p for p in options["channel"].split(",") if p.strip()]
        chans = [int(_number("channel", p.strip(), int)) for p in parts]
        if not chans:
            raise ValueError("option channel must list at least one channel")
        kwargs["channel"] = chans[0] if len(chans) == 1 else chans
    fields: dict[str, object] = {}
    for key, (name, kind) in _PROCESSING_KEYS.items():
        if key in options:
            text = options[key]
            fields[name] = text if kind is str else _number(key, text, kind)
    try:
        if fields:
            kwargs["processing"] = EmgFilterParams(**fields)  # type: ignore[arg-type]
        if "rest" in options or "max" in options:
            kwargs["calibration"] = Calibration(
                rest=float(_number("rest", options.get("rest", "0"), float)),
                max=float(_number("max", options.get("max", "1"), float)),
            )
    except EmgConfigError as exc:
        raise ValueError(f"bad EMG processing option: {exc}") from exc
    return kwargs


def make_emg_source(url: str) -> EmgSource:
    """Build (not open) the EMG source named by ``url`` (see the module docstring).

    Raises
    ------
    ValueError
        The URL is malformed, names an unknown kind or carries a bad option.
    """
    if not isinstance(url, str) or not url.strip():
        raise ValueError("EMG source URL must be a non-empty string")
    url = url.strip()
    if url == "slider":
        from controller.devices.emg.slider import SliderEmg

        return SliderEmg()
    if url.startswith("script:"):
        from controller.devices.emg.script import ScriptedEmg

        path = url.removeprefix("script:")
        if not path:
            raise ValueError("script: needs a file, e.g. script:steps.json")
        return ScriptedEmg.from_file(path)
    if url.startswith(("lsl:", "lsl-type:")):
        from controller.devices.emg.lsl import LslEmg

        scheme, _, rest = url.partition(":")
        target, options = _split(rest)
        if not target:
            raise ValueError(f"{scheme}: needs a stream {'type' if '-' in scheme else 'name'}")
        kwargs = _common(options, {"mode", "timeout"})
        if "mode" in options:
            kwargs["mode"] = options["mode"]
        if "timeout" in options:
            kwargs["resolve_timeout_s"] = float(_number("timeout", options["timeout"], float))
        if scheme == "lsl":
            return LslEmg(name=target, **kwargs)  # type: ignore[arg-type]
        return LslEmg(stream_type=target, **kwargs)  # type: ignore[arg-type]
    if url.startswith("brainflow:"):
        from controller.devices.emg.brainflow import PARAM_FIELDS, BrainFlowEmg

        target, options = _split(url.removeprefix("brainflow:"))
        if not target:
            raise ValueError("brainflow: needs a board, e.g. brainflow:synthetic")
        kwargs = _common(options, set(PARAM_FIELDS))
        params = {k: v for k, v in options.items() if k in PARAM_FIELDS}
        return BrainFlowEmg(target, params=params, **kwargs)  # type: ignore[arg-type]
    if url.startswith("serial://"):
        from controller.devices.emg.serial_emg import SerialEmg

        target, options = _split(url.removeprefix("serial://"))
        if not target:
            raise ValueError("serial:// needs a device, e.g. serial:///dev/ttyACM0")
        kwargs = _common(options, {"baud", "rate", "channels", "mode"})
        if "baud" in options:
            kwargs["baud"] = int(_bounded("baud", options["baud"], int, 50, MAX_BAUD))
        if "rate" in options:
            kwargs["rate_hz"] = float(_bounded("rate", options["rate"], float, 1, MAX_RATE_HZ))
        if "channels" in options:
            channels = _bounded("channels", options["channels"], int, 1, MAX_CHANNELS)
            kwargs["n_channels"] = int(channels)
        if "mode" in options:
            kwargs["mode"] = options["mode"]
        return SerialEmg(target, **kwargs)  # type: ignore[arg-type]
    kinds = "; ".join(KINDS.values())
    raise ValueError(f"unknown EMG source {url!r}; use one of: {kinds}")


# -- URLs from the API ------------------------------------------------------------------------

SCRIPT_OUTSIDE = "script: names a file inside the EMG script folder (e.g. script:steps.json)"
"""The one answer to a script path outside the folder, whether or not it exists."""

API_MAX_TIMEOUT_S = 30.0
"""Longest device timeout (``lsl`` resolve, BrainFlow ``timeout``) a client may ask for, s."""

BRAINFLOW_API_REFUSED = frozenset({"file", "ip_address", "ip_port", "ip_protocol", "other_info"})
"""BrainFlow parameters that reach files or the network: command line only."""

_SERIAL_DEVICE = re.compile(
    r"/dev/tty[A-Za-z.][A-Za-z0-9_.+-]*"  # ttyS0, ttyUSB0, ttyACM0, ttyAMA0, tty.usbserial-X
    r"|/dev/serial/by-(?:id|path)/[A-Za-z0-9_.:+@,=-]+"  # udev's stable names
    r"|(?:\\\\\.\\)?COM[1-9][0-9]{0,2}",  # COM3, \\.\COM12
    re.ASCII | re.IGNORECASE,
)
_SERIAL_HELP = (
    "serial:// takes a serial device (/dev/ttyUSB0, /dev/ttyACM0, /dev/serial/by-id/..., COM3); "
    "pyserial URLs (socket://, rfc2217://, loop://, ...) are not accepted from the API"
)


def is_serial_device(target: str) -> bool:
    """Whether ``target`` is a serial device path the API accepts (see the module docstring)."""
    if not _SERIAL_DEVICE.fullmatch(target):
        return False
    return not any(part in (".", "..") for part in target.split("/"))


def _check_device(target: str, allow_url_handlers: bool, what: str = "serial://") -> None:
    if allow_url_handlers:
        return
    if not is_serial_device(target):
        raise ValueError(f"{_SERIAL_HELP}; got {what} {target!r}")


def _check_timeout(options: dict[str, str], key: str) -> None:
    if key in options:
        value = _number(key, options[key], float)
        if not 0 < value <= API_MAX_TIMEOUT_S:
            raise ValueError(f"option {key} must be > 0 and <= {API_MAX_TIMEOUT_S:g} s")


def resolve_script(name: str, script_dir: str | Path) -> Path:
    """The file ``name`` (relative to ``script_dir``, or absolute inside it) names, resolved.

    ``ValueError`` with :data:`SCRIPT_OUTSIDE` for a ``..`` component, a path outside the
    folder, or one whose symlinks lead out of it (the same message whether or not the target
    exists); a path inside that is missing or not a regular file gets its own message.
    """
    root = Path(script_dir).resolve()
    given = PurePath(name)
    if ".." in given.parts:
        raise ValueError(SCRIPT_OUTSIDE)
    if given.is_absolute():
        lexical = {Path(script_dir).absolute(), root}
        if not any(given.is_relative_to(r) for r in lexical):
            raise ValueError(SCRIPT_OUTSIDE)
        candidate = Path(given)
    else:
        candidate = root / given
    try:
        resolved = candidate.resolve()
    except (OSError, RuntimeError):  # a symlink loop
        raise ValueError(SCRIPT_OUTSIDE) from None
    if resolved == root or not resolved.is_relative_to(root):
        raise ValueError(SCRIPT_OUTSIDE)
    if not resolved.exists():
        raise ValueError(f"no EMG script {name!r} in the script folder")
    if not resolved.is_file():
        raise ValueError(f"EMG script {name!r} is not a regular file")
    return resolved


def check_api_url(
    url: object, *, script_dir: str | Path | None, allow_url_handlers: bool = False
) -> str:
    """Check an EMG source URL a client sent; return the URL to build (see the module docstring).

    Parameters
    ----------
    url : str
        The client's URL.
    script_dir : path or None
        The folder ``script:`` may read from; ``None`` refuses ``script:``.
    allow_url_handlers : bool
        Lift the serial rule (pyserial URLs, any device path): tests only.

    Returns
    -------
    str
        The URL, stripped; a ``script:`` URL names the resolved file.

    Raises
    ------
    ValueError
        The URL is not one a client may use (the message says why); other mistakes (a bad
        option value) are left to :func:`make_emg_source`.
    """
    if not isinstance(url, str) or not url.strip():
        raise ValueError("EMG source URL must be a non-empty string")
    url = url.strip()
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in url):
        raise ValueError("EMG source URL must not contain control characters")
    if url == "slider":
        return url
    if url.startswith("script:"):
        name = url.removeprefix("script:")
        if not name:
            raise ValueError("script: needs a file, e.g. script:steps.json")
        if script_dir is None:
            raise ValueError("script: sources are not enabled on this server")
        return f"script:{resolve_script(name, script_dir)}"
    if url.startswith(("lsl:", "lsl-type:")):
        _, options = _split(url.partition(":")[2])
        _check_timeout(options, "timeout")
        return url
    if url.startswith("brainflow:"):
        _, options = _split(url.removeprefix("brainflow:"))
        refused = sorted(BRAINFLOW_API_REFUSED & set(options))
        if refused:
            raise ValueError(
                f"BrainFlow parameter(s) {', '.join(refused)} reach files or the network and "
                "are accepted only on the command line (myohand serve --emg)"
            )
        if "serial_port" in options:
            _check_device(options["serial_port"], allow_url_handlers, "serial_port")
        _check_timeout(options, "timeout")
        return url
    if url.startswith("serial://"):
        target, _ = _split(url.removeprefix("serial://"))
        if not target:
            raise ValueError("serial:// needs a device, e.g. serial:///dev/ttyACM0")
        _check_device(target, allow_url_handlers)
        return url
    kinds = "; ".join(KINDS.values())
    raise ValueError(f"unknown EMG source {url!r}; use one of: {kinds}")


@dataclass(frozen=True, slots=True)
class ApiUrlPolicy:
    """:func:`check_api_url` with a server's settings: ``policy.check(url)``."""

    script_dir: Path | None
    allow_url_handlers: bool = False

    @classmethod
    def from_settings(cls, settings: Any) -> ApiUrlPolicy:
        """From ``server.settings.Settings``: ``emg_script_dir`` (default
        ``<data_dir>/scripts``) and ``allow_serial_url_handlers``."""
        folder = settings.emg_script_dir
        if folder is None:
            folder = Path(settings.data_dir) / "scripts"
        return cls(Path(folder), bool(settings.allow_serial_url_handlers))

    def check(self, url: object) -> str:
        return check_api_url(
            url, script_dir=self.script_dir, allow_url_handlers=self.allow_url_handlers
        )
