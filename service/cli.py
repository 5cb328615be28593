"""The ``booth`` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from calibration.errors import CalibrationError
from cameras.errors import CameraError
from service.progress import ProgressBar

if TYPE_CHECKING:
    from service.settings import Settings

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
        help="bundled scenario (standard, quick, hard, depth_shapes, colour_realism, partial_views, "
        "curtain_open, other_booth) or a .toml/.json file (default: standard)",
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


def _calibrate(args: argparse.Namespace) -> int:
    from service.commands import calibrate_command  # noqa: PLC0415

    return calibrate_command(
        Path(args.recordings),
        Path(args.out),
        args.method,
        Path(args.report) if args.report else None,
        args.workers,
        args.force,
        depth_self_calibration=args.depth_self_calibration,
        frame=args.frame,
    )


def _add_calibrate(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "calibrate",
        help="calibrate a recording set and write the extrinsics document",
        description="Find the cube in every recording, calibrate every camera and write the extrinsics "
        "(exit status 1 only when no camera besides the reference could be calibrated).",
    )
    parser.add_argument("recordings", help="a recording-set folder (booth.toml + <position>/<serial>.bag|.db3)")
    parser.add_argument("--out", required=True, help="extrinsics JSON to write")
    parser.add_argument(
        "--method",
        default="global",
        choices=["global", "paper"],
        help="global: the paper's graph solution refined by one global least squares with per-camera depth "
        "self-calibration, checked on held-out positions; paper: the graph solution alone (default: global)",
    )
    parser.add_argument(
        "--no-depth-self-calibration",
        dest="depth_self_calibration",
        action="store_false",
        help="global method with rigid poses and one depth scale per camera only (no depth field)",
    )
    parser.add_argument(
        "--frame",
        default="reference",
        choices=["reference", "booth"],
        help="reference: poses in the reference camera's frame only; booth: also add the floor-aligned booth "
        "frame (z up from the floor, origin on the floor under the booth's centre, x towards the reference "
        "camera's pillar) and each camera's T_booth_from_camera (default: reference)",
    )
    parser.add_argument("--report", help="also write a Markdown report with plots into this folder")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default: 2)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    parser.set_defaults(handler=_calibrate)


def _export(args: argparse.Namespace) -> int:
    from service.commands import export_command  # noqa: PLC0415

    return export_command(
        Path(args.extrinsics),
        args.format,
        Path(args.out) if args.out else None,
        Path(args.recordings) if args.recordings else None,
        args.workers,
        frame=args.frame,
        force=args.force,
    )


def _add_export(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "export",
        help="export an extrinsics document (calibmarker .cfg, merged PLY, Open3D)",
        description="calibmarker: the paper's calibrationFile.cfg (idCam:k= serial, matCam:k= 16 row-major "
        "values, k from 0). ply: the cube regions of a recording set merged with these extrinsics. open3d: a "
        "folder of Open3D PinholeCameraParameters per camera and stream, PinholeCameraTrajectory files, and a "
        "depth-correction map per camera (.npy, one factor per depth pixel), described by its cameras.json.",
    )
    parser.add_argument("extrinsics", help="an extrinsics JSON written by booth calibrate")
    parser.add_argument("--format", required=True, choices=["calibmarker", "ply", "open3d"])
    parser.add_argument("--out", help="output (calibmarker: a file, default standard output; ply: a file, required; "
                        "open3d: a folder, default <extrinsics>-open3d beside the document)")
    parser.add_argument("--force", action="store_true", help="replace an existing open3d --out folder")
    parser.add_argument("--recordings", help="recording set whose cube regions to merge (ply only)")
    parser.add_argument(
        "--frame",
        default="reference",
        choices=["reference", "booth"],
        help="frame of the exported poses and points: reference (default) or booth (needs a document "
        "calibrated with --frame booth)",
    )
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default: 2)")
    parser.set_defaults(handler=_export)


def _fuse(args: argparse.Namespace) -> int:
    from service.commands import fuse_command  # noqa: PLC0415

    return fuse_command(Path(args.capture), Path(args.extrinsics), Path(args.out), mesh=args.mesh,
                        position=args.position, frame=args.frame, voxel_mm=args.voxel_mm, workers=args.workers,
                        force=args.force)


def _add_fuse(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "fuse",
        help="merge one capture of every camera into a coloured PLY (or a mesh) with a calibration applied",
        description="Each camera's depth (its burst's per-pixel median, flying pixels removed, corrected by the "
        "document's depth scale and field) lifted with its own intrinsics, coloured from its colour stream and "
        "placed with its pose: the picture to check a calibration by, or a scan of whoever stood in the booth.",
    )
    parser.add_argument("capture", help="a position folder of recordings (<serial>.bag|.db3), or a recording set / "
                        "session (booth.toml + position folders: name the position with --position if it has more)")
    parser.add_argument("--extrinsics", required=True, help="the extrinsics JSON to apply")
    parser.add_argument("--out", required=True, help="the PLY to write")
    parser.add_argument("--mesh", action="store_true", help="write a TSDF mesh (Open3D ScalableTSDFVolume) instead "
                        "of the point cloud")
    parser.add_argument("--position", help="the position of a recording set to fuse (e.g. h01-c1)")
    parser.add_argument("--frame", default="reference", choices=["reference", "booth"],
                        help="frame of the output: reference (default) or booth (needs a document calibrated with "
                        "--frame booth)")
    parser.add_argument("--voxel-mm", type=float, help="mesh: the TSDF voxel (default 8; 4 for detail); cloud: "
                        "thin to one point per voxel of this size (default: every point)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes reading recordings (default: 2)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    parser.set_defaults(handler=_fuse)


def _compare(args: argparse.Namespace) -> int:
    from service.commands import compare_command  # noqa: PLC0415

    return compare_command(Path(args.a), Path(args.b), Path(args.recordings), args.workers)


def _add_compare(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "compare",
        help="compare two calibrations on one recording set (paper Table 3)",
        description="Per-camera change between two extrinsics documents, and the Hausdorff and Wasserstein "
        "distances between the cube clouds they reconstruct from RECORDINGS.",
    )
    parser.add_argument("a", help="first extrinsics JSON")
    parser.add_argument("b", help="second extrinsics JSON")
    parser.add_argument("recordings", help="recording set to reconstruct")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default: 2)")
    parser.set_defaults(handler=_compare)


def _tune(args: argparse.Namespace) -> int:
    from service.tune import format_table, load_grid, tune  # noqa: PLC0415

    rows = tune(Path(args.recordings), load_grid(Path(args.grid)), args.workers)
    print(format_table(rows))
    return EXIT_OK


def _add_tune(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "tune",
        help="search calibration hyperparameters on a recording set (paper Table 2)",
        description="Score every combination of the grid file's parameter values by the mean of the Table 1 "
        "errors (mm + deg); settings that leave a camera uncalibrated rank last. Best first.",
    )
    parser.add_argument("recordings", help="a recording-set folder")
    parser.add_argument("--grid", required=True, help="TOML: [faces] max_normal_deviation_deg = [15, 20], ...")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default: 2)")
    parser.set_defaults(handler=_tune)


def _serials(text: str | None) -> list[str] | None:
    return [serial.strip() for serial in text.split(",") if serial.strip()] if text else None


def _camera_host(args: argparse.Namespace) -> int:
    from cameras.camera_host import run_device_host, run_playback_host  # noqa: PLC0415 - keep `booth --help` fast

    if args.playback:
        if args.booth or args.source_dds_domain is not None:
            raise CameraError("--booth and --source-dds-domain go with --devices (a recording set has its booth.toml)")
        return run_playback_host(Path(args.playback), _serials(args.serials), args.domain, args.fps,
                                 host_name=args.name)
    return run_device_host(_serials(args.serials), args.domain, Path(args.booth) if args.booth else None, args.fps,
                           args.source_dds_domain, host_name=args.name)


def _add_camera_host(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "camera-host",
        help="serve RealSense cameras over DDS: a recording set's, or this host's own",
        description="Serve cameras as live RealSense devices over librealsense's DDS transport, so `booth serve "
        "--dds-domain N` (or any librealsense client on domain N) finds them as if plugged in. --playback: a "
        "recording set's cameras, one position at a time in a loop (the first in sorted order; a line on "
        "standard input names the next, e.g. h02-c1). --devices: this host's USB cameras (or, with "
        "--source-dds-domain, the cameras of another DDS domain) at the booth's capture profile. Prints "
        "`ready` once broadcast and `serving POSITION` once a position is served; SIGTERM disconnects.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--playback", metavar="DIR", help="serve this recording set's cameras")
    source.add_argument("--devices", action="store_true", help="serve this host's RealSense cameras")
    parser.add_argument("--serials", metavar="S1,S2,...", help="serve only these cameras (default: all)")
    parser.add_argument("--domain", metavar="N", type=int, default=0, help="DDS domain to serve on, 0-232 "
                        "(default: 0)")
    parser.add_argument("--fps", metavar="F", type=int, help="frames per second (default: booth.toml [capture] fps, "
                        "else 30)")
    parser.add_argument("--booth", metavar="FILE", help="--devices: the booth.toml whose [capture] profile to stream "
                        "(default: 848x480 depth z16 and colour rgb8 at 30 fps, depth units 1 mm)")
    parser.add_argument("--source-dds-domain", metavar="M", type=int, help="--devices: relay the cameras found on "
                        "DDS domain M (bridging networks) instead of USB ones")
    parser.add_argument("--name", metavar="HOST", help="the host name its cameras' device info announces, as "
                        "`booth doctor` and capture errors report it (default: this machine's name)")
    parser.set_defaults(handler=_camera_host)


def _service_command(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Report the service layer's errors (settings, store, auth) in one line, like the camera errors."""

    def handler(args: argparse.Namespace) -> int:
        from service.store import ServiceError  # noqa: PLC0415 - keep `booth --help` fast

        try:
            return run(args)
        except ServiceError as error:
            print(f"booth {args.command}: error: {error}", file=sys.stderr)
            return EXIT_FAILURE

    return handler


