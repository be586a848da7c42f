"""`python -m litee serve [OPTIONS]`: runs litee-server from the installed wheel.

The server is the same Rust code as the `litee-server` binary; see
`python -m litee serve --help` for its options.
"""

import sys

from litee import _engine

USAGE = "usage: python -m litee serve [OPTIONS]   (python -m litee serve --help for the options)"


def main(argv: list[str]) -> int:
    if not argv or argv[0] != "serve":
        print(USAGE, file=sys.stderr)
        return 2
    try:
        return _engine.serve(argv[1:])
    except KeyboardInterrupt:  # the server already stopped cleanly on SIGINT
        return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
