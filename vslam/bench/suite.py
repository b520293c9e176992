"""Benchmark suite files: a YAML list of sequences to run and evaluate.

Each entry::

    - name: tum_fr3_teddy          # unique, used for --only and the output folder
      path: ../shared/data/tum_fr3_teddy   # sequence for `vslam run` (omit for estimate-only entries)
      camera: calib/tum_fr3.yaml   # optional camera file for `vslam run --camera`
      mode: mono                   # `vslam run --mode` (default mono)
      align: sim3                  # sim3 | se3 | none (default sim3)
      groundtruth: FILE            # optional; default: the run's groundtruth.tum
      estimate: FILE               # optional: evaluate this file only, no run
      max_frames: 200              # optional `vslam run --max-frames`
      runs: 3                      # optional, overrides the default number of runs
      extra_args: ["--foo", "1"]   # optional extra `vslam run` arguments
      frames: 798                  # optional, estimate-only: frames of the sequence, for the tracked %
      max_dt: 0.02                 # optional association window, seconds
      allow_duplicates: false      # optional: accept repeated timestamps in the trajectory files
      kitti: false                 # optional: also compute the KITTI odometry metric
      edit: {jump_back: [140, 60]} # optional sequence edit: reverse / palindrome: true, jump_back: [A, B],
                                   # blackout: [START, COUNT] (`vslam run --reverse` ...; vslam.sources.edit)

An entry with an ``edit`` is evaluated against the run's own ``groundtruth.tum`` (the edited ground truth), so it
takes no ``groundtruth`` (nor an ``estimate``); give it a name of its own (names are unique).

Relative paths are taken relative to the suite file's folder when they exist there, otherwise relative to the
root: the repository checkout the bench runs from, i.e. the current working directory or ``vslam bench --root DIR``
(so that ``../shared/data/...`` and ``calib/...`` work from ``tools/suites/``). The root is never taken from where
the package is installed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from vslam.errors import InputError
from vslam.trajectory.align import ALIGN_METHODS, AlignMethod
from vslam.trajectory.associate import DEFAULT_MAX_DT

if TYPE_CHECKING:
    from vslam.sources.edit import SequenceEdit

log = logging.getLogger(__name__)

#: the default suite, relative to the root (the repository checkout: the working directory or ``--root``)
DEFAULT_SUITE = Path("tools") / "suites" / "default.yaml"


def default_suite(root: Path) -> Path:
    """``root/tools/suites/default.yaml``; :class:`InputError` in one line when it is not there."""
    suite = root / DEFAULT_SUITE
    if not suite.is_file():
        raise InputError(
            f"no default suite {DEFAULT_SUITE} under {root.resolve()}: run from the repository root or give SUITE"
            " (or --root DIR)"
        )
    return suite

_KEYS = {
    "name",
    "path",
    "camera",
    "mode",
    "align",
    "groundtruth",
    "estimate",
    "max_frames",
    "runs",
    "extra_args",
    "frames",
    "max_dt",
    "allow_duplicates",
    "kitti",
    "edit",
}


@dataclass(frozen=True)
class SuiteEntry:
    """One sequence of a suite, with its paths resolved.

    Attributes:
        name: unique name.
        path: the sequence given to ``vslam run`` (``None`` for estimate-only entries).
        camera: camera file for ``vslam run --camera``, or ``None``.
        mode: ``vslam run --mode``.
        align: alignment of the evaluation.
        groundtruth: ground-truth file, or ``None`` for the run's ``groundtruth.tum``.
        estimate: an estimated trajectory to evaluate instead of running, or ``None``.
        max_frames: ``vslam run --max-frames``, or ``None``.
        runs: number of runs of this entry, or ``None`` for the default.
        extra_args: more ``vslam run`` arguments.
        frames: frames of the sequence for estimate-only entries (tracked %), or ``None``.
        max_dt: association window, seconds.
        allow_duplicates: accept repeated timestamps in the trajectory files.
        kitti: also compute the KITTI odometry metric.
        edit: the sequence edit of the runs (``vslam run --reverse`` ...), or ``None``.
    """

    name: str
    path: Path | None
    camera: Path | None = None
    mode: str = "mono"
    align: AlignMethod = "sim3"
    groundtruth: Path | None = None
    estimate: Path | None = None
    max_frames: int | None = None
    runs: int | None = None
    extra_args: tuple[str, ...] = ()
    frames: int | None = None
    max_dt: float = DEFAULT_MAX_DT
    allow_duplicates: bool = False
    kitti: bool = False
    edit: SequenceEdit | None = None

    @property
    def estimate_only(self) -> bool:
        """True when the entry evaluates a given estimate instead of running ``vslam run``."""
        return self.estimate is not None

    def missing(self) -> list[Path]:
        """The entry's input paths that do not exist."""
        paths = (
            [self.estimate, self.groundtruth]
            if self.estimate_only
            else [self.path, self.camera, self.groundtruth]
        )
        return [p for p in paths if p is not None and not p.exists()]