def _add_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="settings file (TOML; default: the one BOOTH_SETTINGS_FILE "
                        "names, else /etc/booth/service.toml when it exists)")


def _service_settings(args: argparse.Namespace) -> Settings:
    from service.settings import load_settings, settings_file_for  # noqa: PLC0415

    config = getattr(args, "config", None)
    return load_settings(
        settings_file=settings_file_for(Path(config) if config else None),
        data_dir=Path(args.data) if getattr(args, "data", None) else None,
        playback_dir=Path(args.playback) if getattr(args, "playback", None) else None,
        dds_domain=getattr(args, "dds_domain", None),
        host=getattr(args, "host", None),
        port=getattr(args, "port", None),
    )


def _serve(args: argparse.Namespace) -> int:
    from service.server import serve_command  # noqa: PLC0415

    return serve_command(_service_settings(args))


def _add_serve(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "serve",
        help="run the capture-and-calibrate service (REST API, worker, nightly scheduler)",
        description="Serve the booth: live cameras from booth.toml, or a recording set with --playback. "
        "Settings also come from BOOTH_* environment variables and a TOML file (--config).",
    )
    _add_config(parser)
    parser.add_argument("--playback", metavar="DIR", help="serve this recording set as the booth")
    parser.add_argument("--dds-domain", metavar="N", type=int,
                        help="also find live cameras served over DDS on domain N (by `booth camera-host`)")
    parser.add_argument("--data", metavar="DIR", help="data folder: database, sessions, versions (default: booth-data)")
    parser.add_argument("--host", metavar="H", help="address to listen on (default: 127.0.0.1)")
    parser.add_argument("--port", metavar="N", type=int, help="port to listen on (default: 8000)")
    parser.set_defaults(handler=_service_command(_serve))


