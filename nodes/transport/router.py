"""Run the secured Zenoh router of a rig: mutual TLS, scouting off, access control by role.

The three peers connect to it as clients (``--secure DIR --connect tls/HOST:PORT``) and never to
each other: a direct peer-to-peer link would bypass the router's access control. Each client is
identified by the common name of its certificate (``soc-hil certs``: CN = plant, estimator,
evaluator) and, with --usrpwd-file, also by its username (= the role: it must match both).
Everything not allowed is denied: only the plant may publish measurement, reference and run,
only the estimator the estimate; each role subscribes only to what it needs and declares only
its own liveliness token (docs/transports.md, "Security", lists every rule; --print-config
shows the whole zenoh config).

The router logs what its access control drops ("ACL denied evaluator: Put (ingress) on
soc-hil/default/plant/measurement", rate-limited), refused TLS handshakes and passwords, and
counts them (--stats-json). Runs until Ctrl-C/SIGTERM. Start it before the peers: a client that
finds no router exits.

--usrpwd-file is zenoh's dictionary: one USER:PASSWORD per line (blank lines ignored, no
comments); a user named like a role gets that role, other users may connect but are denied
everything. Without --secure (user/password only, e.g. tcp/ endpoints) nothing is encrypted.

Examples:
  soc-hil certs --out secrets
  soc-hil router --listen tls/127.0.0.1:7447 --secure secrets
  soc-hil estimator --model layout2 --secure secrets --connect tls/127.0.0.1:7447
  soc-hil router --listen tls/0.0.0.0:7447 --secure secrets --rig bench1 --usrpwd-file users.txt
  soc-hil router --listen tls/0.0.0.0:7447 --secure secrets --print-config > router.json5
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import re
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from codec.keys import DEFAULT_RIG, validate_rig
from nodes.errors import UserError
from nodes.transport.base import RateLimited
from nodes.transport.security import (
    loose_permissions,
    read_dictionary_file,
    router_config_dict,
)

log = logging.getLogger(__name__)

#: zenoh log directives the router needs: ACL decisions and drops (trace in zenoh 1.10), TLS
#: clients accepted (debug) and refused (warn), refused user/password (debug)
LOG_DIRECTIVES = (
    "warn",
    "zenoh::net::routing::interceptor=trace",
    "zenoh_link_tls::unicast=debug",
    "zenoh_transport::unicast::establishment::accept=debug",
)
#: the log reader sleeps this long after a small read (s): zenoh writes a trace line for every
#: message the router forwards, and one wake-up per line costs more than the parsing
BATCH_S = 0.02
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LINE = re.compile(
    r"^\S+\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?P<thread>.*?ThreadId\(\d+\))\s+"
    r"(?P<target>[\w:]+):\s(?P<msg>.*)$"
)
_DECISION = re.compile(
    r"^(?:Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? is "
    r"(?P<verdict>authorized|unauthorized) to (?P<action>.+?) \((?P<flow>ingress|egress)\) "
    r"on (?P<key>.+)$"
)
_NO_SUBJECT = re.compile(r"^(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
_TLS_ACCEPT = re.compile(
    r"Accepted TLS connection on (?P<local>\S+): (?P<remote>\S+)\. Common Name: (?P<cn>.*?)\.?$"
)
_UNDECLARED_DENIED = re.compile(r"^Unknown token id=\d+$")
_SOURCE = re.compile(r" at /\S+\.rs:\d+\.?")
_ATTR = re.compile(r"(CertCommonName|Username)\(([^)]*)\)")
_LEVELS = {
    "ERROR": logging.ERROR,
    "WARN": logging.WARNING,
    "INFO": logging.INFO,
    "DEBUG": logging.DEBUG,
    "TRACE": logging.DEBUG,
}


def clean_zenoh_message(text: object) -> str:
    """Zenoh's error text without the Rust source locations (`` at /root/.cargo/...rs:61.``)."""
    return _SOURCE.sub("", str(text)).strip()


def subject_label(subject: str | None) -> str:
    """``Interface(lo)+CertCommonName(plant)+Username(plant)+...`` -> ``cn=plant user=plant``."""
    if not subject:
        return "?"
    parts = [("cn=" if k == "CertCommonName" else "user=") + v for k, v in _ATTR.findall(subject)]
    return " ".join(parts) or subject


