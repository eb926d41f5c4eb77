"""``npts-roll doctor``: find the Fast DDS shared-memory segments no living process owns, remove them.

What ``fastdds shm clean`` does (a segment whose lock file nobody holds is a dead owner's), with
two more checks (:mod:`npts_roll.io.dds_shm`): a segment a living process maps is kept whatever
its lock says, and a segment that was never initialised, the one on which every new participant
waits for ever, is named as such. Segments of running participants are never touched.

Exit 0 when no never-initialised segment is left; 1 when one is (a living process owns it, or
its owner could not be told); ``--dry-run`` only lists.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..io import dds_shm


def add_doctor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    parser.add_argument("--shm-dir", type=Path, default=dds_shm.SHM_DIR, metavar="DIR",
                        help=f"where Fast DDS keeps its segments (default {dds_shm.SHM_DIR})")


def run_doctor(args: argparse.Namespace) -> int:
    found = dds_shm.scan(args.shm_dir)
    stale = found.stale()
    removed = [] if args.dry_run else dds_shm.remove(stale, args.shm_dir)
    gone = {s.name for s in removed}
    verb = "would remove" if args.dry_run else "removed"
    for seg in found.segments:
        if seg.name in gone or (args.dry_run and seg in stale):
            print(f"npts-roll doctor: {verb} {seg.describe()}", flush=True)
        elif seg.hangs_openers:
            print(f"npts-roll doctor: kept {seg.describe()}: never initialised, every participant that opens it "
                  "waits for ever; stop its owner and run doctor again", file=sys.stderr, flush=True)
    if found.unreadable_processes:
        print(f"npts-roll doctor: {found.unreadable_processes} processes' memory maps could not be read (another "
              "user's): segments without a lock file were kept; run as root to judge them", file=sys.stderr)
    in_use = len(found.segments) - len(stale)
    print(f"npts-roll doctor: {len(found.segments)} Fast DDS segments in {args.shm_dir}: {in_use} in use, "
          f"{len(removed) if not args.dry_run else len(stale)} {verb}", flush=True)
    after = found if args.dry_run else dds_shm.scan(args.shm_dir)
    return 1 if any(s.hangs_openers for s in after.segments if s.name not in gone) and not args.dry_run else 0
