"""The ``bacttrack`` command line: thin click commands over library calls.

Exit status: 0 success; 2 bad usage or unreadable/invalid input (one line on stderr
naming the file and the problem); 1 any other failure. Set ``BACTTRACK_DEBUG=1`` for
tracebacks.
"""

from __future__ import annotations

import math
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import click

from . import __version__
from ._cli_common import (
    build_params,
    config_options,
    input_options,
    open_recording,
    progress_reporter,
    quiet_option,
    stack_to_folder,
    with_params,
)
from .errors import BacttrackWarning, InputError


class _Group(click.Group):
    """Maps library errors to the contract's exit codes and one-line messages.

    Commands living in their own modules load lazily (start-up stays fast).
    """

    # name: (module:attribute, the one-line help `bacttrack --help` shows without importing)
    lazy: dict[str, tuple[str, str]] = {
        "simulate": ("bacttrack.sim.command:simulate", "The regularized-Stokeslet swimmer."),
        "batch": ("bacttrack._cli_batch:batch_command", "Every recording of an experiment."),
        "bench": ("bacttrack.bench:bench_command", "Speed and accuracy benchmarks."),
    }

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*super().list_commands(ctx), *self.lazy})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        cmd = super().get_command(ctx, cmd_name)
        if cmd is None and cmd_name in self.lazy:
            import importlib

            module, attr = self.lazy[cmd_name][0].split(":")
            cmd = getattr(importlib.import_module(module), attr)
        return cmd

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # the lazy commands' one-liners come from the table: `--help` imports nothing heavy
        rows = []
        for name in self.list_commands(ctx):
            if name in self.lazy:
                rows.append((name, self.lazy[name][1]))
            else:
                cmd = super().get_command(ctx, name)
                if cmd is not None and not cmd.hidden:
                    rows.append((name, cmd.get_short_help_str(limit=formatter.width - 20)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)

    def invoke(self, ctx: click.Context) -> Any:
        warnings.showwarning = _one_line_warning
        try:
            return super().invoke(ctx)
        except InputError as exc:
            if os.environ.get("BACTTRACK_DEBUG"):
                raise
            click.echo(f"bacttrack: error: {exc}", err=True)
            ctx.exit(2)
        except click.ClickException as exc:
            # one line, like every other bad input (click would print a usage block)
            click.echo(f"bacttrack: error: {exc.format_message()}", err=True)
            ctx.exit(exc.exit_code)
        except (click.exceptions.Exit, click.Abort):
            raise
        except KeyboardInterrupt:
            click.echo("bacttrack: interrupted", err=True)
            ctx.exit(130)
        except Exception as exc:  # noqa: BLE001 - last resort: one line, exit 1
            if os.environ.get("BACTTRACK_DEBUG"):
                raise
            click.echo(
                f"bacttrack: failed: {type(exc).__name__}: {exc} "
                "(set BACTTRACK_DEBUG=1 for a traceback)",
                err=True,
            )
            ctx.exit(1)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, BacttrackWarning):
        click.echo(f"bacttrack: warning: {message}", err=True)
    elif os.environ.get("BACTTRACK_DEBUG"):
        click.echo(f"{filename}:{lineno}: {category.__name__}: {message}", err=True)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="bacttrack")
def main() -> None:
    """Tracking and swim-mode analysis of two-channel swimming-bacteria recordings.

    Red channel = cell body, green channel = flagellar bundle. Run `bacttrack COMMAND
    --help` for each command.
    """


# --------------------------------------------------------------------------- commands