class AclMonitor:
    """Reads zenoh's log lines and keeps what the router refused: ACL drops by (client, message,
    flow, key), TLS handshakes and user/password logins refused, TLS clients accepted. Logs
    each kind of refusal (rate-limited); other zenoh warnings and errors are passed on."""

    def __init__(self, logger: logging.Logger = log) -> None:
        self._log = logger
        self._limiter = RateLimited(logger, interval_s=5.0)
        self._lock = threading.Lock()
        self._pending: dict[str, tuple[str, str, str, str]] = {}  # thread -> last denial
        self.subjects: dict[str, str] = {}  # zid -> subject label
        self.denials: Counter[tuple[str, str, str, str]] = Counter()
        self.tls_refused = 0
        self.auth_refused = 0
        self.accepted: Counter[str] = Counter()
        self.changed = False

    def feed(self, raw: str) -> None:
        """One log line of zenoh (ANSI colours allowed)."""
        line = _ANSI.sub("", raw).rstrip()
        if " is authorized to " in line:  # the bulk at trace level: nothing to keep
            return
        m = _LINE.match(line)
        if m is None:
            if line:
                self._log.debug("zenoh: %s", line)
            return
        level, thread, target, msg = m.group("level", "thread", "target", "msg")
        if target.startswith("zenoh::net::routing::interceptor"):
            self._interceptor(thread, msg)
        elif target.startswith("zenoh_link_tls") and level == "WARN":
            with self._lock:
                self.tls_refused += 1
                self.changed = True
            reason = msg.split(". Hint:")[0]
            self._limiter.warning(f"tls:{reason}", "refused a TLS connection: %s", reason)
        elif target.startswith("zenoh_link_tls") and (a := _TLS_ACCEPT.search(msg)):
            with self._lock:
                self.accepted[a.group("cn")] += 1
                self.changed = True
            self._log.info("TLS client cn=%s connected from %s", a.group("cn"), a.group("remote"))
        elif "UsrPwd extension" in msg and "accept" in target:
            with self._lock:
                self.auth_refused += 1
                self.changed = True
            reason = msg.split(" at /")[0].replace("UsrPwd extension - ", "")
            self._limiter.warning(
                f"usrpwd:{reason}", "refused a connection: user/password: %s", reason
            )
        elif "Unable to open listener" in msg:  # run() reports it as the error it is
            self._log.debug("zenoh %s: %s", target, clean_zenoh_message(msg))
        elif _UNDECLARED_DENIED.search(msg):  # a client undeclares a token the ACL never let in
            self._log.info("zenoh %s: %s (a token the ACL denied)", target, msg)
        else:
            self._log.log(_LEVELS[level], "zenoh %s: %s", target, clean_zenoh_message(msg))

    def _interceptor(self, thread: str, msg: str) -> None:
        if msg.startswith("Msg intercepted"):
            with self._lock:
                zid, action, flow, key = self._pending.pop(thread, ("?", "?", "?", "?"))
                who = self.subjects.get(zid, "?")
                self.denials[(who, action, flow, key)] += 1
                self.changed = True
            self._limiter.warning(
                f"acl:{who}:{action}:{flow}:{key}",
                "ACL denied %s (zid %s): %s (%s) on %s",
                who,
                zid,
                action,
                flow,
                key,
            )
            return
        d = _DECISION.match(msg)
        if d is not None:
            with self._lock:
                if d.group("subject"):
                    self.subjects[d.group("zid")] = subject_label(d.group("subject"))
                if d.group("verdict") == "unauthorized":
                    self._pending[thread] = d.group("zid", "action", "flow", "key")
                else:
                    self._pending.pop(thread, None)
            return
        n = _NO_SUBJECT.match(msg)
        if n is not None:
            with self._lock:
                self.subjects[n.group("zid")] = "no-role"
            self._log.warning(
                "client %s matches no role (certificate CN / username): everything it sends "
                "is denied",
                n.group("zid"),
            )

    @property
    def denied(self) -> int:
        with self._lock:
            return sum(self.denials.values())

    def stats(self) -> dict:
        with self._lock:
            rows = [
                {"client": who, "message": action, "flow": flow, "key": key, "count": n}
                for (who, action, flow, key), n in sorted(self.denials.items())
            ]
            return {
                "acl_denied": sum(self.denials.values()),
                "acl_denials": rows,
                "tls_refused": self.tls_refused,
                "usrpwd_refused": self.auth_refused,
                "tls_accepted": dict(sorted(self.accepted.items())),
            }


