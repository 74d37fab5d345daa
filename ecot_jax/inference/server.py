"""The policy server's command line: load a checkpoint's policy and serve it over HTTP until
SIGTERM or Ctrl-C (exit 0); the endpoints, sessions and limits are `policy_server`'s.

    python -m ecot_jax.inference.server --checkpoint ckpt/ecot-bridge --unnorm_key bridge_orig --port 8000

It refuses a port it cannot bind with one `error:` line (exit 2), and warns when it listens beyond
loopback without `--token` (or `$ECOT_SERVER_TOKEN`).
"""

from __future__ import annotations

import argparse
import errno
import ipaddress
import os
import signal
import socket
import sys
import threading

from ecot_jax import quiet

if __name__ == "__main__":
    quiet.configure(quiet.verbose_requested(sys.argv))  # before transformers and TensorFlow load

from ecot_jax.inference.decoding import reuse_mode, reuse_mode_names  # noqa: E402
from ecot_jax.inference.policy import load_policy  # noqa: E402
from ecot_jax.inference.policy_server import TOKEN_ENV, PolicyServer, ServerLimits  # noqa: E402

def is_loopback(host: str) -> bool:
    """Whether `host` only listens on this machine.

    >>> is_loopback("127.0.0.1"), is_loopback("localhost"), is_loopback("0.0.0.0"), is_loopback("::")
    (True, True, False, False)
    """
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposure_warning(host: str, token: str | None) -> str | None:
    """What to tell the user about a non-loopback `host` (None on loopback)."""
    if is_loopback(host):
        return None
    if token is None:
        return (f"warning: listening on {host}: this server has no authentication; anyone who can reach the "
                f"port can drive the robot. Pass --token (or set ${TOKEN_ENV}) and use a private network.")
    return (f"warning: listening on {host} with a shared token, over plain HTTP (not encrypted); "
            "keep it on a private network or behind TLS.")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m ecot_jax.inference.server", description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("--checkpoint", required=True, help="checkpoint directory (ours or imported)")
    add("--unnorm_key", default=None, help="dataset whose statistics un-normalise actions (default: the "
        "checkpoint's only dataset; inference.policy.select_norm_stats)")
    add("--host", default="127.0.0.1", help="address to listen on; anything but loopback prints a warning")
    add("--port", type=int, default=8000, help="0 picks a free port (printed on start)")
    add("--token", default=os.environ.get(TOKEN_ENV) or None,
        help=f"shared token clients send as 'Authorization: Bearer <token>' (default ${TOKEN_ENV}); several "
             "comma-separated tokens for several clients, each with its own sessions")
    add("--reuse", choices=reuse_mode_names(), default="every_step",
        help="reasoning reuse: speculative = lossless draft verification of the previous chain")
    add("--freeze_every", type=int, default=5, help="steps between full chains with --reuse freeze")
    add("--max_new_tokens", type=int, default=None)
    add("--constrain_actions", action=argparse.BooleanOptionalAction, default=True,
        help="once an answer's ACTION: is out, decode only action tokens until all seven are, so a robot gets "
             "an action whenever the model reaches it (--no-constrain_actions: the answer as the model writes it)")
    add("--dtype", default="auto",
        help="compute dtype: auto = float32 on a CPU backend, else the checkpoint's (as the evals); or a dtype")
    add("--batch_window_ms", type=float, default=5.0, help="how long a batch waits for more requests")
    add("--max_batch", type=int, default=32, help="most policy steps in one generator call")
    add("--max_sessions", type=int, default=256, help="open sessions (episodes) at most")
    add("--session_idle_s", type=float, default=300.0,
        help="a session stepped within this many seconds is live and never dropped for a new one")
    add("--read_timeout_s", type=float, default=ServerLimits.read_timeout_s)
    add("--max_body_mb", type=float, default=ServerLimits.max_body_bytes / 2 ** 20)
    add("--max_image_pixels", type=int, default=ServerLimits.max_image_pixels)
    add("--max_instruction_chars", type=int, default=ServerLimits.max_instruction_chars)
    add("--max_connections", type=int, default=ServerLimits.max_connections)
    add("--debug", action="store_true", help="show tracebacks of errors")
    add("--verbose", action="store_true", help=quiet.VERBOSE_HELP)
    return parser


