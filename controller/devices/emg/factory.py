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
"""

from __future__ import annotations

import math
from collections.abc import Callable
from urllib.parse import parse_qsl

from controller.core.emg import Calibration, EmgConfigError, EmgFilterParams
from controller.devices.base import EmgSource

KINDS: dict[str, str] = {
    "slider": "slider",
    "script": "script:FILE.json",
    "lsl": "lsl:NAME or lsl-type:TYPE",
    "brainflow": "brainflow:BOARD[?param=value...]",
    "serial": "serial://DEVICE[?baud=115200&rate=1000]",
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
            kwargs["baud"] = int(_number("baud", options["baud"], int))
        if "rate" in options:
            kwargs["rate_hz"] = float(_number("rate", options["rate"], float))
        if "channels" in options:
            kwargs["n_channels"] = int(_number("channels", options["channels"], int))
        if "mode" in options:
            kwargs["mode"] = options["mode"]
        return SerialEmg(target, **kwargs)  # type: ignore[arg-type]
    kinds = "; ".join(KINDS.values())
    raise ValueError(f"unknown EMG source {url!r}; use one of: {kinds}")