def _resolve(value: Any, base: Path, root: Path, suite: Path, key: str) -> Path | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise InputError(f"'{key}' must be a path string, got {value!r}", path=suite)
    p = Path(value).expanduser()
    if p.is_absolute():
        return p
    for folder in (base, root):
        if (folder / p).exists():
            return (folder / p).resolve()
    return (base / p).resolve()


def _int(raw: dict[str, Any], key: str, suite: Path, minimum: int = 1) -> int | None:
    value = raw.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise InputError(f"entry '{raw.get('name')}': '{key}' must be an integer >= {minimum}", path=suite)
    return value


def _edit(raw: dict[str, Any], suite: Path) -> SequenceEdit | None:
    """The entry's ``edit:`` mapping as a :class:`SequenceEdit` (``None`` without one); InputError naming the
    entry and the key for a bad one."""
    value = raw.get("edit")
    if value is None:
        return None
    name = raw.get("name")
    if not isinstance(value, dict):
        raise InputError(f"entry '{name}': edit must be a mapping, e.g. edit: {{jump_back: [140, 60]}}", path=suite)
    if raw.get("groundtruth") is not None or raw.get("estimate") is not None:
        raise InputError(f"entry '{name}': an edited sequence is evaluated against the run's edited groundtruth.tum: "
                         "drop 'groundtruth' / 'estimate'", path=suite)
    from vslam.sources.edit import EditError, SequenceEdit

    try:
        return SequenceEdit.from_mapping(value)
    except EditError as exc:
        key = "edit" if exc.field == "edit" else f"edit.{exc.field}"
        raise InputError(f"entry '{name}': {key}: {exc.problem}", path=suite) from None


def _entry(raw: Any, index: int, suite: Path, root: Path) -> SuiteEntry:
    if not isinstance(raw, dict):
        raise InputError(f"entry {index + 1} is not a mapping", path=suite)
    unknown = set(raw) - _KEYS
    if unknown:
        raise InputError(
            f"entry {index + 1}: unknown keys {sorted(unknown)} (known: {sorted(_KEYS)})", path=suite
        )
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise InputError(f"entry {index + 1} has no 'name'", path=suite)
    align = raw.get("align", "sim3")
    if align not in ALIGN_METHODS:
        raise InputError(f"entry '{name}': align must be one of {', '.join(ALIGN_METHODS)}", path=suite)
    if raw.get("path") is None and raw.get("estimate") is None:
        raise InputError(f"entry '{name}' needs a 'path' (to run) or an 'estimate' (to evaluate)", path=suite)
    if raw.get("estimate") is not None and raw.get("groundtruth") is None:
        raise InputError(f"entry '{name}': an 'estimate' needs a 'groundtruth'", path=suite)
    extra = raw.get("extra_args", [])
    if not isinstance(extra, list) or not all(isinstance(a, (str, int, float)) for a in extra):
        raise InputError(f"entry '{name}': extra_args must be a list of strings", path=suite)
    max_dt = raw.get("max_dt", DEFAULT_MAX_DT)
    if not isinstance(max_dt, (int, float)) or max_dt < 0:
        raise InputError(f"entry '{name}': max_dt must be a non-negative number", path=suite)
    base = suite.parent
    return SuiteEntry(
        name=name,
        path=_resolve(raw.get("path"), base, root, suite, "path"),
        camera=_resolve(raw.get("camera"), base, root, suite, "camera"),
        mode=str(raw.get("mode", "mono")),
        align=align,
        groundtruth=_resolve(raw.get("groundtruth"), base, root, suite, "groundtruth"),
        estimate=_resolve(raw.get("estimate"), base, root, suite, "estimate"),
        max_frames=_int(raw, "max_frames", suite),
        runs=_int(raw, "runs", suite),
        extra_args=tuple(str(a) for a in extra),
        frames=_int(raw, "frames", suite),
        max_dt=float(max_dt),
        allow_duplicates=bool(raw.get("allow_duplicates", False)),
        kitti=bool(raw.get("kitti", False)),
        edit=_edit(raw, suite),
    )


def load_suite(path: str | Path, root: str | Path | None = None) -> list[SuiteEntry]:
    """The entries of a suite file, relative paths resolved against its folder or else ``root`` (default: the
    current working directory); raises :class:`InputError` for a malformed file."""
    suite = Path(path)
    base_root = Path.cwd() if root is None else Path(root)
    try:
        data = yaml.safe_load(suite.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such suite file", path=suite) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = None if mark is None else mark.line + 1
        raise InputError(f"not valid YAML: {getattr(exc, 'problem', exc)}", path=suite, line=line) from None
    if isinstance(data, dict) and "sequences" in data:
        data = data["sequences"]
    if not isinstance(data, list) or not data:
        raise InputError(
            "a suite is a non-empty YAML list of entries (or a mapping with 'sequences:')", path=suite
        )
    entries = [_entry(raw, i, suite, base_root) for i, raw in enumerate(data)]
    names = [e.name for e in entries]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"duplicate entry names: {', '.join(dup)}", path=suite)
    return entries
