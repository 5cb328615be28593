"""The ``booth`` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from calibration.errors import CalibrationError
from cameras.errors import CameraError
from service.progress import ProgressBar

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2  # argparse's own code for bad arguments


def _synth(args: argparse.Namespace) -> int:
    from cameras.synth import synthesize  # noqa: PLC0415 - keep `booth --help` fast

    summary = synthesize(
        Path(args.out),
        scenario=args.scenario,
        seed=args.seed,
        recording_format=args.format,
        workers=args.workers,
        progress=ProgressBar(f"rendering {args.scenario}"),
    )
    print(
        f"wrote {summary.recordings} recordings ({summary.cameras} cameras, {summary.positions} positions, "
        f"scenario {summary.scenario}, seed {args.seed}) to {summary.root} in {summary.elapsed_s:.1f} s"
    )
    print(f"booth config: {summary.root / 'booth.toml'}; ground truth: {summary.root / 'ground_truth.json'}")
    return EXIT_OK


def _add_synth(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "synth",
        help="render a virtual booth as a recording set with exact ground truth",
        description="Render what the booth's cameras would record, as real RealSense recordings "
        "(one per camera per cube position), with booth.toml and ground_truth.json.",
    )
    parser.add_argument("out", help="output folder (must not exist or be empty)")
    parser.add_argument(
        "--scenario",
        default="standard",
        help="bundled scenario (standard, quick, hard) or a .toml/.json file (default: standard)",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument(
        "--format",
        choices=["bag", "db3"],
        default="bag",
        help="bag: ROS1 as SDK <= 2.58 writes; db3: ROS2 as SDK 2.59 writes (default: bag)",
    )
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default: 2)")
    parser.set_defaults(handler=_synth)


def _inspect(args: argparse.Namespace) -> int:
    import json  # noqa: PLC0415

    from cameras.inspect import format_summary, inspect_isolated  # noqa: PLC0415

    summary = inspect_isolated(Path(args.file))
    print(json.dumps(summary.to_dict(), indent=2) if args.json else format_summary(summary))
    return EXIT_OK


def _add_inspect(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "inspect",
        help="show what a .bag or .db3 recording holds",
        description="Device, streams, intrinsics, depth units, depth-to-colour extrinsic, frame counts and "
        "timestamps of one RealSense recording, as librealsense plays it.",
    )
    parser.add_argument("file", help="a .bag or .db3 recording")
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")
    parser.set_defaults(handler=_inspect)


def build_parser() -> argparse.ArgumentParser:
    """The ``booth`` argument parser with all sub-commands."""
    parser = argparse.ArgumentParser(prog="booth", description="Calibrate a multi-camera RealSense booth.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_synth(commands)
    _add_inspect(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``booth`` command; errors are reported in one line naming what is at fault."""
    args = build_parser().parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    try:
        return handler(args)
    except (CameraError, CalibrationError) as error:
        print(f"booth {args.command}: error: {error}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print(f"booth {args.command}: interrupted", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
