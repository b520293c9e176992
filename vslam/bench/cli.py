"""``vslam bench [SUITE]``: the options, and the run from the options to the table.

The bench works in a root: the repository checkout it is run from, i.e. the working directory, or ``--root
DIR``. The default suite is ``ROOT/tools/suites/default.yaml`` (without it and without a SUITE argument: a
one-line error, exit code 2), the default table ``ROOT/docs/benchmarks.md``, the default ``--peer-script``
``ROOT/../shared/peer/run_peer.py``; suite paths that do not exist beside the suite file are taken from the root,
and our runs run in it. Nothing is looked up relative to where the package is installed.

``--realtime`` is the paced mode: our runs are ``vslam run --realtime`` (live camera: frames at the dataset
rate, the busy tracker's superseded frames dropped and counted), and the peer is paced as with
``--peer-realtime``, side by side.

``--ray [ADDRESS]`` runs the runs as Ray tasks (:mod:`vslam.bench.ray_runner`), ``--sweep KEY=V1,V2,...`` over
values of a :class:`~vslam.slam.config.SlamConfig` field (:mod:`vslam.bench.sweep`). :func:`bench` is the same
from Python::

    from vslam.bench import bench

    result = bench("tools/suites/default.yaml", runs=1, ray=True, sweep="n_features=500,1000")
    print(result.table)
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from vslam.bench.peer import DEFAULT_PEER_SCRIPT, PEER_SEQUENCES, PeerConfig, aggregate_peer, peer_sequence, ratios
from vslam.bench.records import BenchRow, RunRecord, aggregate
from vslam.bench.runner import DEFAULT_RUNS, plan, row_name, row_names, run_suite, select
from vslam.bench.suite import DEFAULT_SUITE, SuiteEntry, default_suite, load_suite
from vslam.bench.sweep import Sweep, parse_sweep, sweep_table
from vslam.bench.table import benchmarks_markdown, git_commit, markdown_table, worst_case_table
from vslam.errors import InputError

log = logging.getLogger(__name__)

#: default ``--table``, relative to the root
DEFAULT_TABLE = Path("docs") / "benchmarks.md"
DEFAULT_OUT = Path("out") / "bench"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam bench``."""
    parser.add_argument(
        "suite", nargs="?", help=f"suite YAML (default: ROOT/{DEFAULT_SUITE})"
    )
    parser.add_argument(
        "--root",
        metavar="DIR",
        help="the repository checkout to work in: default suite, table, peer script and suite paths are taken "
        "from it, and the runs run in it (default: the working directory)",
    )
    parser.add_argument(
        "--runs", type=int, help=f"runs per sequence (default: the entry's runs or {DEFAULT_RUNS})"
    )
    parser.add_argument(
        "--out", default=str(DEFAULT_OUT), help="output folder of the runs (default: %(default)s)"
    )
    parser.add_argument(
        "--table", help=f"Markdown file to write (default: ROOT/{DEFAULT_TABLE})"
    )
    parser.add_argument("--no-table", action="store_true", help="only print the table")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="only these entries")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="paced mode: our runs are live-camera runs (vslam run --realtime: frames at the dataset rate, "
        "dropped when the tracker is busy) and the peer is paced too (--peer-realtime); default: unpaced "
        "(vslam run as it feeds a file, the peer flat out)",
    )
    parser.add_argument(
        "--ray",
        nargs="?",
        const="",
        metavar="ADDRESS",
        help="run every run as a Ray task declaring 2 CPUs: on a local Ray instance started for the bench, or on "
        "the cluster at ADDRESS (HOST:PORT of `ray start --head`, auto, or ray://HOST:10001); needs "
        "pip install 'vslam[ray]'",
    )
    parser.add_argument(
        "--sweep",
        metavar="KEY=V1,V2,...",
        help="run the suite once per value of this SlamConfig field (e.g. n_features=500,1000,2000); the table "
        "gets one column per value",
    )
    peer = parser.add_argument_group("ORB-SLAM3 peer comparison (a separate tool, run as a command)")
    peer.add_argument(
        "--peer-python",
        metavar="PATH",
        help="python of the peer's venv (e.g. ~/venvs/vslam-peer/bin/python): also run ORB-SLAM3 on the entries "
        "that run_peer.py knows, interleaved with our runs",
    )
    peer.add_argument(
        "--peer-script",
        metavar="PATH",
        help=f"the peer's run_peer.py; a relative path is taken from the working directory if it exists there, "
        f"else from ROOT (default: ROOT/{DEFAULT_PEER_SCRIPT}, beside the repository)",
    )
    peer.add_argument(
        "--peer-realtime",
        action="store_true",
        help="feed the peer at the dataset rate (default: flat out, --no-realtime; "
        "implied by --realtime)",
    )
    peer.add_argument("--peer-vocab", metavar="FILE", help="run_peer.py --vocab (default: its own default)")


def bench_root(args: argparse.Namespace) -> Path:
    """The root: ``--root`` (which must be a folder) or the working directory."""
    if args.root is None:
        return Path.cwd()
    root = Path(args.root).expanduser()
    if not root.is_dir():
        raise InputError("--root: not a folder", path=root)
    return root.resolve()