def _token_create(args: argparse.Namespace) -> int:
    from service.auth import create_token  # noqa: PLC0415
    from service.store import Role, open_store  # noqa: PLC0415

    settings = _service_settings(args)
    store = open_store(settings.database_path)
    try:
        token_id, token = create_token(store, Role(args.role), args.name)
    finally:
        store.close()
    print(f"created {args.role} token {token_id} in {settings.database_path}; only its hash is stored, "
          "so copy it now:")
    print(token)
    return EXIT_OK


def _add_token(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("token", help="manage API tokens", description="Manage the service's API tokens.")
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    create = actions.add_parser(
        "create",
        help="create a token and print it once (its last line); only its hash is stored",
        description="reader: GET extrinsics and reports; operator: cameras, sessions, captures, calibrate, "
        "jobs, activate, events, nightly; admin: everything, and tokens.",
    )
    create.add_argument("--role", required=True, choices=["reader", "operator", "admin"])
    create.add_argument("--data", metavar="DIR", help="data folder (default: booth-data)")
    create.add_argument("--name", default="", help="a note saying whose token it is")
    _add_config(create)
    create.set_defaults(handler=_service_command(_token_create))


def _recalibrate(args: argparse.Namespace) -> int:
    from service.server import recalibrate_command  # noqa: PLC0415

    return recalibrate_command(_service_settings(args))


def _add_recalibrate(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "recalibrate",
        help="the nightly re-check now: capture the parked cube, measure drift, recalibrate if needed",
        description="Capture the parked cube, measure each camera's drift against the current calibration and, "
        "when a camera drifted beyond the threshold, recalibrate with the last full session; publish only when "
        "the quality gate passes. Runs at most once per scheduled night (for a systemd timer); do not run it "
        "while `booth serve` holds the same cameras.",
    )
    parser.add_argument("--playback", metavar="DIR", help="use this recording set as the booth")
    parser.add_argument("--dds-domain", metavar="N", type=int,
                        help="also find live cameras served over DDS on domain N (by `booth camera-host`)")
    parser.add_argument("--data", metavar="DIR", help="data folder (default: booth-data)")
    _add_config(parser)
    parser.set_defaults(handler=_service_command(_recalibrate))


def _doctor(args: argparse.Namespace) -> int:
    from service.doctor import doctor_command  # noqa: PLC0415 - keep `booth --help` fast

    return doctor_command(_service_settings(args), args.json, args.window, args.link_mb_s, args.url)


def _add_doctor(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "doctor",
        help="check the live booth: links, firmware, frame rates, drops, temperatures, depth, hosts' bandwidth",
        description="Watch every camera's stream for a few seconds and check it as the RealSense Viewer and the "
        "Depth Quality Tool would, for the whole booth at once: link (USB 3 or 2, DDS and its host), firmware, "
        "the stream profile and frame rate achieved, drops, temperature, depth fill rate and a flat surface's "
        "noise; per host the bandwidth in use and its clock offset. Each finding comes with its fix. When "
        "`booth serve` runs it holds the cameras, so the doctor asks it (an operator token in BOOTH_TOKEN); "
        "otherwise it opens the cameras itself, as `booth serve` would. Exit status 1 when a check failed.",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--dds-domain", metavar="N", type=int,
                        help="also find live cameras served over DDS on domain N (as `booth serve --dds-domain N`)")
    parser.add_argument("--data", metavar="DIR", help="data folder holding booth.toml (default: booth-data)")
    parser.add_argument("--window", metavar="S", type=float, default=5.0,
                        help="seconds to watch the streams (default: 5)")
    parser.add_argument("--link-mb-s", metavar="X", type=float, default=110.0,
                        help="MB/s one camera host's network carries (default: 110, one gigabit link)")
    parser.add_argument("--url", help="the running service to ask (default: from the settings' host and port)")
    _add_config(parser)
    parser.set_defaults(handler=_service_command(_doctor))


def _demo(args: argparse.Namespace) -> int:
    from service.server import demo_command  # noqa: PLC0415

    return demo_command(Path(args.data))


def _add_demo(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "demo",
        help="serve a virtual booth (rendered once) as a playback booth, in demo mode",
        description="Render the standard virtual booth into DIR/recordings if it is not there, then serve it as "
        "a playback booth with its database under DIR; prints the URL and a demo operator token.",
    )
    parser.add_argument("--data", metavar="DIR", default="demo-data", help="demo data folder (default: demo-data)")
    parser.set_defaults(handler=_service_command(_demo))


def _backup(args: argparse.Namespace) -> int:
    from service.backup import create_backup  # noqa: PLC0415

    summary = create_backup(_service_settings(args).data_dir, Path(args.archive))
    print(f"wrote {summary.archive}: {summary.versions} versions (current: {summary.current}), "
          f"{summary.sessions} sessions, {summary.files} files")
    return EXIT_OK


def _restore(args: argparse.Namespace) -> int:
    from service.backup import restore_backup  # noqa: PLC0415

    summary, kept = restore_backup(Path(args.archive), _service_settings(args).data_dir)
    print(f"restored {summary.archive}: {summary.versions} versions (current: {summary.current}), "
          f"{summary.sessions} sessions")
    if kept is not None:
        print(f"the data folder that was there is kept at {kept}")
    return EXIT_OK


def _add_backup(commands: argparse._SubParsersAction) -> None:
    backup = commands.add_parser(
        "backup", help="archive the data folder (safe while the service runs)",
        description="Write a .tar.gz of the database (an online SQLite snapshot), every calibration version "
        "and every session's captures.",
    )
    backup.add_argument("archive", metavar="ARCHIVE", help="the .tar.gz to write (must not exist)")
    backup.add_argument("--data", metavar="DIR", help="data folder (default: booth-data)")
    _add_config(backup)
    backup.set_defaults(handler=_service_command(_backup))
    restore = commands.add_parser(
        "restore", help="restore a backup into the data folder (stop the service first)",
        description="Check the archive (database integrity, every version against its SHA-256), then put it in "
        "place; a data folder already there is renamed aside, never deleted.",
    )
    restore.add_argument("archive", metavar="ARCHIVE", help="a .tar.gz written by `booth backup`")
    restore.add_argument("--data", metavar="DIR", help="data folder (default: booth-data)")
    _add_config(restore)
    restore.set_defaults(handler=_service_command(_restore))


def build_parser() -> argparse.ArgumentParser:
    """The ``booth`` argument parser with all sub-commands."""
    parser = argparse.ArgumentParser(prog="booth", description="Calibrate a multi-camera RealSense booth.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_synth(commands)
    _add_inspect(commands)
    _add_calibrate(commands)
    _add_export(commands)
    _add_fuse(commands)
    _add_compare(commands)
    _add_tune(commands)
    _add_serve(commands)
    _add_token(commands)
    _add_recalibrate(commands)
    _add_demo(commands)
    _add_backup(commands)
    _add_camera_host(commands)
    _add_doctor(commands)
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