def serve(args: argparse.Namespace) -> int:
    for name in ("max_batch", "max_sessions", "max_image_pixels", "max_instruction_chars", "max_connections"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.session_idle_s < 0:
        raise ValueError(f"--session_idle_s must be >= 0, got {args.session_idle_s}")
    if args.read_timeout_s <= 0 or args.max_body_mb <= 0:
        raise ValueError(f"--read_timeout_s and --max_body_mb must be > 0, got {args.read_timeout_s} and "
                         f"{args.max_body_mb}")
    limits = ServerLimits(read_timeout_s=args.read_timeout_s, max_body_bytes=int(args.max_body_mb * 2 ** 20),
                          max_image_pixels=args.max_image_pixels, max_instruction_chars=args.max_instruction_chars,
                          max_connections=args.max_connections)
    warning = exposure_warning(args.host, args.token)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    reuse = reuse_mode(args.reuse, freeze_every=args.freeze_every)
    check_port(args.host, args.port)  # before the checkpoint loads (minutes for a 7B)
    policy = load_policy(args.checkpoint, unnorm_key=args.unnorm_key, reuse=reuse,
                         max_new_tokens=args.max_new_tokens, dtype=args.dtype, constrain_actions=args.constrain_actions)
    try:
        with _port_errors(args.host, args.port):
            server = PolicyServer(policy, args.host, args.port, token=args.token,
                                  batch_window_s=args.batch_window_ms / 1e3, max_batch=args.max_batch,
                                  max_sessions=args.max_sessions, session_idle_s=args.session_idle_s, limits=limits)
    except BaseException:
        policy.close()
        raise
    print(f"serving {args.checkpoint} (unnorm_key={policy.unnorm_key}) on {server.url}", file=sys.stderr, flush=True)
    previous = _stop_on_sigterm()
    try:
        server.serve_forever()
    except (KeyboardInterrupt, _Stop):  # Ctrl-C or SIGTERM: a clean shutdown, exit 0
        print("stopping: the requests in flight get their answers", file=sys.stderr, flush=True)
    finally:
        server.close()
        policy.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


class _Stop(Exception):
    """Raised in the main thread by SIGTERM, to leave `serve_forever` and shut down cleanly."""


def _stop_on_sigterm():
    if threading.current_thread() is not threading.main_thread():
        return None

    def stop(signum, frame):
        raise _Stop()

    return signal.signal(signal.SIGTERM, stop)


class _port_errors:
    """An OSError binding `host:port` (in use, not an address of this machine, a privileged port)
    as one user error naming it."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port

    def __enter__(self):
        return self

    def __exit__(self, kind, error, tb):
        if isinstance(error, OSError) and not isinstance(error, (TimeoutError,)):
            from ecot_jax.error_boundary import UserError

            hint = {errno.EADDRINUSE: "another process listens there: stop it or pass another --port (0 picks a "
                                      "free one)",
                    errno.EACCES: "ports below 1024 need privileges: pass --port 1024 or above",
                    errno.EADDRNOTAVAIL: "that is not an address of this machine: pass --host 127.0.0.1 or "
                                         "0.0.0.0"}.get(error.errno, "pass another --host or --port")
            raise UserError(f"cannot listen on {self.host}:{self.port}: {error.strerror or error}; {hint}") from error
        return False


def check_port(host: str, port: int) -> None:
    """Binds `host:port` once (as the server will, SO_REUSEADDR) and lets it go: a port in use is a
    user error now, not after the checkpoint has loaded."""
    if port == 0:
        return
    with _port_errors(host, port):
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind((host, port))


PROG = "python -m ecot_jax.inference.server"


def main(argv=None) -> int:
    """The CLI inside the project's error boundary (`ecot_jax.error_boundary`): a bad flag value or checkpoint
    prints one `error:` paragraph and returns 2; `--debug` or `ECOT_DEBUG=1` shows the traceback."""
    from ecot_jax import error_boundary

    argv = sys.argv[1:] if argv is None else list(argv)
    return error_boundary.run(lambda args: serve(build_parser().parse_args(args[1:])), prog=PROG, argv=[PROG, *argv])


if __name__ == "__main__":
    sys.exit(main())