class ZenohLogTap:
    """Sends zenoh's log (which it writes to stdout, fd 1) through a pipe into an `AclMonitor`;
    Python's own stdout keeps the real one. `start` before `zenoh.open`, `stop` after close."""

    def __init__(self, monitor: AclMonitor, directives: Sequence[str] = LOG_DIRECTIVES) -> None:
        self.monitor = monitor
        self.directives = ",".join(directives)
        self._saved_fd: int | None = None
        self._thread: threading.Thread | None = None
        self._read_fd: int | None = None

    def start(self) -> ZenohLogTap:
        import zenoh

        sys.stdout.flush()
        r, w = os.pipe()
        with contextlib.suppress(OSError, AttributeError):  # Linux: room for bursts of lines
            import fcntl

            fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, 1 << 20)
        self._saved_fd = os.dup(1)
        os.dup2(w, 1)
        os.close(w)
        sys.stdout = open(self._saved_fd, "w", buffering=1, closefd=False)  # noqa: SIM115
        self._read_fd = r
        self._thread = threading.Thread(target=self._run, name="zenoh-log", daemon=True)
        self._thread.start()
        user = os.environ.get("RUST_LOG")
        os.environ["RUST_LOG"] = f"{user},{self.directives}" if user else self.directives
        zenoh.init_log_from_env_or(self.directives)
        return self

    def _run(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._read_fd, 1 << 20)
            except OSError:
                break
            if not chunk:
                break
            if len(chunk) < 1 << 16:
                time.sleep(BATCH_S)  # let lines pile up: one wake-up per batch, not per line
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                try:
                    self.monitor.feed(line.decode("utf-8", "replace"))
                except Exception:  # never let a strange line stop the tap
                    log.debug("zenoh log line not understood: %r", line, exc_info=True)
        if buf:
            self.monitor.feed(buf.decode("utf-8", "replace"))

    def stop(self, timeout_s: float = 5.0) -> None:
        """Give fd 1 back (the pipe then ends) and wait for the last lines."""
        if self._saved_fd is None:
            return
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        os.dup2(self._saved_fd, 1)
        sys.stdout = sys.__stdout__
        if self._thread is not None:
            self._thread.join(timeout_s)
        with contextlib.suppress(OSError):
            os.close(self._read_fd)
        os.close(self._saved_fd)
        self._saved_fd = None


def router_config(
    listen: Sequence[str],
    *,
    secure_dir: str | Path | None = None,
    usrpwd_file: str | Path | None = None,
    rigs: Sequence[str] = (DEFAULT_RIG,),
):
    """The `zenoh.Config` of `nodes.transport.security.router_config_dict` (loaded from its
    JSON5 text, so what tests inspect is what zenoh runs)."""
    import zenoh

    text = json.dumps(
        router_config_dict(listen, secure_dir=secure_dir, usrpwd_file=usrpwd_file, rigs=rigs)
    )
    try:
        return zenoh.Config.from_json5(text)
    except Exception as exc:  # zenoh's own ZError
        raise ValueError(f"zenoh refused the router config: {exc}") from None


def _write_json(path: str | Path, data: dict) -> None:
    """Write `data` to `path` through a temporary file beside it (OSError when it cannot)."""
    tmp = Path(f"{path}.tmp")
    try:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_stats(path: str | Path, data: dict, limiter: RateLimited) -> None:
    """The periodic write of --stats-json: a failure (a full disk, a folder gone) is logged,
    rate-limited; the router goes on serving its rig."""
    try:
        _write_json(path, data)
    except OSError as exc:
        limiter.warning("stats-json", "--stats-json %s: cannot write: %s", path, exc)