@main.command()
@input_options
@config_options
@click.option(
    "--drift",
    "drift_source",
    type=click.Path(),
    help="drift.json from `bacttrack drift`, or the calibration stack itself.",
)
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Output folder: new, empty, or one bacttrack wrote (then replaced when complete).",
)
@click.option(
    "--plots",
    "plots",
    type=click.Choice(["all", "summary", "none"]),
    default="all",
    show_default=True,
    help="Which figures to draw: every one, the summary figures only, or none.",
)
@click.option("--no-plots", is_flag=True, help="Same as --plots none.")
@click.option("--svg", is_flag=True, help="Also write every figure as SVG (PNG always).")
@click.option("--no-report", is_flag=True, help="Skip report.html.")
@quiet_option
@with_params
def run(
    stack,
    red,
    green,
    params,
    config_file,
    drift_source,
    out_dir,
    plots,
    no_plots,
    svg,
    no_report,
    quiet,
):
    """The whole analysis of one recording: frames.csv, runs.csv, tracks, stats, plots."""
    from .pipeline import run_recording

    report = progress_reporter(quiet)
    summary = run_recording(
        stack,
        out_dir,
        red=red,
        green=green,
        params=params,
        drift_source=drift_source,
        plots="none" if no_plots else plots,
        plot_formats=("png", "svg") if svg else ("png",),
        progress=report,
        inputs=tuple(p for p in (config_file,) if p),
        report=not no_report,
        fork_channels=True,  # this process is the command's own
    )
    c = summary["counts"]
    modes = ", ".join(f"{m} {n}" for m, n in c["runs_per_mode"].items() if n)
    report(
        f"done in {summary['wall_time_s']['total']:.2f} s: {c['cells']} cells, "
        f"{c['runs']} runs ({modes or 'none'}) -> {out_dir}"
    )


@main.command()
@input_options
@config_options
@click.option(
    "--out", "out_path", required=True, type=click.Path(dir_okay=False), help="drift.json to write."
)
@quiet_option
@with_params
def drift(stack, red, green, params, config_file, out_path, quiet):
    """Flow drift from a recording of non-motile cells (red channel) -> drift.json."""
    from ._io import claimed_files, sha256_file
    from .drift import write_drift_json
    from .frame_rate import for_frame_rate
    from .pipeline import drift_from_calibration

    report = progress_reporter(quiet)
    path = stack or red
    with claimed_files([out_path], inputs=[stack, red, green, config_file]):
        d, rec = drift_from_calibration(path, params, progress=report)
        write_drift_json(
            d,
            out_path,
            source=str(Path(path).resolve()),
            sha256=sha256_file(path),
            params=for_frame_rate(params, rec.fps)[0].drift,
            extra={
                "pixel_size_um": rec.pixel_size_um,
                "fps": rec.fps,
                "bacttrack_version": __version__,
            },
        )
    report(
        f"drift ({d.vx_um_s:.2f}, {d.vy_um_s:.2f}) µm/s ± ({d.sx_um_s:.2f}, "
        f"{d.sy_um_s:.2f}) from {d.n_tracks} tracks -> {out_path}"
    )


def _channels_summary(rec, params, timings, counts, bleed) -> dict[str, Any]:
    from .pipeline import provenance

    out = {**provenance(rec, params), "counts": counts, "wall_time_s": timings}
    if bleed:
        out["green_in_red"] = bleed
    return out


def _channel_tables(stack, red, green, params, config_file, out_dir, quiet, *, link):
    """`detect` (link=False) and `track` (link=True): per-channel tables + summary.json."""
    from ._io import output_dir, write_csv, write_json
    from ._schema import TRACK_COLUMNS
    from .frame_rate import for_frame_rate
    from .pipeline import _order, track_channels

    report = progress_reporter(quiet)
    command = "track" if link else "detect"
    with output_dir(out_dir, inputs=[stack, red, green, config_file], command=command) as tmp:
        rec = open_recording(stack, red, green, params)
        params, _ = for_frame_rate(params, rec.fps)
        dets, trks, timings, bleed = track_channels(rec, params, progress=report, link=link)
        tables = (
            {f"tracks_{c}": _order(t, TRACK_COLUMNS, None) for c, t in trks.items()}
            if link
            else {f"detections_{c}": d for c, d in dets.items()}
        )
        counts = {
            name: (int(t.track_id.nunique()) if link and len(t) else len(t))
            for name, t in tables.items()
        }
        for name, table in tables.items():
            write_csv(table, tmp / f"{name}.csv")
        write_json(_channels_summary(rec, params, timings, counts, bleed), tmp / "summary.json")
    report(", ".join(f"{n} {k.replace('_', ' ')}" for k, n in counts.items()) + f" -> {out_dir}")


