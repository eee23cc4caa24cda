"""The ``skynav`` command line.

    skynav run [--config FILE] [--simulate [--duration S] [--out DIR]] [--record FILE.mcap]
        [--view]
    skynav replay DATASET --out DIR [--mode absolute|baseline] [--config FILE] [--seed N]
        [--template KIND] [--vary-speed SEED] [--no-seqslam] [--mcap] [--case CASE]
        [--odometer rover|ideal] [--compass e1|gaussian]
    skynav eval DIR [DIR ...] [--out DIR] [--dataset DATASET]
    skynav config check FILE | skynav config show [--config FILE]

Logging goes to stderr, one line per event, in a form journald reads (no timestamps of our own: the
journal adds them; ``--log-format json`` for log shippers). Expected faults are one line, never a
traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import sys
from pathlib import Path

from . import __version__, exit_codes
from . import config as config_mod
from .config import ConfigError
from .core.params import TEMPLATE_KINDS  # not core.descriptors: no numba before the cache choice
from .numba_cache import choose_numba_cache
from .status_line import StatusLine


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return json.dumps(
            {
                "level": record.levelname.lower(),
                "logger": record.name,
                "message": record.getMessage(),
                "t": record.created,
            }
        )


def setup_logging(fmt: str, level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(_JsonFormatter())
    else:
        # under systemd the journal stamps each line; on a terminal a short time helps
        stamp = "" if os.environ.get("JOURNAL_STREAM") else "%(asctime)s "
        handler.setFormatter(
            logging.Formatter(stamp + "%(levelname)s %(name)s: %(message)s", "%H:%M:%S")
        )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


def _check_install(log: logging.Logger) -> bool:
    from .install_check import problems

    found = problems()
    if found:
        log.error("%s", found[0])
        return False
    return True


def _compile_core(log: logging.Logger) -> bool:
    """Fill numba's cache before any device is opened (see ``skynav.warmup``)."""
    from .warmup import ensure_compiled

    try:
        ensure_compiled()
    except (RuntimeError, OSError) as exc:
        log.error("%s", exc)
        return False
    return True


def _load_config(path: str | None, *, warn_defaults: bool = False) -> config_mod.Config:
    """The file given, else the default file, else the built-in defaults (with a warning when
    ``warn_defaults``: a rover's unit without its file would otherwise look configured)."""
    if path is not None:
        return config_mod.load(path)
    default = config_mod.DEFAULT_PATH
    # lexists: a dangling link where the file should be is an error, not "use the defaults"
    if os.path.lexists(default):
        return config_mod.load(default)
    if warn_defaults:
        logging.getLogger("skynav").warning(
            "no configuration file (%s does not exist, no --config): running on the built-in "
            "defaults (`skynav config show` lists them)", default)
    return config_mod.from_dict({}, "defaults")


def _check_parts(cfg: config_mod.Config, simulated: bool) -> None:
    """Every check the daemon's parts run at start (``skynav config check`` and ``skynav run``
    accept exactly the same files); raises ConfigError. Needs a usable installation (the parts'
    modules import their libraries)."""
    from . import registry

    registry.check(cfg, simulated=simulated)


def _with_record(cfg: config_mod.Config, path: str | None) -> config_mod.Config:
    """``--record FILE.mcap``: the configuration with ``[record] path`` set to it."""
    if not path:
        return cfg
    if not path.endswith(".mcap"):
        raise ConfigError(f"--record {path}: the recording is an MCAP file (FILE.mcap)")
    return _with_section(cfg, "record", path=str(Path(path).resolve()))