def peer_config(args: argparse.Namespace, root: Path | None = None) -> PeerConfig | None:
    """The peer options, checked (``None`` without ``--peer-python``). Without ``--peer-script`` the script is
    ``root/../shared/peer/run_peer.py`` (``root`` default: the working directory); a relative ``--peer-script``
    that does not exist from the working directory is taken from ``root``."""
    if not args.peer_python:
        return None
    base = Path.cwd() if root is None else root
    python = Path(args.peer_python).expanduser()
    if args.peer_script is None:
        script = base / DEFAULT_PEER_SCRIPT
    else:
        script = Path(args.peer_script).expanduser()
        if not script.is_absolute() and not script.exists():
            script = base / script
    if not (python.is_file() and os.access(python, os.X_OK)):
        raise InputError("--peer-python is not an executable file", path=python)
    if not script.is_file():
        raise InputError("--peer-script: no such file", path=script)
    vocab = None if args.peer_vocab is None else Path(args.peer_vocab).expanduser().resolve()
    realtime = bool(args.peer_realtime or getattr(args, "realtime", False))
    return PeerConfig(python=python, script=script.resolve(), realtime=realtime, vocab=vocab)


@dataclass(frozen=True)
class BenchResult:
    """What :func:`bench` returns."""

    rows: tuple[BenchRow, ...]
    """The table's rows: ours per entry (per entry and setting in a sweep), each followed by its peer row."""
    records: dict[str, list[RunRecord]]
    """Our runs' records by row name, as in ``results.json``."""
    table: str
    """The Markdown printed by ``vslam bench``: the table (in a sweep, the sweep table first)."""
    results: Path
    """The ``results.json`` written."""
    table_file: Path | None
    """The Markdown file written (``None`` with ``write_table=False``)."""
    interrupted: bool
    """Whether Ctrl-C stopped a Ray bench before every run had finished (the rest is of the runs finished)."""

    @property
    def exit_code(self) -> int:
        """``vslam bench``'s exit code: 130 when interrupted, 1 when every run of ours failed, else 0."""
        if self.interrupted:
            return 130
        return 1 if all(r.failed == r.runs for r in self.rows if r.system != "peer") else 0


def _ray_address(ray: bool | str | None) -> tuple[bool, str | None]:
    """Whether to use Ray, and the address (``None``: local)."""
    if ray is None or ray is False:
        return False, None
    if ray is True or ray.strip() in ("", "local"):
        return True, None
    return True, ray.strip()


def bench(
    suite: str | Path | None = None,
    *,
    root: str | Path | None = None,
    runs: int | None = None,
    out: str | Path = DEFAULT_OUT,
    table: str | Path | None = None,
    write_table: bool = True,
    only: list[str] | None = None,
    realtime: bool = False,
    peer: PeerConfig | None = None,
    ray: bool | str | None = None,
    sweep: str | Sweep | None = None,
    progress: bool = True,
) -> BenchResult:
    """``vslam bench`` from Python: run a suite (default ``ROOT/tools/suites/default.yaml``; ``root``: the
    checkout, default the working directory), write ``OUT/results.json`` and, with ``write_table``, the Markdown
    file (default ``ROOT/docs/benchmarks.md``). ``ray``: ``True`` (or ``""``) runs the runs as Ray tasks on this
    process's Ray instance or a local one, a string on the cluster at that address. ``sweep``: ``KEY=V1,V2,...``
    over a :class:`SlamConfig` field. User mistakes raise :class:`InputError`."""
    if runs is not None and runs < 1:
        raise InputError(f"--runs must be at least 1, got {runs}")
    use_ray, address = _ray_address(ray)
    if use_ray and peer is not None:
        raise InputError("--ray does not run the ORB-SLAM3 peer (its runs are timed beside ours on one machine): "
                         "drop --peer-python or --ray")
    swept = parse_sweep(sweep) if isinstance(sweep, str) else sweep
    if swept is not None and peer is not None:
        raise InputError("--sweep does not run the ORB-SLAM3 peer (it has no SlamConfig): drop --peer-python")
    if use_ray:
        from vslam.bench.ray_runner import import_ray

        import_ray(local=address is None)  # not installed: the install hint, before anything runs
    root_dir = Path.cwd() if root is None else Path(root)
    suite_path = default_suite(root_dir) if suite is None else Path(suite)
    entries = select(load_suite(suite_path, root_dir), only)
    if not entries:
        raise InputError("no suite entry has its inputs present: nothing to benchmark", path=suite_path)
    out_root = Path(out)
    if peer is not None:
        unknown = [e.name for e in entries if peer_sequence(e, peer) is None]
        if unknown:
            log.warning("no peer run for %s: run_peer.py does not know the sequence or cannot make its edit (it "
                        "knows %s under %s, and --palindrome)",
                        ", ".join(unknown), ", ".join(PEER_SEQUENCES), peer.data)
    peer_records: dict[str, list[RunRecord]] = {}
    interrupted = False
    if use_ray:
        records, interrupted = _run_on_ray(entries, runs, out_root, address, root_dir, realtime, swept, progress)
    else:
        records = run_suite(entries, runs, out_root, peer, peer_records, cwd=root_dir, realtime=realtime,
                            sweep=swept)
    rows: list[BenchRow] = []
    for e in entries:
        for name in row_names([e], swept):
            if records[name] or not interrupted:
                rows.append(aggregate(replace(e, name=name), records[name]))
        if peer is not None and e.name in peer_records:
            rows.append(aggregate_peer(e, peer_records[e.name], peer))
    commit = git_commit(root_dir)
    text = markdown_table(rows, commit) + "\n\nWorst run of each row:\n\n" + worst_case_table(rows)
    if swept is not None:
        text = _sweep_text(swept, entries, rows) + "\n\n" + text
    out_root.mkdir(parents=True, exist_ok=True)
    results: dict[str, object] = {
        "commit": commit,
        "suite": str(suite_path),
        "root": str(root_dir),
        "realtime": realtime,
        "rows": [r.__dict__ for r in rows],
        "runs": {name: [r.__dict__ for r in recs] for name, recs in records.items()},
    }
    if swept is not None:
        results["sweep"] = {"key": swept.key, "values": [s.text for s in swept.settings]}
    if interrupted:
        results["interrupted"] = True
    if peer is not None:
        ours = {r.name: r for r in rows if r.system != "peer"}
        results["peer"] = {
            "python": str(peer.python),
            "script": str(peer.script),
            "realtime": peer.realtime,
            "runs": {name: [r.__dict__ for r in recs] for name, recs in peer_records.items()},
            "ratios": {r.peer_of: ratios(ours[r.peer_of], r) for r in rows if r.system == "peer"},
        }
    results_path = out_root / "results.json"
    results_path.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    table_file = None
    if write_table:
        table_file = root_dir / DEFAULT_TABLE if table is None else Path(table)
        table_file.parent.mkdir(parents=True, exist_ok=True)
        table_file.write_text(benchmarks_markdown(text, commit, suite_path, rows, root_dir), encoding="utf-8")
    return BenchResult(tuple(rows), records, text, results_path, table_file, interrupted)