def _rig_arg(text: str) -> str:
    try:
        return validate_rig(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tls/0.0.0.0:7447 (repeatable; only tls/ with --secure)",
    )
    parser.add_argument(
        "--secure",
        metavar="DIR",
        default=None,
        help="mutual TLS: DIR/ca.pem, DIR/router.pem, DIR/router-key.pem (soc-hil certs); "
        "clients are told apart by their certificate's common name",
    )
    parser.add_argument(
        "--usrpwd-file",
        metavar="FILE",
        default=None,
        help="user/password dictionary, one USER:PASSWORD per line (USER = a role)",
    )
    parser.add_argument(
        "--rig",
        action="append",
        type=_rig_arg,
        default=None,
        metavar="RIG",
        help="rig whose key expressions soc-hil/RIG/... the rules cover (repeatable; "
        f"default: {DEFAULT_RIG})",
    )
    parser.add_argument(
        "--stats-json",
        default=None,
        metavar="PATH",
        help="write the refusals counted (ACL drops, TLS, user/password) as JSON, every second "
        "while something changes and at exit",
    )
    parser.add_argument(
        "--no-denial-log",
        action="store_true",
        help="do not read zenoh's ACL trace (slightly less CPU per message; denials are then "
        "neither logged nor counted)",
    )
    parser.add_argument(
        "--print-config",
        action="store_true",
        help="print the zenoh config (JSON5) and exit",
    )
    parser.add_argument("--ready-file", default=None, help=argparse.SUPPRESS)


def _check_args(args: argparse.Namespace) -> dict:
    if args.secure is None and args.usrpwd_file is None:
        raise UserError(
            "soc-hil router needs --secure DIR and/or --usrpwd-file FILE "
            "(an open rig needs no router: run a peer with --mode router)"
        )
    try:
        config = router_config_dict(
            args.listen,
            secure_dir=args.secure,
            usrpwd_file=args.usrpwd_file,
            rigs=args.rig or [DEFAULT_RIG],
        )
    except (ValueError, OSError) as exc:
        raise UserError(str(exc)) from None
    if args.usrpwd_file is not None:
        users = read_dictionary_file(args.usrpwd_file)
        for user in sorted(set(users) - {"plant", "estimator", "evaluator"}):
            log.warning("--usrpwd-file: user %r is no role: it may connect, is denied all", user)
        if loose_permissions(args.usrpwd_file):
            log.warning("--usrpwd-file %s can be read by others (chmod 600 it)", args.usrpwd_file)
    return config


def run(args: argparse.Namespace) -> int:
    config = _check_args(args)
    if args.print_config:
        print(json.dumps(config, indent=2))
        return 0
    import zenoh

    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    monitor = AclMonitor()
    if args.stats_json:  # the first write, before the router starts: a bad path is one line
        try:
            _write_json(args.stats_json, monitor.stats())
        except OSError as exc:
            raise UserError(
                f"--stats-json {args.stats_json}: cannot write: {exc.strerror or exc}"
            ) from None
    limiter = RateLimited(log)
    tap = None if args.no_denial_log else ZenohLogTap(monitor).start()
    session = None
    try:
        try:
            session = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
        except Exception as exc:  # a port in use, an unreadable certificate, ...
            where = ", ".join(args.listen)
            raise UserError(
                f"cannot start the router on {where}: {clean_zenoh_message(exc)}"
            ) from None
        by = [
            w for w, on in (("certificate CN", args.secure), ("username", args.usrpwd_file)) if on
        ]
        print(
            f"soc-hil router {session.info.zid()}: listening on {', '.join(args.listen)} for "
            f"rig(s) {', '.join(args.rig or [DEFAULT_RIG])}; clients told apart by "
            f"{' and '.join(by)}; everything else denied",
            file=sys.stderr,
            flush=True,
        )
        if args.ready_file:
            Path(args.ready_file).write_text("ready\n")
        while not stop.wait(1.0):
            if args.stats_json and monitor.changed:
                monitor.changed = False
                _write_stats(args.stats_json, monitor.stats(), limiter)
    finally:
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
        time.sleep(0.05)  # the last log lines of the close
        if tap is not None:
            tap.stop()
    stats = monitor.stats()
    if args.stats_json:
        _write_stats(args.stats_json, stats, limiter)
    print(
        f"soc-hil router stopped: {stats['acl_denied']} messages denied by the ACL, "
        f"{stats['tls_refused']} TLS and {stats['usrpwd_refused']} user/password connections "
        "refused",
        file=sys.stderr,
        flush=True,
    )
    return 0
