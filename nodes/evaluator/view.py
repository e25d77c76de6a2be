"""Open a run's rerun recordings in the viewer.

RUN is a run folder (recordings/<run>), a run name under the recordings folder, or one
.rrd file; without RUN the newest run is opened. With a display the rerun viewer is started
on all of the run's .rrd files (one recording per layout x dataset, with the default
blueprint saved in each); without one, or with --print, the files and the command to open
them are printed. With --web the rerun web viewer serves them over HTTP (for hosts without a
display): the command prints the URL to open in a browser and serves until Ctrl-C.

  soc-hil view --web recordings/RUN                  # http://127.0.0.1:9090/?url=...
  soc-hil view --web --bind 0.0.0.0 --web-port 8080  # reachable from other hosts
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

from nodes import paths
from nodes.argtypes import ip_address, port
from nodes.errors import UserError

log = logging.getLogger(__name__)


def recordings_roots(root: Path | None = None) -> list[Path]:
    """Where runs are looked for: ``root`` if given, else ./recordings."""
    return [Path(root) if root is not None else paths.recordings_dir()]


def _is_run(path: Path) -> bool:
    return path.is_dir() and ((path / "summary.json").is_file() or any(path.glob("*.rrd")))


def _run_mtime(path: Path) -> float:
    files = [path / "summary.json", *path.glob("*.rrd")]
    return max((f.stat().st_mtime for f in files if f.is_file()), default=path.stat().st_mtime)


def newest_run(root: Path | None = None) -> Path:
    """The run folder whose summary or recordings were written last (see recordings_roots)."""
    roots = recordings_roots(root)
    runs = [p for r in roots if r.is_dir() for p in r.iterdir() if _is_run(p)]
    if not runs:
        where = " or ".join(str(r) for r in roots)
        raise FileNotFoundError(f"no runs under {where} (run `soc-hil demo` first)")
    return max(runs, key=lambda p: (_run_mtime(p), p.name))


def resolve_run(run: str | Path | None, root: Path | None = None) -> Path:
    """A run folder or ``.rrd`` file from a path, a run name under the roots, or None (newest)."""
    if run is None or str(run) == "":
        return newest_run(root)
    path = Path(run)
    if path.exists():
        return path
    for r in recordings_roots(root):
        if (r / path).exists():
            return r / path
    where = " or ".join(str(r) for r in recordings_roots(root))
    raise FileNotFoundError(f"no run {str(run)!r}: neither a path nor a run under {where}")


def run_files(target: Path) -> list[Path]:
    """The ``.rrd`` files of a run folder (sorted), or the one file given."""
    if target.is_file():
        if target.suffix != ".rrd":
            raise ValueError(f"not a rerun recording: {target} (expected a .rrd file)")
        return [target]
    files = sorted(target.glob("*.rrd"))
    if not files:
        raise FileNotFoundError(f"no .rrd recordings in {target}")
    return files


def has_display() -> bool:
    """Whether a graphical viewer can open here (an X11/Wayland display on Linux)."""
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def viewer_command(files: list[Path]) -> list[str]:
    """The command that opens ``files`` in the rerun viewer."""
    from nodes.evaluator.recorder import rerun_cli

    try:
        exe = str(rerun_cli())
    except FileNotFoundError:
        exe = "rerun"
    return [exe, *(str(f) for f in files)]


def web_url(bind: str, web_port: int, grpc_port: int) -> str:
    """The browser URL of the web viewer served by :func:`web_command`."""
    from urllib.parse import quote

    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    proxy = quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
    return f"http://{host}:{web_port}/?url={proxy}&renderer=webgl"


def web_command(files: list[Path], bind: str, web_port: int, grpc_port: int) -> list[str]:
    """The rerun command that serves ``files`` to the web viewer (HTTP + a gRPC proxy)."""
    exe = viewer_command([])[0]
    return [
        exe,
        "--serve-web",
        "--bind",
        bind,
        "--web-viewer-port",
        str(web_port),
        "--port",
        str(grpc_port),
        "--renderer",
        "webgl",  # renders everywhere, software rasterisers included
        *(str(f) for f in files),
    ]


def add_run_args(parser: argparse.ArgumentParser, what: str) -> None:
    """The RUN argument and --recordings, shared by `view` and `report`."""
    parser.add_argument("run", nargs="?", default=None, help=f"{what} (default: newest run)")
    parser.add_argument(
        "--recordings",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder holding the runs (default: ./recordings)",
    )


def configure(parser: argparse.ArgumentParser) -> None:
    add_run_args(parser, "run folder, run name or .rrd file")
    parser.add_argument(
        "--print",
        dest="print_only",
        action="store_true",
        help="only print the files and the command, do not start the viewer",
    )
    parser.add_argument(
        "--web",
        action="store_true",
        help="serve the rerun web viewer over HTTP and print its URL (hosts without a display)",
    )
    parser.add_argument(
        "--bind",
        type=ip_address,
        default="127.0.0.1",
        help="--web: IP address to listen on (default 127.0.0.1)",
    )
    parser.add_argument(
        "--web-port", type=port, default=9090, help="--web: HTTP port (default 9090)"
    )
    parser.add_argument(
        "--grpc-port",
        type=port,
        default=9876,
        help="--web: port of the viewer's data proxy (default 9876)",
    )


def run(args: argparse.Namespace) -> int:
    try:
        target = resolve_run(args.run, args.recordings)
        files = run_files(target)
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(str(exc)) from None
    for f in files:
        print(f)
    if args.web:
        return serve_web(files, args.bind, args.web_port, args.grpc_port)
    cmd = viewer_command(files)
    shown = ["rerun", *cmd[1:]]
    if args.print_only or not has_display():
        if not args.print_only:
            print("no display found; open the recordings with:", file=sys.stderr)
        print(shlex.join(shown))
        return 0
    log.info("starting the viewer: %s", shlex.join(cmd))
    # Detached: the viewer outlives this command, as `rerun FILE` does.
    subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    print(f"viewer started: {shlex.join(shown)}")
    return 0


def serve_web(files: list[Path], bind: str, web_port: int, grpc_port: int) -> int:
    """Serve ``files`` to the web viewer until Ctrl-C / SIGTERM (or the server exits)."""
    import signal
    import tempfile

    for flag, p in (("--web-port", web_port), ("--grpc-port", grpc_port)):
        _check_free(flag, bind, p)
    cmd = web_command(files, bind, web_port, grpc_port)
    log.info("serving the web viewer: %s", shlex.join(cmd))
    with tempfile.TemporaryFile(mode="w+") as err:  # a pipe could fill up over hours
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, text=True)
        print(f"open {web_url(bind, web_port, grpc_port)}", flush=True)
        stop = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, lambda *_: proc.terminate())
        try:
            rc = proc.wait()
        except KeyboardInterrupt:
            proc.terminate()
            proc.wait(timeout=10)
            return 0
        finally:
            signal.signal(signal.SIGTERM, stop)
        if rc not in (0, -signal.SIGTERM):
            err.seek(0)
            raise UserError(f"the web viewer stopped ({rc}): {_last_error(err.read())}")
    return 0


def _check_free(flag: str, bind: str, port_: int) -> None:
    """UserError naming `flag` when `bind`:`port_` cannot be listened on (in use, or an
    address of no interface here), before the viewer starts and its URL is printed."""
    import socket

    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((bind, port_))
        except OSError as exc:
            raise UserError(f"{flag} {port_}: cannot listen on {bind}: {exc.strerror}") from None


def _last_error(text: str) -> str:
    """The viewer's stderr as one line: its last error line, without terminal colours."""
    lines = [ln.strip() for ln in re.sub(r"\x1b\[[0-9;]*m", "", text).splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln.lower()]
    return (errors or lines or ["(no message)"])[-1][:300]
