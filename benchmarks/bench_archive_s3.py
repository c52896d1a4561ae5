"""The lab archive on S3 (moto's server on loopback): writing it, and two ways to read it.

A run database of ``--runs`` runs of ``--ticks`` ticks each (the twin under the ``hardware``
preset, made offline) is archived into ``s3://bench/lab`` on moto's S3 server on 127.0.0.1 and
into a local folder. Printed, best of ``--repeat``:

- ``archive_runs`` to each (s per run, MB written);
- a query over every sample (``SELECT rig, count(*), avg(abs(e)) FROM samples GROUP BY rig``)
  and one over the runs (``SELECT count(*), avg(rmse_deg) FROM runs``) through
  ``pam_control.runs.archive.query`` -- DuckDB reading the files itself in a folder, through the
  fsspec file system registered with DuckDB (``register_filesystem``) on S3 -- beside the same
  query by DuckDB on a pyarrow dataset over the same fsspec file system
  (``pyarrow.fs.PyFileSystem(FSSpecHandler(fs))``), the other way the issue named.

Usage::

    uv run python benchmarks/bench_archive_s3.py [--runs 10] [--ticks 12000] [--repeat 3]

moto keeps the objects in memory: the figures are the client's side (requests, parsing) on a
loopback endpoint, not a real store's bandwidth. Exits 0 whatever the figures.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "tests" / "e2e"))


def _best(fn: Any, repeat: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10, help="runs in the database")
    ap.add_argument("--ticks", type=int, default=12000, help="ticks per run (12000: 1 min)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many")
    args = ap.parse_args(argv)

    import duckdb
    import pyarrow.dataset as ds
    from moto.server import ThreadedMotoServer
    from pyarrow.fs import FSSpecHandler, PyFileSystem
    from test_archive import _record

    from pam_control.runs.archive import archive_runs, archived_stems_of, open_archive, query

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    srv = ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    srv.start()
    try:
        _, port = srv.get_host_and_port()
        opts = {
            "endpoint_url": f"http://127.0.0.1:{port}",
            "key": "bench",
            "secret": "bench",
            "client_kwargs": {"region_name": "eu-west-1"},
        }
        with tempfile.TemporaryDirectory(prefix="pam-bench-archive-") as tmp:
            db = Path(tmp) / "runs.db"
            t0 = time.perf_counter()
            _record(db, 1, runs=args.runs, ticks=args.ticks)
            print(
                f"database: {args.runs} runs x {args.ticks} ticks made in "
                f"{time.perf_counter() - t0:.1f} s"
            )
            fs, root = open_archive("s3://bench/lab", opts)
            fs.mkdir("bench")
            dests = {"folder": str(Path(tmp) / "archive"), "s3 (moto)": "s3://bench/lab"}
            sql_samples = "SELECT rig, count(*), avg(abs(e)) FROM samples GROUP BY rig"
            sql_runs = "SELECT count(*), avg(rmse_deg) FROM runs"
            print(f"{'where':<10} {'archive s/run':>13} {'MB':>7} {'samples query s':>16} "
                  f"{'runs query s':>13}")  # fmt: skip
            for name, dest in dests.items():
                o = opts if dest.startswith("s3://") else None
                t_arch, _ = _best(lambda d=dest, o=o: archive_runs(db, d, "bench-rig", None, o), 1)
                afs, aroot = open_archive(dest, o)
                mb = sum(afs.du(f"{aroot}/{t}") for t in ("samples", "runs", "meta")) / 1e6
                t_s, rows = _best(lambda d=dest, o=o: query(d, sql_samples, o), args.repeat)
                t_r, _ = _best(lambda d=dest, o=o: query(d, sql_runs, o), args.repeat)
                assert rows[1][0][1] == args.runs * args.ticks
                print(f"{name:<10} {t_arch / args.runs:>13.3f} {mb:>7.1f} {t_s:>16.3f} "
                      f"{t_r:>13.3f}")  # fmt: skip

            def via_pyarrow() -> Any:
                files = list(archived_stems_of(fs, root, "samples").values())
                data = ds.dataset(
                    files,
                    filesystem=PyFileSystem(FSSpecHandler(fs)),
                    format="parquet",
                    partitioning=ds.partitioning(flavor="hive"),
                    partition_base_dir=f"{root}/samples",
                )
                con = duckdb.connect()
                con.register("samples", data)
                return con.execute(sql_samples).fetchall()

            t_p, rows = _best(via_pyarrow, args.repeat)
            assert rows[0][1] == args.runs * args.ticks
            print(f"s3 (moto), samples query by DuckDB on a pyarrow dataset: {t_p:.3f} s")
    finally:
        srv.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