@main.command()
@stack_to_folder
def detect(stack, red, green, params, config_file, out_dir, quiet):
    """Per-channel detections: detections_red.csv, detections_green.csv."""
    _channel_tables(stack, red, green, params, config_file, out_dir, quiet, link=False)


@main.command()
@stack_to_folder
def track(stack, red, green, params, config_file, out_dir, quiet):
    """Per-channel linked tracks: tracks_red.csv, tracks_green.csv, summary.json."""
    _channel_tables(stack, red, green, params, config_file, out_dir, quiet, link=True)


@main.command()
@stack_to_folder
def split(stack, red, green, params, config_file, out_dir, quiet):
    """The two channels as separate stacks: DIR/red.tif, DIR/green.tif."""
    from ._io import output_dir
    from .stack import write_split

    report = progress_reporter(quiet)
    with output_dir(out_dir, inputs=[stack, red, green, config_file], command="split") as tmp:
        rec = open_recording(stack, red, green, params)
        rec.require_two_channels()
        write_split(rec, tmp)
    report(f"wrote {out_dir}/red.tif and {out_dir}/green.tif")


@main.command()
@click.argument("dirs", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    help="Output folder [DIR/stats when one DIR is given].",
)
@config_options
@click.option("--no-plots", is_flag=True)
@quiet_option
def stats(dirs, out_dir, config, overrides, no_plots, quiet):
    """Statistics and plots pooled over one or more `bacttrack run` folders."""
    from ._io import output_dir
    from .stats import compute_stats, read_run_dirs, write_stats

    report = progress_reporter(quiet)
    params = build_params(config, overrides)
    if out_dir is None:
        if len(dirs) != 1:
            raise click.UsageError("--out is required when pooling several folders")
        out_dir = str(Path(dirs[0]) / "stats")
    reads = [Path(d) / name for d in dirs for name in ("frames.csv", "runs.csv", "summary.json")]
    with output_dir(out_dir, inputs=[*reads, config], command="stats") as tmp:
        frames, runs, flow_dir = read_run_dirs(dirs)
        tables = compute_stats(frames, runs, params=params.stats, flow_dir=flow_dir)
        write_stats(tables, tmp)
        if not no_plots and len(frames):
            from .plots import make_plots

            make_plots(frames, runs, tables, tmp / "plots", flow_dir=flow_dir)
    report(
        f"pooled {len(dirs)} folder(s): {frames.cell_id.nunique() if len(frames) else 0} "
        f"cells, {len(runs)} runs -> {out_dir}"
    )


