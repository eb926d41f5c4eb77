"""``npts-roll batch INPUT... --out DIR``: a campaign of recordings on Dask (:mod:`npts_roll.batch`).

Exit status 0 when every recording succeeded, 1 when some failed (their rows are in
``campaign.csv`` with ``status: error`` and the error's line), 2 for a usage error (a missing
input, a bad manifest or parameter, an output directory that cannot be written), 130/143 when
interrupted (the cluster is shut down; finished recordings are kept and a rerun reuses them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from ..core.errors import FitError, InputDataError, OutputError, ParameterError
from ..io.csvio import add_csv_arguments, csv_options, is_csv
from ..jobs.caveats import STRICT_EXIT
from ..jobs.settings import add_settings_shortcuts, flat_values, settings_from, settings_overrides
from .series_args import add_series_arguments, series_options


def add_batch_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="recordings: bags (rosbag2 directories, .mcap, .db3, ROS 1 .bag), CSV recordings, "
                        "directories (searched recursively), or a manifest CSV with a 'path' column")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory: DIR/<recording>/ as replay --offline writes it, DIR/campaign.csv, "
                        "DIR/campaign.png; rerunning into it reuses the recordings already done")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help=f"run on a local cluster of N worker processes (default one per core: {os.cpu_count()})")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="run on an existing Dask cluster; its workers must see the recordings and DIR at the "
                       "same paths")
    parser.add_argument("--memory-limit", metavar="SIZE",
                        help="local cluster: memory limit of each worker ('2GiB'; Dask's default 'auto' shares the "
                        "machine's memory); a worker past 95 %% of it is restarted and its recording retried once")
    parser.add_argument("--topic", help="floor IMU topic of the bags (a manifest's 'topic' column overrides it)")
    parser.add_argument("--params", metavar="FILE",
                        help="the node's parameters file for every recording (a manifest row's 'params' file and "
                        "parameter columns override it)")
    add_settings_shortcuts(parser)
    parser.add_argument("--dt", type=float, default=None, metavar="S", help="largest integrator step, overrides dt_s")
    parser.add_argument("--no-predictions", action="store_true", help="skip writing predictions.mcap")
    parser.add_argument("--no-plot", action="store_true", help="skip each recording's report.png")
    parser.add_argument("--resample", type=float, metavar="HZ", help="resample each floor IMU onto a uniform HZ grid")
    add_series_arguments(parser, prefix="each recording: ", where="DIR/<recording>")
    add_csv_arguments(parser)
    parser.add_argument("--fit", action="store_true",
                        help="also fit stiffness and damping where a bag holds measured /npts/imu or /patient/imu")
    parser.add_argument("--fit-free", default=None,
                        help="with --fit: parameters to fit, among K,C,k,c,Ix,d,r,h (default K,C,k,c)")
    parser.add_argument("--fit-band", nargs=2, type=float, default=(1.0, 30.0), metavar=("LO", "HI"),
                        help="with --fit: band of the spectral match [Hz] (default 1 30)")
    design = parser.add_mutually_exclusive_group()
    design.add_argument("--sweep", action="append", default=[], metavar="NAME=V1,V2,...",
                        help="a design study: run every recording under every value of the parameter NAME "
                        "(model.k_n_per_m=4000,8000,16000; any model or conditioning parameter); several --sweep "
                        "make a grid of their values; writes DIR/design.csv and DIR/design.png")
    design.add_argument("--designs", metavar="FILE",
                        help="a design study of a list of designs: a CSV file whose header names parameters and "
                        "whose rows are the designs")
    parser.add_argument("--no-resume", action="store_true", help="run every recording again, even those already done")
    parser.add_argument("--retry-failed", action="store_true",
                        help="run again the recordings whose earlier run failed on their input (a corrupt bag, a "
                        "parameter refused); without it their failure is kept, row and all, until the recording's "
                        "file, its settings or npts_roll's version change. A recording whose worker died or that "
                        "hit a bug is always run again")
    parser.add_argument("--strict", action="store_true",
                        help=f"exit {STRICT_EXIT} when any recording's numbers carry a caveat (campaign.csv: caveats)")


def _output_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise OutputError(f"output directory {out} is a file; choose a directory path")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create output directory {out}: {exc.strerror or exc}") from None
    if not os.access(out, os.W_OK):
        raise OutputError(f"output directory {out} is not writable")


def _read_bytes(path: Path) -> bytes | None:
    try:
        return path.read_bytes()
    except OSError:
        return None


def run_batch(args: argparse.Namespace) -> int:
    from ..batch.inputs import collect, resolve_values, unique_names
    from ..batch.sweep import Design, grid, read_designs, swept_parameters
    from ..batch.task import FIT_FREE, Job, Recording, fingerprint
    from ..jobs.settings import Settings

    if args.workers is not None and args.workers < 1:
        raise ParameterError(f"--workers must be at least 1, got {args.workers}")
    if args.memory_limit is not None and args.scheduler is not None:
        raise ParameterError("--memory-limit applies to the local cluster; an existing cluster's workers have "
                             "their own (dask worker --memory-limit)")
    if args.memory_limit is not None and args.memory_limit != "auto":
        from dask.utils import parse_bytes

        try:
            if parse_bytes(args.memory_limit) <= 0:
                raise ValueError
        except (ValueError, TypeError):
            raise ParameterError(f"--memory-limit: {args.memory_limit!r} is not a size; write it as 2GiB, "
                                 "500MB or auto") from None
    free_params = FIT_FREE
    if args.fit_free is not None:  # the fit's module only when asked for: its imports take a second
        from ..analysis.identify import ALIASES

        free = [n.strip() for n in args.fit_free.split(",") if n.strip()]
        unknown = [n for n in free if n not in ALIASES]
        if unknown:
            raise FitError(f"--fit-free: unknown parameter(s) {', '.join(unknown)}; choose among {', '.join(ALIASES)}")
        free_params = tuple(ALIASES[n] for n in free)
    series = series_options(args)
    job = Job(write_mcap=not args.no_predictions, plot=not args.no_plot, resample_hz=args.resample,
              csv=csv_options(args), fit=args.fit, fit_band_hz=(args.fit_band[0], args.fit_band[1]),
              fit_free=free_params, shocks=series.shocks,
              timeseries_csv=series.timeseries_csv, csv_rate_hz=series.csv_rate_hz)
    out = Path(os.path.abspath(args.out))
    base_values = flat_values(settings_from(args.params, settings_overrides(args)))
    notes: list[str] = []
    entries = collect(args.inputs, skip=out, notes=notes)
    values = [resolve_values(e, base_values) for e in entries]
    names = unique_names(entries, values)
    designs: list[Design] = read_designs(Path(args.designs)) if args.designs else grid(args.sweep) if args.sweep else []
    recordings = []
    # One task per recording and design: a recording's designs side by side, the first design first.
    runs: list[Design | None] = [*designs] or [None]
    pairs = [(e, n, v, d) for e, n, v in zip(entries, names, values, strict=True) for d in runs]
    for entry, base_name, base_vals, design in pairs:
        name, vals = base_name, base_vals
        if design is not None:
            # The design is the strongest setting of the run; checked as a whole, as any row's.
            name = design.directory(base_name)
            try:
                checked = Settings.from_values({**base_vals, **design.values}).values
                vals = {k: checked[k] for k in base_vals}
            except (ParameterError, InputDataError) as exc:
                raise type(exc)(f"{entry.source} under design {design.name}: {exc}") from None
        # The campaign's --topic names the bags' topic; a CSV recording has none.
        topic = entry.topic or (None if is_csv(entry.path) else args.topic)
        if entry.topic and is_csv(entry.path):
            raise InputDataError(f"{entry.source}: {entry.path} is a CSV recording, it has no topics; leave its "
                                 "topic cell empty")
        # Absolute: a worker of an existing cluster runs in a directory of its own.
        path = os.path.abspath(entry.path)
        recordings.append(Recording(name, path, entry.labels, vals, topic, fingerprint(path, vals, topic, job),
                                    recording=base_name, design="" if design is None else design.name))
    for rec in recordings:
        # --out the recordings' own folder: a rosbag2 directory would be its own output directory.
        target, source = (out / rec.name).resolve(), Path(rec.path).resolve()
        if target == source or target in source.parents:
            raise OutputError(f"{rec.path}: its output directory would be {target}, the recording itself; choose an "
                              "--out outside the recordings' folders")
    from ..batch.table import check_labels, label_names, varying_settings, write_campaign_csv

    fit_free = job.fit_free if job.fit else None
    check_labels(label_names({"labels": r.labels} for r in recordings), fit_free=fit_free)
    _output_dir(out)
    from ..batch.table import merge_rows, read_previous

    previous = read_previous(out / "campaign.csv")  # refused now, before any work, if it is not ours
    from ..batch.campaign import dask_client, run_campaign

    where = f"the Dask scheduler at {args.scheduler}" if args.scheduler else \
        f"a local cluster of {args.workers or os.cpu_count() or 1} worker processes"
    for note in notes:
        print(f"npts-roll batch: note: {note}", file=sys.stderr, flush=True)
    print(f"npts-roll batch: {len(recordings)} recordings on {where}", file=sys.stderr, flush=True)
    try:
        rows, reused = run_campaign(
            recordings, job, out,
            lambda: dask_client(workers=args.workers, scheduler=args.scheduler, memory_limit=args.memory_limit),
            resume=not args.no_resume, retry_failed=args.retry_failed,
            # One recording to run, on this machine and no worker memory limit to keep: no cluster.
            in_process=args.scheduler is None and args.memory_limit is None)
    except KeyboardInterrupt as exc:
        exc.add_note(f"the cluster is shut down; recordings finished are kept in {out} and a rerun reuses them")
        raise
    # The settings rows differ by (a manifest's parameter columns, params files) are columns of their own.
    swept = swept_parameters(designs)
    varying = [*swept, *(k for k in varying_settings([r.values for r in recordings]) if k not in swept)]
    by_name = {r.name: r for r in recordings}
    rows = [{**row, "settings": {k: by_name[row["name"]].values[k] for k in varying}} for row in rows]
    if designs:  # which recording and which design a row is, as columns of their own
        rows = [{**row, "recording": by_name[row["name"]].recording, "design": by_name[row["name"]].design}
                for row in rows]
    # A partial rerun adds to the campaign: rows of recordings it did not include are kept.
    rows, kept = merge_rows(previous, rows, fit_free=fit_free)
    if kept:
        print(f"npts-roll batch: note: campaign.csv keeps {kept} rows of an earlier run that this one did not "
              f"include ({len(rows)} rows in all); delete {out / 'campaign.csv'} to start the table afresh",
              file=sys.stderr, flush=True)
    before = _read_bytes(out / "campaign.csv")
    csv_path = write_campaign_csv(out / "campaign.csv", rows, fit_free=fit_free)
    png_path = out / "campaign.png"
    labels = label_names(rows)
    label = next((k for k in labels if any(r.get("labels", {}).get(k) for r in rows)), None)
    # A rerun that ran nothing and left the table as it was byte for byte draws the same figure:
    # matplotlib's import and the drawing were most of its seconds (docs/campaigns.md).
    if not (reused == len(recordings) and before == csv_path.read_bytes() and png_path.is_file()):
        from ..batch.plot import plot_campaign

        tmp = out / f".campaign.partial-{os.getpid()}.png"
        plot_campaign(tmp, rows, out, label=label)
        os.replace(tmp, png_path)
    failed = [r for r in rows if r.get("status") != "ok"]
    caveated = [r for r in rows if r.get("status") == "ok" and r.get("caveat_kinds")]
    report = {"recordings": len(rows), "ok": len(rows) - len(failed), "failed": len(failed),
              "reused": reused, "kept_from_earlier": kept, "with_caveats": len(caveated),
              "campaign_csv": str(csv_path), "campaign_png": str(png_path)}
    if designs:
        from ..batch.design import design_table, plot_design, write_design_csv

        # This run's designs only, over this run's pairs: a table kept from an earlier study is not mixed in.
        this_run = {r.name for r in recordings}
        table = design_table([r for r in rows if r["name"] in this_run], designs, label=label)
        before = _read_bytes(out / "design.csv")
        design_csv = write_design_csv(out / "design.csv", table, swept)
        design_png = out / "design.png"
        if not (reused == len(recordings) and before == design_csv.read_bytes() and design_png.is_file()):
            plot_design(design_png, table)
        report.update(designs=len(designs), design_csv=str(design_csv), design_png=str(design_png))
    print(json.dumps(report))
    if failed:
        return 1
    if args.strict and caveated:
        print(f"npts-roll batch: --strict: {len(caveated)} recordings carry caveats (campaign.csv: caveats), "
              f"exit {STRICT_EXIT}", file=sys.stderr)
        return STRICT_EXIT
    return 0
