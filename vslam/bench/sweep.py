"""``vslam bench --sweep KEY=V1,V2,...``: a suite run over values of one :class:`~vslam.slam.config.SlamConfig`
field, and its table (one column per value).

Each run of a sweep is ``python -m vslam.bench.launch --set KEY=VALUE run ...`` (:mod:`vslam.bench.launch`),
the ``vslam run`` command with the field set on top of the run's own settings. Its folder is
``OUT/<entry>/<KEY>=<VALUE>/run<k>`` and its table row ``<entry> [KEY=VALUE]``.
"""

from __future__ import annotations

import json
import re
import types
import typing
from dataclasses import dataclass, fields
from typing import Any

from vslam.bench.records import BenchRow
from vslam.errors import InputError
from vslam.slam.config import SlamConfig

#: fields a sweep may not set: the bench gives every run its own seed (``run - 1``)
NOT_SWEPT = frozenset({"seed"})

_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}
_NONE = {"none", "null"}

#: a scalar a SlamConfig field holds
Value = int | float | bool | str | None


@dataclass(frozen=True)
class Setting:
    """One value of a swept field: what one column of a sweep table, and its runs, have in common."""

    key: str
    """The :class:`SlamConfig` field."""
    value: Value
    """The field's value, of the field's type."""
    text: str
    """The value as the user wrote it (the column heading and the folder name)."""

    @property
    def label(self) -> str:
        """``KEY=TEXT``: the column heading, and the suffix of the rows' names."""
        return f"{self.key}={self.text}"

    @property
    def folder(self) -> str:
        """The folder of the setting's runs inside the entry's: the label, with characters other than letters,
        digits and ``=._-`` replaced by ``_``."""
        return re.sub(r"[^A-Za-z0-9=._-]", "_", self.label)

    @property
    def argument(self) -> str:
        """``KEY=JSON``: the ``--set`` argument of :mod:`vslam.bench.launch`."""
        return f"{self.key}={json.dumps(self.value)}"


@dataclass(frozen=True)
class Sweep:
    """A field and the values a suite is run with."""

    key: str
    """The :class:`SlamConfig` field."""
    settings: tuple[Setting, ...]
    """One per value, in the order given."""

    @property
    def labels(self) -> tuple[str, ...]:
        """The settings' labels (the columns of the sweep table)."""
        return tuple(s.label for s in self.settings)


def field_types() -> dict[str, Any]:
    """The :class:`SlamConfig` fields and their types."""
    hints = typing.get_type_hints(SlamConfig)
    return {f.name: hints[f.name] for f in fields(SlamConfig)}


def _convert(key: str, kind: Any, text: str) -> Value:
    """``text`` as a value of the field type ``kind``; :class:`InputError` when it is not one."""
    low = text.lower()
    options = typing.get_args(kind) if isinstance(kind, types.UnionType) else (kind,)
    if type(None) in options and low in _NONE:
        return None
    base = next(t for t in options if t is not type(None))
    if base is bool:
        if low in _TRUE | _FALSE:
            return low in _TRUE
        raise InputError(f"--sweep {key}: '{text}' is not a boolean (true / false)")
    if base is int:
        try:
            return int(text)
        except ValueError:
            raise InputError(f"--sweep {key}: '{text}' is not an integer") from None
    if base is float:
        try:
            return float(text)
        except ValueError:
            raise InputError(f"--sweep {key}: '{text}' is not a number") from None
    return text


def parse_sweep(spec: str) -> Sweep:
    """``KEY=V1,V2,...`` as a :class:`Sweep`; :class:`InputError` in one line for an unknown field, a value not of
    the field's type, or a repeated value."""
    key, sep, rest = spec.partition("=")
    key = key.strip()
    known = field_types()
    if not sep or not key:
        raise InputError(f"--sweep wants KEY=V1,V2,... (a SlamConfig field and its values), got '{spec}'")
    if key not in known:
        close = [k for k in known if key.lower() in k.lower() or k.lower() in key.lower()]
        hint = f" (did you mean {', '.join(close[:5])}?)" if close else " (see vslam/slam/config.py)"
        raise InputError(f"--sweep: '{key}' is not a SlamConfig field{hint}")
    if key in NOT_SWEPT:
        raise InputError(f"--sweep: '{key}' cannot be swept: the bench gives each run its own seed (run - 1)")
    texts = [t.strip() for t in rest.split(",")]
    if not rest.strip() or any(not t for t in texts):
        raise InputError(f"--sweep {key}: empty value in '{rest}' (values are separated by commas)")
    settings = tuple(Setting(key, _convert(key, known[key], t), t) for t in texts)
    values = [json.dumps(s.value) for s in settings]
    repeated = sorted({t for t, v in zip(texts, values, strict=True) if values.count(v) > 1})
    if repeated:
        raise InputError(f"--sweep {key}: repeated value {', '.join(repeated)}")
    folders = [s.folder for s in settings]
    if len(set(folders)) < len(folders):
        raise InputError(f"--sweep {key}: values {', '.join(texts)} would share an output folder")
    return Sweep(key, settings)


def parse_settings(arguments: list[str]) -> dict[str, Value]:
    """``--set KEY=JSON`` arguments (:attr:`Setting.argument`) as field values; :class:`InputError` for an unknown
    field or a value that is not JSON."""
    known = field_types()
    out: dict[str, Value] = {}
    for arg in arguments:
        key, sep, raw = arg.partition("=")
        if not sep or key not in known:
            raise InputError(f"--set: '{arg}' is not SLAMCONFIG_FIELD=JSON_VALUE")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            raise InputError(f"--set {key}: '{raw}' is not a JSON value") from None
    return out


# ------------------------------------------------------------------------------------------------ table

_METRICS = ("ATE rmse m, median [min-max]", "tracked % (after init)", "track ms median", "feed fps",
            "runs (failed)")


def _range(values: list[float] | None, digits: int) -> str:
    if values is None:
        return "-"
    med, lo, hi = values
    return f"{med:.{digits}f}" if lo == hi else f"{med:.{digits}f} [{lo:.{digits}f}-{hi:.{digits}f}]"


def _cells(row: BenchRow) -> tuple[str, ...]:
    tracked = _range(row.tracked_pct, 1)
    if row.tracked_after_init_pct is not None:
        tracked += f" ({row.tracked_after_init_pct:.1f})"
    track = "-" if row.track_ms_median is None else f"{row.track_ms_median:.1f}"
    fps = "-" if row.feed_fps is None else f"{row.feed_fps:.1f}"
    return (_range(row.ate_m, 4), tracked, track, fps, f"{row.runs} ({row.failed})")


def sweep_table(sweep: Sweep, rows: list[tuple[str, list[BenchRow]]]) -> str:
    """The Markdown table of a sweep: for each entry (``rows``: its name and its rows, one per setting, in the
    sweep's order) one line per metric, one column per value."""
    header = "| sequence | metric | " + " | ".join(sweep.labels) + " |"
    lines = [header, "|" + "---|" * (2 + len(sweep.settings))]
    for name, entry_rows in rows:
        if len(entry_rows) != len(sweep.settings):
            raise ValueError(f"{name}: {len(entry_rows)} rows for {len(sweep.settings)} sweep values")
        cells = [_cells(r) for r in entry_rows]
        for m, metric in enumerate(_METRICS):
            lines.append(f"| {name} | {metric} | " + " | ".join(c[m] for c in cells) + " |")
    return "\n".join(lines)