@main.command()
@click.option(
    "--out",
    "prefix",
    required=True,
    type=click.Path(),
    help="Writes PREFIX.tif, PREFIX_truth_frames.csv, PREFIX_truth_runs.csv, PREFIX_truth.json.",
)
@click.option("--cells", "n_cells", type=click.IntRange(min=0), default=20, show_default=True)
@click.option("--frames", "n_frames", type=click.IntRange(min=1), default=300, show_default=True)
@click.option(
    "--size",
    default="512x512",
    show_default=True,
    metavar="HxW",
    help="Field size in pixels (per channel).",
)
@click.option(
    "--drift",
    "drift_um_s",
    default="0,0",
    show_default=True,
    metavar="VX,VY",
    help="Uniform flow drift in µm/s.",
)
@click.option("--passive", is_flag=True, help="Non-motile cells (a drift calibration).")
@click.option(
    "--alignment",
    type=float,
    default=0.0,
    show_default=True,
    help="Nematic alignment <cos 2θ> of swimming directions to the flow, [0, 1).",
)
@click.option(
    "--layout",
    type=click.Choice(["channels", "side-by-side", "single"]),
    default="channels",
    show_default=True,
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--pixel-size", "pixel_size_um", type=float, default=0.1083, show_default=True)
@click.option("--fps", type=float, default=100.0, show_default=True)
@click.option("--compress", is_flag=True, help="zlib-compressed TIFF pages (smaller file).")
@quiet_option
def synth(
    prefix,
    n_cells,
    n_frames,
    size,
    drift_um_s,
    passive,
    alignment,
    layout,
    seed,
    pixel_size_um,
    fps,
    compress,
    quiet,
):
    """A synthetic recording with ground truth (multi-mode swimmers, bundles, noise)."""
    from ._io import claimed_files
    from .synth import draw_recording, write_recording

    report = progress_reporter(quiet)
    h, w = _pair(size, "x", int, "--size", "HxW, e.g. 512x512")
    vx, vy = _pair(drift_um_s, ",", float, "--drift", "VX,VY in µm/s, e.g. 0,20")
    if h < 16 or w < 16:
        raise click.BadParameter(f"{size!r}: each side must be >= 16 pixels", param_hint="--size")
    for name, value in (("--pixel-size", pixel_size_um), ("--fps", fps)):
        if not (math.isfinite(value) and value > 0):
            raise click.BadParameter(f"{value}: must be a finite number > 0", param_hint=name)
    if not (0.0 <= alignment < 1.0):
        raise click.BadParameter(f"{alignment}: must be within [0, 1)", param_hint="--alignment")
    outs = [f"{prefix}{tail}" for tail in _SYNTH_FILES]
    with claimed_files(outs):
        rec = draw_recording(
            n_cells=n_cells,
            shape=(h, w),
            n_frames=n_frames,
            fps=fps,
            pixel_size_um=pixel_size_um,
            drift_um_s=(vx, vy),
            passive=passive,
            alignment=alignment,
            seed=seed,
            render=False,
            single_channel=layout == "single",
        )
        write_recording(
            rec,
            prefix,
            layout="side-by-side" if layout == "side-by-side" else "channels",
            compress=compress,
        )
    report(f"wrote {prefix}.tif and its truth tables")


_SYNTH_FILES = (".tif", "_truth_frames.csv", "_truth_runs.csv", "_truth.json")


def _pair(text: str, sep: str, kind: type, option: str, expected: str) -> tuple[Any, Any]:
    try:
        a, b = (kind(v) for v in text.lower().split(sep))
    except ValueError:
        raise click.BadParameter(f"{text!r}: expected {expected}", param_hint=option) from None
    if not all(math.isfinite(v) for v in (a, b)):
        raise click.BadParameter(f"{text!r}: values must be finite", param_hint=option)
    return a, b


def _run_dir_input(run_dir: str, stack: str | None):
    """Reopen the recording a `bacttrack run` folder was made from."""
    import json

    from .params import StackParams
    from .pipeline import open_input

    summary_path = Path(run_dir) / "summary.json"
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"not a `bacttrack run` folder ({exc})", summary_path) from None
    sp = StackParams.from_dict(summary.get("parameters", {}).get("stack", {}))
    paths = [i["path"] for i in summary.get("inputs", [])]
    if stack is not None:
        return open_input(stack, params=sp), summary
    if len(paths) == 2:
        return open_input(None, red=paths[0], green=paths[1], params=sp), summary
    return open_input(paths[0], params=sp), summary


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--out",
    "out_path",
    required=True,
    type=click.Path(dir_okay=False),
    help="movie.mp4 (H.264, default), movie.tif (lossless RGB stack) or movie.gif.",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["mp4", "tif", "gif"]),
    default=None,
    help="Default: from the --out suffix, else mp4.",
)
@click.option(
    "--stack",
    type=click.Path(exists=True, dir_okay=False),
    help="The recording, if it moved since `bacttrack run`.",
)
@click.option("--scale", type=int, default=None, help="Integer upscaling [auto].")
@click.option(
    "--tail",
    "tail_frames",
    type=int,
    default=20,
    show_default=True,
    help="Frames of track drawn behind each cell.",
)
@quiet_option
def overlay(run_dir, out_path, fmt, stack, scale, tail_frames, quiet):
    """Red/green composite with each cell's track, P arrow and mode colour, for QC."""
    import pandas as pd

    from ._io import claimed_files
    from .overlay import render_overlay

    report = progress_reporter(quiet)
    fmt = fmt or Path(out_path).suffix.lstrip(".").lower().replace("tiff", "tif") or "mp4"
    if fmt not in ("tif", "gif", "mp4"):
        raise click.BadParameter(f"cannot tell the format from {out_path!r}; pass --format")
    rec, _ = _run_dir_input(run_dir, stack)
    reads = [Path(run_dir) / "frames.csv", Path(run_dir) / "summary.json", *rec.paths]
    with claimed_files([out_path], inputs=reads):
        frames = pd.read_csv(Path(run_dir) / "frames.csv")
        green = rec.green if rec.green is not None else rec.red
        kw = {} if scale is None else {"scale": scale}
        render_overlay(
            rec.red,
            green,
            frames,
            pixel_size_um=rec.pixel_size_um,
            out=out_path,
            fmt=fmt,
            tail_frames=tail_frames,
            **kw,
        )
    report(f"wrote {out_path}")


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--out", "out_path", required=True, type=click.Path(dir_okay=False), help="TrackMate XML file."
)
@click.option("--channel", type=click.Choice(["red", "green"]), default="red", show_default=True)
@quiet_option
def export(run_dir, out_path, channel, quiet):
    """Export a channel's tracks as TrackMate XML (opens in Fiji's TrackMate)."""
    import json

    import pandas as pd

    from ._io import claimed_files
    from .trackmate import write_trackmate_xml

    report = progress_reporter(quiet)
    run = Path(run_dir)
    src, summary_path = run / f"tracks_{channel}.csv", run / "summary.json"
    other = run / f"tracks_{'green' if channel == 'red' else 'red'}.csv"
    frames_csv = run / "frames.csv"
    if not src.exists():
        raise InputError(f"no tracks_{channel}.csv here", run_dir)
    with claimed_files([out_path], inputs=[src, other, summary_path, frames_csv]):
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"not a `bacttrack run` folder ({exc})", summary_path) from None
        tracks = pd.read_csv(src)
        inputs = summary.get("inputs", [])
        image = (
            inputs[1]["path"] if channel == "green" and len(inputs) == 2 else summary.get("input")
        )
        shape_yx = summary.get("shape_yx")
        write_trackmate_xml(
            tracks,
            out_path,
            pixel_size_um=summary["pixel_size_um"],
            fps=summary["fps"],
            frames=pd.read_csv(frames_csv) if frames_csv.exists() else None,
            partner_tracks=pd.read_csv(other) if other.exists() else None,
            channel=channel,
            image_path=image,
            shape=(summary["n_frames"], *shape_yx) if shape_yx and "n_frames" in summary else None,
            layout=summary.get("parameters", {}).get("stack", {}).get("layout", "channels"),
        )
    report(f"wrote {len(tracks)} spots of {tracks.track_id.nunique()} tracks -> {out_path}")


