"""A stand-in for `zenohd --config FILE`: a Zenoh session in router mode from the same file.

For where the `eclipse/zenoh` image (or a `zenohd` package) cannot be had: the Zenoh Python
library in the project's images embeds the same Zenoh core, so router mode, user/password
authentication and access control behave as zenohd's for what the project uses (the tests'
routers are such sessions too). On a site, run zenohd itself (docs/deploy.md): it is the
supported router, with its admin space, plugins and REST; this has none of them.

    python zenoh_router.py --config /etc/zenoh/zenoh-router.json5

Runs until SIGTERM or SIGINT, then closes the session and exits 0; exits 2 if the config does not
load or the session does not open (a bad file, the port in use).
"""

from __future__ import annotations

import argparse
import signal
import sys

import zenoh

STOP = {signal.SIGTERM, signal.SIGINT}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", "-c", required=True, help="router config file (JSON5), as zenohd's")
    args = parser.parse_args(argv)
    # Blocked before Zenoh starts its threads (they inherit the mask), so the signal waits for
    # sigwait below and is never ignored: as PID 1 of a container a signal with the default
    # action is dropped by the kernel, and `podman stop` would wait for its SIGKILL.
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP)
    try:
        session = zenoh.open(zenoh.Config.from_file(args.config))
    except (zenoh.ZError, OSError) as err:
        print(f"error: {args.config}: {err}", file=sys.stderr)
        return 2
    print(f"zenoh router {session.zid()} up, config {args.config}", flush=True)
    signal.sigwait(STOP)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