def _with_section(cfg: config_mod.Config, section: str, **values: object) -> config_mod.Config:
    """The configuration with ``values`` set in ``section`` (a command-line option's effect)."""
    data = {s: dict(v) for s, v in cfg.sections.items()}
    data[section].update(values)
    data["model"] = {f: getattr(cfg.model, f) for f in cfg.model.__dataclass_fields__}
    return config_mod.from_dict(data, cfg.source)


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _with_record(_load_config(args.config, warn_defaults=not args.simulate),
                       getattr(args, "record", None))
    if getattr(args, "view", False):
        cfg = _with_section(cfg, "view", enabled=True)
    log = logging.getLogger("skynav")
    if not args.simulate:
        state_dir = cfg.vehicle.state_dir
        choose_numba_cache(state_dir / "numba-cache" if os.access(state_dir, os.W_OK) else None)
    else:
        choose_numba_cache()
    if not _check_install(log):
        return exit_codes.UNUSABLE_INSTALL
    # (after the cache choice: the parts' modules define the compiled kernels.) A configuration
    # error is found before the compile and before any device opens.
    _check_parts(cfg, simulated=args.simulate)
    if not _compile_core(log):
        return exit_codes.UNUSABLE_INSTALL
    if args.simulate:
        from skynav.hil.simulate import run_simulated  # the one seam into the simulators

        out = Path(args.out)
        status = StatusLine(sys.stderr) if sys.stderr.isatty() or args.status_line else None
        if status is not None:
            status.attach()  # log records erase and redraw it on a terminal
        seed = cfg.simulation.seed if args.seed is None else int(args.seed)
        try:
            summary = asyncio.run(
                run_simulated(cfg, out, args.duration, seed, on_status=status,
                              sessions=getattr(args, "sessions", 1))
            )
        finally:
            if status is not None:
                status.done()
        print(_format_summary(summary))
        return int(summary.get("exit_code", exit_codes.OK))
    from .supervisor import StartupError, Supervisor  # imports numba: after the cache choice

    try:
        sup = Supervisor(cfg, duration_s=args.duration)
        return asyncio.run(sup.run())
    except StartupError as exc:
        log.error("%s", exc)
        return exit_codes.CONFIG_ERROR


def cmd_warmup(args: argparse.Namespace) -> int:
    """Compile the navigation core into the cache the daemon will use (an install step)."""
    log = logging.getLogger("skynav")
    base = Path(args.cache_dir) if args.cache_dir else None
    if base is not None:
        os.environ["NUMBA_CACHE_DIR"] = str(base)
    target = choose_numba_cache()
    if not _check_install(log):
        return exit_codes.UNUSABLE_INSTALL
    from .warmup import ensure_compiled, exercise, is_compiled

    try:
        took = ensure_compiled(jobs=args.jobs)
    except (RuntimeError, OSError) as exc:
        log.error("%s", exc)
        return exit_codes.UNUSABLE_INSTALL
    load = exercise()
    where = str(target) if target is not None else "numba's default cache (next to the sources)"
    state = f"compiled in {took:.1f} s" if took > 0 else "already compiled"
    print(f"navigation core {state}; loads in {load:.1f} s; cache {where}"
          + ("" if is_compiled() else " (no marker: every start checks it again)"))
    return exit_codes.OK


def _format_summary(s: dict) -> str:
    lines = [
        "simulated run summary",
        f"  heading received by the autopilot: {s['odometry_messages']} ODOMETRY at "
        f"{s['odometry_rate_hz']:.1f} Hz; error vs truth median {s['heading_error_deg_median']:.2f}"
        f" deg, p95 {s['heading_error_deg_p95']:.2f} deg, max {s['heading_error_deg_max']:.2f} "
        f"deg; {s['heading_within_3sigma']:.1%} within 3 declared sigma",
        f"  map: {s['nodes']} nodes, {s['edges']} edges, {s['templates']} templates, "
        f"{s['loop_closures']} loop closures, {s['relocalizations']} relocalizations",
        f"  core step median {s['core_step_ms_median']:.2f} ms ({s['core_steps']} steps, "
        f"{s['dropped_frames']} frames dropped)",
        *(f"  session {x['session']}: relocalized after "
          f"{x.get('relocalized_after_m') or math.nan:.1f} m, nodes per km "
          f"{x['nodes_per_km_vs_first']:.2f} of the first session's, "
          f"{x['loop_closures']} loop closures, {x['false_loops']} false"
          for x in s.get("sessions", [])),
        f"  node positions vs truth ({s['nodes_scored']} of {s['nodes']} nodes scored): rms "
        f"{s['node_position_error_m_rms']:.2f} m, max {s['node_position_error_m_max']:.2f} m; "
        f"{s['nodes_per_km']:.0f} nodes per km",
        f"  state at the end: {s['degraded_at_end']}",
        f"  map plot: {s['map_png']}",
    ]
    return "\n".join(lines)


def cmd_config(args: argparse.Namespace) -> int:
    if args.action == "check":
        if not args.file:
            raise ConfigError("skynav config check FILE: a file is required")
        cfg = config_mod.load(args.file)
        if not _check_install(logging.getLogger("skynav")):
            return exit_codes.UNUSABLE_INSTALL
        _check_parts(cfg, simulated=False)
        print(f"{args.file}: ok")
        return 0
    print(config_mod.to_toml(_load_config(args.file)), end="")
    return 0


def _written(out: Path) -> str:
    """What ``out`` holds now, for the message after a stop: the files, or that it is empty."""
    files = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    return f"{out} holds {', '.join(files)}" if files else f"nothing was written to {out}"


