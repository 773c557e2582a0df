"""``python -m sim_backends.cpv_firmware --pty | --tcp HOST:PORT [key=value ...]``: ``cli.serve``."""

import sys

from sim_backends.cpv_firmware.cli import serve

sys.exit(serve(sys.argv[1:]))
