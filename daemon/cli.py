"""The ``skynav`` command line.

    skynav run [--config FILE] [--simulate [--duration S] [--out DIR]]   the daemon
    skynav replay DATASET --out DIR [--mode absolute|baseline] [--config FILE] [--seed N]
        [--template KIND] [--vary-speed SEED] [--no-seqslam]
    skynav eval DIR [DIR ...] [--out DIR]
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


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _load_config(args.config, warn_defaults=not args.simulate)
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
        status = _StatusLine(sys.stderr) if sys.stderr.isatty() or args.status_line else None
        seed = cfg.simulation.seed if args.seed is None else int(args.seed)
        summary = asyncio.run(
            run_simulated(cfg, out, args.duration, seed, on_status=status)
        )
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
        f"  node positions vs truth ({s['nodes_scored']} of {s['nodes']} nodes scored): rms "
        f"{s['node_position_error_m_rms']:.2f} m, max {s['node_position_error_m_max']:.2f} m; "
        f"{s['nodes_per_km']:.0f} nodes per km",
        f"  state at the end: {s['degraded_at_end']}",
        f"  map plot: {s['map_png']}",
    ]
    return "\n".join(lines)


class _StatusLine:
    """A live one-line status on a terminal (carriage return, no scrolling)."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.tty = stream.isatty()

    def __call__(self, text: str) -> None:
        if self.tty:
            self.stream.write("\r\033[K" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")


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


def cmd_replay(args: argparse.Namespace) -> int:
    choose_numba_cache()
    if not _check_install(logging.getLogger("skynav")):
        return exit_codes.UNUSABLE_INSTALL
    from .replay.cli import replay

    return replay(args)


def cmd_eval(args: argparse.Namespace) -> int:
    from .replay.report import evaluate

    out = evaluate([Path(d) for d in args.dirs], Path(args.out))
    print(out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="skynav", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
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
    r.add_argument("--status-line", action="store_true", help="print the status line every second")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("config", help="check or show the configuration")
    c.add_argument("action", choices=["check", "show"])
    c.add_argument("file", nargs="?", help="configuration file")
    c.add_argument("--config", dest="file_opt", help=argparse.SUPPRESS)
    c.set_defaults(func=cmd_config)

    rp = sub.add_parser("replay", help="replay a recorded dataset through the core")
    rp.add_argument("dataset")
    rp.add_argument("--out", required=True)
    rp.add_argument("--mode", choices=["absolute", "baseline"], default="absolute")
    rp.add_argument("--config", help="TOML with a [model] section")
    rp.add_argument("--seed", type=int, default=0)
    rp.add_argument("--skip-bad", action="store_true", help="skip bad rows and count them")
    rp.add_argument("--limit", type=int, default=None, help="first N frames of each season/session")
    rp.add_argument("--template", choices=list(TEMPLATE_KINDS), default=None,
                    help="descriptor (default: the dataset profile's)")
    rp.add_argument("--vary-speed", type=int, default=None, metavar="SEED",
                    help="replace the second session by its 0.6-1.6x speed variant")
    rp.add_argument("--no-seqslam", action="store_true", help="skip the SeqSLAM reference")
    rp.set_defaults(func=cmd_replay)

    w = sub.add_parser("warmup", help="compile the navigation core into the cache (install step)")
    w.add_argument("--cache-dir", default=None,
                   help="cache base folder (default: $NUMBA_CACHE_DIR, else the user's cache)")
    w.add_argument("--jobs", type=int, default=None, help="worker processes (default: cores, <= 2)")
    w.set_defaults(func=cmd_warmup)

    e = sub.add_parser("eval", help="tables and plots from replay outputs")
    e.add_argument("dirs", nargs="+")
    e.add_argument("--out", default="skynav-eval")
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