def _run_on_ray(
    entries: list[SuiteEntry],
    runs: int | None,
    out_root: Path,
    address: str | None,
    root: Path,
    realtime: bool,
    sweep: Sweep | None,
    progress: bool,
) -> tuple[dict[str, list[RunRecord]], bool]:
    """:func:`vslam.bench.runner.run_suite` on Ray: the records by row name (in run order) and whether Ctrl-C
    stopped it; estimate-only entries are evaluated here."""
    from vslam.bench.ray_runner import run_on_ray
    from vslam.bench.records import evaluate_estimate

    records: dict[str, list[RunRecord]] = {name: [] for name in row_names(entries, sweep)}
    for e in entries:
        if e.estimate_only:
            records[e.name].append(evaluate_estimate(e))
    specs = plan(entries, runs, sweep)
    outcome = run_on_ray(specs, out_root, address, realtime=realtime, root=root, progress=progress)
    for spec, rec in zip(specs, outcome.records, strict=True):
        if rec is not None:
            records[spec.row].append(rec)
    return records, outcome.interrupted


def _sweep_text(sweep: Sweep, entries: list[SuiteEntry], rows: list[BenchRow]) -> str:
    """The sweep table of the rows (entries with a row for every setting)."""
    by_name = {r.name: r for r in rows if r.system != "peer"}
    per_entry = []
    for e in entries:
        if e.estimate_only:
            continue
        entry_rows = [by_name.get(row_name(e, s)) for s in sweep.settings]
        if all(r is not None for r in entry_rows):
            per_entry.append((e.name, [r for r in entry_rows if r is not None]))
    return sweep_table(sweep, per_entry)


def main(args: argparse.Namespace) -> int:
    """Run ``vslam bench``; prints the table; returns 0 (1 when every run failed, 130 when Ctrl-C stopped a Ray
    bench: the table is of the runs finished)."""
    ray = getattr(args, "ray", None)
    suite = args.suite
    if suite is None and ray and ray.endswith((".yaml", ".yml")) and Path(ray).is_file():
        suite, ray = ray, ""  # `vslam bench --ray SUITE`: the suite is not a Ray address
    root = bench_root(args)
    result = bench(
        suite,
        root=root,
        runs=args.runs,
        out=args.out,
        table=args.table,
        write_table=not args.no_table,
        only=args.only,
        realtime=args.realtime,
        peer=peer_config(args, root),
        ray=ray,
        sweep=getattr(args, "sweep", None),
    )
    print(result.table)
    if result.table_file is not None:
        print(f"wrote {result.table_file}")
    if result.interrupted:
        finished = sum(len(v) for v in result.records.values())
        print(f"vslam bench: interrupted: the table has the {finished} runs finished", file=sys.stderr)
    return result.exit_code
