"""``vslam bench [SUITE]``: run ``vslam run`` on each sequence of a suite N times, evaluate, print a table.

Each run is its own process (``python -m vslam run PATH --out DIR --no-viewer --seed K ...``); runs are
interleaved across the sequences (run 1 of every sequence, then run 2, ...) so that machine-load drift affects
all alike. A run writes ``trajectory.tum``, ``summary.json`` and, when the dataset has one,
``groundtruth.tum`` into its folder; the bench evaluates ``trajectory.tum`` against the entry's
``groundtruth`` (or that ``groundtruth.tum``) with the entry's alignment. Entries with ``estimate:`` are
evaluated only. Cells over several runs are ``median [min-max]``. The table, with the commit, its dirty flag
and the date, is written to ``docs/benchmarks.md`` of the root.

Peer comparison (``--peer-python PY``): entries whose sequence the ORB-SLAM3 peer script knows
(``run_peer.py`` in ``../shared/peer``: TUM fr3/teddy mono or RGB-D, KITTI 07 mono, from its ``../data``) also
run the peer, as its own process ``PY run_peer.py --sequence S --mode M --runs 1 --no-realtime --out DIR``,
the same number of times, interleaved with our runs (ours run k, peer run k, next entry, ...). The peer is a
separate GPL tool: it is only ever run as a command, never imported. Its full trajectory
(``traj_full_tum.txt``) is evaluated with our evaluator, against the entry's ground truth (or the dataset's
ground truth over the fed frames, read by our own readers), with the entry's alignment and association window,
like our runs (a KITTI poses file as ``groundtruth`` gets the timestamps of the sequence's ``times.txt``, for
ours and the peer alike); its row in the table is ``ORB-SLAM3 (peer)`` under ours, with the our/peer ratios of
the ATE median and the track ms median. By default our runs are fed as ``vslam run`` feeds a file (each frame
as soon as the tracker is free, after waiting for the keyframe being mapped at most as long as a camera at the
dataset rate would leave; an entry's ``extra_args: ["--flat-out"]`` never waits) and the peer flat out
(``--no-realtime``); ``--realtime`` is the paced mode: our runs get ``vslam run --realtime`` (live camera:
frames at the dataset rate, the ones the busy tracker misses are dropped and counted, the table's ``dropped %``)
and the peer its paced mode; ``--peer-realtime`` paces only the peer. A peer run that fails is counted in its
row's failures and never stops the bench.

Where things are looked up: the root is the repository checkout the bench is run from (the working directory,
or ``--root DIR``); see :mod:`vslam.bench.cli`.

Batch runs on Ray (``--ray [ADDRESS]``): every run is a Ray task declaring 2 CPUs, on a local Ray instance or a
cluster; the driver writes the run folders from what the tasks return, so the outputs are a serial bench's. A
sweep (``--sweep KEY=V1,V2,...``) runs the suite over values of a ``SlamConfig`` field, with one table column
per value. :func:`bench` is the whole bench from Python.

Modules: :mod:`.suite` (suite files), :mod:`.records` (run records, evaluation, aggregation into rows),
:mod:`.peer` (the ORB-SLAM3 peer), :mod:`.runner` (the run processes), :mod:`.sweep` (``--sweep`` and its
table), :mod:`.launch` (the command of a run with a setting, or tied to its Ray worker), :mod:`.ray_runner` (runs
as Ray tasks), :mod:`.table` (the Markdown table and ``docs/benchmarks.md``), :mod:`.cli` (the options and the
whole bench).
"""

from __future__ import annotations

from vslam.bench.cli import DEFAULT_OUT, DEFAULT_TABLE, BenchResult, add_arguments, bench, bench_root, main, peer_config
from vslam.bench.peer import (
    DEFAULT_PEER_SCRIPT,
    PEER_NAME,
    PEER_SEQUENCES,
    PeerConfig,
    aggregate_peer,
    collect_peer_run,
    execute_peer_run,
    peer_command,
    peer_sequence,
    ratios,
)
from vslam.bench.records import RUN_TIMEOUT_S, BenchRow, RunRecord, aggregate, collect_run, evaluate_estimate
from vslam.bench.runner import DEFAULT_RUNS, RunSpec, execute_run, plan, run_command, run_dir, run_suite, select
from vslam.bench.suite import DEFAULT_SUITE, SuiteEntry, default_suite, load_suite
from vslam.bench.sweep import Setting, Sweep, parse_sweep, sweep_table
from vslam.bench.table import PEER_COLUMN, benchmarks_markdown, git_commit, markdown_table, worst_case_table

__all__ = [
    "DEFAULT_OUT",
    "DEFAULT_PEER_SCRIPT",
    "DEFAULT_RUNS",
    "DEFAULT_SUITE",
    "DEFAULT_TABLE",
    "PEER_COLUMN",
    "PEER_NAME",
    "PEER_SEQUENCES",
    "RUN_TIMEOUT_S",
    "BenchResult",
    "BenchRow",
    "PeerConfig",
    "RunRecord",
    "RunSpec",
    "Setting",
    "SuiteEntry",
    "Sweep",
    "add_arguments",
    "aggregate",
    "aggregate_peer",
    "bench",
    "bench_root",
    "benchmarks_markdown",
    "collect_peer_run",
    "collect_run",
    "default_suite",
    "evaluate_estimate",
    "execute_peer_run",
    "execute_run",
    "git_commit",
    "load_suite",
    "main",
    "markdown_table",
    "parse_sweep",
    "peer_command",
    "peer_config",
    "peer_sequence",
    "plan",
    "ratios",
    "run_command",
    "run_dir",
    "run_suite",
    "select",
    "sweep_table",
    "worst_case_table",
]
