"""Start N local processes of one JAX program: ``python -m vibrojax.launch -n N -- COMMAND...``.

Each process runs COMMAND with ``VIBROJAX_COORDINATOR`` (a free port on the loopback
address), ``VIBROJAX_NUM_PROCESSES`` and ``VIBROJAX_PROCESS_ID`` set, which
:func:`vibrojax.distributed.initialize` reads (the CLI calls it; a script calls it first).
Output lines are prefixed with the process index. If one process fails, the others are
stopped; the exit status is the first non-zero status, 0 if all succeed.

For testing and for one node with several processes; on a cluster start the processes
with the scheduler and call ``vibrojax.distributed.initialize(cluster=True)``.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time

from vibrojax.distributed import COORDINATOR_ENV, NUM_PROCESSES_ENV, PROCESS_ID_ENV

__all__ = ["free_port", "launch", "main"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _relay(stream, prefix: str, out) -> None:
    for line in iter(stream.readline, ""):
        out.write(prefix + line)
        out.flush()
    stream.close()


def launch(command: list[str], n: int, *, port: int | None = None, env: dict | None = None,
           timeout: float | None = None, prefix: bool = True) -> int:
    """Run ``command`` in ``n`` processes joined through a coordinator on 127.0.0.1; the
    exit status (see the module docstring). ``timeout`` (s) stops them all (status 124)."""
    if not command:
        raise ValueError("launch: no command given")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"launch: the process count must be a positive integer, got {n!r}")
    address = f"127.0.0.1:{port or free_port()}"
    procs, relays = [], []
    for i in range(n):
        penv = dict(os.environ if env is None else env)
        penv.update({COORDINATOR_ENV: address, NUM_PROCESSES_ENV: str(n), PROCESS_ID_ENV: str(i)})
        p = subprocess.Popen(command, env=penv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, text=True, bufsize=1)
        procs.append(p)
        t = threading.Thread(target=_relay, args=(p.stdout, f"[{i}] " if prefix else "",
                                                   sys.stdout), daemon=True)
        t.start()
        relays.append(t)
    status, deadline = 0, None if timeout is None else time.monotonic() + timeout
    while any(p.poll() is None for p in procs):
        failed = [p.returncode for p in procs if p.returncode not in (None, 0)]
        late = deadline is not None and time.monotonic() > deadline
        if failed or late:
            status = failed[0] if failed else 124
            for p in procs:
                if p.poll() is None:
                    p.kill()
            break
        time.sleep(0.05)
    for p in procs:
        p.wait()
    for t in relays:
        t.join(timeout=5)
    if status == 0:
        status = next((p.returncode for p in procs if p.returncode != 0), 0)
    return status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vibrojax.launch", description=__doc__.split("\n")[0])
    ap.add_argument("-n", "--processes", type=int, required=True, help="number of processes")
    ap.add_argument("--port", type=int, default=None, help="coordinator port [a free one]")
    ap.add_argument("--timeout", type=float, default=None, help="stop all after this many s")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARGS...]")
    args = ap.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if args.processes < 1:
        ap.error(f"-n must be at least 1, got {args.processes}")
    if not command:
        ap.error("no command: python -m vibrojax.launch -n N -- COMMAND [ARGS...]")
    return launch(command, args.processes, port=args.port, timeout=args.timeout)


if __name__ == "__main__":
    sys.exit(main())
