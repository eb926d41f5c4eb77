"""``npts-roll fit BAG``: identify stiffness and damping from a road test's measured spectra."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .bags import find_imu_topic, open_bag, read_imu
from .conditioning import ConditioningConfig
from .errors import FitError
from .identify import ALIASES, DEFAULT_FREE, FitConfig, FitResult, SpectralFit
from .params import ROS_PREFIX, RollParams
from .settings import add_settings_shortcuts, default_values, flat_values, settings_from, settings_overrides


def add_fit_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="bag with the floor IMU and measured NPTS and/or patient IMUs")
    parser.add_argument("--floor-topic", default=None, help="floor IMU topic (default /floor/imu or the only Imu)")
    parser.add_argument("--npts-topic", default="/npts/imu", help="measured NPTS IMU topic ('' for none)")
    parser.add_argument("--patient-topic", default="/patient/imu", help="measured patient IMU topic ('' for none)")
    parser.add_argument("--params", metavar="FILE",
                        help="the node's parameters file (or a flat mapping of its names): model.* is the start, "
                        "conditioning.* reads the floor IMU as the node does (default: the node's defaults)")
    add_settings_shortcuts(parser)
    parser.add_argument("--free", default=",".join(k for k, v in ALIASES.items() if v in DEFAULT_FREE),
                        help="comma-separated parameters to fit, among K,C,k,c,Ix,d,r,h (default K,C,k,c)")
    parser.add_argument("--band", nargs=2, type=float, default=(1.0, 30.0), metavar=("LO", "HI"),
                        help="frequency band of the spectral match [Hz] (default 1 30)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--out", metavar="FILE.yaml", help="write the fitted parameters as a node --params-file")
    parser.add_argument("--plot", metavar="FILE.png", help="before/after PSD plot")


def fit_bag(bag: str | Path, *, floor_topic: str | None, npts_topic: str | None, patient_topic: str | None,
            initial: RollParams, config: FitConfig, conditioning: ConditioningConfig | None = None) -> FitResult:
    with open_bag(bag) as source:
        floor_name = find_imu_topic(source, floor_topic)
        topics = source.topics()
        bodies = {}
        for role, topic in (("npts", npts_topic), ("patient", patient_topic)):
            if topic and topic in topics:
                bodies[role] = read_imu(source, topic).imu
        if not bodies:
            wanted = ", ".join(t for t in (npts_topic, patient_topic) if t)
            raise FitError(f"{bag} has no measured IMU ({wanted or 'none requested'}); "
                           f"it has {', '.join(f'{t} [{ty}]' for t, ty in sorted(topics.items()))}")
        floor = read_imu(source, floor_name).imu
    fit = SpectralFit(floor, npts=bodies.get("npts"), patient=bodies.get("patient"), initial=initial,
                      config=config, floor_conditioning=conditioning or ConditioningConfig())
    return fit.run()


def run_fit(args: argparse.Namespace) -> int:
    # The node's file in full: its mounting and sensor frame read the floor IMU here as live.
    # (dt_s and psd.* do not enter: the fit compares spectra on a grid and segments of its own.)
    settings = settings_from(args.params, settings_overrides(args))
    initial = settings.params
    names = [n.strip() for n in args.free.split(",") if n.strip()]
    unknown = [n for n in names if n not in ALIASES]
    if unknown:
        raise FitError(f"--free: unknown parameter(s) {', '.join(unknown)}; choose among {', '.join(ALIASES)}")
    config = FitConfig(band_hz=(args.band[0], args.band[1]), free=tuple(ALIASES[n] for n in names))
    result = fit_bag(args.bag, floor_topic=args.floor_topic, npts_topic=args.npts_topic or None,
                     patient_topic=args.patient_topic or None, initial=initial, config=config,
                     conditioning=settings.conditioning)
    if args.out:
        # The fitted model with the rest of the settings the fit ran on, so the file drives the
        # node (or a replay) with the same mounting and frame.
        defaults = default_values()
        extra = {k: v for k, v in flat_values(settings).items() if not k.startswith(ROS_PREFIX) and v != defaults[k]}
        result.fitted.save_yaml(args.out, extra=extra)
    if args.plot:
        from .report import plot_report

        plot_report(args.plot, result.predicted_after, result.measured, before=result.predicted_before,
                    title=f"fit of {', '.join(names)} over {args.band[0]:g}-{args.band[1]:g} Hz")
    if args.json:
        print(json.dumps({**result.as_json(), "settings": flat_values(settings)}))
        return 0
    short = {v: k for k, v in ALIASES.items()}
    print(f"fitted over {result.band_hz[0]:g}-{result.band_hz[1]:g} Hz on {', '.join(result.channels)} "
          f"({result.evaluations} model runs, {result.wall_s:.1f} s)")
    for name in result.free:
        lo, hi = result.ci95[name]
        print(f"  {short[name]:>3} = {getattr(result.fitted, name):12.5g}   95 % CI [{lo:.5g}, {hi:.5g}]   "
              f"(start {getattr(result.initial, name):.5g})")
    print("  modes before: " + ", ".join(f"{f:.2f}" for f in result.modes_before_hz) + " Hz")
    print("  modes after:  " + ", ".join(f"{f:.2f}" for f in result.modes_after_hz) + " Hz")
    print(f"  log-spectral residual r.m.s.: {result.residual_before:.3f} -> {result.residual:.3f}")
    print("  (confidence intervals are local, from the Jacobian at the optimum; systematic model error is not in them)")
    if args.out:
        print(f"parameters written to {args.out} (use with --ros-args --params-file)")
    return 0