@main.command()
@click.argument("folder", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--stack",
    type=click.Path(exists=True, dir_okay=False),
    help="The recording, if it moved since `bacttrack run` (for the gallery's crops).",
)
@click.option("--max-cells", type=click.IntRange(min=0), default=200, show_default=True)
@quiet_option
def report(folder, stack, max_cells, quiet):
    """Rebuild FOLDER/report.html for a `bacttrack run` or `bacttrack batch` folder."""
    from .report import write_batch_report, write_report

    say = progress_reporter(quiet)
    # the report module claims report.html itself (checked, locked, registered)
    if (Path(folder) / "batch.json").exists():
        path = write_batch_report(folder)
    else:
        path = write_report(folder, stack=stack, max_cells=max_cells)
    say(f"wrote {path}")


def entry() -> None:
    """The ``bacttrack`` console script: :func:`main`, then a fast exit.

    Every file a command writes is closed and its helpers are ended when it returns, so
    the interpreter's teardown (about 0.3 s of module cleanup after a run) is skipped:
    the streams are flushed and the process leaves with :func:`os._exit`. Callers of
    :func:`main` (``click.testing.CliRunner``, scripts) keep the normal exit. An
    unexpected exception propagates as usual.
    """
    try:
        main()
        code = 0
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            code = exc.code or 0
        else:  # SystemExit("message"): printed, status 1, as Python does
            print(exc.code, file=sys.stderr)
            code = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`| head`): nothing left to say
            pass
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