def _drop_if_empty(out: Path, existed: bool) -> None:
    """Remove the output folder a failed command created and left empty."""
    if not existed and out.is_dir() and not any(out.iterdir()):
        out.rmdir()


def cmd_replay(args: argparse.Namespace) -> int:
    choose_numba_cache()
    log = logging.getLogger("skynav")
    if not _check_install(log):
        return exit_codes.UNUSABLE_INSTALL
    from .replay.cli import replay

    out = Path(args.out)
    existed = out.exists()
    code = 2
    try:
        code = replay(args)
        if code == 0 and getattr(args, "mcap", False):
            code = _replay_mcap(out)
    except KeyboardInterrupt:
        log.error("replay interrupted: %s (the outputs are written at the end of a replay)",
                  _written(out))
        code = 130
    except (OSError, UnicodeDecodeError) as exc:  # what the dataset checks did not catch
        log.error("replay %s: %s", args.dataset, exc)
    finally:
        if code != 0:
            _drop_if_empty(out, existed)
    return code


def _replay_mcap(out: Path) -> int:
    """``--mcap``: OUT/replay.mcap from the image replay's outputs; one error line otherwise."""
    log = logging.getLogger("skynav")
    if not (out / "frames.csv").is_file():
        log.error("--mcap: %s has no frames.csv (only image replays make a recording)", out)
        return 2
    try:
        from .replay.mcap_export import write_replay_mcap
    except ImportError as exc:
        log.error('--mcap needs the ros2 extra: pip install "skynav[ros2]" (%s)', exc)
        return exit_codes.UNUSABLE_INSTALL
    try:
        path = write_replay_mcap(out)
    except (OSError, ValueError) as exc:
        log.error("--mcap: cannot write %s: %s", out / "replay.mcap", exc)
        return 2
    print(f"recording: {path}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from .replay.report import evaluate

    log = logging.getLogger("skynav")
    missing = [d for d in args.dirs if not Path(d).is_dir()]
    if missing:
        log.error("eval: no such replay output folder: %s", ", ".join(missing))
        return 2
    out = Path(args.out)
    existed = out.exists()
    try:
        report = evaluate([Path(d) for d in args.dirs], out,
                          Path(args.dataset) if getattr(args, "dataset", None) else None)
    except (OSError, ValueError, KeyError) as exc:  # a folder that is not a replay's output
        log.error("eval: %s", exc)
        _drop_if_empty(out, existed)
        return 2
    except KeyboardInterrupt:
        log.error("eval interrupted: %s", _written(out))
        _drop_if_empty(out, existed)
        return 130
    print(report)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(  # the docstring without its reStructuredText quoting
        prog="skynav", description=(__doc__ or "").replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--version", action="version", version=f"skynav {__version__}")
    _add_logging_options(p)
    p.set_defaults(log_format="text", log_level="info")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run the navigation daemon")
    r.add_argument("--config", help=f"TOML configuration (default {config_mod.DEFAULT_PATH})")
    r.add_argument(
        "--simulate",
        action="store_true",
        help="replace every device by the built-in simulated rover",
    )
    r.add_argument(
        "--duration",
        type=_duration_s,
        default=None,
        help="stop after this many seconds (default: run until SIGTERM; 60 with --simulate)",
    )
    r.add_argument("--out", default="skynav-sim", help="--simulate: folder for map and summary")
    r.add_argument("--seed", type=int, default=None,
                   help="--simulate: world and noise seed (default: simulation.seed)")
    r.add_argument("--sessions", type=int, choices=(1, 2, 3), default=1,
                   help="--simulate: sessions that build one map (morning, noon, evening; the "
                        "later ones restart on the stored map, kidnapped; default 1)")
    r.add_argument("--status-line", action="store_true", help="print the status line every second")
    r.add_argument("--view", action="store_true",
                   help="serve the live view to Foxglove on [view] host:port (default "
                        "ws://127.0.0.1:8765; needs skynav[view]; docs/ros2.md)")
    r.add_argument("--record", metavar="FILE.mcap", default=None,
                   help="record the run's ROS 2 messages and camera images to this MCAP file "
                        "(needs skynav[ros2]; docs/ros2.md)")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("config", help="check or show the configuration")
    c.add_argument("action", choices=["check", "show"],
                   help="check: validate FILE as the daemon would at start; show: print the "
                        "effective configuration")
    c.add_argument("file", nargs="?", help="configuration file")
    c.add_argument("--config", dest="file_opt", help=argparse.SUPPRESS)
    c.set_defaults(func=cmd_config)

    from .replay.cases import add_case_arguments  # argparse only: imports no numba

    rp = sub.add_parser("replay", help="replay a recorded dataset through the core")
    rp.add_argument("dataset", help="dataset folder: skylight sessions (session.json), Nordland "
                    "(summer/, winter/) or a generic recording (frames.csv)")
    rp.add_argument("--out", required=True, help="folder for the outputs (created if needed)")
    rp.add_argument("--mode", choices=["absolute", "baseline"], default="absolute",
                    help="absolute: with the sky compass; baseline: without (default absolute)")
    rp.add_argument("--config", help="TOML with a [model] section")
    rp.add_argument("--seed", type=int, default=0,
                    help="seed of the modelled sensors' noise (default 0)")
    rp.add_argument("--skip-bad", action="store_true", help="skip bad rows and count them")
    rp.add_argument("--limit", type=int, default=None, help="first N frames of each season/session")
    rp.add_argument("--template", choices=list(TEMPLATE_KINDS), default=None,
                    help="descriptor (default: the dataset profile's)")
    rp.add_argument("--vary-speed", type=int, default=None, metavar="SEED",
                    help="replace the second session by its 0.6-1.6x speed variant")
    rp.add_argument("--no-seqslam", action="store_true", help="skip the SeqSLAM reference")
    rp.add_argument("--mcap", action="store_true",
                    help="also write OUT/replay.mcap: the estimates, truth and map as ROS 2 "
                         "messages (needs skynav[ros2]; docs/ros2.md)")
    add_case_arguments(rp)
    rp.set_defaults(func=cmd_replay)

    w = sub.add_parser("warmup", help="compile the navigation core into the cache (install step)")
    w.add_argument("--cache-dir", default=None,
                   help="cache base folder (default: $NUMBA_CACHE_DIR, else the user's cache)")
    w.add_argument("--jobs", type=int, default=None, help="worker processes (default: cores, <= 2)")
    w.set_defaults(func=cmd_warmup)

    e = sub.add_parser("eval", help="tables and plots from replay outputs")
    e.add_argument("dirs", nargs="+", help="replay output folders (skynav replay --out)")
    e.add_argument("--out", default="skynav-eval",
                   help="folder for the tables and plots (default skynav-eval)")
    e.add_argument("--dataset", default=None,
                   help="the replayed dataset's folder: adds examples of recognised image pairs")
    e.set_defaults(func=cmd_eval)

    from .unit_dropin import add_subcommand as add_unit_dropin

    add_unit_dropin(sub)  # skynav unit-dropin: the sandbox drop-in for a configuration
    from .keygen import add_subcommand as add_keygen

    add_keygen(sub)  # skynav keygen: a new signing key (install step)
    for command in sub.choices.values():  # before or after the command: both work
        _add_logging_options(command)
    return p


def _add_logging_options(parser: argparse.ArgumentParser) -> None:
    # SUPPRESS: a subcommand's parser leaves the value given before the command alone
    parser.add_argument("--log-format", choices=["text", "json"], default=argparse.SUPPRESS,
                        help="text (default) or json (one object per line, for journald/jq)")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"],
                        default=argparse.SUPPRESS, help="default: info")


def _duration_s(text: str) -> float:
    """--duration: a positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive number of seconds")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_format, args.log_level)
    if args.command == "config" and getattr(args, "file_opt", None) and not args.file:
        args.file = args.file_opt
    if args.command == "run" and args.simulate and args.duration is None:
        args.duration = 60.0
    try:
        return int(args.func(args))
    except ConfigError as exc:
        logging.getLogger("skynav").error("%s", exc)
        return exit_codes.CONFIG_ERROR
    except KeyboardInterrupt:
        return 130


def console_main() -> None:
    """The ``skynav`` command: :func:`main`, then the process exit.

    A driver call still running now (a wedged camera or bus, abandoned by its part's bounded
    close) is inside a library's code on a daemon thread; if that is C++ (DepthAI), the
    interpreter's finalization would end the thread through a forced unwind that calls
    ``std::terminate`` and aborts the process (exit 134, a core dump, a failed unit). Everything
    has been closed and written by now, so the process then ends without finalization."""
    code = main()
    from .drivers.worker import busy_workers

    busy = busy_workers()
    if busy:
        logging.getLogger("skynav").warning(
            "exiting with %d driver call(s) still blocked (%s): abandoned", len(busy),
            ", ".join(busy))
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    console_main()
