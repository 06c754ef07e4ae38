"""``lightstage``: the command line. Each subcommand lives in its own module here
(``<name>_cmd.py``) and only parses arguments and calls the library; errors the user can act
on print ``path: problem`` and exit with status 2."""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import re
import sys
import traceback

from lightstage.core.errors import LightstageError
from lightstage.core import log

def _discover() -> dict[str, str]:
    """Subcommand -> module: every ``<name>_cmd.py`` in this package is the subcommand
    ``<name>`` (underscores become hyphens) and defines ``add_arguments(parser)`` and
    ``run(args)``."""
    import pkgutil
    import lightstage_tools
    found = {}
    for info in pkgutil.iter_modules(lightstage_tools.__path__):
        if info.name.endswith("_cmd"):
            found[info.name[:-4].replace("_", "-")] = info.name
    return dict(sorted(found.items()))


COMMANDS = _discover()


def _plugin_path() -> None:
    """Make our USD schema plugin visible to this process (PXR_PLUGINPATH_NAME)."""
    from lightstage.asset import plugin_path
    plugin_path.register()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand, or of ``only`` that one (its module alone imported:
    a command's start does not pay for the others' imports)."""
    parser = argparse.ArgumentParser(
        prog="lightstage",
        description="Relightable, publishable USD assets from light-stage captures of a face "
                    "(Debevec et al., SIGGRAPH 2000).")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS.items():
        if only is not None and name != only:
            continue
        module = importlib.import_module(f"lightstage_tools.{module_name}")
        doc = (module.__doc__ or "").strip()
        p = sub.add_parser(name, help=doc.splitlines()[0] if doc else None, description=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                       help="more log output")
        p.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                       help="only warnings and errors")
        module.add_arguments(p)
        p.set_defaults(_run=module.run,
                       _without_teardown=getattr(module, "EXIT_WITHOUT_TEARDOWN", False))
    return parser


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--exposures -3,0`` -> ``--exposures=-3,0``: argparse would take ``-3,0`` for an
    option, since only a single negative number looks like a value to it."""
    out = []
    for token in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and \
                re.match(r"^-\d", token):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def _command_named(argv: list[str]) -> str | None:
    """The subcommand ``argv`` names (its first word that is not an option), if known."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def process_main() -> None:
    """The ``lightstage`` executable: :func:`main`, and the process ends with its exit code.
    A command whose module sets ``EXIT_WITHOUT_TEARDOWN`` (``render``: a farm runs a process
    a frame) ends, once it has returned, its exit handlers have run and its log and output
    are flushed, without the interpreter's teardown of its modules (0.4 to 0.6 s here, the
    native libraries' registries freed piece by piece), as clang skips freeing its memory
    (``-disable-free``); every file it wrote is closed before it returns."""
    sys.exit(main(end_process=True))


def _end_process(code: int) -> None:
    """End the process with ``code`` after the exit handlers and the log's and streams'
    flushing, skipping the interpreter's teardown (:func:`process_main`)."""
    import atexit
    import logging
    atexit._run_exitfuncs()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def main(argv: list[str] | None = None, *, end_process: bool = False) -> int:
    """Run the command ``argv`` names (default ``sys.argv[1:]``) and return its exit code.
    ``end_process``: the process ends when a command asks for it (:func:`process_main`)."""
    argv = _join_negative_values(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_named(argv))
    args = parser.parse_args(argv)
    log.configure(-1 if args.quiet else args.verbose)
    code = _run(args)
    if end_process and getattr(args, "_without_teardown", False):
        _end_process(code)
    return code


def _run(args) -> int:
    try:
        _plugin_path()
        result = args._run(args)
    except LightstageError as e:
        print(f"lightstage {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lightstage {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:
        if e.errno not in _DISK_ERRORS:
            return _unexpected(args, e)
        # a full disk wherever it happens (the writers clean up what they had begun)
        where = f"{e.filename}: " if e.filename else ""
        print(f"lightstage {args.command}: error: {where}cannot write: "
              f"{_DISK_ERRORS[e.errno]}", file=sys.stderr)
        _traceback_if_verbose(args)
        return 2
    except Exception as e:  # noqa: BLE001: the user gets one line, -v gets the traceback
        return _unexpected(args, e)
    return int(result or 0)


_DISK_ERRORS = {errno.ENOSPC: "disk full (no space left on device)",
                errno.EDQUOT: "disk quota exceeded",
                errno.EFBIG: "file too large for the file system"}


def _traceback_if_verbose(args) -> None:
    if getattr(args, "verbose", 0):
        traceback.print_exc()


def _unexpected(args, e: BaseException) -> int:
    """An error that is not one of ours: one line (exit 1); ``-v`` shows the traceback."""
    text = " ".join(str(e).split())[:300]
    print(f"lightstage {args.command}: internal error: {type(e).__name__}"
          f"{': ' + text if text else ''}", file=sys.stderr)
    if getattr(args, "verbose", 0):
        traceback.print_exc()
    else:
        print(f"lightstage {args.command}: run with -v to see the traceback", file=sys.stderr)
    return 1


if __name__ == "__main__":
    process_main()
