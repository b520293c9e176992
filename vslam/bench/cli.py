"""``vslam bench [SUITE]``: the options, and the run from the options to the table.

The bench works in a root: the repository checkout it is run from, i.e. the working directory, or ``--root
DIR``. The default suite is ``ROOT/tools/suites/default.yaml`` (without it and without a SUITE argument: a
one-line error, exit code 2), the default table ``ROOT/docs/benchmarks.md``, the default ``--peer-script``
``ROOT/../shared/peer/run_peer.py``; suite paths that do not exist beside the suite file are taken from the root,
and our runs run in it. Nothing is looked up relative to where the package is installed.

``--realtime`` is the paced mode: our runs are ``vslam run --realtime`` (live camera: frames at the dataset
rate, the busy tracker's superseded frames dropped and counted), and the peer is paced as with
``--peer-realtime``, side by side.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

from vslam.bench.peer import DEFAULT_PEER_SCRIPT, PEER_SEQUENCES, PeerConfig, aggregate_peer, peer_sequence, ratios
from vslam.bench.records import RunRecord, aggregate
from vslam.bench.runner import DEFAULT_RUNS, run_suite, select
from vslam.bench.suite import DEFAULT_SUITE, default_suite, load_suite
from vslam.bench.table import benchmarks_markdown, git_commit, markdown_table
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
        "dropped when the tracker is busy) and the peer is paced too (--peer-realtime); default: flat out",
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
        help="feed the peer at the dataset rate (default: flat out, --no-realtime, as vslam run is fed; "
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


def main(args: argparse.Namespace) -> int:
    """Run ``vslam bench``; prints the table; returns 0 (1 when every run failed)."""
    if args.runs is not None and args.runs < 1:
        raise InputError(f"--runs must be at least 1, got {args.runs}")
    root = bench_root(args)
    suite = default_suite(root) if args.suite is None else Path(args.suite)
    entries = select(load_suite(suite, root), args.only)
    if not entries:
        raise InputError("no suite entry has its inputs present: nothing to benchmark", path=suite)
    out_root = Path(args.out)
    peer = peer_config(args, root)
    if peer is not None:
        unknown = [e.name for e in entries if peer_sequence(e, peer) is None]
        if unknown:
            log.warning("no peer run for %s: run_peer.py does not know the sequence (it knows %s under %s)",
                        ", ".join(unknown), ", ".join(PEER_SEQUENCES), peer.data)
    peer_records: dict[str, list[RunRecord]] = {}
    records = run_suite(entries, args.runs, out_root, peer, peer_records, cwd=root, realtime=args.realtime)
    rows = []
    for e in entries:
        rows.append(aggregate(e, records[e.name]))
        if peer is not None and e.name in peer_records:
            rows.append(aggregate_peer(e, peer_records[e.name], peer))
    commit = git_commit(root)
    table = markdown_table(rows, commit)
    print(table)
    out_root.mkdir(parents=True, exist_ok=True)
    results = {
        "commit": commit,
        "suite": str(suite),
        "root": str(root),
        "realtime": args.realtime,
        "rows": [r.__dict__ for r in rows],
        "runs": {name: [r.__dict__ for r in recs] for name, recs in records.items()},
    }
    if peer is not None:
        ours = {r.name: r for r in rows if r.system != "peer"}
        results["peer"] = {
            "python": str(peer.python),
            "script": str(peer.script),
            "realtime": peer.realtime,
            "runs": {name: [r.__dict__ for r in recs] for name, recs in peer_records.items()},
            "ratios": {r.peer_of: ratios(ours[r.peer_of], r) for r in rows if r.system == "peer"},
        }
    (out_root / "results.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    if not args.no_table:
        path = root / DEFAULT_TABLE if args.table is None else Path(args.table)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(benchmarks_markdown(table, commit, suite, rows, root), encoding="utf-8")
        print(f"wrote {path}")
    all_failed = all(r.failed == r.runs for r in rows if r.system != "peer")
    return 1 if all_failed else 0
