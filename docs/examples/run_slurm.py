"""damagemap on a SLURM cluster through dask-jobqueue (see docs/cluster.md).

Run on a login or compute node (``sbatch`` it for a long response), in the environment that
has damagemap and ``dask-jobqueue`` (``pip install 'damagemap[slurm]'``)::

    python run_slurm.py PHOTOS OUT [--jobs 16] [--queue compute] [--account ACCOUNT]
        [--cores 4] [--memory 16GiB] [--walltime 04:00:00] [--venv /lustre/response/venv]
        [--local-directory '$TMPDIR'] [--sbatch-option=--exclusive ...]
        [--config settings.toml] [--set KEY=VALUE ...]
        [-- MORE damagemap run OPTIONS, e.g. --reference FILE --boundary FILE]

It starts a Dask scheduler in this process, asks SLURM for ``--jobs`` worker jobs of
``--cores`` worker processes each (one thread per worker; ``--memory`` is the job's, shared
by its workers: 16 GiB over 4 workers is the 4 GiB a 250-photo tile needs), waits for the
first worker, and runs ``damagemap run PHOTOS --out OUT --scheduler ADDRESS`` against it, with
COLMAP and torch at one thread per task (``--config`` and ``--set`` go to damagemap, after
those two). PHOTOS, OUT and the environment (``--venv``) must be
on a filesystem every node sees at the same paths; the driver checks it before any task.
If this job is pre-empted, run the same command again: finished stages and tiles are skipped.
``--print-job-script`` prints the ``sbatch`` script a worker job gets and exits.

Tested (``tests/test_cluster.py``) against a stand-in ``sbatch`` that runs each job script
on the local machine: the outputs equal a single-process run.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """This script's options, and what follows ``--`` (passed on to ``damagemap run``)."""
    own, extra = argv, []
    if "--" in argv:
        at = argv.index("--")
        own, extra = argv[:at], argv[at + 1 :]
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("photos", help="the photo folder (shared filesystem)")
    p.add_argument("out", help="the output folder (shared filesystem)")
    p.add_argument("--jobs", type=int, default=16, help="SLURM worker jobs (default 16)")
    p.add_argument("--queue", default=None, help="SLURM partition (-p)")
    p.add_argument("--account", default=None, help="SLURM account (-A)")
    p.add_argument("--cores", type=int, default=4, help="cores = worker processes per job")
    p.add_argument("--memory", default="16GiB", help="memory per job, shared by its workers")
    p.add_argument("--walltime", default="04:00:00", help="time limit per worker job")
    p.add_argument("--venv", default=None, help="virtual environment the jobs activate")
    p.add_argument(
        "--local-directory",
        default="$TMPDIR",
        help="node-local scratch of the workers (default $TMPDIR, expanded on the node)",
    )
    p.add_argument(
        "--sbatch-option",
        action="append",
        default=[],
        help="extra #SBATCH directive, e.g. --sbatch-option=--exclusive (repeatable)",
    )
    p.add_argument(
        "--wait-timeout",
        type=float,
        default=3600.0,
        help="seconds to wait for the first worker (the queue) before giving up",
    )
    p.add_argument(
        "--dashboard-address", default=":8787", help="the scheduler's dashboard (:0: any port)"
    )
    p.add_argument("--config", default=None, help="damagemap settings file (--config)")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="damagemap --set"
    )
    p.add_argument("--print-job-script", action="store_true", help="print it and exit")
    return p.parse_args(own), extra


def main(argv: list[str] | None = None) -> int:
    args, extra = parse(sys.argv[1:] if argv is None else argv)
    from dask.distributed import Client

    try:
        from dask_jobqueue import SLURMCluster
    except ImportError:
        print("run_slurm.py: needs dask-jobqueue: pip install 'damagemap[slurm]'", file=sys.stderr)
        return 2

    prologue = [f"source {shlex.quote(args.venv)}/bin/activate"] if args.venv else []
    with SLURMCluster(
        queue=args.queue,
        account=args.account,
        cores=args.cores,
        processes=args.cores,  # one thread per worker process
        memory=args.memory,
        walltime=args.walltime,
        local_directory=args.local_directory,
        job_script_prologue=prologue,
        job_extra_directives=args.sbatch_option,
        scheduler_options={"dashboard_address": args.dashboard_address},
    ) as cluster:
        if args.print_job_script:
            print(cluster.job_script())
            return 0
        cluster.scale(jobs=args.jobs)  # or cluster.adapt(minimum_jobs=1, maximum_jobs=...)
        with Client(cluster) as client:
            # So the driver's shared-filesystem check sees at least one worker.
            client.wait_for_workers(1, timeout=args.wait_timeout)
        settings = ["--config", args.config] if args.config else []
        for item in ["georeference.num_threads=1", "detect.num_threads=1", *args.set]:
            settings += ["--set", item]
        command = [
            sys.executable, "-m", "damagemap.cli", *settings,
            "run", args.photos, "--out", args.out, "--scheduler", cluster.scheduler_address,
            *extra,
        ]  # fmt: skip
        return subprocess.run(command, check=False).returncode


if __name__ == "__main__":
    sys.exit(main())
